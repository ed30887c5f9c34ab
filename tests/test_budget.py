"""The action budget (SPEC 2.7): list steps in the core, the budget rule, policies answering B
actions (Greedy-B against the naive loop), B = 1 identical to single actions, aus-eval and env."""

import contextlib
import csv
import dataclasses
import io
import warnings

import gymnasium as gym
import numpy as np
import pytest
from conftest import uncached_copy
from gymnasium.utils.env_checker import check_env

from aus_policy import evaluate
from aus_policy.baselines import Greedy, lookahead, update_lookahead
from aus_policy.ga import RANKINGS, GeneticPlanner
from aus_policy.policy import choose_actions, sequential_actions
from aus_policy.registry import make_policy
from aus_sim import metrics
from aus_sim.budget import auto_budget, parse_budget, resolve_budget
from aus_sim.env import ENV_ID, SwarmRecoveryEnv
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.swarm import DENSE_MAX_NODES, SwarmState
from aus_sim.topology import generate

SMALL = generate(60, seed=3)
BASELINES = ("sr", "rn", "mdn", "greedy", "kcom")


def attacked(topology=SMALL, scenario="MA", seed=5, steps=10, budget=1) -> Episode:
    """An episode after `steps` no-op steps (the attack has struck by step 10)."""
    episode = Episode(EpisodeSpec(topology, scenario, 0.5, seed, budget=budget))
    for _ in range(steps):
        episode.step(None)
    return episode


def feasible(state, k=None):
    pv, pu = state.feasible_pairs()
    pairs = [(int(v), int(u)) for v, u in zip(pv, pu)]
    return pairs if k is None else pairs[:k]


def arrays(state):
    return {name: value.copy() for name, value in state.arrays().items()}


def same_arrays(a, b):
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


# ----- the core: a step takes an ordered list ----------------------------------------------
def test_a_list_is_applied_in_order_each_against_the_state_the_previous_left():
    episode = attacked(budget=4)
    pairs = feasible(episode.state)
    rng = np.random.default_rng(0)
    actions = [pairs[k] for k in rng.choice(len(pairs), 3, replace=False)] + [pairs[0]]
    by_hand = episode.state.copy()
    expected = [by_hand.apply(*a) for a in actions]
    by_hand.t += 1
    by_hand.fail(episode.attack.removed_at(by_hand.t))
    report = episode.step(actions)
    assert report.outcomes == tuple(expected)
    assert same_arrays(arrays(episode.state), arrays(by_hand)) and report.f == by_hand.performance()


def test_an_infeasible_action_is_rejected_with_its_reason_and_the_rest_still_apply():
    episode = attacked(budget=3)
    a, b = feasible(episode.state)[0], feasible(episode.state)[-1]
    report = episode.step([a, a, b])  # the same action twice: the first took every link it could
    first, again, last = report.outcomes
    assert first.applied and last.applied
    assert not again.applied and again.reason.startswith("infeasible") and str(a[0]) in again.reason
    assert (episode.counts.applied, episode.counts.rejected, episode.counts.noops) == (
        2,
        1,
        10,
    )  # 10 no-op steps before
    assert episode.counts.rejections == [again.reason]


def test_malformed_entries_are_rejected_not_raised_and_none_entries_are_skipped():
    episode = attacked(budget=3)
    a = feasible(episode.state)[0]
    report = episode.step([None, 7, (1, 2, 3), a])
    assert [o.applied for o in report.outcomes] == [False, False, True]
    assert all("a pair (v, u)" in o.reason for o in report.outcomes[:2])
    assert (episode.counts.applied, episode.counts.rejected) == (1, 2)


def test_actions_beyond_the_budget_are_rejected_as_over_budget_and_counted():
    episode = attacked(budget=2)
    actions = feasible(episode.state)
    distinct = [actions[0]] + [p for p in actions if p[0] != actions[0][0]][:2]
    untouched = episode.state.copy()
    report = episode.step(distinct)
    assert [o.applied for o in report.outcomes] == [True, True, False]
    assert report.outcomes[2].reason == "over budget: action 3 of 3 in one step, the budget is 2 per step"
    assert (episode.counts.applied, episode.counts.rejected) == (2, 1)
    check = untouched
    for a in distinct[:2]:
        check.apply(*a)
    check.t += 1
    check.fail(episode.attack.removed_at(check.t))
    assert same_arrays(arrays(episode.state), arrays(check))  # the third was never applied


def test_an_empty_list_is_a_noop_and_outcome_reads_single_steps_only():
    episode = attacked(budget=2)
    assert episode.step([]).outcome is None and episode.counts.noops == 11
    a = feasible(episode.state)[0]
    assert episode.step([a]).outcome.applied
    pairs = [p for p in feasible(episode.state)]
    report = episode.step(pairs[:2])
    assert len(report.outcomes) == 2
    with pytest.raises(ValueError, match="sent 2 actions: read StepReport.outcomes"):
        _ = report.outcome


@pytest.mark.parametrize("budget", [0, -1, 1.5, True, "2"])
def test_an_episode_refuses_a_budget_that_is_not_a_positive_integer(budget):
    with pytest.raises(ValueError, match="action budget"):
        Episode(EpisodeSpec(SMALL, "MA", 0.5, 1, budget=budget))


def test_episode_spec_keeps_budget_one_by_default_and_compares_by_it():
    spec = EpisodeSpec(SMALL, "MA", 0.5, 1)
    assert (
        spec.budget == 1
        and spec == EpisodeSpec(SMALL, "MA", 0.5, 1, budget=1)
        and spec != EpisodeSpec(SMALL, "MA", 0.5, 1, budget=2)
    )


# ----- the budget rule ----------------------------------------------------------------------
@pytest.mark.parametrize("nodes, budget", [(185, 1), (60, 1), (186, 2), (370, 2), (1000, 6), (10_000, 55)])
def test_auto_is_one_action_per_185_nodes(nodes, budget):
    assert auto_budget(nodes) == resolve_budget("auto", nodes) == resolve_budget(" AUTO ", nodes) == budget


def test_a_number_is_taken_as_given():
    assert resolve_budget("3", 10_000) == resolve_budget(3, 185) == 3 and parse_budget("auto") == "auto"


@pytest.mark.parametrize("given, message", [("0", "at least 1"), (0, "at least 1"), ("-2", "at least 1"), ("x", "positive integer or 'auto'"),
                                            ("", "positive integer or 'auto'"), ("1.5", "positive integer or 'auto'"), (2.0, "positive integer"),
                                            (True, "positive integer")])  # fmt: skip
def test_bad_budgets_are_refused_with_a_clear_message(given, message):
    with pytest.raises(ValueError, match=message):
        resolve_budget(given, 185)


# ----- B = 1 is the single-action path, episode by episode -----------------------------------
def trace(name, spec, as_list):
    policy, episode = make_policy(name, seed=spec.seed), Episode(spec)
    policy.reset(spec)
    while not episode.done:
        episode.step(choose_actions(policy, episode.state, 1) if as_list else policy.act(episode.state))
    return episode.trace, episode.raw_trace, episode.counts


@pytest.mark.parametrize("name", BASELINES)
def test_budget_one_through_lists_reproduces_single_actions(name):
    for scenario, seed in (("MA", 1), ("SA", 2), ("IA", 3)):
        spec = EpisodeSpec(generate(100, seed), scenario, 0.5, seed)
        assert trace(name, spec, as_list=True) == trace(name, spec, as_list=False), (scenario, seed)


def test_rn_with_budget_one_draws_as_a_single_action_does():
    state = attacked().state
    a, b = make_policy("rn", seed=4), make_policy("rn", seed=4)
    assert a.act_list(state, 1) == [b.act(state)]
    assert a.rng.bit_generator.state == b.rng.bit_generator.state


# ----- Greedy-B: incremental == re-previewing everything ---------------------------------------
def assert_incremental_lookahead_matches(state, budget):
    """Every virtual step of Greedy-B: `update_lookahead` equals a full `lookahead` array by array."""
    virtual, looked, greedy = state.copy(), lookahead(state), Greedy()
    for _ in range(budget - 1):
        choice = greedy.choose(looked)
        if choice is None:
            break
        looked = update_lookahead(virtual, choice, looked)
        full = lookahead(uncached_copy(virtual))
        for name, mine, theirs in zip(full._fields, looked.feasible(), full):
            np.testing.assert_array_equal(mine, theirs, err_msg=name)


@pytest.mark.parametrize("scenario", ["MA", "SA", "DA", "IA"])
def test_an_action_changes_no_preview_outside_its_tracked_pairs(scenario):
    """`apply_tracked`: every field of every pair's preview that it does not mark stale is the
    same after the action (a full preview of the pairs before and after), and every pair it
    marks emptied restores nothing, over a whole Greedy-B step at 1,000 nodes and its
    RN-chosen actions at 185."""
    emptied_pairs = 0
    for n_nodes, chooser in ((1000, "greedy"), (185, "rn")):
        episode = Episode(EpisodeSpec(generate(n_nodes, 1_000_003), scenario, 0.5, 1_000_003))
        for _ in range(6):
            episode.step(None)
        state, policy, checked = episode.state.copy(), make_policy(chooser, seed=5), 0
        policy.reset(episode.spec)
        for _ in range(6):
            action = policy.act(state)
            if action is None:
                break
            pv, pu = state.feasible_pairs()
            before = state.previews_of(pv, pu)
            outcome, change = state.apply_tracked(*action)
            assert outcome.applied and not change.everything
            after, kept = state.previews_of(pv, pu), ~change.stale(pv, pu)
            for field in ("links", "loop_links", "gain", "new_loops", "metapath", "replacement"):
                np.testing.assert_array_equal(getattr(after, field)[kept], getattr(before, field)[kept], err_msg=field)
            still = set(zip(*state.feasible_pairs()))
            assert still == {(v, u) for v, u, k in zip(pv.tolist(), pu.tolist(), after.links.tolist()) if k > 0}
            emptied = change.emptied(pv)
            assert not after.links[emptied].any() and not kept[emptied].any()
            checked, emptied_pairs = checked + int(kept.sum()), emptied_pairs + int(emptied.sum())
        assert checked > 0, f"{n_nodes} nodes: no pair kept its preview, nothing was checked"
    assert emptied_pairs > 0, "no action emptied its failed node: the emptied pairs were not checked"


def test_a_rejected_action_tracks_nothing():
    state = Episode(EpisodeSpec(generate(185, 3), "MA", 0.5, 3)).state
    outcome, change = state.apply_tracked(0, 0)
    assert not outcome.applied and change is None


@pytest.mark.parametrize("scenario", ["MA", "SA", "DA", "IA"])
def test_greedy_b_equals_the_naive_loop_at_185_nodes(scenario):
    greedy = Greedy()
    for seed in (1_000_000, 1_000_001):
        for budget in (2, 5, resolve_budget("auto", 185)):
            episode = Episode(EpisodeSpec(generate(185, seed), scenario, 0.5, seed, budget=budget))
            while not episode.done:
                state = episode.state
                before = arrays(state)
                mine = greedy.act_list(state, budget)
                assert mine == sequential_actions(greedy.act, state, budget), (seed, budget, state.t)
                assert same_arrays(before, arrays(state))
                if 4 <= state.t <= 12 and budget == 5:
                    assert_incremental_lookahead_matches(state, budget)
                episode.step(mine)
            assert episode.counts.rejected == 0


@pytest.mark.parametrize("scenario", ["MA", "IA"])
def test_greedy_b_equals_the_naive_loop_at_1000_nodes(scenario):
    greedy, seed, budget = Greedy(), 1_000_002, resolve_budget("auto", 1000)
    episode = Episode(EpisodeSpec(generate(1000, seed), scenario, 0.5, seed, budget=budget))
    while episode.t < 12:  # the attack's steps, when the pairs are most and change most
        state = episode.state
        mine = greedy.act_list(state, budget)
        if episode.t in (3, 7, 11):
            assert mine == sequential_actions(greedy.act, state, budget), state.t
            assert_incremental_lookahead_matches(state, budget)
        episode.step(mine)
    assert episode.counts.rejected == 0 and episode.counts.applied > 2 * budget


# ----- GA plans with the budget -------------------------------------------------------------------
def test_ga_with_a_budget_replays_its_plan_and_uses_the_budget():
    spec = EpisodeSpec(SMALL, "MA", 0.5, 5, budget=3)
    ga = GeneticPlanner(seed=1, population=3, generations=1)
    ga.reset(spec)
    episode = Episode(spec)
    while not episode.done:
        episode.step(choose_actions(ga, episode.state, spec.budget))
    assert episode.result().R == ga.best_R >= ga.heuristic_R and episode.counts.rejected == 0
    assert max(len(step) for step in ga.plan) == 3 and all(len(step) <= 3 for step in ga.plan)
    assert ga.act_list(episode.state, 3) == []  # past the plan


@pytest.mark.parametrize("ranking", ["gain", "estimate"])
def test_ga_heuristic_first_takes_the_first_ranked_action_after_each_choice(ranking):
    spec = EpisodeSpec(SMALL, "DA", 0.5, 5, budget=4)
    _, plan = GeneticPlanner(ranking=ranking).simulate(spec, np.zeros(spec.horizon * spec.budget))
    episode, rank = Episode(spec), RANKINGS[ranking]
    for actions in plan:
        virtual, expected = episode.state.copy(), []
        while len(expected) < spec.budget and len((ranked := rank(virtual))[0]):
            expected.append((int(ranked[0][0]), int(ranked[1][0])))
            virtual.apply(*expected[-1])
        assert actions == expected, episode.t
        episode.step(actions)
    assert any(len(actions) > 1 for actions in plan)


# ----- every baseline answers a budget ------------------------------------------------------
@pytest.mark.parametrize("name", BASELINES)
def test_each_baseline_answers_at_most_b_distinct_sequentially_feasible_actions(name):
    budget = 5
    for scenario, seed in (("MA", 1_000_000), ("DA", 1_000_001)):
        spec = EpisodeSpec(generate(185, seed), scenario, 0.5, seed, budget=budget)
        policy, episode, longest = make_policy(name, seed=7), Episode(spec), 0
        policy.reset(spec)
        while not episode.done:
            state = episode.state
            before = arrays(state)
            actions = choose_actions(policy, state, budget)
            assert same_arrays(before, arrays(state))  # the caller's state is never changed
            assert len(actions) <= budget and len(set(actions)) == len(actions)
            assert all(isinstance(x, int) for a in actions for x in a)
            check = state.copy()
            assert all(check.apply(*a).applied for a in actions), (name, state.t, actions)
            longest = max(longest, len(actions))
            episode.step(actions)
        assert episode.counts.rejected == 0
        if name == "sr":
            assert longest == 0
        else:  # MA and DA at 50 % leave more than 5 to do (Greedy stops where nothing gains)
            assert longest >= 2 if name == "greedy" else longest == budget, (name, longest)


@pytest.mark.parametrize("name", BASELINES)
def test_budget_decisions_are_deterministic_for_a_seed(name):
    def run():
        spec = EpisodeSpec(generate(100, 9), "MA", 0.5, 9, budget=3)
        policy, episode, chosen = make_policy(name, seed=2), Episode(spec), []
        policy.reset(spec)
        while not episode.done:
            chosen.append(choose_actions(policy, episode.state, 3))
            episode.step(chosen[-1])
        return chosen, episode.trace

    assert run() == run()


def test_the_naive_loop_sends_no_repeat_and_sends_an_infeasible_first_choice_as_b_1_does():
    state = attacked().state
    a = feasible(state)[0]
    assert sequential_actions(lambda s: a, state, 4) == [
        a
    ]  # a policy that repeats itself (GA replays its plan by step)
    assert sequential_actions(lambda s: (0, 0), state, 4) == [(0, 0)]  # rejected by the simulator, as with B = 1
    looked_at = []
    assert sequential_actions(lambda s: looked_at.append(s) or None, state, 4) == [] and looked_at == [state]


def test_policies_refuse_a_bad_budget():
    state = attacked().state
    for name in BASELINES:
        with pytest.raises(ValueError, match="action budget"):
            choose_actions(make_policy(name), state, 0)


# ----- aus-eval and the env -----------------------------------------------------------------
TINY = ["--policies", "greedy,rn", "--scenarios", "MA", "--damage", "0.5", "--seeds", "1", "--workers", "1"]


def run_eval(argv):
    with contextlib.redirect_stdout(io.StringIO()):
        return evaluate.main(argv)


def test_aus_eval_budget_auto_is_resolved_for_the_size_and_recorded(tmp_path):
    assert run_eval([*TINY, "--nodes", "400", "--horizon", "12", "--budget", "auto", "--out", str(tmp_path)]) == 0
    with open(tmp_path / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["budget"] for r in rows] == ["3", "3"]
    assert any(int(r["applied"]) > 12 for r in rows)  # more than one action in some step
    assert "budget 3 actions per step (auto: ceil(N / 185))" in (tmp_path / "summary.md").read_text()


def test_aus_eval_budget_one_gives_the_default_run(tmp_path):
    runs = []
    for extra in ([], ["--budget", "1"]):
        out = tmp_path / str(len(runs))
        assert run_eval([*TINY, "--nodes", "60", "--horizon", "15", *extra, "--out", str(out)]) == 0
        with open(out / "results.csv", newline="") as f:
            runs.append([{k: v for k, v in r.items() if k not in evaluate.TIMING_COLUMNS} for r in csv.DictReader(f)])
    assert runs[0] == runs[1] and runs[0][0]["budget"] == "1"


@pytest.mark.parametrize("given, message", [("0", "at least 1"), ("some", "positive integer or 'auto'")])
def test_aus_eval_refuses_a_bad_budget_before_any_episode(given, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        evaluate.main([*TINY, "--budget", given, "--out", str(tmp_path / "out")])
    assert stop.value.code == 2 and "--budget" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_results_of_earlier_versions_without_a_budget_column_merge_as_budget_one(tmp_path):
    old = tmp_path / "old"
    assert run_eval([*TINY, "--nodes", "60", "--horizon", "10", "--out", str(old)]) == 0
    with open(old / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with open(old / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, [c for c in rows[0] if c != "budget"], extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    assert run_eval(["--merge", str(old), "--out", str(tmp_path / "merged")]) == 0
    with open(tmp_path / "merged" / "results.csv", newline="") as f:
        assert [r["budget"] for r in csv.DictReader(f)] == ["1", "1"]


def test_env_with_a_budget_takes_lists_of_flat_actions():
    env = SwarmRecoveryEnv(n_nodes=100, budget="auto")
    assert env.budget == 1 and env.action_space.n == 1 + 100 * 100
    env = SwarmRecoveryEnv(n_nodes=100, budget=3)
    env.reset(seed=1, options={"scenario": "MA", "damage": 0.5})
    assert env.action_space.shape == (3,)
    while not env.episode.state.feasible_pairs()[0].size:
        env.step(np.zeros(3, np.int64))
    pairs = feasible(env.episode.state)
    a, b = pairs[0], next(p for p in pairs if p[0] != pairs[0][0])
    flat = [env.encode_action(*a), env.encode_action(*a), env.encode_action(*b)]
    _, _, _, _, info = env.step(np.array(flat))
    assert [applied for applied, _ in info["outcomes"]] == [True, False, True]
    assert not info["applied"] and info["rejected"].startswith("infeasible")
    assert env.action_space.contains(np.array(flat))
    _, _, _, _, info = env.step(np.zeros(3, np.int64))
    assert info["outcomes"] == [] and info["counts"]["noops"] >= 1


def test_env_with_a_budget_passes_the_gymnasium_checker():
    env = gym.make(ENV_ID, n_nodes=100, budget=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)


# What `apply_tracked` carries over, by cache key, and how a state with empty caches computes it.
CARRIED = {
    "loops": SwarmState.loops,
    "blocks": SwarmState.blocks,
    "live": SwarmState.live,
    "degree": SwarmState.degree,
    "spare": SwarmState.spare,
    "orphans": SwarmState.orphans,
    "orphan_links": SwarmState._orphan_links,
    "record_keys": SwarmState._record_keys,
    "feedback_ends": SwarmState.feedback_ends,
    "loop_blocks": SwarmState.loop_blocks,
    "offers": SwarmState._offers,
}


def assert_same(mine, fresh, where: str) -> None:
    """Equal values, the same sparse structure (canonical CSR) and the same types."""
    assert type(mine) is type(fresh), where
    if isinstance(mine, metrics.SparseBlock):
        np.testing.assert_array_equal(mine._keys, fresh._keys, err_msg=where)
        np.testing.assert_array_equal(mine._data, fresh._data, err_msg=where)
        assert_same(mine.lines, fresh.lines, f"{where}.lines")
    elif isinstance(mine, metrics.LoopBlocks):
        for field in dataclasses.fields(mine):
            assert_same(getattr(mine, field.name), getattr(fresh, field.name), f"{where}.{field.name}")
        for key, lines in fresh.targets_of.items():
            assert_same(mine.targets_of[key], lines, f"{where}.targets_of[{key}]")
    elif isinstance(mine, dict):
        assert mine.keys() == fresh.keys(), where
        for key in mine:
            assert_same(mine[key], fresh[key], f"{where}[{key}]")
    elif isinstance(mine, tuple):
        assert len(mine) == len(fresh), where
        for k, (a, b) in enumerate(zip(mine, fresh)):
            assert_same(a, b, f"{where}[{k}]")
    elif hasattr(mine, "toarray"):
        np.testing.assert_array_equal(mine.toarray(), fresh.toarray(), err_msg=where)
    else:
        np.testing.assert_array_equal(mine, fresh, err_msg=where)
        assert mine.dtype == fresh.dtype, where


@pytest.mark.parametrize("scenario", ["MA", "SA", "DA", "IA"])
def test_tracked_actions_carry_their_caches_over_exactly(scenario):
    """`apply` (and so `apply_tracked`) updates the caches it derives from the old state (loop
    counts, typed blocks, live links, degrees, spare capacity, orphaned links, sorted record
    keys, feedback ends, the slots each node offers and, with sparse blocks, the loop path
    counts) instead of recomputing them: each equal to a recomputation after every virtual
    choice of Greedy-B (dense blocks at 185 nodes, sparse at 1,000)."""
    for n_nodes in (185, 1000):
        episode = Episode(EpisodeSpec(generate(n_nodes, 1_000_002), scenario, 0.5, 1_000_002))
        for _ in range(6):
            episode.step(None)
        virtual, greedy, carried = episode.state.copy(), Greedy(), set()
        looked = lookahead(virtual)
        virtual.feedback_ends()  # previews read it only for S and D nodes' pairs (not in an IA attack's)
        for _ in range(8):
            choice = greedy.choose(looked)
            if choice is None:
                break
            probe = virtual.copy()  # with the caches as Greedy-B left them
            outcome, _ = probe.apply_tracked(*choice)
            assert outcome.applied
            if "pending_links" in probe._cache:
                probe.blocks()  # sparse blocks take a tracked action's links when next read
            carried |= set(probe._cache)
            fresh = uncached_copy(probe)  # everything recomputed
            for key, value in probe._cache.items():
                assert_same(value, CARRIED[key](fresh), f"{n_nodes} nodes, {choice}: {key}")
            looked = update_lookahead(virtual, choice, looked)
            assert probe.performance() == fresh.performance() == virtual.performance()
        expected = set(CARRIED) - ({"loop_blocks"} if n_nodes <= DENSE_MAX_NODES else set())
        assert carried == expected, (n_nodes, carried ^ expected)


def test_a_simulator_step_carries_the_caches_its_actions_read():
    """The simulator's own `apply` of a list (only what checking an action reads is cached: no
    previews, no loop path counts) carries those caches over exactly, L is recomputed where
    nothing carries it, and each outcome is that of a state that never carries a cache."""
    episode = Episode(EpisodeSpec(generate(1000, 1_000_004), "MA", 0.5, 1_000_004, budget=6))
    for _ in range(5):
        episode.step(None)
    actions = Greedy().act_list(episode.state.copy(), 6)
    state, plain = uncached_copy(episode.state), uncached_copy(episode.state)
    for action in actions:
        assert state.apply(*action) == plain.apply(*action)
        plain._changed()  # nothing to carry from
        for key, value in state._cache.items():
            assert_same(value, CARRIED[key](uncached_copy(state)), f"{action}: {key}")
    assert len(actions) > 1 and {"spare", "orphans", "record_keys"} <= set(state._cache)
    assert "loops" not in state._cache and state.performance() == plain.performance()
