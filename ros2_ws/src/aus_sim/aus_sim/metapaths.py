"""Meta-paths (SPEC 2.2) as data, and their induced neighbour sets E_k.

E_k = {(v, u): some path from v to u has the type sequence of P_k}, computed by sparse
boolean products of the typed adjacency blocks of the current graph. A meta-path may
have several type sequences (the kill chain and its rotations, so every type has it);
E_k is the union over them. Self pairs (v, v) are left out: an encoder adds its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .model import NodeType, edge_type_of

S, D, I, T = NodeType.S, NodeType.D, NodeType.I, NodeType.T  # noqa: E741


@dataclass(frozen=True)
class MetaPath:
    name: str
    description: str
    sequences: tuple[tuple[NodeType, ...], ...]

    def __post_init__(self) -> None:
        for seq in self.sequences:
            for a, b in zip(seq, seq[1:]):
                if edge_type_of(a, b) is None:
                    raise ValueError(f"meta-path {self.name}: no edge type {a.name}->{b.name} in SPEC 2.1")


# [R] SPEC 2.2. The list is the single source of truth: encoders build one channel each.
METAPATHS: tuple[MetaPath, ...] = (
    MetaPath(
        "P1", "kill chain S-D-I-T-S and rotations", ((S, D, I, T, S), (D, I, T, S, D), (I, T, S, D, I), (T, S, D, I, T))
    ),
    MetaPath("P2", "sensor consensus S-S", ((S, S),)),
    MetaPath("P3", "hierarchical decision coordination D-D", ((D, D),)),
    MetaPath("P4", "decision feedback S-D-S", ((S, D, S),)),
)
METAPATH_NAMES = tuple(p.name for p in METAPATHS)


def induced_pairs(blocks: dict[tuple[int, int], sp.csr_array], members: list[np.ndarray], metapaths=METAPATHS):
    """E_k for every meta-path, as (2, M_k) int64 arrays of global node ids [v; u], sorted.

    `blocks[(a, b)]` is the live adjacency from type a to type b (dense or scipy sparse),
    indexed by position within each type; `members[t]` maps positions of type t back to global ids.
    """
    n, counts, out = sum(len(m) for m in members), {}, []
    for path in metapaths:
        keys = []
        for seq in path.sequences:
            rows, cols = _walks(blocks, tuple(seq), counts).nonzero()
            v, u = members[seq[0]][rows].astype(np.int64), members[seq[-1]][cols].astype(np.int64)
            keys.append((v * n + u)[v != u])
        keys = np.sort(np.concatenate(keys)) if keys else np.empty(0, np.int64)  # the pairs are distinct: (v, u) order
        out.append(np.stack([keys // n, keys % n]))
    return out


def _walks(blocks, seq: tuple, counts: dict):
    """Walks along the type sequence `seq` (the product of its blocks), as the product of its
    two halves, each memoised in `counts`: the kill chain's rotations share their halves
    (S-D-I-T-S is S-D-I times I-T-S, and I-T-S-D-I is I-T-S times S-D-I). The counts are
    integers, so the grouping does not change which entries are nonzero."""
    if len(seq) == 2:
        return blocks[seq]
    if seq not in counts:
        mid = len(seq) // 2
        counts[seq] = _walks(blocks, seq[: mid + 1], counts) @ _walks(blocks, seq[mid:], counts)
    return counts[seq]
