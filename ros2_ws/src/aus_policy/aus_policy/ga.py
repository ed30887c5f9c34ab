"""GA: a genetic algorithm over the whole recovery plan, given the attack (SPEC 3).

An offline planner: `reset(spec)` receives the episode spec (topology, scenario, damage,
seed, so the exact removal schedule `spec.attack()`), plans the whole episode by
simulating candidate plans with `Episode(spec)`, and `act` replays the plan.

Encoding (random keys). A chromosome has one gene in [0, 1) per step. At a step with
feasible actions, the actions are ranked (see below) and the gene picks entry
floor(gene x n) of the first n = min(candidates, feasible) of them, so gene 0 is the
ranking's first choice. There is no no-op gene: an action never lowers f, and the choice
among the ranked candidates already lets a plan keep a spare for later.

Rankings (`ranking=`):
- "gain" (default): `rank_by_lookahead`, Greedy's key (gain in f, then links restored)
  for every feasible action, from the batched previews. Gene 0 is then Greedy's choice
  (Greedy itself no-ops at gain <= 0), so the search starts from Greedy's plan and
  improves on it where spending a spare or a link now costs more later.
- "estimate": `rank_actions`, a cheap vectorised heuristic: estimated loop links
  restored, then estimated links restored, both descending, then lowest (v, u). Ten times
  cheaper, much weaker (Greedy's choice is often far down this order).

Search. Fitness = R of the simulated episode (`episode.result().R`). The population is the
heuristic-first individual (all genes 0) and `population - 1` random ones. Each generation
keeps the `elite` best and breeds the rest by binary tournament selection, uniform
crossover (probability `crossover`) and per-gene mutation to a fresh random key
(probability `mutation`). The best plan seen is the result (ties: the earliest, so the
heuristic first): the GA is never worse than its ranking's first choices. Within one plan
the state after a given sequence of choices is always the same (the attack is fixed), so
rankings are cached by choice prefix and computed once per prefix.

Action budget B (SPEC 2.7). A chromosome has B genes per step, one per choice, decoded in
order: each choice is ranked on the state the step's earlier choices left (a copy; with
the "gain" ranking Greedy's lookahead is updated incrementally, as Greedy-B does), so the
all-zero chromosome takes Greedy-B's choices (and goes on where Greedy-B stops at gain <= 0).
B = 1 is the single-action GA, gene for gene.

Search budget. The default, population 8 x 4 generations = 36 simulated episodes (fewer
rankings, thanks to the cache), plans one 185-node episode in 1-30 s on the reference
machine (2 cores; MA-50 the slowest, a single-type attack at 25 % the fastest). On four
cells of topology seed 1,000,001 it gave R 0.419 / 0.637 / 0.718 / 0.889 at MA-50 /
IA-75 / SA-75 / DA-50 against Greedy's 0.390 / 0.210 / 0.698 / 0.879; with the
"estimate" ranking and 12 x 6 the same budget class gave 0.12-0.21 at MA-50 and IA-75.
`planning_seconds` is the wall time of the last plan; `best_R` and `heuristic_R` are the
fitness of the plan and of the heuristic-first individual; `evaluations` the episodes
simulated.
"""

from __future__ import annotations

import time

import numpy as np

from aus_sim.budget import check_budget
from aus_sim.episode import Action, Actions, Episode, EpisodeSpec
from aus_sim.model import DI, IT, N_SLOTS, SD, TS
from aus_sim.swarm import SwarmState

from .baselines import Lookahead, episode_rng, lookahead, update_lookahead
from .policy import Deadline

DEFAULT_POPULATION = 8
DEFAULT_GENERATIONS = 4
DEFAULT_CANDIDATES = 8
_LOOP_SLOTS = np.array([2 * e + d for e in (TS, SD, DI, IT) for d in (0, 1)])


def rank_actions(state: SwarmState) -> tuple[np.ndarray, np.ndarray]:
    """Feasible actions ranked by the GA's cheap heuristic, best first.

    The estimate of the links (v, u) restores is, per (edge type, direction) slot,
    min(v's orphaned links whose peer has room, u's spare capacity), summed over slots: an
    upper bound on `preview(v, u).links` computed for all pairs at once (it ignores
    duplicates and u's capacity shared between peers). Key: estimated loop links, then
    estimated links, both descending, then (v, u) ascending.
    """
    pv, pu = state.feasible_pairs()
    if len(pv) == 0:
        return pv, pu
    _, v, p, side, e = state.orphans()
    spare = state.spare()
    restorable = spare[p, 2 * e + (1 - side)] > 0
    need = np.zeros((state.n_nodes, N_SLOTS), np.int64)
    np.add.at(need, (v[restorable], (2 * e + side)[restorable]), 1)
    estimate = np.minimum(need[pv], spare[pu])
    order = np.lexsort((pu, pv, -estimate.sum(axis=1), -estimate[:, _LOOP_SLOTS].sum(axis=1)))
    return pv[order], pu[order]


def rank_by_lookahead(state: SwarmState) -> tuple[np.ndarray, np.ndarray]:
    """Feasible actions ranked by Greedy's key (gain, links) descending, then (v, u) ascending."""
    return rank_looked(lookahead(state))


def rank_looked(looked: Lookahead) -> tuple[np.ndarray, np.ndarray]:
    pv, pu, gain, links = looked.feasible()
    order = np.lexsort((pu, pv, -links, -gain))
    return pv[order], pu[order]


RANKINGS = {"estimate": rank_actions, "gain": rank_by_lookahead}


class StepRanker:
    """The rankings of one step's successive choices: each on the state the earlier choices
    left (a copy of the step's state), Greedy's lookahead updated incrementally ("gain")."""

    def __init__(self, ranking: str, state: SwarmState):
        self.ranking, self.state, self.copied = ranking, state, False
        self.looked: Lookahead | None = None

    def ranked(self) -> tuple[np.ndarray, np.ndarray]:
        if self.ranking == "estimate":
            return rank_actions(self.state)
        self.looked = lookahead(self.state) if self.looked is None else self.looked
        return rank_looked(self.looked)

    def apply(self, action: tuple[int, int]) -> None:
        if not self.copied:
            self.state, self.copied = self.state.copy(), True
        if self.looked is not None:
            self.looked = update_lookahead(self.state, action, self.looked)
        else:
            self.state.apply(*action)


class GeneticPlanner:
    """GA (offline planner given the attack); see the module docstring for the method."""

    name = "ga"

    def __init__(
        self,
        seed: int = 0,
        population: int = DEFAULT_POPULATION,
        generations: int = DEFAULT_GENERATIONS,
        candidates: int = DEFAULT_CANDIDATES,
        ranking: str = "gain",
        elite: int = 1,
        crossover: float = 0.9,
        mutation: float = 0.05,
    ):
        if population < 1 or generations < 0 or candidates < 1 or not 0 <= elite <= population:
            raise ValueError(
                f"need population >= 1, generations >= 0, candidates >= 1, 0 <= elite <= population; got "
                f"population={population}, generations={generations}, candidates={candidates}, elite={elite}"
            )
        if ranking not in RANKINGS:
            raise ValueError(f"unknown GA ranking {ranking!r}: choose one of {', '.join(RANKINGS)}")
        self.seed = seed
        self.population = population
        self.generations = generations
        self.candidates = candidates
        self.ranking = ranking
        self.elite = elite
        self.crossover = crossover
        self.mutation = mutation
        self.plan: list[Actions] = []  # per step, the planned actions in order
        self.planning_seconds = 0.0
        self.best_R = float("nan")
        self.heuristic_R = float("nan")
        self.evaluations = 0

    # ----- planning -------------------------------------------------------------------
    def simulate(self, spec: EpisodeSpec, genes: np.ndarray, ranked: dict | None = None) -> tuple[float, list[Actions]]:
        """R of the episode that the chromosome (B genes per step) decodes to, and its
        actions per step.

        `ranked` caches the candidates by the prefix of choices that leads to a state; it
        is only valid for one spec (`reset` passes a fresh one per plan).
        """
        ranked = {} if ranked is None else ranked
        episode = Episode(spec)
        plan: list[Actions] = []
        prefix: tuple[int, ...] = ()
        while not episode.done:
            ranker, actions = StepRanker(self.ranking, episode.state), []
            for choice in range(spec.budget):
                if prefix not in ranked:
                    pv, pu = ranker.ranked()
                    ranked[prefix] = pv[: self.candidates], pu[: self.candidates]
                pv, pu = ranked[prefix]
                if not len(pv):
                    prefix += (-1,)
                    break
                k = min(int(genes[episode.t * spec.budget + choice] * len(pv)), len(pv) - 1)
                actions.append((int(pv[k]), int(pu[k])))
                prefix += (k,)
                if choice + 1 < spec.budget:
                    ranker.apply(actions[-1])
            plan.append(actions)
            episode.step(actions)
        self.evaluations += 1
        return episode.result().R, plan

    def reset(self, spec: EpisodeSpec) -> None:
        start = time.perf_counter()
        rng = episode_rng(self.seed, spec, self.name)
        ranked: dict = {}
        self.evaluations = 0
        n_genes = spec.horizon * check_budget(spec.budget)
        genes = [np.zeros(n_genes)] + [rng.random(n_genes) for _ in range(self.population - 1)]
        scored = [self.simulate(spec, g, ranked) for g in genes]
        self.heuristic_R = scored[0][0]
        best = max(scored, key=lambda s: s[0])  # the first of the best: earlier plans win ties
        for _ in range(self.generations):
            fitness = np.array([r for r, _ in scored])
            keep = np.argsort(-fitness, kind="stable")[: self.elite].tolist()
            children = [self._breed(genes, fitness, rng) for _ in range(self.population - self.elite)]
            genes = [genes[i] for i in keep] + children
            scored = [scored[i] for i in keep] + [self.simulate(spec, c, ranked) for c in children]
            best = max([best, *scored], key=lambda s: s[0])
        self.best_R, self.plan = best
        self.planning_seconds = time.perf_counter() - start

    def _breed(self, genes: list[np.ndarray], fitness: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        def tournament() -> np.ndarray:
            a, b = rng.integers(len(genes), size=2)
            return genes[a if fitness[a] >= fitness[b] else b]

        first, second = tournament(), tournament()
        child = np.where(rng.random(len(first)) < 0.5, first, second) if rng.random() < self.crossover else first.copy()
        mutate = rng.random(len(child)) < self.mutation
        child[mutate] = rng.random(int(mutate.sum()))
        return child

    # ----- replay ---------------------------------------------------------------------
    def act(self, state: SwarmState) -> Action:
        """The first planned action for this step (`state.t`), if it is still feasible; else a no-op."""
        planned = self.act_list(state, 1)
        return planned[0] if planned else None

    def act_list(self, state: SwarmState, budget: int, deadline: Deadline | None = None) -> Actions:
        """This step's planned actions (at most `budget`) while each is feasible after the
        earlier ones (on a copy); off plan (e.g. a step missed live) the rest is dropped.
        Replaying a plan takes no time worth a `deadline`: it is not consulted."""
        if not 0 <= state.t < len(self.plan):
            return []
        kept, virtual = [], state
        for action in self.plan[state.t][: check_budget(budget)]:
            if action not in virtual.feasible():
                break
            kept.append(action)
            if len(kept) < budget:
                virtual = state.copy() if virtual is state else virtual
                virtual.apply(*action)
        return kept
