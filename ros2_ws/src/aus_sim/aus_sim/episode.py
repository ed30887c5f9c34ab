"""One recovery episode: attack schedule, step order, performance trace, result.

Order within a step (SPEC 2.5): apply the action, then that step's removals, then record
f_t. The simulator node, the Gymnasium environment and `aus-eval` all run this class.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import metrics
from .attacks import DEFAULT_HORIZON, Attack, plan_attack
from .swarm import Outcome, SwarmState
from .topology import Topology

Action = tuple[int, int] | None  # (failed node v, acting node u) or None for a no-op


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything that determines an episode (and so everything a planner may be given)."""

    topology: Topology
    scenario: str
    damage: float
    seed: int
    horizon: int = DEFAULT_HORIZON

    def attack(self) -> Attack:
        return plan_attack(self.topology, self.scenario, self.damage, self.seed)


@dataclass(frozen=True)
class StepReport:
    t: int
    f: int
    outcome: Outcome | None  # None for a no-op
    removed: np.ndarray
    done: bool


@dataclass
class EpisodeCounts:
    applied: int = 0
    rejected: int = 0
    noops: int = 0
    rejections: list[str] = field(default_factory=list)  # the first few reasons, for reports

    MAX_REASONS = 20

    def count(self, outcome: Outcome | None) -> None:
        if outcome is None:
            self.noops += 1
        elif outcome.applied:
            self.applied += 1
        else:
            self.rejected += 1
            if len(self.rejections) < self.MAX_REASONS:
                self.rejections.append(outcome.reason)


class Episode:
    def __init__(self, spec: EpisodeSpec):
        if spec.horizon < 1:
            raise ValueError(f"horizon must be at least 1 step, got {spec.horizon}")
        self.spec = spec
        self.attack = spec.attack()
        self.state = SwarmState(spec.topology)
        self.trace = [self.state.performance()]
        self.raw_trace = [self.state.raw_performance()]
        self.counts = EpisodeCounts()

    @property
    def t(self) -> int:
        return self.state.t

    @property
    def done(self) -> bool:
        return self.state.t >= self.spec.horizon

    @property
    def f0(self) -> int:
        return self.trace[0]

    @property
    def t_attack(self) -> int | None:
        """Step of the first removal, once it has happened."""
        first = self.attack.first_step
        return first if first is not None and first <= self.t else None

    def step(self, action: Action) -> StepReport:
        if self.done:
            raise RuntimeError(f"episode is over (horizon {self.spec.horizon}); start a new one")
        self.state.t += 1
        outcome = None if action is None else self.state.apply(*action)
        self.counts.count(outcome)
        removed = self.attack.removed_at(self.state.t)
        self.state.fail(removed)
        self.trace.append(self.state.performance())
        self.raw_trace.append(self.state.raw_performance())
        return StepReport(self.state.t, self.trace[-1], outcome, removed, self.done)

    def resilience_so_far(self) -> float:
        """r_t (SPEC 2.4)."""
        return metrics.instantaneous_resilience(self.trace, self.t_attack)

    def result(self) -> metrics.Resilience:
        return metrics.resilience(self.trace, self.t_attack)
