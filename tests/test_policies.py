"""The baseline policies (SR, RN, MDN, Greedy, KCOM, GA, the rollout planner) and the policy registry."""

import numpy as np
import pytest

from aus_policy.baselines import (
    KILL_CHAIN,
    Greedy,
    KillChainOptimisation,
    MaxDegreeNode,
    TwoStepGreedy,
    best_pair,
    greedy_order,
    lookahead,
    loops_per_node,
    next_step_features,
)
from aus_policy.ga import GeneticPlanner, rank_actions
from aus_policy.policy import Policy
from aus_policy.policy import play as play_episode
from aus_policy.registry import POLICY_NAMES, make_policy
from aus_sim.attacks import SCENARIOS
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.model import NodeType
from aus_sim.swarm import SwarmState
from aus_sim.topology import demo, generate

TINY_GA = {"population": 3, "generations": 1}
SMALL = generate(60, seed=3)
DEMO = demo()


def policy(name, seed=0):
    return make_policy(name, seed=seed, **(TINY_GA if name == "ga" else {}))


def play(pol, spec, check=True):
    """Run one episode; with `check`, assert every action is feasible and the state untouched."""
    pol.reset(spec)
    episode = Episode(spec)
    actions = []
    while not episode.done:
        state = episode.state
        before = {k: v.copy() for k, v in state.arrays().items()}, state.t
        action = pol.act(state)
        if check:
            assert all(np.array_equal(before[0][k], v) for k, v in state.arrays().items()) and state.t == before[1]
            if action is not None:
                pv, pu = state.feasible_pairs()
                assert isinstance(action[0], int) and isinstance(action[1], int)
                assert np.any((pv == action[0]) & (pu == action[1])), f"{pol.name} chose infeasible {action}"
        actions.append(action)
        episode.step(action)
    assert episode.counts.rejected == 0
    return episode.result(), actions


def test_play_runs_the_whole_episode_and_reports_every_step():
    """policy.play, the one episode loop: the answers of a hand-written loop, step by step, and lists with a budget."""
    spec, steps = EpisodeSpec(SMALL, "MA", 0.5, seed=11), []
    episode = play_episode(
        policy("greedy"), Episode(spec), lambda answer, report, s: steps.append((answer, report.t, s))
    )
    expected, actions = play(policy("greedy"), spec)
    assert episode.done and episode.result() == expected
    assert [a for a, _, _ in steps] == actions and [t for _, t, _ in steps] == list(range(1, spec.horizon + 1))
    assert all(s >= 0 for *_, s in steps)
    lists = []
    budgeted = EpisodeSpec(SMALL, "MA", 0.5, seed=11, budget=3)
    play_episode(policy("greedy"), Episode(budgeted), lambda answer, report, s: lists.append(answer))
    assert all(isinstance(a, list) and len(a) <= 3 for a in lists) and any(len(a) > 1 for a in lists)


@pytest.mark.parametrize("name", POLICY_NAMES)
def test_small_graph_every_scenario_feasible_untouched_deterministic(name):
    for scenario in SCENARIOS:
        spec = EpisodeSpec(SMALL, scenario, 0.5, seed=11)
        first = play(policy(name, seed=5), spec)
        again = play(policy(name, seed=5), spec, check=False)
        assert first[1] == again[1] and first[0].R == again[0].R


@pytest.mark.parametrize("name", POLICY_NAMES)
def test_demo_every_scenario_feasible_and_untouched(name):
    for scenario in SCENARIOS:
        play(policy(name), EpisodeSpec(DEMO, scenario, 0.5, seed=2, horizon=8))


def test_policies_satisfy_the_interface():
    for name in POLICY_NAMES:
        pol = policy(name)
        assert isinstance(pol, Policy) and pol.name == name


def test_sr_is_the_noop_trace():
    spec = EpisodeSpec(SMALL, "MA", 0.5, seed=4)
    result, actions = play(policy("sr"), spec)
    episode = Episode(spec)
    while not episode.done:
        episode.step(None)
    assert actions == [None] * spec.horizon and result == episode.result()


def test_rn_depends_on_seed_and_episode():
    spec = EpisodeSpec(SMALL, "SA", 0.5, seed=4)
    a, b = play(policy("rn", 1), spec)[1], play(policy("rn", 2), spec)[1]
    c = play(policy("rn", 1), EpisodeSpec(SMALL, "SA", 0.5, seed=5))[1]
    assert a != b and a != c


def _mid_attack_states(topology, scenario, steps=4):
    episode = Episode(EpisodeSpec(topology, scenario, 0.5, seed=7))
    while episode.t < steps:
        episode.step(Greedy().act(episode.state))
        yield episode.state


def test_greedy_takes_the_max_gain_then_most_links_then_lowest_ids():
    for scenario in ("DA", "MA"):
        for state in _mid_attack_states(SMALL, scenario):
            pv, pu = state.feasible_pairs()
            previews = [state.preview(int(v), int(u)) for v, u in zip(pv, pu)]
            action = Greedy().act(state)
            if not previews or max(p.gain for p in previews) <= 0:
                assert action is None
                continue
            best = max((p.gain, p.links) for p in previews)
            first = next(k for k, p in enumerate(previews) if (p.gain, p.links) == best)
            assert action == (int(pv[first]), int(pu[first]))


def test_two_step_greedy_breaks_greedys_ties_by_what_they_leave_for_the_next_step():
    """It plays Greedy's action wherever Greedy's best gain is unique (or Greedy waits); among
    the top actions of equal gain, the one whose next step gains most, then most often, then
    one that keeps the standby spare."""
    ties = spare_decided = 0
    for scenario in ("IA", "MA"):
        spec = EpisodeSpec(generate(185, 1_000_001), scenario, 0.75, 1_000_001)
        run, two_step = Episode(spec), TwoStepGreedy()
        while not run.done:
            state, looked = run.state, lookahead(run.state)
            action, greedy = two_step.act(state), Greedy().act(state)
            rows = greedy_order(looked, TwoStepGreedy.TOP_K)
            tied = rows[looked.gain[rows] == looked.gain[rows[0]]] if greedy is not None else rows[:0]
            if len(tied) <= 1:
                assert action == greedy
            else:
                ties += 1
                replacement = state.previews_of(looked.pv[tied], looked.pu[tied]).replacement
                after = {  # the largest gain next, then the fewest gaining actions lost, then no spare used
                    (int(looked.pv[r]), int(looked.pu[r])): (f[0], -f[1], not spare)
                    for r, f, spare in zip(tied, next_step_features(state, looked, tied), replacement)
                }
                assert action in after and after[action] == max(after.values())
                spare_decided += len({key for key in after.values() if key[:2] == after[action][:2]}) > 1
            run.step(action)
    assert ties > 0 and spare_decided > 0


@pytest.mark.parametrize("scenario,damage", [("SA", 0.5), ("DA", 0.75), ("IA", 0.25), ("MA", 0.5)])
def test_greedy_beats_self_resistance(scenario, damage):
    spec = EpisodeSpec(SMALL, scenario, damage, seed=9)
    assert play(Greedy(), spec, check=False)[0].R >= play(policy("sr"), spec, check=False)[0].R


def test_mdn_takes_the_highest_degree_candidate():
    for state in _mid_attack_states(SMALL, "MA"):
        v, u = MaxDegreeNode().act(state)
        degree = state.degree().sum(axis=1)
        pv, pu = state.feasible_pairs()
        assert degree[u] == degree[pu].max()
        assert (v, u) == next((int(a), int(b)) for a, b in zip(pv, pu) if degree[b] == degree[u])


def test_kcom_works_phase_by_phase_on_the_highest_priority_node():
    kcom = KillChainOptimisation()
    kcom.reset(EpisodeSpec(SMALL, "MA", 0.5, seed=7))
    for state in _mid_attack_states(SMALL, "MA"):
        v, u = kcom.act(state)
        pv, pu = state.feasible_pairs()
        phases = [KILL_CHAIN.index(NodeType(t)) for t in state.node_type[pv]]
        assert KILL_CHAIN.index(NodeType(state.node_type[v])) == min(phases)
        same_phase = pv[state.node_type[pv] == state.node_type[v]]
        assert kcom.priority[v] == kcom.priority[same_phase].max()
        loop_links = [state.preview(v, int(c)).loop_links for c in pu[pv == v]]
        assert state.preview(v, u).loop_links == max(loop_links)


def test_loops_per_node_counts_every_loop_once_per_type():
    state = SwarmState(SMALL)
    loops = loops_per_node(state)
    assert all(loops[ids].sum() == state.raw_performance() for ids in state.members)
    # brute force on the typed blocks
    b = {k: np.asarray(v, bool) for k, v in state.blocks().items()}  # SMALL: dense blocks
    S, D, I, T = (int(t) for t in NodeType)  # noqa: E741
    count = np.zeros(state.n_nodes, np.int64)
    for t, s, d, i in zip(*np.nonzero(np.einsum("ts,sd,di,it->tsdi", b[(T, S)], b[(S, D)], b[(D, I)], b[(I, T)]))):
        for kind, pos in ((T, t), (S, s), (D, d), (I, i)):
            count[state.members[kind][pos]] += 1
    assert np.array_equal(loops, count)
    assert np.all(loops[state.state == 0] > 0)  # the backbone puts every active node on a loop


def test_best_pair_is_lexicographic_with_ties_to_the_lowest_pair():
    pv, pu = np.array([2, 1, 1]), np.array([6, 5, 4])
    assert best_pair(pv, pu, np.zeros(3)) == (1, 4)
    assert best_pair(pv, pu, pu % 2) == (1, 5)
    assert best_pair(pv, pu, np.array([1, 1, 0]), np.array([0, 3, 9])) == (1, 5)
    assert best_pair(pv[:0], pu[:0], pu[:0]) is None


def test_ga_is_at_least_its_heuristic_and_replays_its_plan():
    for topology, scenario in ((SMALL, "IA"), (DEMO, "DA")):
        spec = EpisodeSpec(topology, scenario, 0.5, seed=3)
        ga = GeneticPlanner(seed=1, **TINY_GA)
        result, actions = play(ga, spec)
        assert ga.planning_seconds > 0 and ga.evaluations == 3 + 1 * 2
        heuristic_R, heuristic_plan = ga.simulate(spec, np.zeros(spec.horizon))
        assert heuristic_R == ga.heuristic_R and ga.best_R >= heuristic_R
        assert result.R == ga.best_R and actions == [step[0] if step else None for step in ga.plan]


def test_ga_heuristic_first_follows_the_ranking():
    spec = EpisodeSpec(SMALL, "SA", 0.5, seed=3)
    _, plan = GeneticPlanner(population=1, generations=0, ranking="estimate").simulate(spec, np.zeros(spec.horizon))
    episode = Episode(spec)
    for action in (step[0] if step else None for step in plan):
        pv, pu = rank_actions(episode.state)
        assert action == ((int(pv[0]), int(pu[0])) if len(pv) else None)
        episode.step(action)


def test_ga_gain_ranking_starts_from_greedy():
    spec = EpisodeSpec(SMALL, "MA", 0.5, seed=3)
    _, plan = GeneticPlanner(ranking="gain").simulate(spec, np.zeros(spec.horizon))
    episode = Episode(spec)
    for action in (step[0] if step else None for step in plan):
        greedy = Greedy().act(episode.state)
        assert greedy is None or action == greedy
        episode.step(action)
    with pytest.raises(ValueError, match="estimate, gain"):
        GeneticPlanner(ranking="nope")


def test_ga_ranking_cache_is_exact():
    spec = EpisodeSpec(SMALL, "MA", 0.5, seed=3)
    ga, rng, cache = GeneticPlanner(), np.random.default_rng(0), {}
    chromosomes = [rng.random(spec.horizon) for _ in range(4)]
    cached = [ga.simulate(spec, g, cache) for g in chromosomes + chromosomes[::-1]]
    fresh = [ga.simulate(spec, g) for g in chromosomes + chromosomes[::-1]]
    assert cached == fresh and len(cache) > spec.horizon


def test_ga_falls_back_to_noop_off_plan():
    spec = EpisodeSpec(SMALL, "SA", 0.5, seed=3)
    ga = GeneticPlanner(population=1, generations=0)
    ga.reset(spec)
    state = SwarmState(SMALL)  # nothing failed: no planned action is feasible
    for t in range(spec.horizon + 2):
        state.t = t
        assert ga.act(state) is None


def test_make_policy_errors():
    assert POLICY_NAMES == ("sr", "rn", "mdn", "greedy", "greedy2", "kcom", "ga", "rollout")
    with pytest.raises(ValueError, match="sr, rn, mdn, greedy, greedy2, kcom, ga, rollout"):
        make_policy("nope")
    with pytest.raises(ValueError, match="population"):
        make_policy("greedy", population=3)
    assert make_policy(" GA ", seed=2, population=4).population == 4
