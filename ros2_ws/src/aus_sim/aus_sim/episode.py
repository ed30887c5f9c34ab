"""One recovery episode: attack schedule, step order, performance trace, result.

Order within a step (SPEC 2.5, 2.7): apply the step's actions in order, each checked
against the state the previous ones left, then that step's removals, then record f_t.
A step takes one action ((v, u) or None, the paper's setting) or a Python list of up to
`EpisodeSpec.budget` actions (None entries in a list are skipped). An infeasible action is
rejected with its reason and counted, and the rest still apply; actions beyond the budget
are rejected ("over budget") and counted, never applied. A caller that already knows why an
action cannot be taken sends `swarm.Rejected(reason)` in its place (the env's empty candidate
slot): it is counted as a rejection with that reason, in order. The simulator node, the
Gymnasium environment and `aus-eval` all run this class.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import metrics
from .attacks import DEFAULT_HORIZON, Attack, plan_attack
from .budget import check_budget
from .swarm import Outcome, Rejected, SwarmState
from .topology import Topology

Action = tuple[int, int] | None  # (failed node v, acting node u) or None for a no-op
Actions = list[Action]  # the ordered actions of one step, at most the episode's budget


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything that determines an episode (and so everything a planner may be given)."""

    topology: Topology
    scenario: str
    damage: float
    seed: int
    horizon: int = DEFAULT_HORIZON
    budget: int = 1  # B, actions per step (SPEC 2.7); 1 is the paper's setting

    def attack(self) -> Attack:
        return plan_attack(self.topology, self.scenario, self.damage, self.seed)


@dataclass(frozen=True)
class StepReport:
    t: int
    f: int
    outcomes: tuple[Outcome, ...]  # one per action sent, in order (empty for a no-op)
    removed: np.ndarray
    done: bool

    @property
    def outcome(self) -> Outcome | None:
        """The outcome of a step that sent at most one action (None: a no-op)."""
        if len(self.outcomes) > 1:
            raise ValueError(f"step {self.t} sent {len(self.outcomes)} actions: read StepReport.outcomes")
        return self.outcomes[0] if self.outcomes else None


@dataclass
class EpisodeCounts:
    applied: int = 0
    rejected: int = 0
    noops: int = 0
    rejections: list[str] = field(default_factory=list)  # the first few reasons, for reports

    MAX_REASONS = 20

    def count_step(self, outcomes: tuple[Outcome, ...]) -> None:
        """Count one step's outcomes; a step that sent no action is a no-op."""
        if not outcomes:
            self.noops += 1
        for outcome in outcomes:
            self.count(outcome)

    def count(self, outcome: Outcome) -> None:
        if outcome.applied:
            self.applied += 1
        else:
            self.rejected += 1
            if len(self.rejections) < self.MAX_REASONS:
                self.rejections.append(outcome.reason)


class Episode:
    def __init__(self, spec: EpisodeSpec):
        if spec.horizon < 1:
            raise ValueError(f"horizon must be at least 1 step, got {spec.horizon}")
        check_budget(spec.budget)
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

    def step(self, actions: Action | Actions) -> StepReport:
        """One step: `actions` (one action, or a list of up to the budget), then the removals."""
        if self.done:
            raise RuntimeError(f"episode is over (horizon {self.spec.horizon}); start a new one")
        self.state.t += 1
        outcomes = self._apply_all(actions if isinstance(actions, list) else [actions])
        self.counts.count_step(outcomes)
        removed = self.attack.removed_at(self.state.t)
        self.state.fail(removed)
        self.trace.append(self.state.performance())
        self.raw_trace.append(self.state.raw_performance())
        return StepReport(self.state.t, self.trace[-1], outcomes, removed, self.done)

    def _apply_all(self, actions: Actions) -> tuple[Outcome, ...]:
        """Apply the actions in order (None entries skipped), the ones beyond the budget rejected."""
        sent = [action for action in actions if action is not None]
        budget = self.spec.budget
        outcomes = [self._apply(action) for action in sent[:budget]]
        for k in range(budget, len(sent)):
            outcomes.append(
                Outcome(
                    applied=False,
                    reason=f"over budget: action {k + 1} of {len(sent)} in one step, the budget is {budget} per step",
                )
            )
        return tuple(outcomes)

    def _apply(self, action) -> Outcome:
        """`SwarmState.apply` of one (v, u); a malformed action is rejected, not raised."""
        if isinstance(action, Rejected):
            return Outcome(applied=False, reason=action.reason)
        try:
            v, u = action
        except (TypeError, ValueError):
            return Outcome(applied=False, reason=f"an action is a pair (v, u) or None, got {action!r}")
        return self.state.apply(v, u)

    def resilience_so_far(self) -> float:
        """r_t (SPEC 2.4)."""
        return metrics.instantaneous_resilience(self.trace, self.t_attack)

    def result(self) -> metrics.Resilience:
        return metrics.resilience(self.trace, self.t_attack)
