"""MGE: the meta-path guided embedding (SPEC 3, paper section 4.2), in pure torch.

One graph-attention stack per meta-path P_k runs over its induced pairs E_k
(`SwarmState.metapath_pairs()`, [v; u] = u is a P_k-neighbour of v). The per-path
embeddings z^k are fused by HAN-style semantic attention into z, and z is pooled by
attention into the global state s that the teacher and the student read. The layout
follows PyG's `HANConv` (sparse attention by segment softmax over the target index),
with `index_add_` instead of torch_geometric.

[R] choices (reconstructions where the paper's formulas were lost), all here:
- Attention logits are additive: e_vu = a^T tanh(Q h_v + K h_u), the paper's wording
  ("query and key projections and an attention vector"); GAT's LeakyReLU(a^T [.||.]) is
  the other reading.
- Update h_v' = ELU(sum_u alpha_vu m_uv + W_self h_v). The self term keeps a defined,
  input-dependent embedding for a node with no P_k-neighbour (common after failures).
- The per-segment max in the softmax is detached: softmax is invariant to it, so it only
  serves numerical stability.
- Semantic attention gives one beta_k per meta-path, the node mean of q^T tanh(W_s z_v^k + b_s)
  as in HAN, not one per node: the paper shares these weights with the meta-path-aware
  similarity metric of its collaborative assessment (section 3), which needs one
  importance per meta-path for the whole swarm.
- `node_mask` restricts both the semantic mean and the pooling to the masked nodes (e.g.
  the non-failed ones); message passing still runs on all nodes.
- Negative pairs of the reconstruction loss are uniform over all ordered node pairs;
  self pairs and accidental positives are masked out, not resampled.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from aus_sim.metapaths import METAPATHS
from aus_sim.observation import N_FEATURES, node_features


class MGEOutput(NamedTuple):
    """One graph: no batch dimension. A batch of B graphs (`graph` given): beta (B, K),
    state (B, dim), path_states (B, K, dim)."""

    per_path: torch.Tensor  # (K, N, dim) z^k
    fused: torch.Tensor  # (N, dim) z = sum_k beta_k z^k
    beta: torch.Tensor  # (K,) semantic weights, sum to 1
    state: torch.Tensor  # (dim,) pooled global state s
    path_states: torch.Tensor  # (K, dim) e_k: each z^k pooled with s's attention weights


def segment_softmax(logits: torch.Tensor, index: torch.Tensor, n_segments: int) -> torch.Tensor:
    """Softmax of `logits` within each group of equal `index` (stable: minus the group max)."""
    group_max = torch.full((n_segments,), float("-inf"), dtype=logits.dtype, device=logits.device)
    group_max = group_max.scatter_reduce(0, index, logits.detach(), reduce="amax")
    exp = (logits - group_max[index]).exp()
    total = torch.zeros(n_segments, dtype=logits.dtype, device=logits.device).index_add_(0, index, exp)
    return exp / total[index]


def segment_mean(values: torch.Tensor, index: torch.Tensor, n_segments: int, weights: torch.Tensor) -> torch.Tensor:
    """Weighted mean of `values` (..., N) per group of `index` -> (..., n_segments); 0 for empty groups."""
    shape = (*values.shape[:-1], n_segments)
    total = values.new_zeros(shape).index_add_(-1, index, values * weights)
    count = weights.new_zeros(n_segments).index_add_(0, index, weights)
    return total / count.clamp(min=1)


class MetaPathAttention(nn.Module):
    """One attention layer over the pairs E_k of one meta-path.

    m_uv = ReLU(W h_u + b), e_vu = a^T tanh(Q h_v + K h_u), alpha_v. = softmax over v's
    neighbours, h_v' = ELU(sum_u alpha_vu m_uv + W_self h_v).
    """

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.message = nn.Linear(in_dim, out_dim)
        self.query = nn.Linear(in_dim, out_dim)
        self.key = nn.Linear(in_dim, out_dim, bias=False)
        self.att = nn.Linear(out_dim, 1, bias=False)
        self.self_loop = nn.Linear(in_dim, out_dim, bias=False)

    def forward(self, h: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        """h (N, in_dim), edge_index (2, M) [v; u] -> (N, out_dim)."""
        v, u = edge_index
        n = h.shape[0]
        logits = self.att(torch.tanh(self.query(h)[v] + self.key(h)[u])).squeeze(-1)
        alpha = segment_softmax(logits, v, n)
        messages = F.relu(self.message(h))[u] * alpha.unsqueeze(-1)
        aggregated = torch.zeros(n, messages.shape[1], dtype=h.dtype, device=h.device).index_add_(0, v, messages)
        return F.elu(aggregated + self.self_loop(h))


class GCNLayer(nn.Module):
    """A GCN layer over [v; u] pairs: h_v' = ReLU(W_self h_v + sum_u W h_u / sqrt((d_v + 1)(d_u + 1)))."""

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.message = nn.Linear(in_dim, out_dim)
        self.self_loop = nn.Linear(in_dim, out_dim, bias=False)

    def forward(self, h: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        v, u = edge_index
        n = h.shape[0]
        degree = torch.ones(n, dtype=h.dtype, device=h.device).index_add_(0, v, torch.ones_like(v, dtype=h.dtype))
        norm = (degree[v] * degree[u]).rsqrt().unsqueeze(-1)
        aggregated = torch.zeros(n, self.message.out_features, dtype=h.dtype, device=h.device)
        aggregated.index_add_(0, v, self.message(h)[u] * norm)
        return torch.relu(aggregated + self.self_loop(h) / degree.unsqueeze(-1))


LAYERS = {"attention": MetaPathAttention, "gcn": GCNLayer}


class MGE(nn.Module):
    """Per-meta-path attention stacks, semantic fusion and attention pooling; any N.

    `layer="gcn"` swaps the attention layers for GCN layers (the w/o-MGE ablation and CGPPO
    run it over one channel, the live links)."""

    def __init__(
        self,
        in_dim: int = N_FEATURES,
        dim: int = 128,
        n_metapaths: int = len(METAPATHS),
        layers: int = 1,
        layer: str = "attention",
    ):
        super().__init__()
        self.dim = dim
        make = LAYERS[layer]
        self.paths = nn.ModuleList(
            nn.ModuleList(make(in_dim if i == 0 else dim, dim) for i in range(layers)) for _ in range(n_metapaths)
        )
        self.semantic = nn.Linear(dim, dim)  # W_s, b_s
        self.semantic_query = nn.Linear(dim, 1, bias=False)  # q
        self.pool = nn.Linear(dim, dim, bias=False)  # V
        self.pool_query = nn.Linear(dim, 1, bias=False)  # w

    def forward(
        self,
        x: torch.Tensor,
        edge_sets: list[torch.Tensor],
        node_mask: torch.Tensor | None = None,
        graph: torch.Tensor | None = None,
        n_graphs: int = 1,
    ) -> MGEOutput:
        """x (N, in_dim) node features, edge_sets: one (2, M_k) [v; u] per meta-path,
        node_mask (N,) bool: the nodes the semantic mean and the pooling run over.
        A batch of disjoint graphs: `graph` (N,) is each node's graph index in 0..n_graphs-1."""
        if len(edge_sets) != len(self.paths):
            raise ValueError(f"expected {len(self.paths)} edge sets, got {len(edge_sets)}")
        per_path = []
        for stack, edge_index in zip(self.paths, edge_sets):
            h = x
            for layer in stack:
                h = layer(h, edge_index)
            per_path.append(h)
        z = torch.stack(per_path)  # (K, N, dim)

        single = graph is None
        if single:
            graph = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
        weight = x.new_ones(x.shape[0]) if node_mask is None else node_mask.to(x.dtype)
        scores = self.semantic_query(torch.tanh(self.semantic(z))).squeeze(-1)  # (K, N)
        beta = segment_mean(scores, graph, n_graphs, weight).softmax(0).T  # (B, K)
        fused = torch.einsum("nk,knd->nd", beta[graph], z)

        pool_logits = self.pool_query(torch.tanh(self.pool(fused))).squeeze(-1)
        if node_mask is not None:  # a finite fill keeps gradients finite; an empty mask pools to 0
            pool_logits = pool_logits.masked_fill(~node_mask, -1e9)
        weights = segment_softmax(pool_logits, graph, n_graphs) * weight
        pooled = z.new_zeros(len(self.paths) + 1, n_graphs, self.dim)
        pooled.index_add_(1, graph, torch.cat([fused.unsqueeze(0), z]) * weights[:, None])
        state, path_states = pooled[0], pooled[1:].transpose(0, 1)  # (B, dim), (B, K, dim)
        if single:
            return MGEOutput(z, fused, beta[0], state[0], path_states[0])
        return MGEOutput(z, fused, beta, state, path_states)


def reconstruction_scores(
    per_path: torch.Tensor, edge_sets: list[torch.Tensor], generator: torch.Generator, negatives_per_positive: int = 1
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per meta-path with pairs, the logits z_v . z_u of its pairs E_k and of uniform random
    non-pairs (`negatives_per_positive` per pair drawn; self pairs and accidental positives
    dropped)."""
    n = per_path.shape[1]
    scores = []
    for z, edge_index in zip(per_path, edge_sets):
        if edge_index.shape[1] == 0:
            continue
        v, u = edge_index
        count = edge_index.shape[1] * negatives_per_positive
        nv, nu = torch.randint(n, (2, count), generator=generator, device=generator.device).to(z.device)
        keep = (nv != nu) & ~torch.isin(nv * n + nu, v * n + u)
        scores.append(((z[v] * z[u]).sum(-1), (z[nv[keep]] * z[nu[keep]]).sum(-1)))
    return scores


def contrastive_reconstruction_loss(
    per_path: torch.Tensor, edge_sets: list[torch.Tensor], generator: torch.Generator, negatives_per_positive: int = 1
) -> torch.Tensor:
    """Sum over k of the mean of -log sigmoid(z_v . z_u) on E_k and -log(1 - sigmoid(z_v . z_u))
    on uniform random non-pairs (`negatives_per_positive` per pair); an empty E_k gives 0."""
    total = per_path.new_zeros(())
    for positive, negative in reconstruction_scores(per_path, edge_sets, generator, negatives_per_positive):
        total = (
            total + torch.cat([F.softplus(-positive), F.softplus(negative)]).mean()
        )  # -log sigmoid, -log(1 - sigmoid)
    return total


@torch.no_grad()
def reconstruction_auc(per_path: torch.Tensor, edge_sets: list[torch.Tensor], generator: torch.Generator) -> float:
    """How well the embeddings reconstruct E_k: the chance that a pair of a meta-path scores
    above a random non-pair of that meta-path (ties count half; 0.5 is chance), over all of
    them. NaN without any pair."""
    wins, total = 0.0, 0
    for positive, negative in reconstruction_scores(per_path, edge_sets, generator):
        if len(negative) == 0:
            continue
        ordered = torch.sort(negative).values
        below = torch.searchsorted(ordered, positive, right=False)  # negatives strictly below each positive
        ties = torch.searchsorted(ordered, positive, right=True) - below
        wins += float((below + 0.5 * ties).sum())
        total += len(positive) * len(negative)
    return wins / total if total else float("nan")


def edge_sets_to_tensors(pairs_list: list[np.ndarray]) -> list[torch.Tensor]:
    """`SwarmState.metapath_pairs()` -> one (2, M_k) int64 tensor per meta-path."""
    out = []
    for pairs in pairs_list:
        pairs = np.asarray(pairs, np.int64)
        if pairs.ndim != 2 or pairs.shape[0] != 2:
            raise ValueError(f"expected a (2, M) array of [v; u] pairs, got shape {pairs.shape}")
        out.append(torch.from_numpy(np.ascontiguousarray(pairs)))
    return out


def encode_state(model: MGE, state, horizon: int, node_mask: torch.Tensor | None = None) -> MGEOutput:
    """MGE of a `SwarmState`: its node features and meta-path pairs, on the model's device."""
    device = next(model.parameters()).device
    x = torch.from_numpy(node_features(state, horizon)).to(device)
    edge_sets = [e.to(device) for e in edge_sets_to_tensors(state.metapath_pairs())]
    return model(x, edge_sets, None if node_mask is None else node_mask.to(device))
