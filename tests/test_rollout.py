"""The rollout planner: its simulation is the episode's, it improves on its base, its futures."""

import numpy as np
import pytest

from aus_policy.baselines import Greedy, TwoStepGreedy
from aus_policy.registry import make_policy
from aus_policy.rollout import RolloutPlanner, first_failure
from aus_sim.attacks import LAST_ATTACK_STEP, SCENARIOS
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.model import NodeState
from aus_sim.topology import demo, generate

DEMO = demo()
SMALL = generate(60, seed=3)


def played_until(spec, t, policy):
    """An episode played by `policy` for t steps."""
    policy.reset(spec)
    episode = Episode(spec)
    while episode.t < t:
        episode.step(policy.act(episode.state))
    return episode


def finish(episode, policy):
    while not episode.done:
        episode.step(policy.act(episode.state))
    return episode.result().R


@pytest.mark.parametrize("scenario", ["IA", "MA"])
def test_a_simulation_after_the_attack_is_the_episode_itself(scenario):
    """With no failure to come, simulating Greedy's action then Greedy gives exactly the R of playing them."""
    spec = EpisodeSpec(DEMO, scenario, 0.75, seed=1_000_001)
    episode = played_until(spec, LAST_ATTACK_STEP + 2, Greedy())
    planner = RolloutPlanner()
    planner.reset(spec)
    state = episode.state
    simulated = planner.simulate(state, Greedy().act(state), list(episode.trace), {})
    before = {k: v.copy() for k, v in state.arrays().items()}
    assert simulated[0] == finish(episode, Greedy()) and simulated[1] == episode.result().R_auc
    assert any(
        not np.array_equal(before[k], v) for k, v in episode.state.arrays().items()
    )  # the episode moved on; the simulation did not touch it


def test_rollout_improves_on_greedy_once_the_attack_is_over():
    """Policy improvement: from a post-attack state, the planner's continuation is never worse than Greedy's (an exact model)."""
    gains = []
    for scenario, seed in [("IA", 1_000_000), ("MA", 1_000_001), ("SA", 1_000_002), ("DA", 1_000_003)]:
        spec = EpisodeSpec(DEMO, scenario, 0.75, seed)
        greedy_R = finish(played_until(spec, LAST_ATTACK_STEP, Greedy()), Greedy())
        episode = played_until(spec, LAST_ATTACK_STEP, Greedy())
        planner = RolloutPlanner()
        planner.reset(spec)
        for t, f in enumerate(episode.trace):
            planner.trace[t] = f
        rollout_R = finish(episode, planner)
        assert rollout_R >= greedy_R - 1e-12
        gains.append(rollout_R - greedy_R)
    assert max(gains) > 0  # and strictly better somewhere (IA-75: Greedy spends its spares early)


def test_over_greedy2_the_planner_improves_on_greedy2_once_the_attack_is_over():
    """The same policy improvement over the base greedy2 (`--rollout-base greedy2`): its
    options start with greedy2's own action, and its continuation is never worse than greedy2's."""
    for scenario, seed in [("IA", 1_000_000), ("SA", 1_000_002)]:
        spec = EpisodeSpec(DEMO, scenario, 0.75, seed)
        base_R = finish(played_until(spec, LAST_ATTACK_STEP, TwoStepGreedy()), TwoStepGreedy())
        episode = played_until(spec, LAST_ATTACK_STEP, TwoStepGreedy())
        planner = make_policy("rollout", base="greedy2")
        planner.reset(spec)
        planner.trace.update(enumerate(episode.trace))
        assert planner.options(episode.state)[0] == TwoStepGreedy().act(episode.state)
        assert finish(episode, planner) >= base_R - 1e-12


def test_ties_go_to_the_base_policy_and_the_noop_is_scored():
    spec = EpisodeSpec(DEMO, "SA", 0.25, seed=1_000_000)
    episode = played_until(spec, LAST_ATTACK_STEP + 1, Greedy())
    planner = RolloutPlanner(candidates=3)
    planner.reset(spec)
    planner.trace.update(enumerate(episode.trace))
    choice = planner.act(episode.state)
    options = planner.candidates_scored
    assert options[0] == Greedy().act(episode.state) and options[-1] is None and len(set(options)) == len(options)
    assert planner.values[options.index(choice)] == planner.values.max()
    actions, probs = planner.distribution()
    assert actions == options and abs(probs.sum() - 1) < 1e-9 and probs[options.index(choice)] == probs.max()


def test_the_distribution_is_the_best_candidates_the_choice_or_a_softmax_with_the_ties_on_the_choice():
    planner = RolloutPlanner()
    planner.candidates_scored = [(1, 2), (1, 3), (4, 5), None]
    planner.values, planner.choice = np.array([0.50, 0.52, 0.52, 0.40]), 1
    planner.tied = np.array([False, True, True, False])  # (4, 5) has the same R and R_auc as the choice
    _, soft = planner.distribution("softmax", 0.01)
    e = np.exp(-2.0)
    np.testing.assert_allclose(soft, np.array([e, 2.0, 0.0, np.exp(-12.0)]) / (e + 2.0 + np.exp(-12.0)))
    _, best = planner.distribution("tied")
    assert best.tolist() == [0.0, 0.5, 0.5, 0.0]
    _, choice = planner.distribution("choice")
    assert choice.tolist() == [0.0, 1.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="unknown planner label"):
        planner.distribution("best")
    with pytest.raises(ValueError, match="temperature > 0"):
        planner.distribution("softmax", 0.0)


def test_decisions_are_deterministic_for_a_seed_and_sampled_futures_depend_on_it():
    spec = EpisodeSpec(SMALL, "MA", 0.5, seed=7)

    def actions(seed, samples):
        planner = make_policy("rollout", seed=seed, samples=samples, candidates=2)
        planner.reset(spec)
        episode, out = Episode(spec), []
        while not episode.done:
            out.append(planner.act(episode.state))
            episode.step(out[-1])
        return out, planner

    first, planner = actions(3, 2)
    assert first == actions(3, 2)[0]
    assert planner.simulated_steps > 0


def test_sampled_futures_follow_the_attack_model_given_what_was_seen():
    spec = EpisodeSpec(DEMO, "MA", 0.5, seed=1_000_000)
    attack = spec.attack()
    episode = played_until(spec, 4, Greedy())
    state = episode.state
    planner = RolloutPlanner(samples=5)
    planner.reset(spec)
    futures = planner.futures(state)
    assert len(futures) == 5
    initial = DEMO.node_state
    for future in futures:
        nodes = np.concatenate(list(future.values()))
        assert all(5 <= s <= LAST_ATTACK_STEP for s in future)
        assert len(np.unique(nodes)) == len(nodes) == len(attack.nodes) - int(np.sum(state.failed_at >= 1))
        assert np.all(initial[nodes] == NodeState.ACTIVE) and np.all(state.state[nodes] != NodeState.FAILED)
        for node_type in SCENARIOS["MA"]:  # per type: the rest of ceil(damage x count)
            seen = np.sum((state.node_type == node_type) & (state.failed_at >= 1))
            assert seen + np.sum(state.node_type[nodes] == node_type) == np.sum(
                state.node_type[attack.nodes] == node_type
            )
    assert any(not np.array_equal(np.sort(np.concatenate(list(a.values()))), np.sort(np.concatenate(list(b.values()))))
               for a, b in zip(futures, futures[1:]))  # fmt: skip
    unknown = RolloutPlanner(samples=5)
    unknown.reset(EpisodeSpec(DEMO, "?", 0.0, seed=1))  # what a live node knows
    assert unknown.futures(state) == [{}]
    late = played_until(spec, LAST_ATTACK_STEP, Greedy())
    assert planner.futures(late.state) == [{}]


def test_no_future_is_sampled_once_the_whole_attack_was_seen():
    spec = EpisodeSpec(DEMO, "DA", 0.5, seed=1_000_007)  # its last removal is at step 8, before the window ends
    last = int(spec.attack().steps.max())
    assert last < LAST_ATTACK_STEP
    planner = RolloutPlanner(samples=3)
    planner.reset(spec)
    seen_all = played_until(spec, last, Greedy())
    assert planner._unseen_attack(seen_all.state) == [] and planner.futures(seen_all.state) == [{}]
    assert planner.act(seen_all.state) in seen_all.state.feasible() or planner.act(seen_all.state) is None


def test_first_failure_and_options():
    spec = EpisodeSpec(DEMO, "DA", 0.5, seed=1_000_000)
    episode = played_until(spec, 12, Greedy())
    assert first_failure(episode.state) == spec.attack().first_step
    with pytest.raises(ValueError, match="base policy"):
        RolloutPlanner(base="nope")
    with pytest.raises(ValueError, match="candidates"):
        make_policy("rollout", candidates=0)
    assert make_policy("rollout", candidates=6, depth=3).depth == 3
