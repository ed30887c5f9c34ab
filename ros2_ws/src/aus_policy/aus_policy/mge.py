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

from aus_sim.env import N_FEATURES, node_features
from aus_sim.metapaths import METAPATHS


class MGEOutput(NamedTuple):
    per_path: torch.Tensor  # (K, N, dim) z^k
    fused: torch.Tensor  # (N, dim) z = sum_k beta_k z^k
    beta: torch.Tensor  # (K,) semantic weights, sum to 1
    state: torch.Tensor  # (dim,) pooled global state s


def segment_softmax(logits: torch.Tensor, index: torch.Tensor, n_segments: int) -> torch.Tensor:
    """Softmax of `logits` within each group of equal `index` (stable: minus the group max)."""
    group_max = torch.full((n_segments,), float("-inf"), dtype=logits.dtype, device=logits.device)
    group_max = group_max.scatter_reduce(0, index, logits.detach(), reduce="amax")
    exp = (logits - group_max[index]).exp()
    total = torch.zeros(n_segments, dtype=logits.dtype, device=logits.device).index_add_(0, index, exp)
    return exp / total[index]


def masked_softmax(logits: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Softmax over the masked entries of a 1-d tensor, 0 elsewhere (all 0 if none is masked)."""
    if mask is None:
        return logits.softmax(0)
    if not bool(mask.any()):
        return torch.zeros_like(logits)
    return logits.masked_fill(~mask, float("-inf")).softmax(0)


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


class MGE(nn.Module):
    """Per-meta-path attention stacks, semantic fusion and attention pooling; any N."""

    def __init__(self, in_dim: int = N_FEATURES, dim: int = 128, n_metapaths: int = len(METAPATHS), layers: int = 1):
        super().__init__()
        self.dim = dim
        self.paths = nn.ModuleList(
            nn.ModuleList(MetaPathAttention(in_dim if i == 0 else dim, dim) for i in range(layers))
            for _ in range(n_metapaths)
        )
        self.semantic = nn.Linear(dim, dim)  # W_s, b_s
        self.semantic_query = nn.Linear(dim, 1, bias=False)  # q
        self.pool = nn.Linear(dim, dim, bias=False)  # V
        self.pool_query = nn.Linear(dim, 1, bias=False)  # w

    def forward(
        self, x: torch.Tensor, edge_sets: list[torch.Tensor], node_mask: torch.Tensor | None = None
    ) -> MGEOutput:
        """x (N, in_dim) node features, edge_sets: one (2, M_k) [v; u] per meta-path,
        node_mask (N,) bool: the nodes the semantic mean and the pooling run over."""
        if len(edge_sets) != len(self.paths):
            raise ValueError(f"expected {len(self.paths)} edge sets, got {len(edge_sets)}")
        per_path = []
        for stack, edge_index in zip(self.paths, edge_sets):
            h = x
            for layer in stack:
                h = layer(h, edge_index)
            per_path.append(h)
        z = torch.stack(per_path)  # (K, N, dim)

        scores = self.semantic_query(torch.tanh(self.semantic(z))).squeeze(-1)  # (K, N)
        if node_mask is not None:
            scores = scores * node_mask / node_mask.sum().clamp(min=1)
            beta = scores.sum(1).softmax(0)
        else:
            beta = scores.mean(1).softmax(0)
        fused = torch.einsum("k,knd->nd", beta, z)

        weights = masked_softmax(self.pool_query(torch.tanh(self.pool(fused))).squeeze(-1), node_mask)
        return MGEOutput(z, fused, beta, weights @ fused)


def contrastive_reconstruction_loss(
    per_path: torch.Tensor, edge_sets: list[torch.Tensor], generator: torch.Generator, negatives_per_positive: int = 1
) -> torch.Tensor:
    """Sum over k of the mean of -log sigmoid(z_v . z_u) on E_k and -log(1 - sigmoid(z_v . z_u))
    on uniform random non-pairs (`negatives_per_positive` per pair); an empty E_k gives 0."""
    n = per_path.shape[1]
    total = per_path.new_zeros(())
    for z, edge_index in zip(per_path, edge_sets):
        if edge_index.shape[1] == 0:
            continue
        v, u = edge_index
        positive = F.softplus(-(z[v] * z[u]).sum(-1))  # -log sigmoid
        count = edge_index.shape[1] * negatives_per_positive
        nv, nu = torch.randint(n, (2, count), generator=generator, device=generator.device).to(z.device)
        keep = (nv != nu) & ~torch.isin(nv * n + nu, v * n + u)
        negative = F.softplus((z[nv[keep]] * z[nu[keep]]).sum(-1))  # -log(1 - sigmoid)
        total = total + torch.cat([positive, negative]).mean()
    return total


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
