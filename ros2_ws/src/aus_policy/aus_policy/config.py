"""The learned recovery policies (SPEC 3) as configurations of one actor-critic (`agent.Agent`).

`AgentConfig` picks the encoder, the action head, the exploration guide and whether the
policy carries a GRU trajectory code; every learned method of the comparison is a config:

| method            | encoder | head     | guide    | recurrent |
|-------------------|---------|----------|----------|-----------|
| MPGPD-RC teacher  | mge     | joint    | metapath | no        |
| MPGPD-RC student  | mge     | shortlist| none     | yes       |
| student-joint     | mge     | joint    | none     | yes       |
| student-factored  | mge     | factored | none     | yes       |
| w/o mask          | mge     | joint    | none     | no        |
| w/o MGE (teacher) | gcn     | joint    | metapath | no        |
| CGPPO             | gcn     | joint    | carci    | no        |
| EGCN              | egcn    | joint    | none     | no        |

The paper's w/o MPA ablation is the teacher alone, trained by PPO with no distillation: the
teacher row. "w/o mask" (kind wo-mask; wo-mpa before 2026-12-24, still read) is an extra
ablation of ours: the teacher trained without its meta-path mask.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from aus_sim.metapaths import METAPATHS
from aus_sim.observation import GUIDES

from .policy_head import DEFAULT_EPS

ENCODERS = ("mge", "gcn", "egcn")
HEADS = ("joint", "factored", "shortlist")
NOOPS = ("context", "gate")  # the no-op logit: `policy_head.PairPolicyHead.noop_logits`


@dataclass(frozen=True)
class AgentConfig:
    encoder: str = "mge"
    head: str = "joint"
    guide: str = "metapath"
    recurrent: bool = False
    dim: int = 128  # the paper's embedding dimension (the student is narrower)
    layers: int = 1  # encoder layers per channel
    hidden: int = 64  # width of the head and critic MLPs
    gru_hidden: int = 128
    eps: float = DEFAULT_EPS  # the relaxed mask's weight on unguided pairs
    # failed nodes whose candidates the shortlist head scores at decision time (chosen on validation)
    shortlist: int = 24
    noop: str = "context"  # "gate": p(no-op) = sigmoid(MLP(context, the listed pairs' previews)), decided first (joint and shortlist heads)
    # K >= 1: a joint head chooses among Greedy's top K pairs and the no-op only (the rollout planner's options),
    # reading their next-step features too, with a learned bias towards Greedy's own action; 0: every feasible pair
    rerank: int = 0

    def __post_init__(self) -> None:
        for name, value, valid in (
            ("encoder", self.encoder, ENCODERS),
            ("head", self.head, HEADS),
            ("guide", self.guide, GUIDES),
            ("noop", self.noop, NOOPS),
        ):
            if value not in valid:
                raise ValueError(f"{name} must be one of {', '.join(valid)}, got {value!r}")
        if min(self.dim, self.layers, self.hidden, self.gru_hidden, self.shortlist) < 1:
            raise ValueError("dim, layers, hidden, gru_hidden and shortlist must be positive")
        if self.noop == "gate" and self.head == "factored":
            raise ValueError(
                "the no-op gate reads the listed pairs: a factored head chooses its node before any pair is listed"
            )
        if self.rerank < 0 or (self.rerank and self.head != "joint"):
            raise ValueError(
                f"rerank must be 0, or K >= 1 with the joint head (it scores Greedy's top K pairs), got {self.rerank} with the {self.head} head"
            )
        if not 0.0 < self.eps <= 1.0:
            raise ValueError(f"eps must be in (0, 1], got {self.eps}")

    @property
    def gated(self) -> bool:
        """Whether the no-op is a gate, decided first: act iff p(no-op) < 1/2, then the best pair."""
        return self.noop == "gate"

    @property
    def metapaths(self) -> bool:
        """Whether the encoder reads E_k per meta-path (the `ObservationView` of an agent)."""
        return self.encoder == "mge"

    @property
    def repair(self) -> bool:
        """Whether the head has a node stage, which reads per-node repair features."""
        return self.head != "joint"

    @property
    def channels(self) -> int:
        return len(METAPATHS) if self.encoder == "mge" else 1

    def as_dict(self) -> dict:
        return asdict(self)


# The learned methods of the comparison (SPEC 3) as configs; checkpoints record theirs.
METHODS: dict[str, AgentConfig] = {
    "teacher": AgentConfig(),
    "student": AgentConfig(head="shortlist", guide="none", recurrent=True, dim=32, hidden=32),
    "student-joint": AgentConfig(guide="none", recurrent=True, dim=32, hidden=32),
    "student-factored": AgentConfig(head="factored", guide="none", recurrent=True, dim=32, hidden=32),
    "wo-mask": AgentConfig(guide="none"),  # an extra ablation; the paper's w/o MPA is the teacher alone
    "wo-mge": AgentConfig(encoder="gcn"),
    "cgppo": AgentConfig(encoder="gcn", guide="carci"),
    "egcn": AgentConfig(encoder="egcn", guide="none", layers=2),
}
