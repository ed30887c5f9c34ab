"""The learned recovery policies (SPEC 3): one actor-critic whose parts are switches
(`config.AgentConfig`; the methods of the comparison are `config.METHODS`).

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
- The no-op's logit is an MLP of the context (`noop="context"`, every shipped model), or a
  stop gate that also reads the previews of the pairs the head favours (`noop="gate"`):
  p(no-op) = sigmoid(gate) whatever pairs are listed, and the decision is act iff
  p(no-op) < 1/2, then the most likely pair (`PairPolicyHead.noop_logits`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from aus_msgs_py.messages import TeacherStep
from aus_sim.observation import GAIN_FEATURE, N_PAIR_FEATURES, N_REPAIR_FEATURES, Observation

from .baselines import N_NEXT_FEATURES
from .batching import Batch
from .checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from .config import AgentConfig
from .distributions import ActionLogProbs, normalise, segment_logsumexp
from .mge import MGE, MetaPathAttention, MGEOutput
from .policy_head import PairPolicyHead

GREEDY_BIAS = 3.0  # the reranking head's initial bias towards Greedy's own action (learned)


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
        n_features = N_PAIR_FEATURES + (
            N_NEXT_FEATURES if c.rerank else 0
        )  # a reranking head also reads `next_step_features`
        self.pairs = PairPolicyHead(c.dim, c.hidden, n_features=n_features, noop_gate=c.gated)
        node_stage = c.head != "joint"
        self.nodes = (
            nn.Sequential(nn.Linear(2 * c.dim + N_REPAIR_FEATURES, c.hidden), nn.ReLU(), nn.Linear(c.hidden, 1))
            if node_stage
            else None
        )
        self.critic = nn.Sequential(nn.Linear(c.dim, c.hidden), nn.Tanh(), nn.Linear(c.hidden, 1))
        self.greedy_bias = nn.Parameter(torch.tensor(GREEDY_BIAS)) if c.rerank else None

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
        logits = self.pairs.pair_logits(z, context[batch.graph], batch.pv, batch.pu, batch.features)
        if self.config.head != "factored":
            if self.config.guide != "none":
                logits = logits + torch.where(batch.guide, 0.0, float(np.log(self.config.eps)))
            noop = self.pairs.noop_logits(context, logits, batch.features, batch.pair_graph)
            if self.greedy_bias is not None:
                noop, logits = self.with_greedy_bias(noop, logits, batch.features, batch.pair_graph, batch.pair_start)
            return normalise(noop, logits, batch.pair_graph, batch.pair_start)
        noop = self.pairs.noop_logits(context)
        nodes, node_of_pair = torch.unique(batch.pv, return_inverse=True)
        stage_one = normalise(
            noop, self.node_logits(z, context, batch.graph, nodes, batch.repair), batch.graph[nodes], batch.pair_start
        )
        within = logits - segment_logsumexp(logits, node_of_pair, len(nodes))[node_of_pair]
        return ActionLogProbs(
            stage_one.noop, stage_one.pairs[node_of_pair] + within, batch.pair_graph, batch.pair_start
        )

    def with_greedy_bias(
        self,
        noop: torch.Tensor,
        logits: torch.Tensor,
        features: torch.Tensor,
        pair_graph: torch.Tensor,
        pair_start: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A reranking head's (no-op, pair) logits with `greedy_bias` added to Greedy's own
        action in each graph: its first listed pair (Greedy's top) if that gains, else the no-op."""
        n_graphs = len(noop)
        listed = torch.bincount(pair_graph, minlength=n_graphs) > 0
        first = pair_start.clamp(max=max(len(logits) - 1, 0))
        acts = listed & (features[first, GAIN_FEATURE] > 0) if len(logits) else listed
        bonus = torch.zeros_like(logits)
        bonus[first[acts]] = 1.0
        return noop + self.greedy_bias * (~acts).to(noop), logits + self.greedy_bias * bonus

    def shortlist_log_probs(
        self, batch: Batch, z: torch.Tensor, context: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The shortlist head's node scorer as a distribution over each graph's nodes with a
        feasible pair: (log p(v) per such node, the node index of every pair)."""
        nodes, node_of_pair = torch.unique(batch.pv, return_inverse=True)
        logits = self.node_logits(z, context, batch.graph, nodes, batch.repair)
        node_graph = batch.graph[nodes]
        return logits - segment_logsumexp(logits, node_graph, batch.n_graphs)[node_graph], node_of_pair

    def node_logits(
        self, z: torch.Tensor, context: torch.Tensor, graph: torch.Tensor, nodes: torch.Tensor, repair: torch.Tensor
    ) -> torch.Tensor:
        return self.nodes(torch.cat([z[nodes], context[graph[nodes]], repair[nodes]], dim=1)).squeeze(-1)

    def forward(self, batch: Batch, code: torch.Tensor | None = None):
        """(ActionLogProbs, values (B,), encoder output) for a batch; `code` (B, gru_hidden)
        is the GRU code after this step (recurrent configs only)."""
        z, out = self.encode(batch)
        context = self.contexts(batch, out.state, code)
        return self.log_probs(batch, z, context), self.value(context), out


def teacher_step(
    episode: int,
    step: int,
    stamp_ns: int,
    probs: torch.Tensor,
    obs: Observation,
    path_states: torch.Tensor,
    beta: torch.Tensor,
    value: float,
    policy: str,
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


def with_noop(agent: Agent, noop: str) -> Agent:
    """The agent with another kind of no-op logit (`AgentConfig.noop`), every other weight
    kept: a gate starts from the context no-op's MLP, the pairs' previews weighted 0."""
    return reconfigured(agent, noop=noop)


def with_rerank(agent: Agent, k: int) -> Agent:
    """The agent as a reranking joint head over Greedy's top k pairs (`AgentConfig.rerank`),
    every weight kept but a node stage's (a shortlist student's node scorer)."""
    return reconfigured(agent, head="joint", rerank=k)


def reconfigured(agent: Agent, **changes) -> Agent:
    """The agent under a config with `changes` (only the no-op, head and rerank), every
    weight both configs share kept; a new gate reads the pairs' previews with weight 0."""
    assert set(changes) <= {"noop", "head", "rerank"}, changes
    config = replace(agent.config, **changes)
    if config == agent.config:
        return agent
    changed = Agent(config)
    weights, padded = changed.state_dict(), {}
    for (
        name,
        value,
    ) in agent.state_dict().items():  # wider pair features (a reranking head's): the new columns start at 0
        if name in weights and weights[name].shape != value.shape:
            assert value.shape[:-1] == weights[name].shape[:-1], (name, value.shape, weights[name].shape)
            padded[name] = torch.zeros_like(weights[name])
            padded[name][..., : value.shape[-1]] = value
    missing, unexpected = changed.load_state_dict({**agent.state_dict(), **padded}, strict=False)
    assert all(name.startswith("pairs.gate_from_pairs") or name == "greedy_bias" for name in missing), missing
    assert all(name.startswith("nodes.") for name in unexpected), unexpected
    if changed.pairs.gate_from_pairs is not None and agent.pairs.gate_from_pairs is None:
        nn.init.zeros_(changed.pairs.gate_from_pairs.weight)
    return changed.train(agent.training)


def load_agent(path, kind: str | None = None) -> tuple[Agent, Checkpoint]:
    """The agent of a checkpoint (CheckpointError if it is not an agent of `kind` of this build)."""
    checkpoint = load_checkpoint(path, expected_kind=kind)
    try:
        agent = Agent(AgentConfig(**checkpoint.config))
        agent.load_state_dict(checkpoint.state_dict)
    except (TypeError, ValueError, RuntimeError) as error:
        raise CheckpointError(path, f"not an agent of this build: {error}") from None
    return agent.eval(), checkpoint


@dataclass
class ParameterCount:
    total: int
    by_part: dict[str, int] = field(default_factory=dict)


def parameter_count(agent: Agent) -> ParameterCount:
    parts = {name: sum(p.numel() for p in module.parameters()) for name, module in agent.named_children()}
    return ParameterCount(sum(parts.values()), parts)
