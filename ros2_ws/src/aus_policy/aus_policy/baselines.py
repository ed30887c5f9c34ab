"""The heuristic baselines of SPEC 3: SR, RN, MDN, Greedy and KCOM (pure Python, no rclpy).

Every policy decides from the `SwarmState` it is given and only reads it: the core's
query methods (`feasible_pairs`, `preview`, `degree`, ...) fill the state's per-step
caches, which the simulator would compute anyway, but no array of the state changes.
Actions are chosen among the feasible pairs (`state.feasible()`), so a policy never sends an
infeasible action. "The best pair by a key" has one tie rule: the lowest (v, u), which is the
order `feasible_pairs()` returns (`best_pair` over listed pairs; MDN and RN pick theirs from
the factored set without listing the pairs, which run to millions at 10,000 nodes).

With an action budget B (SPEC 2.7) each answers an ordered list (`act_list`): SR none, RN,
MDN and KCOM their own rule re-applied to the state the earlier choices leave (the
`OnlinePolicy` default), and Greedy-B sequential Greedy, re-previewing after each virtual
choice only the pairs it can change (`update_lookahead`).
"""

from __future__ import annotations

import zlib
from typing import NamedTuple

import numpy as np

from aus_sim import metrics
from aus_sim.budget import check_budget
from aus_sim.episode import Action, Actions, EpisodeSpec
from aus_sim.model import DI, EDGE_TYPES, IT, SD, TS, NodeState, NodeType
from aus_sim.observation import signed_log1p
from aus_sim.swarm import SwarmState

from .policy import Deadline, OnlinePolicy, choices_start, in_time

# The kill chain's phases, in the order KCOM works through them (SPEC 3), and each type's phase.
KILL_CHAIN = (NodeType.S, NodeType.D, NodeType.I, NodeType.T)
_PHASE = np.array([KILL_CHAIN.index(t) for t in sorted(NodeType)])
# The typed blocks of the operation loop T->S->D->I->T, in loop order.
_LOOP = tuple((int(a), int(b)) for a, b in (EDGE_TYPES[k] for k in (TS, SD, DI, IT)))


def best_pair(pv: np.ndarray, pu: np.ndarray, *keys: np.ndarray) -> Action:
    """The pair (v, u) with the lexicographically largest keys (first key first).

    Ties go to the lowest (v, u). Returns None when there is no pair.
    """
    if len(pv) == 0:
        return None
    k = np.lexsort((pu, pv, *(-np.asarray(key, np.int64) for key in reversed(keys))))[0]
    return int(pv[k]), int(pu[k])


class Lookahead(NamedTuple):
    """Every feasible action (sorted by (v, u)) with Greedy's key: gain in f, links restored.
    After `update_lookahead`, pairs no longer feasible stay in place with links = gain = 0."""

    pv: np.ndarray
    pu: np.ndarray
    gain: np.ndarray
    links: np.ndarray

    def feasible(self) -> Lookahead:
        """The pairs still feasible (links > 0), as a full `lookahead` would list them."""
        keep = self.links > 0
        return Lookahead(*(column[keep] for column in self))


def lookahead(state: SwarmState) -> Lookahead:
    """Every feasible action with Greedy's key: one vectorised `state.previews_of` over all feasible pairs."""
    p = state.previews_of(*state.feasible_pairs())
    return Lookahead(p.v, p.u, p.gain, p.links)


def update_lookahead(state: SwarmState, action: tuple[int, int], looked: Lookahead) -> Lookahead:
    """Apply `action` to `state` (a policy's virtual copy) and return the new state's lookahead:
    `looked` updated in place, re-previewing only the pairs the action can change
    (`SwarmState.apply_tracked` says which, and why). Its `feasible()` equals a full
    `lookahead(state)` (tested)."""
    outcome, change = state.apply_tracked(*action)
    if not outcome.applied:
        raise ValueError(f"update_lookahead: {action} is not feasible in this state")
    if change.everything:
        return lookahead(state)
    emptied = change.emptied(looked.pv)
    looked.links[emptied] = looked.gain[emptied] = 0
    _preview_into(state, looked, np.flatnonzero(change.stale(looked.pv, looked.pu) & ~emptied & (looked.links > 0)))
    return looked


def _preview_into(state: SwarmState, looked: Lookahead, rows: np.ndarray) -> None:
    """Preview the pairs `looked[rows]` on `state` into `looked` (links = gain = 0 where infeasible)."""
    p = state.previews_of(looked.pv[rows], looked.pu[rows])
    looked.links[rows] = p.links
    looked.gain[rows] = np.where(p.links > 0, p.gain, 0)


N_NEXT_FEATURES = 2


def next_step_features(state: SwarmState, looked: Lookahead, rows: np.ndarray) -> np.ndarray:
    """(len(rows), N_NEXT_FEATURES) float32: what each action `rows` of `looked` (a full
    lookahead of `state`) leaves for the next step, one step of Greedy's lookahead further:
    the largest gain in f then available, and how many of the actions that gain now no
    longer gain then, besides the action itself (both signed log1p: the second is a small
    count, often 0 or 1, where the number left runs to hundreds). Each is `update_lookahead`
    on a copy: only the pairs the action touches are previewed."""
    out = np.zeros((len(rows), N_NEXT_FEATURES), np.float32)
    gaining_now = int(np.sum(looked.gain[looked.links > 0] > 0))
    for k, row in enumerate(rows):
        after = update_lookahead(
            state.copy(),
            (int(looked.pv[row]), int(looked.pu[row])),
            looked._replace(gain=looked.gain.copy(), links=looked.links.copy()),
        )
        gain = after.gain[after.links > 0]
        best = float(gain.max()) if len(gain) else 0.0
        lost = gaining_now - int(looked.gain[row] > 0) - int(np.sum(gain > 0))
        out[k] = signed_log1p(best), signed_log1p(lost)
    return out


def greedy_order(looked: Lookahead, k: int) -> np.ndarray:
    """The rows of Greedy's top k actions in `looked`, best first by its key (gain in f,
    then links restored, then lowest (v, u)): the pairs the planner scores, and those a
    reranking student chooses among (`AgentConfig.rerank`)."""
    return np.lexsort((looked.pu, looked.pv, -looked.links, -looked.gain))[:k]


def episode_rng(seed: int, spec: EpisodeSpec, stream: str) -> np.random.Generator:
    """A generator that depends only on (policy seed, episode seed, scenario, damage, stream).

    Policies reseed from it in `reset`, so an episode replays identically whatever ran before.
    """
    key = f"{stream}/{spec.scenario}/{round(spec.damage * 1000)}"
    return np.random.default_rng([int(seed), int(spec.seed), zlib.crc32(key.encode())])


def loops_per_node(state: SwarmState) -> np.ndarray:
    """Operation loops through every node (0 for nodes on none), shape (N,).

    A loop T->S->D->I->T has one node of each type, so the loops through the nodes of a type
    are the diagonal of the loop product rotated to start at that type: `metrics.loop_counts`
    applied to the rotated typed blocks. Each type's entries sum to the raw loop count.
    """
    b = state.blocks()
    out = np.zeros(state.n_nodes, np.int64)
    for k in range(len(_LOOP)):
        rotated = _LOOP[k:] + _LOOP[:k]  # the loop read from the type rotated[0][0]
        out[state.members[rotated[0][0]]] = metrics.loop_counts(*(b[pair] for pair in rotated))
    return out


class SelfResistance(OnlinePolicy):
    """SR: no recovery at all; the swarm only resists (always a no-op)."""

    name = "sr"

    def __init__(self, seed: int = 0):
        self.seed = seed

    def act(self, state: SwarmState) -> Action:
        return None


class RandomReconnection(OnlinePolicy):
    """RN: a uniformly random feasible action; a no-op only when nothing is feasible.

    The generator is reseeded in `reset` from (seed, episode seed, scenario, damage). With a
    budget B: B draws, each among the actions feasible after the earlier ones (one draw
    per action, so B = 1 draws exactly as a single action does).
    """

    name = "rn"

    def __init__(self, seed: int = 0):
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def reset(self, spec: EpisodeSpec) -> None:
        self.rng = episode_rng(self.seed, spec, self.name)

    def act(self, state: SwarmState) -> Action:
        feasible = state.feasible()
        count = int(feasible.pair_counts()[0].sum())
        if count == 0:
            return None
        return feasible.pair_at(int(self.rng.integers(count)))  # the k-th of feasible_pairs(), not listing them


class MaxDegreeNode(OnlinePolicy):
    """MDN: the feasible action whose acting node u has the highest current live degree.

    Degree = sum of u's live degree over all (edge type, direction) slots; standby nodes
    have degree 0. Ties go to the lowest (v, u).
    """

    name = "mdn"

    def __init__(self, seed: int = 0):
        self.seed = seed

    def act(self, state: SwarmState) -> Action:
        return state.feasible().best_pair(state.degree().sum(axis=1))  # best_pair's rule, not listing the pairs


class Greedy(OnlinePolicy):
    """Greedy: one-step lookahead on the capped performance f (the CARCI of CGPPO).

    Every feasible action is previewed once (`lookahead`: one vectorised preview of all
    feasible pairs) and the largest gain in f wins; ties go to the most links restored, then to the
    lowest (v, u). No-op when no action gains (gain <= 0). Its cost grows with the number
    of feasible actions: about 4 ms a decision under MA-50 at 185 nodes.

    Greedy-B (`act_list`): sequential Greedy, the best action applied to a virtual copy, then
    the best on the state it leaves, up to B or the first no-op; the same actions as
    re-previewing everything after each choice, but only the pairs a choice can change are
    previewed again (`update_lookahead`).
    """

    name = "greedy"

    def __init__(self, seed: int = 0):
        self.seed = seed

    def act(self, state: SwarmState) -> Action:
        return self.choose(lookahead(state))

    @staticmethod
    def choose(looked: Lookahead) -> Action:
        """Greedy's rule over a lookahead: the largest gain > 0, then the most links, then the
        lowest (v, u); `best_pair` over the pairs of the largest gain only (no sort of them all)."""
        if len(looked.gain) == 0 or (top := looked.gain.max()) <= 0:
            return None
        best = np.flatnonzero(looked.gain == top)
        return best_pair(looked.pv[best], looked.pu[best], looked.links[best])

    def act_list(self, state: SwarmState, budget: int, deadline: Deadline | None = None) -> Actions:
        budget = check_budget(budget)
        looked = lookahead(state)
        choices_start(deadline)
        virtual, chosen = None, []
        while (choice := self.choose(looked)) is not None:
            chosen.append(choice)
            if len(chosen) == budget or not in_time(deadline):
                break
            virtual = state.copy() if virtual is None else virtual
            looked = update_lookahead(virtual, choice, looked)
        return chosen


class TwoStepGreedy(Greedy):
    """Greedy with a second step of lookahead for its ties: among Greedy's top TOP_K actions of
    the largest gain, the one that leaves the largest gain for the next step, then the fewest
    gaining actions lost (`next_step_features`), then a cooperation before a replacement (the
    standby spare kept), then Greedy's own order. The same actions as Greedy wherever its best
    gain is unique; up to TOP_K more incremental lookaheads a step. TOP_K = 16 and the spare
    key were chosen on held-out topologies (docs/results/rollout-185-nodes.md).
    Not a method of the paper: a yardstick of how much a tie-break can hold (issue 21)."""

    name = "greedy2"
    TOP_K = 16

    def act(self, state: SwarmState) -> Action:
        looked = lookahead(state)
        if self.choose(looked) is None:
            return None
        rows = greedy_order(looked, self.TOP_K)
        rows = rows[looked.gain[rows] == looked.gain[rows[0]]]
        if len(rows) == 1:
            return int(looked.pv[rows[0]]), int(looked.pu[rows[0]])
        after = next_step_features(state, looked, rows)
        replacement = state.state[looked.pu[rows]] == NodeState.STANDBY  # what a preview's `replacement` says
        best = rows[np.lexsort((np.arange(len(rows)), replacement, after[:, 1], -after[:, 0]))[0]]
        return int(looked.pv[best]), int(looked.pu[best])

    act_list = OnlinePolicy.act_list  # its own choice on the state the earlier ones leave, not Greedy-B's


class KillChainOptimisation(OnlinePolicy):
    """KCOM: restore the most broken S-D-I-T operation loops first, phase by phase.

    - Priority of a node = the operation loops T->S->D->I->T it lay on before the attack
      (`loops_per_node` of the episode's initial topology, computed in `reset`).
    - Phases follow the kill chain S -> D -> I -> T: the policy works on the earliest phase
      whose type still has a failed node with a feasible action.
    - In that phase it takes the failed node v of highest priority (ties: lowest id).
    - For v it previews only v's feasible candidates u (never every action: that is
      Greedy) and picks, in this order: the most loop links restored (T->S, S->D, D->I,
      I->T); then an action completing a meta-path instance; then, if v was a hub (its
      priority is at least the mean priority of its type), a replacement by a standby
      spare, otherwise a cooperation by an active node (spares are kept for the hubs);
      then the most links restored; then the lowest u.
    - No-op only when nothing is feasible.
    """

    name = "kcom"

    def __init__(self, seed: int = 0):
        self.seed = seed
        self.topology = None  # the topology whose priorities are computed
        self.priority = np.empty(0, np.int64)
        self.hub = np.empty(0, bool)

    def reset(self, spec: EpisodeSpec) -> None:
        self._prepare(spec.topology)

    def _prepare(self, topology) -> None:
        initial = SwarmState(topology)
        self.topology = topology
        self.priority = loops_per_node(initial)
        self.hub = np.zeros(initial.n_nodes, bool)
        for ids in initial.members:
            on_loops = ids[self.priority[ids] > 0]
            if len(on_loops):
                self.hub[ids] = self.priority[ids] >= self.priority[on_loops].mean()

    def act(self, state: SwarmState) -> Action:
        if self.topology is not state.topology:  # used without reset: the state's pre-attack topology
            self._prepare(state.topology)
        acting = state.feasible().acting_nodes()
        if len(acting) == 0:
            return None
        phase = _PHASE[state.node_type[acting]]
        failed = acting[phase == phase.min()]
        v = int(failed[np.lexsort((failed, -self.priority[failed]))[0]])
        p = state.previews(v)
        kind = p.replacement == bool(self.hub[v])
        return best_pair(np.full(len(p.u), v), p.u, p.loop_links, p.metapath, kind, p.links)
