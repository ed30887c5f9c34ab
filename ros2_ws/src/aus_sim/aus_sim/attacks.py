"""Attacks SA/DA/IA/MA (SPEC 2.5): which active nodes are removed, and when."""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np

from .model import NodeState, NodeType
from .topology import Topology

SCENARIOS: dict[str, tuple[NodeType, ...]] = {
    "SA": (NodeType.S,),
    "DA": (NodeType.D,),
    "IA": (NodeType.I,),
    "MA": (NodeType.S, NodeType.D, NodeType.I, NodeType.T),
}
FIRST_ATTACK_STEP, LAST_ATTACK_STEP = 1, 10  # [R] removal times uniform in 1..10
DEFAULT_HORIZON = 50


@dataclass(frozen=True)
class Attack:
    """A seeded attack plan: node `nodes[i]` is removed at step `steps[i]`."""

    scenario: str
    damage: float
    nodes: np.ndarray  # int64, sorted by (step, node)
    steps: np.ndarray  # int64

    @property
    def first_step(self) -> int | None:
        return int(self.steps[0]) if len(self.steps) else None

    def removed_at(self, step: int) -> np.ndarray:
        lo, hi = np.searchsorted(self.steps, [step, step + 1])
        return self.nodes[lo:hi]


def validate_scenario(scenario: str, damage: float) -> None:
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}: choose one of {', '.join(SCENARIOS)}")
    if isinstance(damage, bool) or not isinstance(damage, (int, float)) or not 0.0 <= damage <= 1.0:
        raise ValueError(f"damage ratio must be in [0, 1], got {damage}")


def attack_rng(seed: int, scenario: str, damage: float) -> np.random.Generator:
    """One independent stream per (seed, scenario, damage), the same on every machine."""
    return np.random.default_rng([seed, zlib.crc32(scenario.encode()), round(damage * 1000)])


def plan_attack(topology: Topology, scenario: str, damage: float, seed: int) -> Attack:
    """ceil(damage x count) of each targeted type's active nodes, each at a uniform step 1..10."""
    validate_scenario(scenario, damage)
    rng = attack_rng(seed, scenario, damage)
    chosen = []
    for node_type in SCENARIOS[scenario]:
        active = np.flatnonzero((topology.node_type == node_type) & (topology.node_state == NodeState.ACTIVE))
        chosen.append(rng.choice(active, size=math.ceil(damage * len(active)), replace=False))
    nodes = np.concatenate(chosen).astype(np.int64)
    steps = rng.integers(FIRST_ATTACK_STEP, LAST_ATTACK_STEP + 1, size=len(nodes)).astype(np.int64)
    order = np.lexsort((nodes, steps))
    return Attack(scenario, float(damage), nodes[order], steps[order])
