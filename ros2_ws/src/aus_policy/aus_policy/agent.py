"""The learned recovery policies (SPEC 3): one actor-critic whose parts are switches.

`AgentConfig` picks the encoder, the action head, the exploration guide and whether the
policy carries a GRU trajectory code; every learned method of the comparison is a config:

| method            | encoder | head     | guide    | recurrent |
|-------------------|---------|----------|----------|-----------|
| MPGPD-RC teacher  | mge     | joint    | metapath | no        |
| MPGPD-RC student  | mge     | shortlist| none     | yes       |
| student-joint     | mge     | joint    | none     | yes       |
| student-factored  | mge     | factored | none     | yes       |
| w/o MPA           | mge     | joint    | none     | no        |
| w/o MGE (teacher) | gcn     | joint    | metapath | no        |
| CGPPO             | gcn     | joint    | carci    | no        |
| EGCN              | egcn    | joint    | none     | no        |

Encoders (all `MGE` modules, so pooling and semantic fusion are one code): "mge" runs one
attention stack per meta-path over E_k; "egcn" a multi-layer attention GCN over the live
links (one channel); "gcn" a GCN over the live links (one channel). After the encoder a
failed node reads its orphaned peers through one attention layer: failed nodes have no
live link and no meta-path pair, and which links they lost is what makes them worth
repairing.

Heads. "joint" scores every feasible pair (the teacher: `PairPolicyHead` over the pairs,
plus the no-op). "factored" chooses the failed node v first (no-op or one of the nodes
with a feasible pair), then u among v's candidates: log p(v, u) = log p(v) + log p(u | v).
"shortlist" (the student) is the joint policy decoded through a node stage: at decision
time a node scorer keeps the `shortlist` most promising failed nodes and only their
candidates are listed, previewed and scored by the joint pair head (with the no-op); it is
trained on the joint distribution plus a cross-entropy of the node scorer against the
teacher's probability of acting on each node. Both node stages read z_v, the context and
`repair_features` (candidate and orphaned-link counts, no previews), so neither ever
previews every feasible pair at decision time, which is what makes them cheap on a large swarm.

[R] choices:
- Pair features: the action's one-step preview (links restored, operation-loop links,
  change in f, change in the raw loop count, meta-path completion, replacement), signed
  log1p-scaled. The simulator computes these facts for the meta-path mask anyway; CGPPO's
  CARCI is the change in f.
- The exploration guide is a relaxed mask m + eps (1 - m) on the pairs (SPEC 2.6):
  "metapath": m = completes a meta-path instance (MPGPD-RC); "carci": m = raises f (CGPPO);
  "none": no mask. It is part of the policy, so the teacher acts under it too.
- The active meta-path at step t (which block of z_t = concat_k(e_k) the GRU sees) is the
  one with the largest semantic weight beta_k at that step.
- The context every head reads is tanh(W [s, t / horizon, c]) (c: the GRU code, if any).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from aus_msgs_py.messages import TeacherStep
from aus_sim.env import node_features
from aus_sim.budget import check_budget
from aus_sim.episode import Action, Actions, EpisodeSpec
from aus_sim.metapaths import METAPATHS
from aus_sim.model import DI, IT, SD, TS, NodeState
from aus_sim.swarm import PreviewChange, Previews, SwarmState

from .baselines import episode_rng
from .checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from .mge import MGE, MetaPathAttention, MGEOutput
from .policy_head import DEFAULT_EPS, PairPolicyHead

LOOP_EDGE_TYPES = np.array([TS, SD, DI, IT])
ENCODERS = ("mge", "gcn", "egcn")
HEADS = ("joint", "factored", "shortlist")
GUIDES = ("metapath", "carci", "none")
N_PAIR_FEATURES = 6
N_REPAIR_FEATURES = 3  # per failed node, for the node stages (factored, shortlist)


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
    shortlist: int = 24  # failed nodes whose candidates the shortlist head scores at decision time (chosen on validation)

    def __post_init__(self) -> None:
        for name, value, valid in (("encoder", self.encoder, ENCODERS), ("head", self.head, HEADS), ("guide", self.guide, GUIDES)):
            if value not in valid:
                raise ValueError(f"{name} must be one of {', '.join(valid)}, got {value!r}")
        if min(self.dim, self.layers, self.hidden, self.gru_hidden, self.shortlist) < 1:
            raise ValueError("dim, layers, hidden, gru_hidden and shortlist must be positive")
        if not 0.0 < self.eps <= 1.0:
            raise ValueError(f"eps must be in (0, 1], got {self.eps}")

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
    "wo-mpa": AgentConfig(guide="none"),
    "wo-mge": AgentConfig(encoder="gcn"),
    "cgppo": AgentConfig(encoder="gcn", guide="carci"),
    "egcn": AgentConfig(encoder="egcn", guide="none", layers=2),
}


# ----- observations ----------------------------------------------------------------------------
@dataclass
class Observation:
    """What the agent reads from one state (numpy, no torch): built by `observe`."""

    x: np.ndarray  # (N, N_FEATURES) node features
    edge_sets: list[np.ndarray]  # one (2, M_k) [v; u] per encoder channel
    orphan_edges: np.ndarray  # (2, O) [failed v; its active peer]
    node_mask: np.ndarray  # (N,) not failed
    time: float  # t / horizon
    pv: np.ndarray  # (M,) feasible pairs, sorted by (v, u)
    pu: np.ndarray
    features: np.ndarray | None = None  # (M, N_PAIR_FEATURES), None until previewed
    guide: np.ndarray | None = None  # (M,) bool exploration mask m
    repair: np.ndarray | None = None  # (N, N_REPAIR_FEATURES) what repairing each node offers (factored heads)

    @property
    def n_pairs(self) -> int:
        return len(self.pv)


def live_link_pairs(state: SwarmState) -> np.ndarray:
    """The live links in both directions, (2, 2L) [v; u]."""
    live = state.live()
    src, dst = state.src[live].astype(np.int64), state.dst[live].astype(np.int64)
    return np.stack([np.concatenate([dst, src]), np.concatenate([src, dst])])


def preview_features(state: SwarmState, pv: np.ndarray, pu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features (M, 6) float32, meta-path completion (M,), raises f (M,)) of pairs, from one preview pass."""
    p = state.previews_of(pv, pu)
    return features_of(p), np.asarray(p.metapath, bool), np.asarray(p.gain > 0, bool)


def features_of(p: Previews) -> np.ndarray:
    """The (M, 6) float32 pair features of previews."""
    signed = lambda a: np.sign(a) * np.log1p(np.abs(a))  # noqa: E731
    return np.stack(
        [np.log1p(p.links), np.log1p(p.loop_links), signed(p.gain), signed(p.new_loops), p.metapath, p.replacement], axis=1
    ).astype(np.float32)


def observe(state: SwarmState, horizon: int, config: AgentConfig, previews: bool = True, pairs: bool = True) -> Observation:
    """The agent's view of a state. `previews=False` leaves the pair features for later;
    `pairs=False` does not list the feasible pairs at all (the factored and shortlist heads
    at decision time find their candidates node by node)."""
    pv, pu = state.feasible_pairs() if pairs else (np.empty(0, np.int64), np.empty(0, np.int64))
    edge_sets = state.metapath_pairs() if config.encoder == "mge" else [live_link_pairs(state)]
    _, orphan_v, orphan_peer, _, _ = state.orphans()
    obs = Observation(
        x=node_features(state, horizon),
        edge_sets=[np.asarray(e, np.int64) for e in edge_sets],
        orphan_edges=np.stack([orphan_v, orphan_peer]).astype(np.int64),
        node_mask=state.state != NodeState.FAILED,
        time=state.t / horizon,
        pv=pv,
        pu=pu,
    )
    if previews and pairs:
        add_previews(obs, state, config)
    if config.head != "joint":
        obs.repair = repair_features(state)
    return obs


def repair_features(state: SwarmState) -> np.ndarray:
    """Per node, log1p of: its feasible candidates, its orphaned links, and those on the
    operation loop (T->S, S->D, D->I, I->T). Counted from the factored feasible set and the
    orphan list, without listing or previewing pairs: what the factored head's first stage
    knows about a failed node besides its embedding."""
    n = state.n_nodes
    feasible = state.feasible()
    as_v, _ = feasible.pair_counts()
    _, v, _, _, etype = state.orphans()
    out = np.zeros((n, N_REPAIR_FEATURES), np.float32)
    out[feasible.nodes, 0] = as_v
    out[:, 1] = np.bincount(v, minlength=n)
    out[:, 2] = np.bincount(v[np.isin(etype, LOOP_EDGE_TYPES)], minlength=n)
    return np.log1p(out)


def add_previews(obs: Observation, state: SwarmState, config: AgentConfig) -> None:
    features, metapath, raises_f = preview_features(state, obs.pv, obs.pu)
    obs.features = features
    obs.guide = {"metapath": metapath, "carci": raises_f, "none": np.ones(len(obs.pv), bool)}[config.guide]


class Batch(NamedTuple):
    """Observations of B graphs as one disjoint graph (node ids offset graph by graph)."""

    x: torch.Tensor
    edge_sets: list[torch.Tensor]
    orphan_edges: torch.Tensor
    node_mask: torch.Tensor
    graph: torch.Tensor  # (N_total,) graph of each node
    time: torch.Tensor  # (B,)
    pv: torch.Tensor  # (M_total,) global node ids
    pu: torch.Tensor
    pair_graph: torch.Tensor  # (M_total,) graph of each pair
    pair_start: torch.Tensor  # (B,) index of each graph's first pair
    features: torch.Tensor
    guide: torch.Tensor
    repair: torch.Tensor  # (N_total, N_REPAIR_FEATURES)

    @property
    def n_graphs(self) -> int:
        return len(self.time)


def collate(observations: list[Observation]) -> Batch:
    sizes = np.array([len(o.x) for o in observations])
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    pairs = np.array([o.n_pairs for o in observations])
    channels = len(observations[0].edge_sets)

    def cat(arrays, dtype):
        return torch.from_numpy(np.concatenate(arrays).astype(dtype, copy=False))

    def shifted(get):
        return torch.from_numpy(np.concatenate([get(o) + off for o, off in zip(observations, offsets)], axis=-1))

    features = [o.features if o.features is not None else np.zeros((o.n_pairs, N_PAIR_FEATURES), np.float32) for o in observations]
    guide = [o.guide if o.guide is not None else np.ones(o.n_pairs, bool) for o in observations]
    return Batch(
        x=cat([o.x for o in observations], np.float32),
        edge_sets=[shifted(lambda o: o.edge_sets[k]) for k in range(channels)],
        orphan_edges=shifted(lambda o: o.orphan_edges),
        node_mask=cat([o.node_mask for o in observations], bool),
        graph=torch.from_numpy(np.repeat(np.arange(len(observations)), sizes)),
        time=torch.tensor([o.time for o in observations], dtype=torch.float32),
        pv=shifted(lambda o: o.pv),
        pu=shifted(lambda o: o.pu),
        pair_graph=torch.from_numpy(np.repeat(np.arange(len(observations)), pairs)),
        pair_start=torch.from_numpy(np.concatenate([[0], np.cumsum(pairs)[:-1]])),
        features=torch.from_numpy(np.concatenate(features).reshape(-1, N_PAIR_FEATURES)),
        guide=cat(guide, bool),
        repair=torch.from_numpy(np.concatenate([o.repair if o.repair is not None else np.zeros((len(o.x), N_REPAIR_FEATURES), np.float32) for o in observations])),
    )


# ----- distributions ---------------------------------------------------------------------------
def segment_logsumexp(values: torch.Tensor, index: torch.Tensor, n_segments: int) -> torch.Tensor:
    """log sum exp of `values` per group of `index` (-inf for empty groups)."""
    top = values.new_full((n_segments,), float("-inf")).scatter_reduce(0, index, values.detach(), reduce="amax")
    safe = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
    total = values.new_zeros(n_segments).index_add_(0, index, (values - safe[index]).exp())
    return total.log() + safe


class ActionLogProbs(NamedTuple):
    """Normalised log-probabilities over [no-op] + the feasible pairs of every graph of a batch.

    An action is a candidate index per graph: 0 the no-op, i >= 1 its i-th pair."""

    noop: torch.Tensor  # (B,)
    pairs: torch.Tensor  # (M_total,)
    pair_graph: torch.Tensor
    pair_start: torch.Tensor

    def log_prob(self, index: torch.Tensor) -> torch.Tensor:
        """(B,) candidate indices -> (B,) log-probabilities."""
        at = (self.pair_start + index - 1).clamp(min=0, max=max(len(self.pairs) - 1, 0))
        pair = self.pairs[at] if len(self.pairs) else self.noop.new_zeros(len(index))
        return torch.where(index == 0, self.noop, pair)

    def entropy(self) -> torch.Tensor:
        plogp = self.pairs.exp() * self.pairs
        pair_part = self.noop.new_zeros(len(self.noop)).index_add_(0, self.pair_graph, plogp.nan_to_num(0.0))
        return -(self.noop.exp() * self.noop + pair_part)

    def _best(self, noop: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
        """Per graph, the candidate index of the largest score (ties: the lowest index)."""
        b = len(noop)
        top = noop.clone().scatter_reduce(0, self.pair_graph, pairs, reduce="amax")
        local = torch.arange(len(pairs)) - self.pair_start[self.pair_graph] + 1
        hit = torch.where(pairs == top[self.pair_graph], local, torch.full_like(local, torch.iinfo(torch.long).max))
        first = torch.full((b,), torch.iinfo(torch.long).max).scatter_reduce(0, self.pair_graph, hit, reduce="amin")
        return torch.where(noop >= top, torch.zeros_like(first), first)

    def mode(self) -> torch.Tensor:
        return self._best(self.noop, self.pairs)

    def sample(self, generator: torch.Generator) -> torch.Tensor:
        """Gumbel-max: one candidate index per graph."""
        gumbel = -torch.empty(len(self.noop) + len(self.pairs)).exponential_(generator=generator).log()
        return self._best(self.noop + gumbel[: len(self.noop)], self.pairs + gumbel[len(self.noop) :])

    def probs_of(self, graph: int) -> torch.Tensor:
        """(M_b + 1,) probabilities of one graph, the no-op first."""
        start = int(self.pair_start[graph])
        count = int((self.pair_graph == graph).sum())
        return torch.cat([self.noop[graph : graph + 1], self.pairs[start : start + count]]).exp()


def normalise(noop: torch.Tensor, pairs: torch.Tensor, pair_graph: torch.Tensor, pair_start: torch.Tensor) -> ActionLogProbs:
    b = len(noop)
    groups = torch.cat([torch.arange(b), pair_graph])
    log_z = segment_logsumexp(torch.cat([noop, pairs]), groups, b)
    return ActionLogProbs(noop - log_z, pairs - log_z[pair_graph], pair_graph, pair_start)


# ----- the network -----------------------------------------------------------------------------
class Encoded(NamedTuple):
    z: torch.Tensor  # (N_total, dim) node embeddings after the orphan layer
    out: MGEOutput  # the encoder's output (batched shapes)


class Agent(nn.Module):
    def __init__(self, config: AgentConfig):
        super().__init__()
        self.config = config
        c = config
        layer = "gcn" if c.encoder == "gcn" else "attention"
        layers = max(c.layers, 2) if c.encoder in ("gcn", "egcn") else c.layers
        self.encoder = MGE(dim=c.dim, n_metapaths=c.channels, layers=layers, layer=layer)
        self.orphans = MetaPathAttention(c.dim, c.dim)
        self.gru = nn.GRUCell(c.channels * c.dim, c.gru_hidden) if c.recurrent else None
        self.context = nn.Linear(c.dim + 1 + (c.gru_hidden if c.recurrent else 0), c.dim)
        self.pairs = PairPolicyHead(c.dim, c.hidden, n_features=N_PAIR_FEATURES)
        node_stage = c.head != "joint"
        self.nodes = nn.Sequential(nn.Linear(2 * c.dim + N_REPAIR_FEATURES, c.hidden), nn.ReLU(), nn.Linear(c.hidden, 1)) if node_stage else None
        self.critic = nn.Sequential(nn.Linear(c.dim, c.hidden), nn.Tanh(), nn.Linear(c.hidden, 1))

    def embed(self, batch: Batch) -> MGEOutput:
        """The encoder's output alone (what MGE pre-training trains), without the orphan layer."""
        return self.encoder(batch.x, batch.edge_sets, batch.node_mask, batch.graph, batch.n_graphs)

    def encode(self, batch: Batch) -> Encoded:
        out = self.embed(batch)
        return Encoded(self.orphans(out.fused, batch.orphan_edges), out)

    def path_code_input(self, out: MGEOutput) -> torch.Tensor:
        """z_t = concat_k(e_k) masked by the one-hot of the active meta-path, (B, K * dim)."""
        active = nn.functional.one_hot(out.beta.argmax(-1), self.config.channels).to(out.path_states)
        return (out.path_states * active[..., None]).flatten(1)

    def contexts(self, batch: Batch, state: torch.Tensor, code: torch.Tensor | None) -> torch.Tensor:
        parts = [state, batch.time[:, None]] + ([code] if self.config.recurrent else [])
        return torch.tanh(self.context(torch.cat(parts, dim=1)))

    def value(self, context: torch.Tensor) -> torch.Tensor:
        return self.critic(context).squeeze(-1)

    def log_probs(self, batch: Batch, z: torch.Tensor, context: torch.Tensor) -> ActionLogProbs:
        """The policy over every feasible pair of every graph (the batch must carry previews)."""
        noop = self.pairs.noop(context).squeeze(-1)
        logits = self.pairs.pair_logits(z, context[batch.graph], batch.pv, batch.pu, batch.features)
        if self.config.head != "factored":
            if self.config.guide != "none":
                logits = logits + torch.where(batch.guide, 0.0, float(np.log(self.config.eps)))
            return normalise(noop, logits, batch.pair_graph, batch.pair_start)
        nodes, node_of_pair = torch.unique(batch.pv, return_inverse=True)
        stage_one = normalise(noop, self.node_logits(z, context, batch.graph, nodes, batch.repair), batch.graph[nodes], batch.pair_start)
        within = logits - segment_logsumexp(logits, node_of_pair, len(nodes))[node_of_pair]
        return ActionLogProbs(stage_one.noop, stage_one.pairs[node_of_pair] + within, batch.pair_graph, batch.pair_start)

    def shortlist_log_probs(self, batch: Batch, z: torch.Tensor, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The shortlist head's node scorer as a distribution over each graph's nodes with a
        feasible pair: (log p(v) per such node, the node index of every pair)."""
        nodes, node_of_pair = torch.unique(batch.pv, return_inverse=True)
        logits = self.node_logits(z, context, batch.graph, nodes, batch.repair)
        node_graph = batch.graph[nodes]
        return logits - segment_logsumexp(logits, node_graph, batch.n_graphs)[node_graph], node_of_pair

    def node_logits(self, z: torch.Tensor, context: torch.Tensor, graph: torch.Tensor, nodes: torch.Tensor, repair: torch.Tensor) -> torch.Tensor:
        return self.nodes(torch.cat([z[nodes], context[graph[nodes]], repair[nodes]], dim=1)).squeeze(-1)

    def forward(self, batch: Batch, code: torch.Tensor | None = None):
        """(ActionLogProbs, values (B,), encoder output) for a batch; `code` (B, gru_hidden)
        is the GRU code after this step (recurrent configs only)."""
        z, out = self.encode(batch)
        context = self.contexts(batch, out.state, code)
        return self.log_probs(batch, z, context), self.value(context), out


def teacher_step(
    episode: int, step: int, stamp_ns: int, probs: torch.Tensor, obs: Observation, path_states: torch.Tensor, beta: torch.Tensor,
    value: float, policy: str,
) -> TeacherStep:
    """The agent's output behind one action as /aus/teacher carries it: its distribution over
    [no-op] + the observation's pairs, e_k per meta-path, the active one, the critic's value."""
    probs = probs.detach().to(torch.float32)
    return TeacherStep(
        episode=episode, step=step, stamp_ns=stamp_ns, pv=obs.pv.astype(np.int32), pu=obs.pu.astype(np.int32),
        probs=(probs / probs.sum()).numpy(), path_embeddings=path_states.detach().numpy().astype(np.float32),
        active_path=int(beta.argmax()), value=float(value), policy=policy,
    )  # fmt: skip


# ----- checkpoints -----------------------------------------------------------------------------
def save_agent(path, agent: Agent, kind: str, extra: dict | None = None):
    """An agent as a checkpoint of `kind` (a METHODS name), with its config."""
    return save_checkpoint(path, kind=kind, config=agent.config.as_dict(), state_dict=agent.state_dict(), extra=extra)


def load_agent(path, kind: str | None = None) -> tuple[Agent, Checkpoint]:
    """The agent of a checkpoint (CheckpointError if it is not an agent of `kind` of this build)."""
    checkpoint = load_checkpoint(path, expected_kind=kind)
    try:
        agent = Agent(AgentConfig(**checkpoint.config))
        agent.load_state_dict(checkpoint.state_dict)
    except (TypeError, ValueError, RuntimeError) as error:
        raise CheckpointError(path, f"not an agent of this build: {error}") from None
    return agent.eval(), checkpoint


# ----- the policy ------------------------------------------------------------------------------
class _View(NamedTuple):
    """What `LearnedPolicy` reads from one state: embeddings, context, encoder output and
    the observation (None: not built for this state)."""

    z: torch.Tensor
    context: torch.Tensor
    out: MGEOutput
    obs: Observation | None


class LearnedPolicy:
    """A trained `Agent` behind the `Policy` interface: the most likely action of its
    distribution (or a sample with `sample=True`), the GRU code carried through the episode.
    With a joint head, `output(episode, step, stamp_ns)` is the last decision's TeacherStep
    (what a live teacher publishes on /aus/teacher). `shortlist` decodes a shortlist head
    with that many nodes instead of its config's (the weights are the same). With a budget
    (`act_list`) the later choices of a step reuse its embeddings, or re-encode the state
    their predecessors left with `reencode=True`."""

    def __init__(
        self, agent: Agent, name: str = "learned", sample: bool = False, seed: int = 0, shortlist: int | None = None, reencode: bool = False,
    ):  # fmt: skip
        if shortlist is not None and (agent.config.head != "shortlist" or shortlist < 1):
            raise ValueError(f"shortlist={shortlist}: only a shortlist head takes one, and it must be at least 1 (this head: {agent.config.head})")
        self.agent = agent.eval()
        self.name = name
        self.sample = sample
        self.seed = seed
        self.shortlist = agent.config.shortlist if shortlist is None else shortlist
        self.reencode = reencode
        self.horizon = 1
        self.code: torch.Tensor | None = None
        self.generator = torch.Generator().manual_seed(seed)
        self._last = None  # (observation, log-probabilities, encoder output, context) of the last joint decision

    def reset(self, spec: EpisodeSpec) -> None:
        self.horizon = spec.horizon
        c = self.agent.config
        self.code = torch.zeros(1, c.gru_hidden) if c.recurrent else None
        self.generator = torch.Generator().manual_seed(int(episode_rng(self.seed, spec, "learned").integers(2**62)))

    @torch.no_grad()
    def act(self, state: SwarmState) -> Action:
        chosen = self.act_list(state, 1)
        return chosen[0] if chosen else None

    @torch.no_grad()
    def act_list(self, state: SwarmState, budget: int) -> Actions:
        """Up to `budget` actions (SPEC 2.7), an ordered choice without replacement.

        The state is encoded, and the GRU stepped, once per step. Each later choice is
        made on a copy with the earlier ones applied: its feasible candidates, their
        previews and the repair features are listed again there, so the head never
        chooses a pair an earlier choice made infeasible or pointless; the embeddings are
        re-encoded on the copy only with `reencode=True`. It stops at the first no-op.
        The log-probability of the set is the sum over its choices. With a joint head,
        `output` gives the distribution of the first choice."""
        budget = check_budget(budget)
        view = self._view(state, step_code=True)
        self._last = None
        if self.agent.config.head == "shortlist" and not self.reencode:
            return self._shortlist_list(state, view, budget)
        chosen, virtual = [], state
        while len(chosen) < budget:
            if chosen:
                virtual = state.copy() if virtual is state else virtual
                virtual.apply(*chosen[-1])  # feasible there: chosen among the copy's feasible pairs
                view = self._view(virtual, step_code=False) if self.reencode else view._replace(obs=None)
            action = self._choose(virtual, view, remember=not chosen)
            if action is None:
                break
            chosen.append(action)
        return chosen

    def _view(self, state: SwarmState, step_code: bool) -> "_View":
        """The agent's reading of a state; `step_code` advances the GRU code (once per step:
        the later choices of a step read the code as it is)."""
        agent, config = self.agent, self.agent.config
        obs = observe(state, self.horizon, config, pairs=config.head == "joint")
        batch = collate([obs])
        z, out = agent.encode(batch)
        if config.recurrent and step_code:
            self.code = agent.gru(agent.path_code_input(out), self.code)
        return _View(z, agent.contexts(batch, out.state, self.code), out, obs)

    def _choose(self, state: SwarmState, view: "_View", remember: bool) -> Action:
        """One choice on `state` with the view's embeddings and context. Without the view's
        observation (a later choice that is not re-encoded) the pairs (joint head) or the
        repair features (node stages) are read from `state`; `remember` keeps the joint
        head's distribution for `output`."""
        agent, config = self.agent, self.agent.config
        z, context = view.z, view.context
        if config.head != "joint":
            repair = torch.from_numpy(view.obs.repair if view.obs is not None else repair_features(state))
            act = self._act_factored if config.head == "factored" else self._act_shortlist
            return act(state, z, context, repair)
        obs = view.obs if view.obs is not None else observe(state, self.horizon, config)
        log_probs = agent.log_probs(collate([obs]), z, context)
        if remember:
            self._last = (obs, log_probs, view.out, context)
        index = self._pick(log_probs.noop, log_probs.pairs)  # one graph: (1,) and (M,)
        return None if index == 0 else (int(obs.pv[index - 1]), int(obs.pu[index - 1]))

    @property
    def has_distribution(self) -> bool:
        """Whether `output` gives a distribution over every feasible pair (joint heads only)."""
        return self.agent.config.head == "joint"

    @torch.no_grad()
    def output(self, episode: int, step: int, stamp_ns: int) -> TeacherStep | None:
        """The last decision as a TeacherStep (None before any, or with a node-stage head)."""
        if self._last is None:
            return None
        obs, log_probs, out, context = self._last
        value = float(self.agent.value(context)[0])
        return teacher_step(episode, step, stamp_ns, log_probs.probs_of(0), obs, out.path_states[0], out.beta[0], value, self.name)

    def _pick(self, noop: torch.Tensor, logits: torch.Tensor) -> int:
        """The candidate index of one graph's decision: 0 the no-op (`noop`, (1,)), i >= 1 the
        i-th of `logits`; `ActionLogProbs.mode` or `.sample` (the same Gumbel draws) of their
        distribution. Log-probabilities or raw logits give the same choice (up to float
        ties), and raw logits skip the normalisation: about 0.3 ms per decision at 185 nodes."""
        scores = torch.cat([noop, logits])
        if self.sample:
            scores = scores - torch.empty(len(scores)).exponential_(generator=self.generator).log()
        return int(scores.argmax())  # ties: the first, as in `mode`

    def _act_factored(self, state: SwarmState, z: torch.Tensor, context: torch.Tensor, repair: torch.Tensor) -> Action:
        """Choose v among the nodes with a feasible pair (or the no-op), then list, preview
        and score only v's candidates: the full pair list is never built."""
        agent = self.agent
        nodes = torch.from_numpy(state.feasible().acting_nodes())
        if len(nodes) == 0:
            return None
        one_graph = torch.zeros(len(z), dtype=torch.long)
        index = self._pick(agent.pairs.noop(context).squeeze(-1), agent.node_logits(z, context, one_graph, nodes, repair))
        if index == 0:
            return None
        return self._act_among(state, z, context, nodes[index - 1 : index].numpy(), noop=None)

    def _act_shortlist(self, state: SwarmState, z: torch.Tensor, context: torch.Tensor, repair: torch.Tensor) -> Action:
        """Keep the `shortlist` nodes the node scorer ranks highest, then choose among their
        candidates and the no-op with the joint pair head."""
        pairs = self._shortlisted(state, z, context, repair)
        if pairs is None:
            return None
        pv, pu, logits, _ = pairs
        choice = self._pick(self.agent.pairs.noop(context).squeeze(-1), logits)
        return None if choice == 0 else (int(pv[choice - 1]), int(pu[choice - 1]))

    def _shortlist_list(self, state: SwarmState, view: "_View", budget: int) -> Actions:
        """The shortlist head's action list, incrementally: the candidates of the shortlisted
        nodes are previewed and scored once; after each choice (applied to a copy) only the
        pairs it may have changed (`SwarmState.apply_tracked`) are previewed and scored again,
        and those it made infeasible drop out. When none is left the node scorer shortlists
        again on the copy. Its first choice is `_act_shortlist`'s."""
        z, context = view.z, view.context
        noop = self.agent.pairs.noop(context).squeeze(-1)
        chosen, virtual = [], state
        pairs = self._shortlisted(state, z, context, torch.from_numpy(view.obs.repair))
        while pairs is not None and len(chosen) < budget:
            pv, pu, logits, _ = pairs
            choice = self._pick(noop, logits)
            if choice == 0:
                break
            chosen.append((int(pv[choice - 1]), int(pu[choice - 1])))
            if len(chosen) == budget:
                break
            virtual = state.copy() if virtual is state else virtual
            _, change = virtual.apply_tracked(*chosen[-1])  # feasible: one of the copy's feasible pairs
            pairs = self._rescored(virtual, z, context, pairs, change)
            if pairs is None:
                pairs = self._shortlisted(virtual, z, context, torch.from_numpy(repair_features(virtual)))
        return chosen

    def _shortlisted(self, state: SwarmState, z: torch.Tensor, context: torch.Tensor, repair: torch.Tensor) -> "_Scored | None":
        """The candidates of the `shortlist` nodes the node scorer ranks highest, previewed and
        scored (None if no node has a feasible pair)."""
        nodes = state.feasible().acting_nodes()
        if len(nodes) == 0:
            return None
        if len(nodes) > self.shortlist:
            scores = self.agent.node_logits(z, context, torch.zeros(len(z), dtype=torch.long), torch.from_numpy(nodes), repair)
            nodes = np.sort(nodes[scores.topk(self.shortlist).indices.numpy()])
        pv, pu = state.feasible().pairs(nodes)
        return self._scored(state, z, context, pv, pu)

    def _scored(self, state: SwarmState, z: torch.Tensor, context: torch.Tensor, pv: np.ndarray, pu: np.ndarray) -> "_Scored":
        p = state.previews_of(pv, pu)
        logits = self.agent.pairs.pair_logits(z, context[0], torch.from_numpy(pv), torch.from_numpy(pu), torch.from_numpy(features_of(p)))
        return _Scored(pv, pu, logits, p.links)

    def _rescored(self, state: SwarmState, z: torch.Tensor, context: torch.Tensor, pairs: "_Scored", change: PreviewChange) -> "_Scored | None":
        """`pairs` after an action: the stale ones previewed and scored again on `state`, the
        infeasible ones (no link to restore) left out; None if none is left."""
        stale = np.flatnonzero(change.stale(pairs.pv, pairs.pu))
        fresh = self._scored(state, z, context, pairs.pv[stale], pairs.pu[stale])
        logits, links = pairs.logits.clone(), pairs.links.copy()
        logits[stale], links[stale] = fresh.logits, fresh.links
        keep = links > 0
        if not keep.any():
            return None
        return _Scored(pairs.pv[keep], pairs.pu[keep], logits[torch.from_numpy(keep)], links[keep])

    def _act_among(self, state: SwarmState, z: torch.Tensor, context: torch.Tensor, nodes: np.ndarray, noop: torch.Tensor | None) -> Action:
        """List, preview and score the candidates of `nodes` only; choose one of them, or the
        no-op when its logit `noop` is given."""
        pv, pu = state.feasible().pairs(nodes)
        scored = self._scored(state, z, context, pv, pu)
        choice = self._pick(scored.logits.new_full((1,), float("-inf")) if noop is None else noop, scored.logits)
        return None if choice == 0 else (int(pv[choice - 1]), int(pu[choice - 1]))


class _Scored(NamedTuple):
    """Candidate pairs with their logits and the links each restores (0: infeasible)."""

    pv: np.ndarray
    pu: np.ndarray
    logits: torch.Tensor
    links: np.ndarray


@dataclass
class ParameterCount:
    total: int
    by_part: dict[str, int] = field(default_factory=dict)


def parameter_count(agent: Agent) -> ParameterCount:
    parts = {name: sum(p.numel() for p in module.parameters()) for name, module in agent.named_children()}
    return ParameterCount(sum(parts.values()), parts)
