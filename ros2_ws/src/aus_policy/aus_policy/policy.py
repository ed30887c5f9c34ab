"""The one small interface every recovery policy implements.

A policy sees the current `SwarmState` (the observation: the graph with node types,
states, capacities, typed links and target shares; everything a graph snapshot carries)
and returns an action: (failed node v, acting node u) or None for a no-op. It must not
modify the state. `reset` is called at the start of each episode with its `EpisodeSpec`;
only offline planners (GA) may use the spec's attack, online policies ignore it.

With an action budget B (SPEC 2.7) a policy answers an ordered list of up to B actions:
`choose_actions(policy, state, budget)` calls the policy's own `act_list(state, budget)`
if it has one, and otherwise re-observes after each choice (`sequential_actions`).
`play` is the one loop that runs a policy through a whole episode.

In real time a list may have to be sent by a deadline (`Deadline`, aus-policy
--time-budget): every `act_list` here is then anytime, it stops adding choices once
another, as long as the last, would not end in time, and sends the ones it has (always
its first).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

from aus_sim.budget import check_budget
from aus_sim.episode import Action, Actions, Episode, EpisodeSpec, StepReport
from aus_sim.swarm import SwarmState


@runtime_checkable
class Policy(Protocol):
    name: str

    def reset(self, spec: EpisodeSpec) -> None: ...

    def act(self, state: SwarmState) -> Action: ...


class Deadline:
    """When a step's list must be sent, `seconds` from now (see `step_deadline`), for an anytime
    `act_list`: `fits()`, asked after each choice, says whether one more, as long as the last
    one took, still ends before it. `choose_actions` calls `begin()` as the list starts, and a
    list policy again once its one-off work for the step is done (`choices_start`), so the
    first choice is timed alone (what came before it, decoding the graph, encoding the state,
    is not a choice's cost). `stopped`: a list was cut short by it.

    A first choice can be cheaper than the later ones (a student's first is a pick from its
    shortlist; each later one also applies the earlier and rescores), so one more after the
    first is judged by the longer of it and `prior`, a later choice's cost from an earlier
    list, which the caller carries from list to list (`next_prior`)."""

    def __init__(self, seconds: float, prior: float = 0.0):
        self._since = time.monotonic()
        self.at, self.stopped = self._since + seconds, False
        self.prior, self.longest_later, self._timed = prior, 0.0, 0

    def begin(self) -> None:
        self._since = time.monotonic()

    def fits(self) -> bool:
        now = time.monotonic()
        last, self._since = now - self._since, now
        self._timed += 1
        if self._timed > 1:
            self.longest_later = max(self.longest_later, last)
        self.stopped = now + (max(last, self.prior) if self._timed == 1 else last) >= self.at
        return not self.stopped

    def next_prior(self) -> float:
        """The `prior` of the next list: this list's longest choice after its first; if it made
        none, the same prior, or half of it when this list was cut after its first choice (so
        that a prior from a slower moment cannot keep every list at one choice)."""
        if self.longest_later:
            return self.longest_later
        return self.prior / 2 if self.stopped else self.prior


def step_deadline(seconds: float, stamp_age_s: float, arrival_age_s: float, prior: float = 0.0) -> Deadline:
    """The deadline of a live step's list: `seconds` after the step's stamp (when the simulator
    took the step, its tick in real time; `stamp_age_s` ago on this clock), so that the time
    the simulator spent on the step, on publishing and on transport counts; or after the
    graph's arrival (`arrival_age_s` ago) if that leaves less (a stamp from a clock ahead of
    this one). `prior`: a later choice's cost from an earlier list (`Deadline`)."""
    return Deadline(seconds - max(stamp_age_s, arrival_age_s, 0.0), prior)


def choices_start(deadline: Deadline | None) -> None:
    """A list policy's one-off work for the step (encoding the state, a shortlist, a full
    lookahead) is done: its first choice is timed from here, so that the time a choice is
    measured to take, by which `Deadline.fits` judges one more, is what one more costs."""
    if deadline is not None:
        deadline.begin()


def in_time(deadline: Deadline | None) -> bool:
    """Whether an `act_list` may add another choice: always without a deadline."""
    return deadline is None or deadline.fits()


def sequential_actions(
    act: Callable[[SwarmState], Action], state: SwarmState, budget: int, deadline: Deadline | None = None
) -> Actions:
    """Up to `budget` actions by re-observing ("naive sequential"): `act` on the state, the
    choice applied to a copy, `act` again on the copy, and so on; stops at the first no-op,
    at a later choice the copy rejects (not sent), or when another would miss `deadline`.
    `state` itself is never changed; B = 1 calls `act(state)` once and sends its answer,
    exactly as a single-action step does."""
    budget = check_budget(budget)
    first = act(state)
    if first is None:
        return []
    chosen, virtual = [first], None
    while len(chosen) < budget and in_time(deadline):
        if virtual is None:
            virtual = state.copy()
            if not virtual.apply(*first).applied:
                break  # the policy's own first choice is infeasible: sent as is, for the simulator to reject
        action = act(virtual)
        if action is None or not virtual.apply(*action).applied:
            break
        chosen.append(action)
    return chosen


def choose_actions(policy: Policy, state: SwarmState, budget: int, deadline: Deadline | None = None) -> Actions:
    """The ordered actions `policy` sends in one step with budget B: its own `act_list` if
    it has one, else `sequential_actions` over its `act`; with a `deadline`, the ones that
    fit before it (an `act_list` of its own must then take `deadline`)."""
    own = getattr(policy, "act_list", None)
    if deadline is not None:
        deadline.begin()
    if own is None:
        return sequential_actions(policy.act, state, budget, deadline)
    return own(state, budget) if deadline is None else own(state, budget, deadline)


class OnlinePolicy:
    """Base for policies that need nothing from the episode spec."""

    name = "online"

    def reset(self, spec: EpisodeSpec) -> None:
        pass

    def act(self, state: SwarmState) -> Action:
        raise NotImplementedError

    def act_list(self, state: SwarmState, budget: int, deadline: Deadline | None = None) -> Actions:
        """Up to `budget` actions; by default `sequential_actions` (re-observing after each)."""
        return sequential_actions(self.act, state, budget, deadline)


def play(
    policy: Policy, episode: Episode, on_step: Callable[[Action | Actions, StepReport, float], None] | None = None
) -> Episode:
    """`policy` through the whole of `episode` (fresh, from its step 0): `reset` with its spec,
    then at every step its answer (`act` with B = 1, else `choose_actions`) applied, and
    `on_step(answer, report, decision_s)` called after it; returns the finished episode. The
    caller makes the episode, so it still has it (its counts, its trace) if the policy raises."""
    spec = episode.spec
    policy.reset(spec)
    while not episode.done:
        started = time.perf_counter()
        answer = policy.act(episode.state) if spec.budget == 1 else choose_actions(policy, episode.state, spec.budget)
        decision_s = time.perf_counter() - started
        report = episode.step(answer)
        if on_step is not None:
            on_step(answer, report, decision_s)
    return episode
