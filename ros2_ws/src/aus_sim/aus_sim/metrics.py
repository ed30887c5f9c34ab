"""Performance and resilience metrics, SPEC 2.3 and 2.4: the one place they are defined.

- `loop_counts`: L_t(j), operation loops T->S->D->I->T through each target j.
- `capped_performance`: f_t = sum_j min(L_t(j), share_j).
- `loop_changes`: the change in L that new links at one acting node make. A recovery
  action only adds links at its acting node, so this is its exact change in L.
- `resilience`: R, its factors, and R_auc of a performance trace; `instantaneous_resilience`
  is r_t, the same expression with the horizon cut at t.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cached_property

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


Entries = tuple  # (rows, cols, values) of a sparse change; a (row, col) may repeat (summed)


class SparseBlock:
    """A sparse matrix as its sorted entry keys (row * columns + column) and values, whose
    single entries are read vectorised, `block[rows, cols]` (zeros where nothing is stored).
    `LoopBlocks` holds these above `DENSE_MAX_NODES`: dense, its path counts would be |A| x |B|
    arrays, hundreds of MB on 10,000 nodes. Its row lines are built on first use: a block
    changed by one action is often read only by entry."""

    def __init__(self, matrix):
        csr = sp.csr_array(matrix, dtype=np.float64, copy=True)  # a copy: made canonical in place below
        csr.sum_duplicates()  # canonical: sorted column indices, so the keys below are sorted
        csr.eliminate_zeros()
        keys = np.repeat(np.arange(csr.shape[0], dtype=np.int64), np.diff(csr.indptr)) * csr.shape[1] + csr.indices
        self._init(csr.shape, keys, csr.data)

    def _init(self, shape: tuple[int, int], keys: np.ndarray, data: np.ndarray) -> None:
        self.shape, self._keys, self._data = shape, keys, data

    @classmethod
    def _of(cls, shape: tuple[int, int], keys: np.ndarray, data: np.ndarray) -> SparseBlock:
        out = object.__new__(cls)
        out._init(shape, keys, data)
        return out

    @cached_property
    def lines(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The nonzeros of each row: (indptr, columns, values), as a CSR matrix's."""
        n_rows, n_cols = self.shape
        return np.searchsorted(self._keys, np.arange(n_rows + 1) * n_cols), self._keys % n_cols, self._data

    def __getitem__(self, index: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        rows, cols = index
        keys = np.asarray(rows, np.int64) * self.shape[1] + np.asarray(cols, np.int64)
        if len(self._keys) == 0:
            return np.zeros(keys.shape)
        at = np.minimum(np.searchsorted(self._keys, keys), len(self._keys) - 1)
        return np.where(self._keys[at] == keys, self._data[at], 0.0)

    def plus(self, delta: Entries) -> SparseBlock:
        """This block with the entries `delta` (values > 0) added: the stored entries updated
        and the new ones merged in key order, without a sort of the whole block."""
        rows, cols, values = delta
        keys, inverse = np.unique(rows.astype(np.int64) * self.shape[1] + cols, return_inverse=True)
        values = np.bincount(inverse.ravel(), values.astype(np.float64), minlength=len(keys))
        at = np.searchsorted(self._keys, keys)
        found = np.zeros(len(keys), bool)
        inside = at < len(self._keys)
        found[inside] = self._keys[at[inside]] == keys[inside]
        data = self._data.copy()
        data[at[found]] += values[found]
        new = ~found
        return SparseBlock._of(
            self.shape, np.insert(self._keys, at[new], keys[new]), np.insert(data, at[new], values[new])
        )


def _lines(matrix: np.ndarray | SparseBlock) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nonzeros of each row: (indptr, columns, values)."""
    if isinstance(matrix, SparseBlock):
        return matrix.lines
    rows, cols = np.nonzero(matrix)
    return np.searchsorted(rows, np.arange(matrix.shape[0] + 1)), cols, matrix[rows, cols]


def _in_rows(matrix: SparseBlock, rows: np.ndarray) -> Entries:
    """The entries of a `SparseBlock` in the (distinct) `rows`."""
    return _expand(rows, rows, _lines(matrix))


def _in_columns(matrix: SparseBlock, cols: np.ndarray) -> Entries:
    """The entries of a `SparseBlock` in the columns `cols`."""
    indptr, all_cols, values = _lines(matrix)
    at = np.flatnonzero(np.isin(all_cols, cols))
    return np.searchsorted(indptr, at, "right") - 1, all_cols[at], values[at]


def _times(d: Entries, b: SparseBlock) -> Entries:
    """The product d @ b of the entries `d` and a block b, as entries."""
    rows, mid, x = d
    b_rows, b_cols, y = _in_rows(b, np.unique(mid))
    i, j = _same_pair(mid, b_rows, b.shape[0])
    return rows[i], b_cols[j], x[i] * y[j]


def _times_entries(a: SparseBlock, d: Entries) -> Entries:
    """The product a @ d of a block a and the entries `d`, as entries."""
    mid, cols, y = d
    a_rows, a_cols, x = _in_columns(a, np.unique(mid))
    i, j = _same_pair(a_cols, mid, a.shape[1])
    return a_rows[i], cols[j], x[i] * y[j]


def _product_change(d_a: Entries | None, b: SparseBlock, a: SparseBlock, d_b: Entries | None) -> Entries | None:
    """The change dA B + A dB of a product A B (B taken after the change and A before it, or
    the other way round), skipping the term of an empty change (None or no entries); None if
    both are empty."""
    terms = []
    if d_a is not None and len(d_a[0]):
        terms.append(_times(d_a, b))
    if d_b is not None and len(d_b[0]):
        terms.append(_times_entries(a, d_b))
    return None if not terms else tuple(np.concatenate(column) for column in zip(*terms))


@dataclass(frozen=True)
class LoopBlocks:
    """Typed path counts from which the change in loops through any single node follows.

    A loop T->S->D->I->T visits one node of each type, so the loops a recovery action adds
    at its acting node u depend only on u's new loop neighbours and on path counts among
    the other types (u itself is on none of those paths). Each block is a dense float64
    array for dense adjacency blocks and a `SparseBlock` for scipy sparse ones; both are
    read as block[rows, cols].
    """

    ts: np.ndarray | SparseBlock  # |T| x |S| links T->S
    it: np.ndarray | SparseBlock  # |I| x |T| links I->T
    dt: np.ndarray | SparseBlock  # |D| x |T| paths D->I->T
    td: np.ndarray | SparseBlock  # |T| x |D| paths T->S->D
    si: np.ndarray | SparseBlock  # |S| x |I| paths S->D->I
    st: np.ndarray | SparseBlock  # |S| x |T| paths S->D->I->T
    ti: np.ndarray | SparseBlock  # |T| x |I| paths T->S->D->I
    ts_t: np.ndarray | SparseBlock  # ts transposed: |S| x |T|
    td_t: np.ndarray | SparseBlock  # td transposed: |D| x |T|
    sd: np.ndarray | SparseBlock  # |S| x |D| links S->D
    di: np.ndarray | SparseBlock  # |D| x |I| links D->I

    @classmethod
    def from_blocks(cls, ts, sd, di, it) -> LoopBlocks:
        td = ts @ sd
        products = (ts, it, di @ it, td, sd @ di, sd @ di @ it, td @ di, ts.T, td.T, sd, di)
        block = SparseBlock if sp.issparse(ts) else (lambda m: np.asarray(m, np.float64))
        return cls(*(block(m) for m in products))

    def with_added(self, added: tuple) -> tuple[LoopBlocks, tuple[np.ndarray, np.ndarray]]:
        """These path counts once the links `added` (entries of ts, sd, di, it; None where none
        is added) join the sparse blocks, and the change in the loop counts L they make
        (targets, possibly repeated, and their changes). Each product P = A B changes by
        dA B' + A dB (B' = B + dB), a few of its rows and columns, so nothing is multiplied out
        again (the same counts as `from_blocks` on the new blocks; tested), and L(j) =
        sum_s ts[j, s] st[s, j] by dts st' + ts dst on the diagonal. One action adds links at
        one node, so at most two of the four blocks change: the terms of the others are
        skipped. The products of a few entries are numpy's: scipy's per-call overhead was
        most of this."""
        d_ts, d_sd, d_di, d_it = added
        ts, sd, di, it = (b if d is None else b.plus(d) for b, d in zip((self.ts, self.sd, self.di, self.it), added))
        d_dt = _product_change(d_di, it, self.di, d_it)
        d_td = _product_change(d_ts, sd, self.ts, d_sd)
        d_si = _product_change(d_sd, di, self.sd, d_di)
        d_st = _product_change(d_sd, self.dt, sd, d_dt)  # sd' dt' - sd dt
        d_ti = _product_change(d_td, di, self.td, d_di)  # td' di' - td di
        transposed = lambda d: None if d is None else (d[1], d[0], d[2])  # noqa: E731
        changes = (d_dt, d_td, d_si, d_st, d_ti, transposed(d_ts), transposed(d_td))
        paths = (self.dt, self.td, self.si, self.st, self.ti, self.ts_t, self.td_t)
        new = LoopBlocks(ts, it, *(b if d is None else b.plus(d) for b, d in zip(paths, changes)), sd, di)
        terms = [(np.empty(0, np.int64), np.empty(0))]
        if d_ts is not None:  # dts[j, s] st'[s, j]
            terms.append((d_ts[0], d_ts[2] * new.st[d_ts[1], d_ts[0]]))
        if d_st is not None:  # ts[j, s] dst[s, j]
            terms.append((d_st[1], self.ts[d_st[1], d_st[0]] * d_st[2]))
        targets, delta = (np.concatenate(column) for column in zip(*terms))
        return new, (targets.astype(np.int64), delta)

    @cached_property
    def targets_of(self) -> dict[NodeType, tuple]:
        """Per predecessor/successor type, the targets it reaches on a loop, as row lines."""
        return {
            NodeType.S: _lines(self.ts_t),
            NodeType.I: _lines(self.it),
            "D->T": _lines(self.dt),
            "T->D": _lines(self.td_t),
        }


def _expand(pairs: np.ndarray, nodes: np.ndarray, lines) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pair, target, count) for every target on the lines of `nodes`."""
    indptr, cols, values = lines
    lo, counts = indptr[nodes], indptr[nodes + 1] - indptr[nodes]
    rep = np.repeat(np.arange(len(nodes)), counts)
    at = np.repeat(lo, counts) + np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return pairs[rep], cols[at], values[at]


def _same_pair(a: np.ndarray, b: np.ndarray, n_pairs: int) -> tuple[np.ndarray, np.ndarray]:
    """Every (index into a, index into b) with a[i] == b[k]: the cross product within each pair."""
    a_order, b_order = np.argsort(a, kind="stable"), np.argsort(b, kind="stable")
    b_count = np.bincount(b, minlength=n_pairs)
    reps = b_count[a[a_order]]
    offsets = np.arange(reps.sum()) - np.repeat(np.cumsum(reps) - reps, reps)
    b_start = np.cumsum(b_count) - b_count
    return np.repeat(a_order, reps), b_order[np.repeat(b_start[a[a_order]], reps) + offsets]


def loop_changes(node_type: int, u: np.ndarray, gained: tuple[np.ndarray, np.ndarray, np.ndarray], blocks: LoopBlocks):
    """The change in loops through acting nodes that gain loop neighbours: (pair, target, delta).

    `u[p]` is the acting node of pair p (position within its type); `gained` lists the new
    loop links as (pair, neighbour position, kind), kind 0 for a predecessor on the loop
    (an S node's T in-neighbour; D: S; I: D; T: I) and 1 for a successor (S: D; D: I;
    I: T; T: S). The loops through u are a product F_j G_j per target j of a predecessor
    and a successor factor (a T node's own loops: a sum over its S x I neighbour pairs),
    so the change is dF G + F dG + dF dG on the few targets the new links reach.
    """
    pair, node, kind = gained
    before, after = kind == 0, kind == 1
    n_targets = blocks.ts.shape[0]
    if node_type == NodeType.T:  # node -> s -> d -> i -> node, target: the node itself
        # Path counts are whole numbers, so the three sums are exact in any order.
        delta = np.zeros(len(u))
        delta += np.bincount(pair[after], blocks.st[node[after], u[pair[after]]], minlength=len(u))
        delta += np.bincount(pair[before], blocks.ti[u[pair[before]], node[before]], minlength=len(u))
        k_s, k_i = _same_pair(pair[after], pair[before], len(u))  # a new S and a new I together
        delta += np.bincount(pair[after][k_s], blocks.si[node[after][k_s], node[before][k_i]], minlength=len(u))
        keep = np.flatnonzero(delta)
        return keep, u[keep], delta[keep]
    identity = lambda p, n: (p, n, np.ones(len(p)))  # noqa: E731 - a neighbour that is the target
    if node_type == NodeType.S:  # T_j -> node -> d -> i -> T_j
        d_first = identity(pair[before], node[before])
        d_second = _expand(pair[after], node[after], blocks.targets_of["D->T"])
        first_old, second_old = lambda j, p: blocks.ts[j, u[p]], lambda j, p: blocks.st[u[p], j]
    elif node_type == NodeType.D:  # T_j -> s -> node -> i -> T_j
        d_first = _expand(pair[before], node[before], blocks.targets_of[NodeType.S])
        d_second = _expand(pair[after], node[after], blocks.targets_of[NodeType.I])
        first_old, second_old = lambda j, p: blocks.td[j, u[p]], lambda j, p: blocks.dt[u[p], j]
    else:  # I: T_j -> s -> d -> node -> T_j
        d_first = _expand(pair[before], node[before], blocks.targets_of["T->D"])
        d_second = identity(pair[after], node[after])
        first_old, second_old = lambda j, p: blocks.ti[j, u[p]], lambda j, p: blocks.it[u[p], j]
    keys = np.concatenate([d_first[0] * n_targets + d_first[1], d_second[0] * n_targets + d_second[1]])
    keys, inverse = np.unique(keys, return_inverse=True)
    split = len(d_first[0])
    df = np.bincount(inverse[:split], d_first[2], minlength=len(keys))
    dg = np.bincount(inverse[split:], d_second[2], minlength=len(keys))
    p, j = keys // n_targets, keys % n_targets
    delta = df * second_old(j, p) + first_old(j, p) * dg + df * dg
    keep = delta != 0
    return p[keep], j[keep], delta[keep]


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
