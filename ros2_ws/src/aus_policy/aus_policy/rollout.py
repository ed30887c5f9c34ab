"""Rollout: one step of policy improvement over a base policy (Bertsekas' rollout algorithm).

At every step the planner takes the base policy's top-K candidate actions and the no-op,
and scores each by simulating the rest of the episode: the candidate now, then the base
policy at every later step, on a copy of the current state (the core's `SwarmState.copy`,
`apply` and previews: no second simulator). The score is R of the whole trace (the f_t
observed so far, then the simulated ones), R_auc breaking ties, and the best candidate
is played; ties go to the base policy's own action, so under the planner's model of the
future it is never worse than the base.

The future it simulates [R]:
- `samples=0` (default): no further failures. Exact after the attack window (steps
  1..10), optimistic inside it.
- `samples=S`: S futures drawn from the attack model's distribution given what has been
  seen, and the candidate's mean score over them (the same S futures for every candidate).
  The attack model (SPEC 2.5) removes ceil(damage x count) of each targeted type's
  initially active nodes, each at a uniform step 1..10; given the failures seen up to t,
  the rest are a uniform draw of the type's not yet failed, initially active nodes, at
  uniform steps t+1..10. This needs the episode's scenario and damage ratio (the spec
  given to `reset`), never its seed or its realised attack; when they are unknown (a live
  node's spec says scenario "?"), it falls back to no further failures.

A simulated episode ends early when it can no longer change: the base policy no-ops (it
is a function of the state, and the state no longer changes) and no failure is to come;
f then stays where it is. `depth` caps the base policy's steps per simulation (f is then
held to the horizon): cheaper and more myopic.

The base policy must rank its actions (`ranked(state, k)`: its own action and its top k): "greedy" ranks by
its own key (gain in f, then links restored, then lowest (v, u)), so the scratch planner
of issue 21 is `rollout` with its defaults.

After each decision, `candidates_scored` and `values` hold what was scored (the no-op as
None) and `choice` the index played; `distribution(label)` turns them into the planner's
action distribution (uniform over the best candidates by default, its choice alone, or a
softmax over their R; 0 elsewhere): what its bags carry for distillation.
"""

from __future__ import annotations

import math

import numpy as np

from aus_sim import metrics
from aus_sim.attacks import LAST_ATTACK_STEP, SCENARIOS
from aus_sim.episode import Action, EpisodeSpec
from aus_sim.model import NodeState
from aus_sim.swarm import FAILED, SwarmState

from .baselines import Greedy, TwoStepGreedy, episode_rng, greedy_order, lookahead

DEFAULT_CANDIDATES = 4
LABELS = ("tied", "choice", "softmax")  # what `distribution` puts its mass on; see there
DEFAULT_LABEL = "tied"
DEFAULT_TEMPERATURE = 0.1  # of the softmax label


class RankedGreedy(Greedy):
    """Greedy with its ranking exposed: the base policy of the default rollout."""

    def ranked(self, state: SwarmState, k: int) -> tuple[Action, list[Action]]:
        """(its own action, its top k by its key) from one lookahead: its action is the top
        one when that gains, else the no-op."""
        looked = lookahead(state)
        order = greedy_order(looked, k)
        top = [(int(looked.pv[i]), int(looked.pu[i])) for i in order]
        return (top[0] if len(top) and looked.gain[order[0]] > 0 else None), top


class RankedTwoStepGreedy(TwoStepGreedy):
    """greedy2 with its ranking exposed: its own action (Greedy's, or a better-placed one of
    Greedy's ties), then Greedy's top k by Greedy's key."""

    def ranked(self, state: SwarmState, k: int) -> tuple[Action, list[Action]]:
        looked = lookahead(state)
        top = [(int(looked.pv[i]), int(looked.pu[i])) for i in greedy_order(looked, k)]
        return self.act(state), top


BASE_POLICIES = {"greedy": RankedGreedy, "greedy2": RankedTwoStepGreedy}


class RolloutPlanner:
    """Rollout policy improvement over `base` (see the module docstring).

    seed: seeds the sampled futures (decisions are deterministic for a seed and episode);
    base: the base policy's name (BASE_POLICIES); candidates: K, the base's top actions
    scored besides its own choice and the no-op; depth: the base policy's steps per
    simulation (None: to the horizon); samples: sampled futures per decision (0: none).
    """

    name = "rollout"

    def __init__(
        self,
        seed: int = 0,
        base: str = "greedy",
        candidates: int = DEFAULT_CANDIDATES,
        depth: int | None = None,
        samples: int = 0,
    ):
        if base not in BASE_POLICIES:
            raise ValueError(f"unknown rollout base policy {base!r}: choose one of {', '.join(BASE_POLICIES)}")
        if candidates < 1 or samples < 0 or (depth is not None and depth < 0):
            raise ValueError(
                f"need candidates >= 1, samples >= 0 and depth >= 0 (or None); got candidates={candidates}, samples={samples}, depth={depth}"
            )
        self.seed, self.candidates, self.depth, self.samples = seed, candidates, depth, samples
        self.base = BASE_POLICIES[base](seed=seed)
        self.spec: EpisodeSpec | None = None
        self.horizon = 0
        self.trace: dict[int, int] = {}
        self.rng = np.random.default_rng(seed)
        self.candidates_scored: list[Action] = []
        self.values = np.empty(0)
        self.choice, self.tied = 0, np.empty(0, bool)  # the last decision: its index, and the candidates tied with it
        self.simulated_steps = 0  # base-policy decisions simulated in this episode

    def reset(self, spec: EpisodeSpec) -> None:
        self.base.reset(spec)
        self.spec, self.horizon = spec, spec.horizon
        self.trace = {}
        self.rng = episode_rng(self.seed, spec, self.name)
        self.simulated_steps = 0

    # ----- one decision ---------------------------------------------------------------
    def act(self, state: SwarmState) -> Action:
        self.trace.setdefault(0, int(state.share.sum()))  # f_0: the target shares sum to it (SPEC 2.3)
        self.trace[state.t] = state.performance()
        options = self.options(state)
        if len(options) == 1:
            self.candidates_scored, self.values, self.choice, self.tied = options, np.zeros(1), 0, np.ones(1, bool)
            return options[0]
        history = self.history(state.t)
        futures = self.futures(state)
        scores = np.array([[self.simulate(state, a, history, f) for f in futures] for a in options]).mean(
            axis=1
        )  # (options, 2)
        best = int(
            np.lexsort((np.arange(len(options)), -scores[:, 1], -scores[:, 0]))[0]
        )  # R, then R_auc, then the base's first
        self.candidates_scored, self.values, self.choice = options, scores[:, 0], best
        self.tied = np.all(scores == scores[best], axis=1)
        return options[best]

    def options(self, state: SwarmState) -> list[Action]:
        """The base policy's choice first, then its top-K, then the no-op (each once)."""
        own, top = self.base.ranked(state, self.candidates)
        return list(dict.fromkeys([own, *top, None]))

    def history(self, t: int) -> list[int]:
        """f_0..f_t as observed; a step never observed (a missed graph) repeats the one before."""
        out = []
        for step in range(t + 1):
            out.append(self.trace.get(step, out[-1] if out else self.trace[0]))
        return out

    # ----- the simulated future -------------------------------------------------------
    def futures(self, state: SwarmState) -> list[dict[int, np.ndarray]]:
        """The failure schedules the candidates are scored under: {step: nodes removed}."""
        remaining = self._unseen_attack(state)
        if self.samples == 0 or not remaining or state.t >= LAST_ATTACK_STEP:  # unknown, or nothing left to come
            return [{}]
        futures = []
        for _ in range(self.samples):
            nodes = np.concatenate(
                [self.rng.choice(pool, size=count, replace=False) for pool, count in remaining]
            ).astype(np.int64)
            steps = self.rng.integers(state.t + 1, LAST_ATTACK_STEP + 1, size=len(nodes))
            futures.append({int(s): nodes[steps == s] for s in np.unique(steps)})
        return futures

    def _unseen_attack(self, state: SwarmState) -> list[tuple[np.ndarray, int]] | None:
        """Per targeted type with failures to come: (nodes the rest of the attack is drawn from,
        how many); None when the scenario is unknown."""
        if self.spec is None or self.spec.scenario not in SCENARIOS:
            return None
        initial = state.topology.node_state
        out = []
        for node_type in SCENARIOS[self.spec.scenario]:
            of_type = state.node_type == node_type
            attacked = math.ceil(self.spec.damage * int(np.sum(of_type & (initial == NodeState.ACTIVE))))
            seen = int(np.sum(of_type & (state.failed_at >= 1)))
            pool = np.flatnonzero(of_type & (initial == NodeState.ACTIVE) & (state.state != FAILED))
            count = min(max(attacked - seen, 0), len(pool))
            if count:
                out.append((pool, count))
        return out

    def simulate(
        self, state: SwarmState, action: Action, history: list[int], future: dict[int, np.ndarray]
    ) -> tuple[float, float]:
        """(R, R_auc) of the episode: `history`, then `action`, then the base policy."""
        sim = state.copy()
        trace = list(history)
        last_failure = max(future, default=0)
        base_steps = 0
        while sim.t < self.horizon:
            sim.t += 1
            if action is not None:
                sim.apply(*action)
            if sim.t in future:
                sim.fail(future[sim.t])
            trace.append(sim.performance())
            if sim.t == self.horizon:
                break
            if self.depth is not None and base_steps >= self.depth:
                action = None
            else:
                action = self.base.act(sim)
                base_steps += 1
            if action is None and sim.t >= last_failure:  # nothing changes any more
                trace += [trace[-1]] * (self.horizon - sim.t)
                break
        self.simulated_steps += base_steps
        result = metrics.resilience(trace, first_failure(sim))
        return result.R, result.R_auc

    # ----- what the bags carry ----------------------------------------------------------
    def distribution(
        self, label: str = DEFAULT_LABEL, temperature: float = DEFAULT_TEMPERATURE
    ) -> tuple[list[Action], np.ndarray]:
        """The last decision's candidates and a distribution over them.

        "tied": uniform over the best candidates (the choice and those tied with it: the
        same R and R_auc, so the same simulated outcome); most decisions have several.
        "choice": all mass on the action played, so ties go to the base policy's order:
        the base policy itself wherever the simulations see no strict improvement.
        "softmax": a softmax over R / temperature, the ties' mass on the choice (it spreads
        mass over worse near-ties and the no-op, and a student's argmax then no-ops).
        """
        if label not in LABELS:
            raise ValueError(f"unknown planner label {label!r}: choose one of {', '.join(LABELS)}")
        p = np.zeros(len(self.values))
        if label == "tied":
            p[self.tied] = 1.0
        elif label == "choice":
            p[self.choice] = 1.0
        else:
            if temperature <= 0:
                raise ValueError(f"the softmax label needs a temperature > 0, got {temperature}")
            z = self.values / temperature
            p = np.exp(z - z.max())
            p[self.choice] = p[self.tied].sum()
            p[self.tied & (np.arange(len(p)) != self.choice)] = 0.0
        return self.candidates_scored, p / p.sum()


def first_failure(state: SwarmState) -> int | None:
    """t_a: the step of the first removal so far (failed_at >= 1), None before any."""
    hit = state.failed_at[state.failed_at >= 1]
    return int(hit.min()) if len(hit) else None
