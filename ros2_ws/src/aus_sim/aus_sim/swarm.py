"""The swarm during an episode: failures, recovery actions, feasibility and meta-path masks.

Action semantics (SPEC 2.6), owned here and nowhere else:

- An action is (v, u): v a failed node, u an active or standby node of the same type.
- v's **orphaned links** are its links whose other end (the peer) is active. Links are
  records (src, dst, type); taking one over rewrites its v end to u, so a link is
  restored at most once and v leaves the action pool when none is left.
- u standby: a **replacement** (u activates); u active: a **cooperation** (rerouting).
- [R] A link is taken only if u has spare capacity on that (type, direction) slot, the
  peer has spare capacity on its slot (a link to a failed node frees its slot), u is not
  the peer and u does not already hold the same link. Links are considered in the
  documented order: edge type as in `model.EDGE_TYPES` (loop edges first), then v's side
  (v as source first), then peer id. Feasible means at least one link is taken.
- A target u taking over a target v's links takes over v's share of f: share[u] +=
  share[v], share[v] = 0 (SPEC 2.3; the mission load moves with the links).
- Meta-path mask [R]: the action completes at least one P_k instance through a restored
  link: new operation loops through u (P1), a restored S->S (P2) or D->D (P3) link, or a
  restored S->D / D->S link that closes an S->D->S chain (P4).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from . import metrics
from .metapaths import METAPATHS, induced_pairs
from .model import DD, DI, DS, EDGE_TYPES, IN, IT, N_SLOTS, OUT, SD, SS, TS, NodeState, NodeType
from .topology import Topology, slot_degrees

ACTIVE, FAILED, STANDBY = NodeState.ACTIVE, NodeState.FAILED, NodeState.STANDBY
DENSE_MAX_NODES = 500  # typed adjacency blocks are dense below this size: faster than scipy there
PREVIEW_CHUNK = 4096  # pairs previewed per vectorised batch (bounds memory at large sizes)
FEW_LINKS = 64  # `_excluded` with fewer than 1/FEW_LINKS of the records as links sorts only the records they match

# For each node type, the loop edge types of its predecessors and successors on the
# operation loop T->S->D->I->T, with the node's side of each: (edge type, side).
_LOOP_NEIGHBOURS = {
    NodeType.S: ((TS, IN), (SD, OUT)),
    NodeType.D: ((SD, IN), (DI, OUT)),
    NodeType.I: ((DI, IN), (IT, OUT)),
    NodeType.T: ((IT, IN), (TS, OUT)),
}
_LOOP_LINK = np.isin(np.arange(len(EDGE_TYPES)), (TS, SD, DI, IT))  # by edge type: a link of the operation loop
_PEER_LINK = np.isin(np.arange(len(EDGE_TYPES)), (SS, DD))  # by edge type: a peer link (P1, P2)


class Rejected(NamedTuple):
    """Why an action was not applied."""

    reason: str


class Transfer(NamedTuple):
    """The links an action (v, u) would take over: record ids, u's side, peer ids."""

    records: np.ndarray
    sides: np.ndarray
    peers: np.ndarray
    edge_types: np.ndarray


class OrphanLinks(NamedTuple):
    """The orphaned links sorted by (v, edge type, v's side, peer): v, its peer p, v's side, the
    edge type, whether p can take the link back (spare capacity) and the link record."""

    v: np.ndarray
    p: np.ndarray
    side: np.ndarray
    e: np.ndarray
    peer_ok: np.ndarray
    record: np.ndarray


@dataclass(frozen=True)
class Preview:
    """What an action would do, without doing it."""

    links: int  # links restored
    loop_links: int  # of which on the operation loop (T->S, S->D, D->I, I->T)
    gain: int  # change in the capped performance f
    new_loops: int  # change in the raw loop count (uncapped)
    metapath: bool  # completes at least one meta-path instance
    replacement: bool


@dataclass(frozen=True)
class Previews:
    """`Preview` fields as arrays over pairs (v, u)."""

    v: np.ndarray
    u: np.ndarray
    links: np.ndarray
    loop_links: np.ndarray
    gain: np.ndarray
    new_loops: np.ndarray
    metapath: np.ndarray
    replacement: np.ndarray

    def rows(self, start: int, stop: int | None) -> Previews:
        """The previews of pairs start..stop - 1 (views)."""
        part = slice(start, stop)
        return Previews(**{name: getattr(self, name)[part] for name in self.__dataclass_fields__})


@dataclass(frozen=True)
class PreviewChange:
    """Which pairs' previews an applied action may have changed (`SwarmState.apply_tracked`):
    (v, u) with `v_touched[v]` or `zone[u]`; every pair when `everything`. Of those, the pairs
    of a failed node the action left with no orphaned link (`v_emptied[v]`: v* when it gave
    all its links) restore nothing: infeasible, known without a preview."""

    v_touched: np.ndarray  # bool (N,)
    zone: np.ndarray  # bool (N,)
    v_emptied: np.ndarray  # bool (N,), within v_touched
    everything: bool = False

    def stale(self, pv: np.ndarray, pu: np.ndarray) -> np.ndarray:
        """Mask of the pairs (v, u) whose preview may have changed."""
        return np.ones(len(pv), bool) if self.everything else self.v_touched[pv] | self.zone[pu]

    def emptied(self, pv: np.ndarray) -> np.ndarray:
        """Mask of the pairs now infeasible because their v has no orphaned link left (all stale)."""
        return self.v_emptied[pv]


@dataclass(frozen=True)
class Outcome:
    """The result of sending an action to the simulator."""

    applied: bool
    reason: str | None = None
    links: int = 0
    replacement: bool = False


def _offers_of(alive: np.ndarray, spare: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`SwarmState._offers` of nodes that are `alive` (not failed) with `spare` capacity (n, N_SLOTS)."""
    offer = alive[:, None] & (spare > 0)
    return offer, (offer.astype(np.uint16) << np.arange(N_SLOTS, dtype=np.uint16)).sum(axis=1).astype(np.uint16)


def _sparse(entries: tuple, like: sp.csr_array) -> sp.csr_array:
    """Entries (rows, cols, values) as a CSR array of `like`'s shape and type."""
    rows, cols, values = entries
    return sp.csr_array((values.astype(like.dtype), (rows, cols)), shape=like.shape)


class SwarmState:
    """Mutable state of one swarm: node states, link records, target shares, time.

    Derived quantities (live links, degrees, loops, meta-path pairs, feasible actions)
    are computed on demand and cached until the next change.
    """

    def __init__(self, topology: Topology, share: np.ndarray | None = None):
        """A swarm at t = 0; `share` defaults to each target's initial loop count L_0."""
        self._set_topology(topology)
        self.state = topology.node_state.copy()
        self.src = topology.src.copy()
        self.dst = topology.dst.copy()
        self.failed_at = np.where(self.state == FAILED, 0, -1).astype(np.int64)
        self.t = 0
        self._cache: dict[str, object] = {}
        if share is None:
            share = np.zeros(topology.n_nodes, np.int64)
            share[self.members[NodeType.T]] = self.loops()
            self._cache.clear()
        self.share = np.asarray(share, np.int64).copy()

    @classmethod
    def restore(cls, topology: Topology, state, src, dst, share, failed_at, t: int) -> SwarmState:
        """Rebuild a state from its arrays (a graph snapshot): the inverse of `arrays()`."""
        n, e = topology.n_nodes, topology.n_edges
        swarm = cls.__new__(cls)
        swarm._set_topology(topology)
        for name, value, size, dtype in (
            ("state", state, n, topology.node_state.dtype), ("src", src, e, topology.src.dtype), ("dst", dst, e, topology.dst.dtype),
            ("share", share, n, np.int64), ("failed_at", failed_at, n, np.int64),
        ):  # fmt: skip
            value = np.asarray(value, dtype=dtype)
            if value.shape != (size,):
                raise ValueError(f"{name} has shape {value.shape}, expected ({size},)")
            setattr(swarm, name, value.copy())
        swarm.t = int(t)
        swarm._cache = {}
        return swarm

    def _set_topology(self, topology: Topology) -> None:
        """The fixed parts: the topology's arrays and the per-type index of the nodes."""
        self.topology = topology
        self.node_type = topology.node_type
        self.capacity = topology.capacity
        self.edge_type = topology.edge_type
        self.members = [np.flatnonzero(self.node_type == t) for t in NodeType]
        self.position = np.empty(topology.n_nodes, np.int64)
        for ids in self.members:
            self.position[ids] = np.arange(len(ids))

    def arrays(self) -> dict[str, np.ndarray]:
        return {"state": self.state, "src": self.src, "dst": self.dst, "share": self.share, "failed_at": self.failed_at}

    def copy(self) -> SwarmState:
        """An independent copy of the state. It starts with this state's derived caches,
        shared (a cache is replaced when the state changes, never changed in place), and the
        per-type `members` and `position` index arrays, fixed by the topology: a policy's
        virtual copy carries them over from its first choice on instead of recomputing
        them (at 10,000 nodes the sparse loop path counts alone take tens of ms)."""
        clone = object.__new__(SwarmState)
        clone.__dict__.update(self.__dict__)
        for name in ("state", "src", "dst", "share", "failed_at"):
            setattr(clone, name, getattr(self, name).copy())
        clone._cache = dict(self._cache)
        return clone

    @property
    def n_nodes(self) -> int:
        return self.topology.n_nodes

    def _cached(self, key: str, compute):
        if key not in self._cache:
            self._cache[key] = compute()
        return self._cache[key]

    def _changed(self) -> None:
        self._cache.clear()

    # ----- structure --------------------------------------------------------------
    def live(self) -> np.ndarray:
        """Mask of link records whose both ends are active."""
        return self._cached("live", lambda: (self.state[self.src] == ACTIVE) & (self.state[self.dst] == ACTIVE))

    def degree(self) -> np.ndarray:
        """Live degree per (edge type, direction) slot, (N, N_SLOTS)."""

        def compute():
            live = self.live()
            return slot_degrees(self.n_nodes, self.src[live], self.dst[live], self.edge_type[live])

        return self._cached("degree", compute)

    def spare(self) -> np.ndarray:
        return self._cached("spare", lambda: np.maximum(self.capacity - self.degree(), 0))

    def blocks(self) -> dict[tuple[int, int], np.ndarray | sp.csr_array]:
        """Live adjacency per (src type, dst type), indexed by position within each type.

        Dense float64 arrays up to DENSE_MAX_NODES nodes, scipy CSR arrays above; both
        support `@`, `*` (elementwise), `.T`, `.sum(axis=...)` and `.nonzero()`.
        """

        def compute():
            if "pending_links" in self._cache:  # the links of tracked actions, added now
                base, pending = self._cache.pop("pending_links")
                return {
                    key: base[key] + _sparse(pending[key], base[key]) if key in pending else base[key] for key in base
                }
            live = self.live()
            out = {}
            for e, (a, b) in enumerate(EDGE_TYPES):
                sel = live & (self.edge_type == e)
                rows, cols = self.position[self.src[sel]], self.position[self.dst[sel]]
                shape = (len(self.members[a]), len(self.members[b]))
                if self.n_nodes <= DENSE_MAX_NODES:
                    block = np.zeros(shape)  # float64: BLAS products, exact for these counts
                    block[rows, cols] = 1
                else:
                    block = sp.csr_array((np.ones(len(rows), np.int64), (rows, cols)), shape=shape)
                out[(int(a), int(b))] = block
            return out

        return self._cached("blocks", compute)

    def feedback_ends(self) -> tuple[np.ndarray, np.ndarray]:
        """Per D node (position within D): has it a live S->D link in, a live D->S link out?
        (What previews need to tell whether a restored link closes an S->D->S chain.)"""

        def compute():
            b = self.blocks()
            S, D = int(NodeType.S), int(NodeType.D)
            return np.asarray(b[(S, D)].sum(axis=0)).ravel() > 0, np.asarray(b[(D, S)].sum(axis=1)).ravel() > 0

        return self._cached("feedback_ends", compute)

    def loop_blocks(self) -> metrics.LoopBlocks:
        def compute():
            b = self.blocks()
            S, D, I, T = (int(t) for t in NodeType)  # noqa: E741
            return metrics.LoopBlocks.from_blocks(b[(T, S)], b[(S, D)], b[(D, I)], b[(I, T)])

        return self._cached("loop_blocks", compute)

    def metapath_pairs(self) -> list[np.ndarray]:
        """E_k of every meta-path in `METAPATHS`, (2, M_k) arrays of global ids [v; u]."""
        return self._cached("metapaths", lambda: induced_pairs(self.blocks(), self.members, METAPATHS))

    # ----- performance ------------------------------------------------------------
    def loops(self) -> np.ndarray:
        """L(j) for every target, in target position order."""

        def compute():
            b = self.blocks()
            S, D, I, T = (int(t) for t in NodeType)  # noqa: E741
            return metrics.loop_counts(b[(T, S)], b[(S, D)], b[(D, I)], b[(I, T)])

        return self._cached("loops", compute)

    def performance(self) -> int:
        """The capped loop count f (SPEC 2.3)."""
        return metrics.capped_performance(self.loops(), self.share[self.members[NodeType.T]])

    def raw_performance(self) -> int:
        return int(self.loops().sum())

    # ----- failures and the action pool -------------------------------------------
    def fail(self, nodes) -> None:
        nodes = np.asarray(nodes, np.int64)
        if len(nodes) == 0:
            return
        hit = nodes[self.state[nodes] != FAILED]
        self.state[hit] = FAILED
        self.failed_at[hit] = self.t
        self._changed()

    def orphans(self):
        """All orphaned links: (record, failed end v, active peer p, v's side, edge type)."""

        def compute():
            s_state, d_state = self.state[self.src], self.state[self.dst]
            src_failed = np.flatnonzero((s_state == FAILED) & (d_state == ACTIVE))
            dst_failed = np.flatnonzero((d_state == FAILED) & (s_state == ACTIVE))
            records = np.concatenate([src_failed, dst_failed])
            v = np.concatenate([self.src[src_failed], self.dst[dst_failed]])
            p = np.concatenate([self.dst[src_failed], self.src[dst_failed]])
            side = np.concatenate([np.full(len(src_failed), OUT), np.full(len(dst_failed), IN)])
            return records, v, p, side, self.edge_type[records].astype(np.int64)

        return self._cached("orphans", compute)

    def pool(self) -> np.ndarray:
        """Failed nodes with at least one orphaned link left."""
        return np.unique(self.orphans()[1])

    def in_pool(self, v: int) -> bool:
        return bool(np.any(self.orphans()[1] == v))

    # ----- one action -------------------------------------------------------------
    def check(self, v, u) -> Rejected | None:
        """Why (v, u) is not a valid action for its types and states, or None."""
        n = self.n_nodes
        for name, x in (("v", v), ("u", u)):
            if not isinstance(x, (int, np.integer)) or isinstance(x, bool):
                return Rejected(f"{name} must be a node index, got {x!r}")
            if not 0 <= x < n:
                return Rejected(f"{name}={x} is not a node index (0..{n - 1})")
        names = self.topology.names
        if self.state[v] != FAILED:
            return Rejected(f"v={v} ({names[v]}) is {NodeState(self.state[v]).name.lower()}, not failed")
        if self.state[u] == FAILED:
            return Rejected(f"u={u} ({names[u]}) is failed")
        if self.node_type[u] != self.node_type[v]:
            tu, tv = NodeType(self.node_type[u]).name, NodeType(self.node_type[v]).name
            return Rejected(f"u={u} ({names[u]}) has type {tu}, v={v} ({names[v]}) has type {tv}")
        return None

    def plan_transfer(self, v: int, u: int) -> Transfer:
        """The links u would take over from v, in the documented order, within capacity."""
        records, rv, peers, sides, etypes = self.orphans()
        mine = np.flatnonzero(rv == v)
        mine = mine[np.lexsort((peers[mine], sides[mine], etypes[mine]))]
        spare = self.spare()
        u_spare = spare[u].copy()
        duplicate = self._holds(np.full(len(mine), u, np.int64), peers[mine], sides[mine], etypes[mine])
        taken = []
        for k, held in zip(mine.tolist(), duplicate.tolist()):
            p, side, e = int(peers[k]), int(sides[k]), int(etypes[k])
            u_slot, p_slot = 2 * e + side, 2 * e + (1 - side)
            if p == u or held or u_spare[u_slot] <= 0 or spare[p, p_slot] <= 0:
                continue
            u_spare[u_slot] -= 1
            taken.append(k)
        taken = np.asarray(taken, np.int64)
        return Transfer(records[taken], sides[taken], peers[taken], etypes[taken])

    def apply(self, v, u) -> Outcome:
        """Apply (v, u) if it is feasible; otherwise reject it with a reason. Never raises.
        What checking and planning the next action reads (live links, degrees, spare
        capacity, orphaned links, record keys) carries over (`_carry_over`) instead of being
        recomputed: at 10,000 nodes a step's list of 55 actions took 60-80 ms without."""
        return self._apply_carrying(v, u, blocks=False)

    def _apply_carrying(self, v, u, blocks: bool) -> Outcome:
        """`apply`; with `blocks`, the typed blocks and what derives from them carry over too."""
        outcome, transfer, before = self._apply(v, u)
        if outcome.applied and not (outcome.replacement and self._held_links(int(u), transfer)):
            self._carry_over(before, transfer, int(v), blocks)  # else u*'s own links turned live too
        return outcome

    def _held_links(self, u: int, transfer: Transfer) -> bool:
        """Whether u holds links besides the ones `transfer` just moved to it."""
        return np.count_nonzero(self.src == u) + np.count_nonzero(self.dst == u) > len(transfer.records)

    def _apply(self, v, u) -> tuple[Outcome, Transfer | None, dict]:
        """`apply` without the carry-over, the links that moved (None if rejected) and the
        caches as they were just before the change (with what planning it computed)."""
        rejected = self.check(v, u)
        if rejected is None:
            v, u = int(v), int(u)
            transfer = self.plan_transfer(v, u)
            if len(transfer.records) == 0:
                name = self.topology.names
                why = (
                    "has no orphaned link left"
                    if not self.in_pool(v)
                    else f"has no link that {name[u]} can take over (capacity, duplicates)"
                )
                rejected = Rejected(f"infeasible: v={v} ({name[v]}) {why}")
        if rejected is not None:
            return Outcome(applied=False, reason=rejected.reason), None, {}
        before = dict(self._cache)
        replacement = self.state[u] == STANDBY
        for r, side in zip(transfer.records.tolist(), transfer.sides.tolist()):
            if side == OUT:
                self.src[r] = u
            else:
                self.dst[r] = u
        self.state[u] = ACTIVE
        if self.node_type[v] == NodeType.T:
            self.share[u] += self.share[v]
            self.share[v] = 0
        self._changed()
        return Outcome(applied=True, links=len(transfer.records), replacement=bool(replacement)), transfer, before

    def apply_tracked(self, v: int, u: int) -> tuple[Outcome, PreviewChange | None]:
        """`apply`, and which pairs' previews it may have changed (None if it was rejected):
        after a choice, a policy previews only those again (Greedy-B, the student's lists).

        Why the others keep their preview: the action (v*, u*) only adds live links u*-p at its
        peers p, so only u* and those peers lose spare capacity, only u* becomes a holder of new
        links, only v* loses orphaned links, and only the targets J* on the new loops change L.
        A pair (v, u) previews the loops through u closed by its new links u-p: 4-cycles whose
        nodes are u, its peers p and their live neighbours (and the S-D-S chains and S-S, D-D
        links of its meta-path completion, within the same reach). Such a cycle changes only
        if it holds u*, and its capped gain only if it holds a target of J*; every input above
        (spare, holders, feedback ends, shares) sits at u* or at its neighbours. So with Z the
        closed live neighbourhood of {u*} and J*, (v, u) may change if v = v*, u is in Z or one
        of v's orphaned links has its peer in Z. Feasibility only shrinks (capacity is consumed,
        links are only added), so the pairs that stay feasible are the old ones minus the
        changed pairs that restore no link; a standby u* that held links (not in generated
        swarms) could add orphaned links, and then every pair may change.
        """
        v_star, u_star = int(v), int(u)
        loops_before = self.loops()
        outcome = self._apply_carrying(v_star, u_star, blocks=True)
        if not outcome.applied:
            return outcome, None
        _, orphan_v, orphan_peer, _, _ = self.orphans()
        n = self.n_nodes
        emptied = np.zeros(n, bool)
        emptied[v_star] = not np.any(orphan_v == v_star)
        if outcome.replacement and np.any(orphan_peer == u_star):
            return outcome, PreviewChange(np.ones(n, bool), np.ones(n, bool), emptied, everything=True)
        seeds = np.zeros(n, bool)
        seeds[u_star] = True
        seeds[self.members[NodeType.T][self.loops() != loops_before]] = True
        live = self.live()
        near = live & (seeds[self.src] | seeds[self.dst])
        zone = seeds.copy()
        zone[self.src[near]] = zone[self.dst[near]] = True
        touched_v = np.zeros(n, bool)
        touched_v[orphan_v[zone[orphan_peer]]] = True
        touched_v[v_star] = True
        return outcome, PreviewChange(touched_v, zone, emptied)

    def _carry_over(self, before: dict, transfer: Transfer, v_star: int, blocks: bool) -> None:
        """After an action whose moved links all turned live (u* held none before): the derived
        caches of the new state from the old state's `before`, without recomputing them (the
        same values; tested against a recomputation). The moved records keep their peer and
        trade their failed end v* for u*: each is now live and no longer orphaned. The loop
        counts L carry over with sparse loop path counts (their change gives L's); dense
        blocks recompute them in microseconds. Without `blocks`, the typed blocks and what
        derives from them are left to be recomputed when read."""
        records, cache = transfer.records, self._cache
        if "record_keys" in before:
            cache["record_keys"] = self._moved_record_keys(before["record_keys"], transfer, v_star)
        if "live" in before:
            cache["live"] = live = before["live"].copy()
            live[records] = True
        src, dst, etype = self.src[records], self.dst[records], self.edge_type[records].astype(np.int64)
        if "degree" in before:
            cache["degree"] = degree = before["degree"].copy()
            np.add.at(degree, (src, 2 * etype + OUT), 1)
            np.add.at(degree, (dst, 2 * etype + IN), 1)
            if "spare" in before:
                cache["spare"] = spare = before["spare"].copy()
                ends = np.unique(np.concatenate([src, dst]))
                spare[ends] = np.maximum(self.capacity[ends] - degree[ends], 0)
                if "offers" in before:  # only the ends' capacity changed; no node failed or recovered
                    offer, bits = (column.copy() for column in before["offers"])
                    offer[ends], bits[ends] = _offers_of(self.state[ends] != FAILED, spare[ends])
                    cache["offers"] = offer, bits
        if "orphans" in before:
            kept = ~np.isin(before["orphans"][0], records)
            cache["orphans"] = tuple(column[kept] for column in before["orphans"])
            if "orphan_links" in before and "spare" in cache:  # the same order; the peers' capacity read again
                kept = ~np.isin(before["orphan_links"].record, records)
                links = OrphanLinks(*(column[kept] for column in before["orphan_links"]))
                cache["orphan_links"] = links._replace(
                    peer_ok=cache["spare"][links.p, 2 * links.e + (1 - links.side)] > 0
                )
        loop_change = None
        if blocks and ("blocks" in before or "pending_links" in before):
            loop_change = self._carry_blocks(before, records, etype)
        if loop_change is not None and "loops" in before:
            targets, delta = loop_change
            cache["loops"] = loops = before["loops"].copy()
            np.add.at(loops, targets, delta.astype(loops.dtype))

    def _moved_record_keys(self, keys: np.ndarray, transfer: Transfer, v_star: int) -> np.ndarray:
        """The sorted record keys `keys` with the moved records' keys (v* at u*'s side) traded
        for their new ones, in place of a sort of every record."""
        new = self._keys_of(transfer.records)
        u_star = np.where(transfer.sides == OUT, self.src[transfer.records], self.dst[transfer.records])
        old = np.sort(new - (u_star - v_star) * np.where(transfer.sides == OUT, self.n_nodes, 1) * len(EDGE_TYPES))
        repeat = np.arange(len(old)) - np.searchsorted(old, old)  # equal keys: one record each
        kept = np.delete(keys, np.searchsorted(keys, old) + repeat)
        new = np.sort(new)
        return np.insert(kept, np.searchsorted(kept, new), new)

    def _carry_blocks(self, before: dict, records: np.ndarray, etype: np.ndarray):
        """The typed blocks with the moved (now live) links added, and what is derived from
        them: the feedback ends and, for sparse blocks, the loop path counts, whose change
        gives the action's change in L (returned: targets, change; else None). Sparse blocks
        take the links only when next read (`pending_links`): a list's later choices read
        only what is derived from them, and a scipy sum per choice cost more than the rest."""
        base, pending = (before["blocks"], {}) if "blocks" in before else before["pending_links"]
        added = {}
        for e in np.unique(etype).tolist():
            moved = records[etype == e]
            rows, cols = self.position[self.src[moved]], self.position[self.dst[moved]]
            added[tuple(int(t) for t in EDGE_TYPES[e])] = rows, cols, np.ones(len(rows))
        S, D, I, T = (int(t) for t in NodeType)  # noqa: E741
        sparse = sp.issparse(base[(T, S)])
        if sparse:
            merged = dict(pending)
            for key, entries in added.items():
                merged[key] = tuple(map(np.concatenate, zip(pending[key], entries))) if key in pending else entries
            self._cache["pending_links"] = base, merged
        else:
            self._cache["blocks"] = blocks = dict(base)
            for key, (rows, cols, _) in added.items():
                blocks[key] = base[key].copy()
                blocks[key][rows, cols] = 1
        if "feedback_ends" in before:
            report_in, feedback_out = (ends.copy() for ends in before["feedback_ends"])
            report_in[self.position[self.dst[records[etype == SD]]]] = True
            feedback_out[self.position[self.src[records[etype == DS]]]] = True
            self._cache["feedback_ends"] = report_in, feedback_out
        if "loop_blocks" in before and sparse:
            loop = ((T, S), (S, D), (D, I), (I, T))
            self._cache["loop_blocks"], loop_change = before["loop_blocks"].with_added(
                tuple(added.get(key) for key in loop)
            )
            return loop_change
        return None

    def preview(self, v: int, u: int) -> Preview:
        """Links restored, change in f and meta-path completion of (v, u), without applying it."""
        p = self.previews_of(np.array([v]), np.array([u]))
        return Preview(
            links=int(p.links[0]),
            loop_links=int(p.loop_links[0]),
            gain=int(p.gain[0]),
            new_loops=int(p.new_loops[0]),
            metapath=bool(p.metapath[0]),
            replacement=bool(p.replacement[0]),
        )

    def previews(self, v: int, candidates: np.ndarray | None = None) -> Previews:
        """`preview` of (v, u) for many u (default: v's feasible candidates)."""
        us = self.feasible().candidates(v) if candidates is None else np.asarray(candidates, np.int64)
        return self.previews_of(np.full(len(us), v, np.int64), us)

    def previews_of(self, pv: np.ndarray, pu: np.ndarray) -> Previews:
        """`preview` of many pairs (v, u) at once, vectorised (in chunks of PREVIEW_CHUNK pairs).

        The same transfer as `plan_transfer` (links in the documented order, u's capacity
        consumed per slot), the loops the new links add through u (`metrics.loop_changes`)
        and the capped change in f.
        """
        pv, pu = np.asarray(pv, np.int64), np.asarray(pu, np.int64)
        chunks = [
            self._previews_chunk(pv[k : k + PREVIEW_CHUNK], pu[k : k + PREVIEW_CHUNK])
            for k in range(0, len(pv), PREVIEW_CHUNK)
        ]
        if not chunks:
            chunks = [self._previews_chunk(pv, pu)]
        return Previews(*(np.concatenate([getattr(c, f) for c in chunks]) for f in Previews.__dataclass_fields__))

    def _orphan_links(self) -> OrphanLinks:
        def compute():
            records, v, p, side, e = self.orphans()
            order = np.lexsort((p, side, e, v))
            v, p, side, e = v[order], p[order], side[order], e[order]
            return OrphanLinks(v, p, side, e, self.spare()[p, 2 * e + (1 - side)] > 0, records[order])

        return self._cached("orphan_links", compute)

    def _previews_chunk(self, pv: np.ndarray, pu: np.ndarray) -> Previews:
        v, p, side, e, peer_ok, _ = self._orphan_links()
        # One entry per (pair, orphaned link of the pair's v), grouped by pair in link order.
        lo, hi = np.searchsorted(v, pv, "left"), np.searchsorted(v, pv, "right")
        counts = hi - lo
        pair = np.repeat(np.arange(len(pv)), counts)
        link = np.repeat(lo, counts) + (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
        u, peer, link_side, link_type = pu[pair], p[link], side[link], e[link]
        eligible = peer_ok[link] & (peer != u) & ~self._holds(u, peer, link_side, link_type)
        # u takes the eligible links of each slot in order, up to its spare capacity there.
        slot = 2 * link_type + link_side
        rank = np.cumsum(eligible)
        new_group = np.r_[True, (pair[1:] != pair[:-1]) | (slot[1:] != slot[:-1])]
        group = np.cumsum(new_group) - 1
        rank -= np.r_[0, rank][np.flatnonzero(new_group)][group]
        taken = np.flatnonzero(eligible & (rank <= self.spare()[u, slot]))  # the entries whose link u takes
        pair, peer, link_side, link_type = pair[taken], peer[taken], link_side[taken], link_type[taken]

        def per_pair(mask):
            return np.bincount(pair[mask], minlength=len(pv))

        links = np.bincount(pair, minlength=len(pv))
        loop_links = per_pair(_LOOP_LINK[link_type])
        gain = np.zeros(len(pv), np.int64)
        new_loops = np.zeros(len(pv), np.int64)
        metapath = per_pair(_PEER_LINK[link_type]) > 0
        loops, share = self.loops(), self.share[self.members[NodeType.T]]
        blocks = self.loop_blocks()
        pair_type = self.node_type[pv]
        entry_type = pair_type[pair]
        for node_type in NodeType:
            rows = np.flatnonzero(pair_type == node_type)
            if len(rows) == 0:
                continue
            row_of = np.full(len(pv), -1)
            row_of[rows] = np.arange(len(rows))
            u_pos = self.position[pu[rows]]
            entries = np.flatnonzero(entry_type == node_type)  # the links this type's acting nodes take
            row, neighbour = row_of[pair[entries]], peer[entries]
            entry_side, entry_etype = link_side[entries], link_type[entries]
            gained = [], [], []
            for kind, (et, et_side) in enumerate(_LOOP_NEIGHBOURS[node_type]):
                mask = (entry_etype == et) & (entry_side == et_side)
                gained[0].append(row[mask])
                gained[1].append(self.position[neighbour[mask]])
                gained[2].append(np.full(int(mask.sum()), kind))
            k, j, delta = metrics.loop_changes(node_type, u_pos, tuple(np.concatenate(g) for g in gained), blocks)
            if node_type == NodeType.T:  # the mission load moves with the links: share[u] += share[v]
                full = np.zeros(len(rows))
                full[k] = delta
                cap = share[u_pos] + share[self.position[pv[rows]]]
                gain[rows] = np.minimum(loops[u_pos] + full, cap) - np.minimum(loops[u_pos], share[u_pos])
            else:
                change = np.minimum(loops[j] + delta, share[j]) - np.minimum(loops[j], share[j])
                gain[rows] = np.bincount(k, change, minlength=len(rows))
            added = np.bincount(k, delta, minlength=len(rows))
            new_loops[rows] = added
            metapath[rows] |= added > 0
            if node_type in (NodeType.S, NodeType.D):
                metapath[rows] |= self._closes_feedback_chain(node_type, u_pos, row, neighbour, entry_etype, len(rows))
        return Previews(pv, pu, links, loop_links, gain, new_loops, metapath, self.state[pu] == STANDBY)

    def _closes_feedback_chain(self, node_type, u_pos, row, peer, link_type, n_rows) -> np.ndarray:
        """Per pair of one type (S or D): a restored S->D or D->S link closes an S->D->S chain
        (P4). `row`, `peer`, `link_type`: the pair (its row within the type), the peer and the
        type of every link the pairs' acting nodes take."""
        report_in, feedback_out = self.feedback_ends()
        report, feedback = link_type == SD, link_type == DS
        if node_type == NodeType.D:  # s -> u -> s' with a restored end
            gets_report = np.bincount(row[report], minlength=n_rows) > 0
            gets_feedback = np.bincount(row[feedback], minlength=n_rows) > 0
            has_in = gets_report | report_in[u_pos]
            has_out = gets_feedback | feedback_out[u_pos]
            return (gets_report & has_out) | (gets_feedback & has_in)
        # S: u -> d -> s' or s' -> d -> u through a restored link
        closes = np.zeros(len(row), bool)
        closes[report] = feedback_out[self.position[peer[report]]]  # the peer is a D node
        closes[feedback] = report_in[self.position[peer[feedback]]]
        return np.bincount(row[closes], minlength=n_rows) > 0

    # ----- all feasible actions ---------------------------------------------------
    def feasible(self) -> FeasibleSet:
        """Every feasible action, in factored form (cheap at any size)."""
        return self._cached("feasible", self._feasible_set)

    def feasible_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Every feasible action (v, u), as two int64 arrays sorted by (v, u)."""
        return self._cached("feasible_pairs", lambda: self.feasible().pairs())

    def feasible_of(self, nodes: np.ndarray) -> FeasibleSet:
        """The feasible actions whose v is one of `nodes` (its `pairs(nodes)` are `feasible()`'s):
        `feasible()` if it is cached, else built from those nodes' orphaned links only (a
        policy's copy after each virtual choice needs one node's candidates, not all of them)."""
        cached = self._cache.get("feasible")
        return cached if cached is not None else self._feasible_set(np.asarray(nodes, np.int64))

    def _feasible_set(self, only: np.ndarray | None = None) -> FeasibleSet:
        _, v, p, side, e = self.orphans()
        if only is not None:
            mine = np.isin(v, only)
            v, p, side, e = v[mine], p[mine], side[mine], e[mine]
        ok = self.spare()[p, 2 * e + (1 - side)] > 0  # the peer can take the link back
        v, p, side, e = v[ok], p[ok], side[ok], e[ok]
        v_slot = 2 * e + side
        offer, offer_bits = self._offers()
        nodes, link_node = np.unique(v, return_inverse=True)
        need = np.zeros(len(nodes), np.uint16)
        np.bitwise_or.at(need, link_node, (1 << v_slot).astype(np.uint16))
        # Pairs the bits admit but every matching link excludes (u is the peer or holds the link already).
        links, xs = self._excluded(p, side, e)
        valid = (self.node_type[xs] == self.node_type[v[links]]) & offer[xs, v_slot[links]]
        links, xs = links[valid], xs[valid]
        n = self.n_nodes
        keys, excluded = np.unique(v[links] * n + xs, return_counts=True)
        slot_counts = np.zeros((len(nodes), N_SLOTS), np.int64)
        np.add.at(slot_counts, (link_node, v_slot), 1)
        matching = (slot_counts[np.searchsorted(nodes, keys // n)] * offer[keys % n]).sum(axis=1)
        return FeasibleSet(self.node_type, self.members, nodes, need, offer_bits, keys[matching == excluded])

    def _offers(self) -> tuple[np.ndarray, np.ndarray]:
        """Which slots each node offers to take a link in (N, N_SLOTS): a node that has not
        failed, with spare capacity there; and the same as one bit mask per node."""

        return self._cached("offers", lambda: _offers_of(self.state != FAILED, self.spare()))

    def _holds(self, u: np.ndarray, peers: np.ndarray, sides: np.ndarray, etypes: np.ndarray) -> np.ndarray:
        """Whether each node u already holds the link (its peer, v's side, type) it would take
        over, as a link record (a duplicate): one search in the sorted record keys."""
        n = self.n_nodes
        src, dst = np.where(sides == OUT, u, peers), np.where(sides == OUT, peers, u)
        keys = (src.astype(np.int64) * n + dst) * len(EDGE_TYPES) + etypes
        records = self._record_keys()
        if len(records) == 0:
            return np.zeros(len(keys), bool)
        at = np.minimum(np.searchsorted(records, keys), len(records) - 1)
        return records[at] == keys

    def _record_keys(self) -> np.ndarray:
        """Every link record (src, dst, type) as one int64 key, sorted."""
        return self._cached("record_keys", lambda: np.sort(self._keys_of(slice(None))))

    def _keys_of(self, records) -> np.ndarray:
        return (self.src[records].astype(np.int64) * self.n_nodes + self.dst[records]) * len(
            EDGE_TYPES
        ) + self.edge_type[records]

    def _excluded(self, peers, sides, etypes):
        """For orphaned links (peer, v's side, type): the nodes that may not take them.

        Returns (link index, node) pairs: the peer itself, and every node that already
        holds the same link to that peer (a duplicate).
        """
        n = len(peers)
        key_by_dst = self.dst.astype(np.int64) * len(EDGE_TYPES) + self.edge_type
        key_by_src = self.src.astype(np.int64) * len(EDGE_TYPES) + self.edge_type
        rows, nodes = [np.arange(n)], [peers]
        for side, keys, holders in ((OUT, key_by_dst, self.src), (IN, key_by_src, self.dst)):
            links = np.flatnonzero(sides == side)
            query = peers[links] * len(EDGE_TYPES) + etypes[links]
            if len(query) * FEW_LINKS < len(keys):  # a few links: sort only the records they match
                held = np.flatnonzero(np.isin(keys, query))
                order = held[np.argsort(keys[held], kind="stable")]
            else:
                order = np.argsort(keys, kind="stable")
            sorted_keys = keys[order]
            lo = np.searchsorted(sorted_keys, query, "left")
            hi = np.searchsorted(sorted_keys, query, "right")
            counts = hi - lo
            total = int(counts.sum())
            if total == 0:
                continue
            offsets = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
            rows.append(np.repeat(links, counts))
            nodes.append(holders[order[np.repeat(lo, counts) + offsets]])
        return np.concatenate(rows), np.concatenate(nodes).astype(np.int64)

    def metapath_mask(self, pv: np.ndarray, pu: np.ndarray) -> np.ndarray:
        """For pairs (v, u): does the action complete at least one meta-path instance?"""
        return self.previews_of(pv, pu).metapath


@dataclass(frozen=True, eq=False)
class FeasibleSet:
    """All feasible actions in factored form.

    (v, u) is feasible iff v is in `nodes`, u has v's type, need[v] & offer[u] != 0 (u has
    spare capacity on a slot where v has a restorable link) and v * N + u is not in
    `blocked` (every such link is excluded for u: u is its peer or already holds it).
    Its size is O(links), so it can be rebuilt every step at any swarm size; `pairs()`
    materialises the (possibly millions of) pairs on demand.
    """

    node_type: np.ndarray
    members: list[np.ndarray]
    nodes: np.ndarray  # failed nodes with at least one restorable link, sorted
    need: np.ndarray  # uint16 slot bits per entry of `nodes`
    offer: np.ndarray  # uint16 slot bits per node (0 for failed nodes)
    blocked: np.ndarray  # sorted int64 keys v * N + u

    def candidates(self, v: int) -> np.ndarray:
        """The nodes u for which (v, u) is feasible, sorted."""
        k = np.searchsorted(self.nodes, v)
        if k == len(self.nodes) or self.nodes[k] != v:
            return np.empty(0, np.int64)
        group = self.members[self.node_type[v]]
        cand = group[(self.offer[group] & self.need[k]) != 0]
        return cand[~self._is_blocked(np.full(len(cand), v), cand)]

    def pairs(self, nodes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The feasible pairs (v, u) sorted by (v, u); with `nodes`, only those whose v is
        one of them (the candidates of a few nodes at once)."""
        entries = slice(None) if nodes is None else np.flatnonzero(np.isin(self.nodes, nodes))
        pv, pu = [], []
        for t, group in enumerate(self.members):
            of_type = self.node_type[self.nodes[entries]] == t
            vs, need = self.nodes[entries][of_type], self.need[entries][of_type]
            vi, ui = np.nonzero(need[:, None] & self.offer[group][None, :])
            pv.append(vs[vi])
            pu.append(group[ui])
        pv, pu = np.concatenate(pv).astype(np.int64), np.concatenate(pu).astype(np.int64)
        keep = ~self._is_blocked(pv, pu)
        pv, pu = pv[keep], pu[keep]
        order = np.lexsort((pu, pv))
        return pv[order], pu[order]

    def acting_nodes(self) -> np.ndarray:
        """The failed nodes with at least one feasible pair, sorted (without listing the pairs)."""
        return self.nodes[self.pair_counts()[0] > 0]

    def pair_at(self, k: int) -> tuple[int, int]:
        """The k-th pair of `pairs()` (0 <= k < the number of pairs), without listing them."""
        as_v, _ = self.pair_counts()
        ends = np.cumsum(as_v)
        entry = int(np.searchsorted(ends, k, side="right"))
        v = int(self.nodes[entry])
        return v, int(self.candidates(v)[k - int(ends[entry] - as_v[entry])])

    def best_pair(self, key: np.ndarray) -> tuple[int, int] | None:
        """The pair whose u has the largest key[u] (ties: the lowest (v, u)), None if there is
        no pair; without listing the pairs: per type and slot pattern, v's best u is the first
        of the ranked nodes that offers what v needs and is not blocked for v."""
        best = None  # (key[u], -v, -u) of the best pair so far
        for t, group in enumerate(self.members):
            entries = np.flatnonzero(self.node_type[self.nodes] == t)
            if len(entries) == 0:
                continue
            ranked = group[np.lexsort((group, -key[group]))]  # largest key first, then lowest id
            for need in np.unique(self.need[entries]):
                offered = ranked[(self.offer[ranked] & need) != 0]
                for v in self.nodes[entries[self.need[entries] == need]].tolist():  # ascending
                    open_to_v = offered[~self._is_blocked(np.full(len(offered), v), offered)]
                    if len(open_to_v):
                        u = int(open_to_v[0])
                        if best is None or (key[u], -v, -u) > best:
                            best = (key[u], -v, -u)
                        if u == offered[0]:
                            break  # a later v (larger, and no better u) cannot beat this one
        return None if best is None else (-best[1], -best[2])

    def pair_counts(self) -> tuple[np.ndarray, np.ndarray]:
        """Feasible pairs per entry of `nodes` (as v) and per node (as u, shape (N,)),
        without listing the pairs: slot patterns are few, so counts go pattern by pattern.
        Computed once per set (read-only arrays: the observation and the policy share them)."""
        return self._pair_counts

    @cached_property
    def _pair_counts(self) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.node_type)
        as_v, as_u = np.zeros(len(self.nodes), np.int64), np.zeros(n, np.int64)
        for t, group in enumerate(self.members):
            of_type = self.node_type[self.nodes] == t
            if not of_type.any():
                continue
            needs, need_of, need_counts = np.unique(self.need[of_type], return_inverse=True, return_counts=True)
            offers, offer_of, offer_counts = np.unique(self.offer[group], return_inverse=True, return_counts=True)
            match = (needs[:, None] & offers[None, :]) != 0
            as_v[of_type] = (match @ offer_counts)[need_of]
            as_u[group] = (match.T @ need_counts)[offer_of]
        if len(self.blocked):  # blocked keys are pairs the slot bits admit: take them off
            as_v -= np.bincount(np.searchsorted(self.nodes, self.blocked // n), minlength=len(self.nodes))
            as_u -= np.bincount(self.blocked % n, minlength=n)
        as_v.flags.writeable = as_u.flags.writeable = False
        return as_v, as_u

    def __contains__(self, action) -> bool:
        v, u = action
        k = np.searchsorted(self.nodes, v)
        if k == len(self.nodes) or self.nodes[k] != v or self.node_type[u] != self.node_type[v]:
            return False
        return bool(self.offer[u] & self.need[k]) and not self._is_blocked(np.array([v]), np.array([u]))[0]

    def _is_blocked(self, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        if len(self.blocked) == 0:
            return np.zeros(len(v), bool)
        keys = v.astype(np.int64) * len(self.node_type) + u
        k = np.searchsorted(self.blocked, keys)
        return (k < len(self.blocked)) & (self.blocked[np.minimum(k, len(self.blocked) - 1)] == keys)
