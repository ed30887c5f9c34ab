"""The policy head over the (failed node v, acting node u) action space (SPEC 2.6, 3), pure torch.

The action set of a state is [no-op] + its feasible pairs, given as index tensors (pv, pu)
(`candidates(state)`), never as a dense N x N matrix. `PairPolicyHead` scores them from
the MGE node embeddings z (N, dim) and the global state s (dim,); `RelaxedMask` is the
teacher's exploration mask; `PairDistribution` is the resulting masked categorical with
`sample`, `mode`, `log_prob` and `entropy` in terms of actions (v, u) or None.

[R] choices:
- Pair logit = MLP([z_v, z_u, z_v * z_u, s, f_vu]) with one hidden layer (ReLU), f_vu optional
  per-pair features (`n_features`, e.g. the action's preview), which also reach the logit
  through a linear skip (w^T f_vu: an informative feature is usable from the first step). Its first
  layer is split by input block: W_v z_v + W_s s + b and W_u z_u are computed once per
  node, only W_p (z_v * z_u) runs per pair. This is the full (unfactorised) MLP, exactly;
  the split only saves work (per pair: dim x hidden multiply-adds).
- No-op logit = MLP(s), same hidden width: a learned function of the global state only.
  With `noop_gate` it is a stop gate instead: g = MLP over s and the mean preview features
  of the listed pairs under their softmax (the features of what the head would do; weights
  detached), plus the logsumexp of the pair logits, so that p(no-op) = sigmoid(g) and
  p(pair) = sigmoid(-g) softmax(pair logits): whether to act no longer depends on how many
  pairs are listed (a shortlist lists fewer than training saw) nor on their logits' scale.
- Pairs are scored in chunks of `chunk_size` (default 65,536) so the activations stay
  bounded; with gradients on, each chunk is checkpointed (recomputed in backward), so
  training memory is O(pairs) for the logits only, not O(pairs x hidden).
- RelaxedMask: log p'(a) = log p(a) + log w(a) - logsumexp over a of the same, with
  w = m + eps (1 - m) on pairs (m = `state.metapath_mask`) and w = 1 on the no-op (it
  completes no meta-path but is never masked: doing nothing must stay possible).
  eps default 0.1; eps = 1 is the unmasked head, eps = 0 the hard meta-path mask.
  Feasibility stays hard: only feasible pairs are ever candidates.
- Candidate index 0 is the no-op, index i >= 1 the pair (pv[i-1], pu[i-1]).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from aus_sim.episode import Action

from .distributions import segment_logsumexp

DEFAULT_EPS = 0.1
DEFAULT_CHUNK = 65_536


def candidates(state) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A `SwarmState`'s feasible pairs (pv, pu) (int64, sorted by (v, u)) and their
    meta-path mask (bool): does the action complete at least one meta-path instance?"""
    pv, pu = state.feasible_pairs()
    mask = state.metapath_mask(pv, pu) if len(pv) else np.zeros(0, bool)
    return torch.from_numpy(pv), torch.from_numpy(pu), torch.from_numpy(np.asarray(mask, bool))


class RelaxedMask:
    """The teacher's relaxed meta-path mask: weight m + eps (1 - m) per pair, 1 for the no-op."""

    def __init__(self, eps: float = DEFAULT_EPS):
        if not 0.0 <= eps <= 1.0:
            raise ValueError(f"eps must be in [0, 1], got {eps}")
        self.eps = eps

    def log_weights(self, metapath_mask: torch.Tensor) -> torch.Tensor:
        """(M,) bool -> (M + 1,) log w, no-op first (-inf for masked pairs when eps = 0)."""
        pair = torch.full(metapath_mask.shape, float(np.log(self.eps)) if self.eps > 0 else float("-inf"))
        pair[metapath_mask] = 0.0
        return torch.cat([torch.zeros(1), pair])

    def apply(self, logits: torch.Tensor, metapath_mask: torch.Tensor) -> torch.Tensor:
        """Normalised log p' = log p + log w - logsumexp(log p + log w), for (M + 1,) logits."""
        weighted = logits + self.log_weights(metapath_mask).to(logits)
        return weighted - weighted.logsumexp(0)


@dataclass
class PairDistribution:
    """A categorical over [no-op] + the candidate pairs (pv, pu) of one state."""

    categorical: torch.distributions.Categorical
    pv: torch.Tensor
    pu: torch.Tensor

    def action(self, index: int) -> Action:
        """Candidate index -> (v, u), or None for the no-op (index 0)."""
        return None if index == 0 else (int(self.pv[index - 1]), int(self.pu[index - 1]))

    def index(self, action: Action) -> int:
        """(v, u) or None -> its candidate index; KeyError if not a candidate."""
        if action is None:
            return 0
        v, u = action
        hits = torch.nonzero((self.pv == v) & (self.pu == u))
        if len(hits) == 0:
            raise KeyError(f"{action} is not a candidate")
        return int(hits[0, 0]) + 1

    def sample(self, generator: torch.Generator | None = None) -> Action:
        probs = self.categorical.probs.detach()
        return self.action(int(torch.multinomial(probs, 1, generator=generator)))

    def mode(self) -> Action:
        return self.action(int(self.categorical.logits.argmax()))

    def log_prob(self, action: Action) -> torch.Tensor:
        return self.categorical.logits[self.index(action)]

    def entropy(self) -> torch.Tensor:
        return self.categorical.entropy()


class PairPolicyHead(nn.Module):
    """logit(v, u) = MLP([z_v, z_u, z_v * z_u, s, f_vu]) on candidate pairs, logit(no-op) = MLP(s)
    (or the stop gate: `noop_gate`, see `noop_logits`)."""

    def __init__(
        self,
        dim: int = 128,
        hidden: int = 128,
        chunk_size: int = DEFAULT_CHUNK,
        n_features: int = 0,
        noop_gate: bool = False,
    ):
        super().__init__()
        if noop_gate and not n_features:
            raise ValueError("the no-op gate reads the pairs' features: it needs n_features > 0")
        self.chunk_size = chunk_size
        self.from_features = nn.Linear(n_features, hidden, bias=False) if n_features else None
        self.feature_skip = nn.Linear(n_features, 1, bias=False) if n_features else None  # a linear path to the logit
        self.from_v = nn.Linear(dim, hidden)  # carries the first layer's bias
        self.from_u = nn.Linear(dim, hidden, bias=False)
        self.from_product = nn.Linear(dim, hidden, bias=False)
        self.from_state = nn.Linear(dim, hidden, bias=False)
        self.out = nn.Linear(hidden, 1)
        self.noop = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.gate_from_pairs = nn.Linear(n_features, hidden, bias=False) if noop_gate else None

    def noop_logits(
        self, s: torch.Tensor, logits: torch.Tensor | None = None, features: torch.Tensor | None = None, pair_graph: torch.Tensor | None = None,
    ) -> torch.Tensor:  # fmt: skip
        """(B,) no-op logits of the B graphs whose contexts are `s` (B, dim). The gate also
        reads the graphs' pair `logits` (M,), their `features` (M, n_features) and the graph of
        each pair (`pair_graph`; default: all of one graph)."""
        if self.gate_from_pairs is None:
            return self.noop(s).squeeze(-1)
        graph = torch.zeros(len(logits), dtype=torch.long) if pair_graph is None else pair_graph.to(logits.device)
        log_z = segment_logsumexp(logits, graph, len(s))  # -inf for a graph without pairs
        weight = (logits - log_z[graph]).detach().exp()
        pooled = s.new_zeros(len(s), features.shape[1]).index_add_(0, graph, weight[:, None] * features.to(s))
        gate = self.noop[2](torch.relu(self.noop[0](s) + self.gate_from_pairs(pooled))).squeeze(-1)
        return gate + torch.where(torch.isfinite(log_z), log_z, torch.zeros_like(log_z))

    def node_parts(self, z: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The per-node terms of the pair layer, (N, hidden) each: as v, with the context, and
        as u. A policy choosing several pairs of one state's embeddings computes them once."""
        return self.from_v(z) + self.from_state(s), self.from_u(z)

    def pair_logits(
        self, z: torch.Tensor, s: torch.Tensor, pv: torch.Tensor, pu: torch.Tensor, features: torch.Tensor | None = None,
        node_parts: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:  # fmt: skip
        """(M,) logits of the pairs (pv, pu), computed chunk by chunk. `s` is (dim,) or one
        row per node (N, dim) (a batch of graphs); `features` (M, n_features) per-pair inputs;
        `node_parts`: `node_parts(z, s)` if the caller has them already."""
        pv, pu = pv.to(z.device), pu.to(z.device)
        node_v, node_u = self.node_parts(z, s) if node_parts is None else node_parts
        pair_part = skip = None
        if self.from_features is not None:
            features = features.to(z)
            pair_part, skip = self.from_features(features), self.feature_skip(features).squeeze(-1)
        use_checkpoint = torch.is_grad_enabled() and len(pv) > self.chunk_size
        chunks = []
        for start in range(0, len(pv), self.chunk_size):
            part = slice(start, start + self.chunk_size)
            args = (z, node_v, node_u, pv[part], pu[part], None if pair_part is None else pair_part[part])
            if use_checkpoint:
                chunks.append(checkpoint(self._chunk, *args, use_reentrant=False))
            else:
                chunks.append(self._chunk(*args))
        logits = torch.cat(chunks) if chunks else z.new_zeros(0)
        return logits if skip is None else logits + skip

    def _chunk(self, z, node_v, node_u, pv, pu, pair_part) -> torch.Tensor:
        pre = node_v[pv] + node_u[pu] + self.from_product(z[pv] * z[pu])
        hidden = torch.relu(pre if pair_part is None else pre + pair_part)
        return self.out(hidden).squeeze(-1)

    def forward(self, z: torch.Tensor, s: torch.Tensor, pv: torch.Tensor, pu: torch.Tensor) -> torch.Tensor:
        """(M + 1,) unnormalised logits: the no-op first, then the pairs (no pair features)."""
        return torch.cat([self.noop(s), self.pair_logits(z, s, pv, pu)])

    def distribution(
        self,
        z: torch.Tensor,
        s: torch.Tensor,
        pv: torch.Tensor,
        pu: torch.Tensor,
        metapath_mask: torch.Tensor | None = None,
        relaxed: RelaxedMask | None = None,
    ) -> PairDistribution:
        """The categorical over [no-op] + (pv, pu); with `relaxed` (and the pairs' meta-path
        mask) it is the teacher's relaxed-mask distribution."""
        logits = self(z, s, pv, pu)
        if relaxed is not None:
            if metapath_mask is None:
                raise ValueError("a relaxed mask needs the pairs' meta-path mask")
            logits = relaxed.apply(logits, metapath_mask.to(logits.device))
        return PairDistribution(torch.distributions.Categorical(logits=logits), pv, pu)
