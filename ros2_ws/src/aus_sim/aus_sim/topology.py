"""Swarm topologies: the data class and the seeded generator of SPEC 2.1.

A `Topology` is immutable input to a simulation: node ids, types, initial states,
capacities per (edge type, direction) slot, and typed directed edges. Edges are stored
sorted by (edge type, src, dst); that order is the documented order in which orphaned
links are taken over when capacity runs out (see `aus_sim.swarm`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .model import EDGE_TYPES, IN, N_EDGE_TYPES, N_SLOTS, OUT, NodeState, NodeType

# [R] The demo network (the paper's Table 1), SPEC 2.1.
DEMO_NODES = 185
DEMO_ACTIVE = {NodeType.S: 50, NodeType.D: 15, NodeType.I: 45, NodeType.T: 50}
DEMO_STANDBY = {NodeType.S: 10, NodeType.D: 5, NodeType.I: 5, NodeType.T: 5}
DEMO_EDGE_BUDGET = (90, 60, 60, 90, 40, 14, 45)  # in EDGE_TYPES order; 399 in all
NODES_PER_SUBSWARM = 37  # 5 sub-swarms at 185 nodes
INSIDE_SUBSWARM_SHARE = 0.8
CAPACITY_FACTOR = 1.5


@dataclass(frozen=True, eq=False)
class Topology:
    """A swarm graph before any attack. Arrays are read-only."""

    names: tuple[str, ...]
    node_type: np.ndarray  # int8 (N,) NodeType
    node_state: np.ndarray  # int8 (N,) NodeState
    capacity: np.ndarray  # int32 (N, N_SLOTS)
    src: np.ndarray  # int32 (E,)
    dst: np.ndarray  # int32 (E,)
    edge_type: np.ndarray  # int8 (E,) index into EDGE_TYPES
    meta: dict = field(default_factory=dict)  # generator settings, file origin, ...

    def __post_init__(self) -> None:
        order = np.lexsort((self.dst, self.src, self.edge_type))
        arrays = {
            "node_type": np.asarray(self.node_type, np.int8),
            "node_state": np.asarray(self.node_state, np.int8),
            "capacity": np.asarray(self.capacity, np.int32).reshape(-1, N_SLOTS),
            "src": np.asarray(self.src, np.int32)[order],
            "dst": np.asarray(self.dst, np.int32)[order],
            "edge_type": np.asarray(self.edge_type, np.int8)[order],
        }
        for name, array in arrays.items():
            array.setflags(write=False)
            object.__setattr__(self, name, array)
        object.__setattr__(self, "names", tuple(self.names))

    @property
    def n_nodes(self) -> int:
        return len(self.names)

    @property
    def n_edges(self) -> int:
        return len(self.src)

    def counts_by_type(self) -> dict[str, dict[str, int]]:
        """{"S": {"active": 50, "standby": 10, "failed": 0}, ...}"""
        out = {}
        for t in NodeType:
            of_type = self.node_state[self.node_type == t]
            out[t.name] = {s.name.lower(): int(np.sum(of_type == s)) for s in NodeState}
        return out

    def edges_by_type(self) -> dict[str, int]:
        counts = np.bincount(self.edge_type, minlength=N_EDGE_TYPES)
        return {f"{a.name}->{b.name}": int(c) for (a, b), c in zip(EDGE_TYPES, counts)}


def _apportion(weights: list[float], total: int) -> list[int]:
    """Integers proportional to weights, summing to total (largest remainder)."""
    raw = [w * total / sum(weights) for w in weights]
    out = [math.floor(r) for r in raw]
    by_remainder = sorted(range(len(raw)), key=lambda i: (out[i] - raw[i], i))
    for i in by_remainder[: total - sum(out)]:
        out[i] += 1
    return out


def capacities_from_degrees(degree: np.ndarray, node_type: np.ndarray, node_state: np.ndarray) -> np.ndarray:
    """[R] SPEC 2.1: ceil(1.5 x initial degree) per slot; standby nodes get their type's median.

    The median is over the type's non-standby nodes (active, or already failed in a
    user's file), so spares get a capacity even when every deployed node has failed.
    """
    capacity = np.ceil(CAPACITY_FACTOR * degree).astype(np.int32)
    for t in NodeType:
        deployed = (node_type == t) & (node_state != NodeState.STANDBY)
        standby = (node_type == t) & (node_state == NodeState.STANDBY)
        if deployed.any() and standby.any():
            capacity[standby] = np.ceil(np.median(capacity[deployed], axis=0)).astype(np.int32)
    return capacity


def slot_degrees(n_nodes: int, src: np.ndarray, dst: np.ndarray, edge_type: np.ndarray) -> np.ndarray:
    """Degree of every node per (edge type, direction) slot."""
    out_slots = 2 * edge_type.astype(np.int64) + OUT
    in_slots = 2 * edge_type.astype(np.int64) + IN
    flat = np.bincount(src * N_SLOTS + out_slots, minlength=n_nodes * N_SLOTS)
    flat += np.bincount(dst * N_SLOTS + in_slots, minlength=n_nodes * N_SLOTS)
    return flat.reshape(n_nodes, N_SLOTS)


def generate(n_nodes: int = DEMO_NODES, seed: int = 0) -> Topology:
    """[R] The SPEC 2.1 generator: the demo proportions at any size, one realization per seed.

    A backbone puts every active node on at least one operation loop T->S->D->I->T inside
    its sub-swarm; then random typed pairs fill each edge type's budget, 80 % inside a
    sub-swarm. With n_nodes=185 the counts are exactly those of the paper's Table 1.
    """
    if n_nodes < 8:
        raise ValueError(f"n_nodes must be at least 8 (one active and one standby node per type), got {n_nodes}")
    rng = np.random.default_rng(seed)
    types = list(NodeType)
    counts = _apportion([DEMO_ACTIVE[t] for t in types] + [DEMO_STANDBY[t] for t in types], n_nodes)
    counts = [max(c, 1) for c in counts]
    while sum(counts) > n_nodes:  # keep the total exact after the max(.,1) floor
        counts[int(np.argmax(counts))] -= 1
    n_edges = round(sum(DEMO_EDGE_BUDGET) * n_nodes / DEMO_NODES)
    budget = _apportion(list(DEMO_EDGE_BUDGET), n_edges)
    n_subswarms = max(1, round(n_nodes / NODES_PER_SUBSWARM))

    names, node_type, node_state = [], [], []
    active_of: dict[NodeType, np.ndarray] = {}
    for k, t in enumerate(types):
        n_active, n_standby = counts[k], counts[k + len(types)]
        first = len(names)
        names += [f"{t.name}{i}" for i in range(n_active + n_standby)]
        node_type += [t] * (n_active + n_standby)
        node_state += [NodeState.ACTIVE] * n_active + [NodeState.STANDBY] * n_standby
        active_of[t] = np.arange(first, first + n_active)
    subswarm = np.full(len(names), -1)
    members: list[dict[NodeType, np.ndarray]] = [{} for _ in range(n_subswarms)]
    for t in types:
        shuffled = rng.permutation(active_of[t])
        for w in range(n_subswarms):
            members[w][t] = shuffled[w::n_subswarms]
            subswarm[members[w][t]] = w

    edges: list[set[tuple[int, int]]] = [set() for _ in EDGE_TYPES]
    loop = [NodeType.T, NodeType.S, NodeType.D, NodeType.I]
    for w in range(n_subswarms):
        pools = [members[w][t] if len(members[w][t]) else active_of[t] for t in loop]
        for k in range(max(len(p) for p in pools)):
            tgt, sen, dec, inf = (int(p[k % len(p)]) for p in pools)
            edges[0].add((tgt, sen))
            edges[1].add((sen, dec))
            edges[2].add((dec, inf))
            edges[3].add((inf, tgt))

    for e, (a, b) in enumerate(EDGE_TYPES):
        _fill(edges[e], budget[e], active_of[a], active_of[b], members, subswarm, a, b, rng)

    src = np.array([s for e in edges for s, _ in sorted(e)], np.int32)
    dst = np.array([d for e in edges for _, d in sorted(e)], np.int32)
    edge_type = np.array([k for k, e in enumerate(edges) for _ in e], np.int8)
    node_type_arr = np.array(node_type, np.int8)
    node_state_arr = np.array(node_state, np.int8)
    degree = slot_degrees(len(names), src, dst, edge_type)
    return Topology(
        names=tuple(names),
        node_type=node_type_arr,
        node_state=node_state_arr,
        capacity=capacities_from_degrees(degree, node_type_arr, node_state_arr),
        src=src,
        dst=dst,
        edge_type=edge_type,
        meta={"generator": "aus_sim.topology.generate", "n_nodes": n_nodes, "seed": seed, "subswarms": n_subswarms},
    )


def _fill(edges, budget, sources, targets, members, subswarm, a, b, rng) -> None:
    """Add random (source, target) pairs until the budget is met, 80 % inside a sub-swarm."""
    same_type = a == b
    max_pairs = len(sources) * (len(targets) - (1 if same_type else 0))
    budget = min(budget, max_pairs)
    attempts = 0
    while len(edges) < budget and attempts < 50 * budget:
        attempts += 1
        s = int(rng.choice(sources))
        inside = members[subswarm[s]][b]
        pool = inside if len(inside) and rng.random() < INSIDE_SUBSWARM_SHARE else targets
        d = int(rng.choice(pool))
        if d != s:
            edges.add((s, d))
    if len(edges) < budget:  # dense corner of a tiny graph: take the remaining pairs in order
        for s in sources:
            for d in targets:
                if len(edges) >= budget:
                    return
                if d != s:
                    edges.add((int(s), int(d)))


def demo() -> Topology:
    """The 185-node, 399-edge demo network (seed 0)."""
    return generate(DEMO_NODES, seed=0)
