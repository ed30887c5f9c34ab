"""Performance and resilience metrics, SPEC 2.3 and 2.4: the one place they are defined.

- `loop_counts`: L_t(j), operation loops T->S->D->I->T through each target j.
- `capped_performance`: f_t = sum_j min(L_t(j), share_j).
- `loops_through`: the loops through one node, from its neighbour sets. A recovery
  action only adds links at the acting node, so this gives its exact change in L.
- `resilience`: R, its factors, and R_auc of a performance trace; `instantaneous_resilience`
  is r_t, the same expression with the horizon cut at t.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import scipy.sparse as sp

from .model import NodeType

METRIC_VERSION = 1  # bump when any definition below changes; checkpoints record it
BASELINE_RATIO = 0.8  # [R] f_b = 0.8 f_0
COMPLETION_WEIGHT = 1.0  # [R] C_m


def loop_counts(ts: sp.csr_array, sd: sp.csr_array, di: sp.csr_array, it: sp.csr_array) -> np.ndarray:
    """[R] L(j) = diag(A_TS A_SD A_DI A_IT)_j for every target j.

    Arguments are the typed adjacency blocks over live edges (both ends active), indexed
    by position within each node type: ts is |T| x |S|, sd |S| x |D|, and so on; dense
    numpy arrays or scipy sparse arrays.
    """
    chain = (ts @ sd) @ di
    return np.asarray((chain * it.T).sum(axis=1)).ravel().astype(np.int64)


def capped_performance(loops: np.ndarray, share: np.ndarray) -> int:
    """[R] f = sum_j min(L(j), share_j): each target counts up to its pre-attack redundancy."""
    return int(np.minimum(loops, share).sum())


def to_dense(matrix, dtype) -> np.ndarray:
    """A dense array of `matrix` (numpy or scipy sparse) with the given dtype."""
    return matrix.astype(dtype).toarray() if sp.issparse(matrix) else np.asarray(matrix, dtype)


@dataclass(frozen=True)
class LoopBlocks:
    """Dense typed blocks from which the loops through any single node follow.

    A loop T->S->D->I->T visits one node of each type, so the loops through a node depend
    only on its own loop-edge neighbours and on two-hop counts among the other types.
    """

    ts: np.ndarray  # |T| x |S|
    it: np.ndarray  # |I| x |T|
    dt: np.ndarray  # |D| x |T| paths D->I->T
    td: np.ndarray  # |T| x |D| paths T->S->D
    si: np.ndarray  # |S| x |I| paths S->D->I

    @classmethod
    def from_blocks(cls, ts, sd, di, it) -> "LoopBlocks":
        return cls(*(to_dense(m, np.float64) for m in (ts, it, di @ it, ts @ sd, sd @ di)))


def loops_through(node_type: int, nodes: np.ndarray, before: np.ndarray, after: np.ndarray, blocks: LoopBlocks) -> np.ndarray:
    """Loops through each of several nodes of one type, per target: (len(nodes), |T|).

    `nodes` are positions within the type; `before`/`after` are boolean rows of each
    node's loop predecessors and successors (an S node: T in-neighbours and D
    out-neighbours; a D node: S and I; an I node: D and T; a T node: I in-neighbours and
    S out-neighbours), as they are or as they would be after a recovery action.
    """
    before, after = before.astype(np.float64), after.astype(np.float64)
    if node_type == NodeType.S:  # T_j -> node -> d -> i -> T_j
        loops = before * (after @ blocks.dt)
    elif node_type == NodeType.D:  # T_j -> s -> node -> i -> T_j
        loops = (before @ blocks.ts.T) * (after @ blocks.it)
    elif node_type == NodeType.I:  # T_j -> s -> d -> node -> T_j
        loops = after * (before @ blocks.td.T)
    else:  # node -> s -> d -> i -> node
        loops = np.zeros((len(nodes), blocks.ts.shape[0]))
        loops[np.arange(len(nodes)), nodes] = ((after @ blocks.si) * before).sum(axis=1)
    return np.rint(loops).astype(np.int64)


@dataclass(frozen=True)
class Resilience:
    """R and its factors for one performance trace (SPEC 2.4)."""

    R: float
    R_auc: float
    f0: float
    fmin: float
    t_attack: int | None
    t_min: int | None
    t_restored: int | None  # None: never reached f_b after the minimum
    restored: bool
    completion: float  # kappa
    mean_after_restore: float  # fbar
    recovery_time_factor: float  # tau

    def as_dict(self) -> dict:
        return asdict(self)


def resilience(trace, t_attack: int | None, baseline_ratio: float = BASELINE_RATIO) -> Resilience:
    """[R] SPEC 2.4 over f_0..f_{t_e}: R = kappa (f_m/f_0 + fbar + tau) / 3, ratios capped at 1.

    `trace[t]` is f_t for t = 0..t_e, `t_attack` the step of the first removal (None: no
    attack happened, R = 1). t_r is the first step at or after t_m with f_t >= f_b.
    """
    f = np.asarray(trace, dtype=float)
    if f.ndim != 1 or len(f) < 1:
        raise ValueError("trace must be a 1-D sequence f_0..f_te")
    f0 = float(f[0])
    if f0 <= 0:
        raise ValueError(f"f_0 must be positive to measure resilience, got {f0}")
    t_end = len(f) - 1
    if t_attack is None:
        return Resilience(1.0, 1.0, f0, float(f.min()), None, None, None, True, 1.0, 1.0, 1.0)
    if not 0 <= t_attack <= t_end:
        raise ValueError(f"t_attack={t_attack} is outside the trace 0..{t_end}")
    ratio = np.minimum(f / f0, 1.0)
    f_base = baseline_ratio * f0
    after = f[t_attack:]
    t_min = t_attack + int(np.argmin(after))
    reached = np.flatnonzero(f[t_min:] >= f_base)
    restored = len(reached) > 0
    t_restored = t_min + int(reached[0]) if restored else t_end
    mean_after = float(ratio[t_restored:].mean())
    if not restored:
        tau = 0.0
    elif t_end == t_attack:
        tau = 1.0
    else:
        tau = 1.0 - (t_restored - t_attack) / (t_end - t_attack)
    kappa = (1.0 + COMPLETION_WEIGHT * float(f[t_end] >= f_base)) / (1.0 + COMPLETION_WEIGHT)
    r = kappa * (float(ratio[t_min]) + mean_after + tau) / 3.0
    return Resilience(
        R=r,
        R_auc=float(ratio[t_attack:].mean()),
        f0=f0,
        fmin=float(f[t_min]),
        t_attack=t_attack,
        t_min=t_min,
        t_restored=t_restored if restored else None,
        restored=restored,
        completion=kappa,
        mean_after_restore=mean_after,
        recovery_time_factor=tau,
    )


def instantaneous_resilience(trace, t_attack: int | None) -> float:
    """[R] r_t: R of the trace so far (t_e := t). Before the attack, r_t = 1."""
    if t_attack is None or len(trace) - 1 < t_attack:
        return 1.0
    return resilience(trace, t_attack).R
