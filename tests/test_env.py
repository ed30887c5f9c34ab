"""The Gymnasium environment: API conformance, seeding, masks, rejection, observation round trip."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from aus_sim import metrics
from aus_sim.env import (
    ENV_ID,
    N_FEATURES,
    SwarmRecoveryEnv,
    make_vec_env,
    observe,
    state_from_observation,
    vec_action_masks,
)
from aus_sim.seeds import EVAL_SEED_START, TRAIN_SEEDS, eval_seeds
from aus_sim.topology import generate

MA50 = {"scenario": "MA", "damage": 0.5, "topology_seed": 3, "episode_seed": 7}


def masked_random_action(env, rng) -> int:
    return int(rng.choice(np.flatnonzero(env.action_masks())))


def assert_same(a, b):
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def state_arrays(state):
    return {**state.arrays(), "t": np.array(state.t)}


def test_check_env_passes_without_warnings():
    env = gym.make(ENV_ID)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)


def test_reset_is_deterministic_given_seed_and_options():
    rollouts = []
    for _ in range(2):
        env = SwarmRecoveryEnv()
        obs, info = env.reset(seed=11, options=MA50)
        rng = np.random.default_rng(0)
        steps = [obs]
        for _ in range(12):
            steps.append(env.step(masked_random_action(env, rng))[0])
        rollouts.append((info, steps))
    (info_a, steps_a), (info_b, steps_b) = rollouts
    assert info_a == info_b
    assert {k: info_a[k] for k in MA50} == MA50
    for a, b in zip(steps_a, steps_b):
        assert_same(a, b)


def test_options_override_only_their_own_field():
    env = SwarmRecoveryEnv()
    _, drawn = env.reset(seed=5)
    _, overridden = env.reset(seed=5, options={"scenario": "IA" if drawn["scenario"] != "IA" else "SA"})
    assert drawn["topology_seed"] in TRAIN_SEEDS
    for key in ("damage", "topology_seed", "episode_seed"):
        assert overridden[key] == drawn[key]


@pytest.mark.parametrize(
    "options, match",
    [
        ({"bogus": 1}, "unknown reset option"),
        ({"scenario": "XA"}, "unknown scenario"),
        ({"damage": 1.5}, r"\[0, 1\]"),
        ({"damage": -0.1}, r"\[0, 1\]"),
        ({"damage": "half"}, "number"),
        ({"episode_seed": -1}, "non-negative"),
        ({"topology_seed": 2.5}, "non-negative integer"),
    ],
)
def test_bad_options_are_refused(options, match):
    with pytest.raises(ValueError, match=match):
        SwarmRecoveryEnv().reset(seed=0, options=options)


def test_fixed_topology_refuses_a_topology_seed():
    env = SwarmRecoveryEnv(topology=generate(185, seed=4))
    _, info = env.reset(seed=0)
    assert info["topology_seed"] is None
    with pytest.raises(ValueError, match="fixed topology"):
        env.reset(options={"topology_seed": 1})


def test_masks_agree_with_feasible_pairs():
    env = SwarmRecoveryEnv()
    env.reset(seed=0, options=MA50)
    rng = np.random.default_rng(1)
    checked_nonempty = False
    for _ in range(15):
        mask = env.action_masks()
        assert mask.dtype == bool and mask.shape == (1 + 185 * 185,) and mask[0]
        pv, pu = env.episode.state.feasible_pairs()
        decoded = [env.decode_action(a) for a in np.flatnonzero(mask[1:]) + 1]
        assert decoded == list(zip(pv.tolist(), pu.tolist()))
        assert all(env.encode_action(v, u) == a for (v, u), a in zip(decoded, np.flatnonzero(mask[1:]) + 1))
        checked_nonempty |= len(pv) > 0
        env.step(masked_random_action(env, rng))
    assert checked_nonempty


def test_infeasible_action_is_rejected_counted_and_not_applied():
    env = SwarmRecoveryEnv()
    env.reset(seed=0, options=MA50)
    while len(env.episode.state.pool()) == 0:
        env.step(0)
    state = env.episode.state
    failed = int(state.pool()[0])
    active_other_type = int(np.flatnonzero((state.state == 0) & (state.node_type != state.node_type[failed]))[0])
    for v, u in ((active_other_type, failed), (failed, active_other_type)):
        action = env.encode_action(v, u)
        assert not env.action_masks()[action]
        expected = env.episode.state.copy()
        rejected_before = env.episode.counts.rejected
        _, _, _, _, info = env.step(action)
        expected.t += 1
        expected.fail(info["removed"])
        assert not info["applied"] and isinstance(info["rejected"], str) and info["rejected"]
        assert info["counts"]["rejected"] == rejected_before + 1
        assert_same(state_arrays(env.episode.state), state_arrays(expected))


def test_any_integer_action_in_range_is_applied_or_rejected():
    env = SwarmRecoveryEnv()
    env.reset(seed=1, options=MA50)
    for action in np.random.default_rng(1).integers(env.action_space.n, size=env.horizon):
        _, _, _, _, info = env.step(action)
        assert info["applied"] or info["rejected"]
    assert info["aus"]["counts"]["rejected"] + info["aus"]["counts"]["applied"] == env.horizon
    with pytest.raises(ValueError, match="outside"):
        env.decode_action(env.action_space.n)


def test_random_masked_policy_runs_to_termination():
    env = SwarmRecoveryEnv(shaping_weight=0.1)
    _, info = env.reset(seed=2, options={"scenario": "DA", "damage": 0.5})
    rng = np.random.default_rng(2)
    f_prev, steps, terminated = info["f"], 0, False
    while not terminated:
        _, reward, terminated, truncated, info = env.step(masked_random_action(env, rng))
        steps += 1
        assert not truncated and info["t"] == steps and info["rejected"] is None
        assert reward == pytest.approx((info["f"] - f_prev) / info["f0"] + 0.1 * info["r_t"])
        f_prev = info["f"]
    summary = info["aus"]
    assert steps == env.horizon == summary["steps"]
    assert 0.0 <= summary["R"] <= 1.0 and 0.0 <= summary["R_auc"] <= 1.0
    assert summary["counts"]["rejected"] == 0
    assert summary["counts"]["applied"] + summary["counts"]["noops"] == steps


def test_noop_episode_resilience_matches_its_trace():
    env = SwarmRecoveryEnv()
    _, info = env.reset(seed=3, options={"scenario": "SA", "damage": 0.25})
    trace, t_attack, terminated = [info["f"]], None, False
    while not terminated:
        _, _, terminated, _, info = env.step(0)
        trace.append(info["f"])
        if info["removed"] and t_attack is None:
            t_attack = info["t"]
    expected = metrics.resilience(trace, t_attack)
    assert info["aus"]["R"] == expected.R and info["aus"]["R_auc"] == expected.R_auc
    assert info["aus"]["counts"]["noops"] == env.horizon


def test_observation_round_trip_rebuilds_the_state():
    env = SwarmRecoveryEnv(include_metapaths=True)
    obs, info = env.reset(seed=4, options=MA50)
    assert obs["node_features"].shape == (185, N_FEATURES)
    rng = np.random.default_rng(4)
    for _ in range(20):
        restored = state_from_observation(env.topology, obs)
        live = env.episode.state
        assert restored.performance() == live.performance()
        for a, b in zip(restored.feasible_pairs(), live.feasible_pairs()):
            np.testing.assert_array_equal(a, b)
        for a, b in zip(restored.metapath_pairs(), info["metapath_pairs"]):
            np.testing.assert_array_equal(a, b)
        assert_same(observe(restored, env.horizon), obs)
        obs, _, _, _, info = env.step(masked_random_action(env, rng))


def test_state_from_observation_refuses_another_topology():
    env = SwarmRecoveryEnv()
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="do not match"):
        state_from_observation(generate(100, seed=0), obs)


@pytest.mark.parametrize("asynchronous", [False, True])
def test_vector_env_steps_and_returns_masks(asynchronous):
    envs = make_vec_env(2, asynchronous=asynchronous, seed=0, scenarios=("MA",))
    try:
        obs, _ = envs.reset()
        assert obs["node_features"].shape == (2, 185, N_FEATURES)
        rng = np.random.default_rng(0)
        for _ in range(3):
            masks = vec_action_masks(envs)
            assert masks.shape == (2, 1 + 185 * 185) and masks[:, 0].all()
            actions = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
            obs, rewards, terminated, truncated, infos = envs.step(actions)
            assert rewards.shape == (2,) and not truncated.any()
            assert infos["rejected"].tolist() == [None, None]
    finally:
        envs.close()


def test_vector_env_batches_episode_summaries_across_autoreset():
    envs = make_vec_env(2, seed=1, horizon=12)
    envs.reset()
    rng = np.random.default_rng(1)
    for _ in range(2 * 12 + 2):
        actions = np.array([rng.choice(np.flatnonzero(m)) for m in vec_action_masks(envs)])
        _, _, terminated, _, infos = envs.step(actions)
        if terminated.any():
            assert ((0 <= infos["aus"]["R"]) & (infos["aus"]["R"] <= 1))[terminated].all()
    envs.close()


def test_vector_env_seed_is_reproducible():
    first = [make_vec_env(2, seed=9).reset()[0] for _ in range(2)]
    assert_same(*first)


def test_too_many_nodes_for_a_flat_mask_is_refused():
    with pytest.raises(ValueError, match="feasible_pairs"):
        SwarmRecoveryEnv(n_nodes=2001)


def test_eval_seeds_are_disjoint_from_training():
    seeds = eval_seeds(50)
    assert seeds[0] == EVAL_SEED_START and len(seeds) == 50
    assert seeds.start >= TRAIN_SEEDS.stop
    with pytest.raises(ValueError):
        eval_seeds(5, start=10)
