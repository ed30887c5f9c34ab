"""The env's options for standard libraries: candidate actions, the box observation, the
episode summary under info["aus"] (module docstring of aus_sim.env)."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from aus_policy.baselines import Greedy
from aus_policy.evaluate import Job, run_episode
from aus_sim.env import (
    ENV_ID,
    EPISODE_INFO_KEY,
    N_CANDIDATE_FEATURES,
    N_FEATURES,
    SwarmRecoveryEnv,
    box_layout,
    make_vec_env,
    observe,
    vec_action_masks,
)
from aus_sim.observation import features_of
from aus_sim.seeds import EVAL_SEED_START

MA50 = {"scenario": "MA", "damage": 0.5, "topology_seed": 3, "episode_seed": 7}


def greedy_index(env) -> int:
    """Greedy's action as a candidate index: candidate 1 when its gain is positive (module docstring)."""
    cand = env.candidates()
    return 1 if len(cand.pv) and cand.features[0, 2] > 0 else 0


@pytest.mark.parametrize(
    "kwargs", [{"actions": "candidates"}, {"observation": "box"}, {"observation": "box", "actions": "candidates"}]
)
def test_every_option_passes_the_gymnasium_checker(kwargs):
    env = gym.make(ENV_ID, **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)


def test_default_spaces_are_unchanged():
    env = SwarmRecoveryEnv()
    assert env.action_space == gym.spaces.Discrete(1 + 185 * 185)
    assert set(env.observation_space.spaces) == {
        "node_features",
        "node_type",
        "node_state",
        "capacity",
        "share",
        "failed_at",
        "edges",
        "edge_live",
        "t",
    }


def test_candidates_are_the_best_feasible_pairs_by_greedys_key():
    env = SwarmRecoveryEnv(actions="candidates", max_candidates=40)
    obs, info = env.reset(seed=0, options=MA50)
    rng = np.random.default_rng(0)
    truncated_seen = False
    for _ in range(20):
        cand = env.candidates()
        state = env.episode.state
        pv, pu = state.feasible_pairs()
        p = state.previews_of(pv, pu)
        keys = sorted(zip(-p.gain, -p.links, pv, pu))[:40]
        assert [(v, u) for _, _, v, u in keys] == list(zip(cand.pv.tolist(), cand.pu.tolist()))
        assert info["n_feasible"] == cand.n_feasible == len(pv)
        truncated_seen |= len(pv) > 40
        m = len(cand.pv)
        mask = env.action_masks()
        assert mask.shape == (41,) and mask[0] and mask[1 : 1 + m].all() and not mask[1 + m :].any()
        np.testing.assert_array_equal(obs["candidate_pairs"][:m], np.stack([cand.pv, cand.pu], 1))
        assert (obs["candidate_pairs"][m:] == -1).all() and (obs["candidate_features"][m:] == 0).all()
        x = obs["node_features"]
        rows = state.previews_of(cand.pv, cand.pu)
        np.testing.assert_array_equal(
            obs["candidate_features"][:m], np.concatenate([features_of(rows), x[cand.pv], x[cand.pu]], 1)
        )
        obs, _, _, _, info = env.step(int(rng.choice(np.flatnonzero(mask))))
        assert info["rejected"] is None
    assert truncated_seen


def test_greedy_as_candidate_one_gives_aus_evals_greedy_result():
    """B = 1 results do not change: Greedy played through candidate indices in the env equals
    aus-eval's Greedy on the same evaluation episode."""
    seed = EVAL_SEED_START + 2
    env = SwarmRecoveryEnv(actions="candidates", observation="box")
    env.reset(seed=0, options={"scenario": "MA", "damage": 0.5, "topology_seed": seed, "episode_seed": seed})
    greedy, done = Greedy(), False
    while not done:
        index = greedy_index(env)
        assert env.decode_action(index) == greedy.act(env.episode.state)
        _, _, done, _, info = env.step(index)
    row = run_episode(Job("greedy", "MA", 0.5, seed, 50, 185))
    assert info[EPISODE_INFO_KEY]["R"] == row["R"] and list(env.episode.trace) == row["trace"]


def test_an_empty_candidate_slot_is_rejected_counted_and_not_applied():
    env = SwarmRecoveryEnv(actions="candidates", max_candidates=8, scenarios=("DA",), damages=(0.25,))
    env.reset(seed=1)
    assert len(env.candidates().pv) < 8  # nothing failed yet
    before = env.episode.state.copy()
    _, _, _, _, info = env.step(8)
    assert not info["applied"] and "empty slot" in info["rejected"] and info["counts"]["rejected"] == 1
    before.t += 1
    before.fail(info["removed"])
    np.testing.assert_array_equal(env.episode.state.src, before.src)
    np.testing.assert_array_equal(env.episode.state.state, before.state)
    with pytest.raises(ValueError, match="outside"):
        env.step(9)


def test_candidates_with_a_budget_index_the_steps_own_list():
    env = SwarmRecoveryEnv(actions="candidates", budget=3)
    env.reset(seed=2, options=MA50)
    while len({int(v) for v in env.candidates().pv}) < 2:
        env.step(np.zeros(3, np.int64))
    assert env.action_space == gym.spaces.MultiDiscrete([1 + 64] * 3)
    cand = env.candidates()
    other = 1 + int(np.flatnonzero(cand.pv != cand.pv[0])[0])
    expected = [(int(cand.pv[0]), int(cand.pu[0])), (int(cand.pv[other - 1]), int(cand.pu[other - 1]))]
    assert env.decode_actions(np.array([1, other, 0])) == [*expected, None]
    _, _, _, _, info = env.step(np.array([1, other, 0]))
    assert [a for a, _ in info["outcomes"]] == [True, True]


def test_candidate_actions_lift_the_flat_size_limit():
    env = SwarmRecoveryEnv(n_nodes=2001, actions="candidates", horizon=3, scenarios=("MA",), damages=(0.25,))
    env.reset(seed=0)
    for _ in range(3):
        _, _, done, _, info = env.step(1 if env.action_masks()[1] else 0)
    assert done and EPISODE_INFO_KEY in info


def test_box_observation_splits_into_the_dict_views():
    env = SwarmRecoveryEnv(observation="box", actions="candidates", max_candidates=16)
    twin = SwarmRecoveryEnv(actions="candidates", max_candidates=16)
    obs, _ = env.reset(seed=3, options=MA50)
    twin_obs, _ = twin.reset(seed=3, options=MA50)
    layout = box_layout(185, 16)
    assert env.observation_space.shape == (layout.size,) == (185 * N_FEATURES + 1 + 16 * N_CANDIDATE_FEATURES,)
    for step in range(12):
        assert env.observation_space.contains(obs)
        parts = layout.split(obs)
        np.testing.assert_array_equal(parts["node_features"], twin_obs["node_features"])
        np.testing.assert_array_equal(parts["candidate_features"], twin_obs["candidate_features"])
        assert parts["time"][0] == pytest.approx(step / env.horizon)
        batched = layout.split(np.stack([obs, obs]))
        assert batched["candidate_features"].shape == (2, 16, N_CANDIDATE_FEATURES)
        action = greedy_index(env)
        obs, _, _, _, _ = env.step(action)
        twin_obs, _, _, _, _ = twin.step(action)
    flat = SwarmRecoveryEnv(observation="box")
    assert flat.observation_space.shape == (185 * N_FEATURES + 1,) and "candidate_features" not in flat.box_layout.parts


def test_the_episode_summary_is_under_aus_and_episode_is_left_free():
    env = SwarmRecoveryEnv(horizon=5)
    env.reset(seed=4)
    for _ in range(5):
        _, _, done, _, info = env.step(0)
        assert "episode" not in info
    assert done and info[EPISODE_INFO_KEY]["steps"] == 5 and 0 <= info[EPISODE_INFO_KEY]["R"] <= 1


def test_gymnasiums_episode_statistics_wrapper_keeps_both():
    env = gym.wrappers.RecordEpisodeStatistics(SwarmRecoveryEnv(horizon=5))
    env.reset(seed=5)
    for _ in range(5):
        _, _, done, _, info = env.step(0)
    assert done and info["episode"]["l"] == 5 and info[EPISODE_INFO_KEY]["steps"] == 5


def test_vector_env_masks_with_candidates():
    envs = make_vec_env(2, seed=0, actions="candidates", max_candidates=32, scenarios=("MA",))
    try:
        obs, _ = envs.reset()
        assert obs["candidate_features"].shape == (2, 32, N_CANDIDATE_FEATURES)
        for _ in range(3):
            masks = vec_action_masks(envs)
            assert masks.shape == (2, 33) and masks[:, 0].all()
            envs.step(masks.sum(1) - 1)  # each env's last filled slot (0: the no-op)
    finally:
        envs.close()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"observation": "graph"}, "observation must be one of 'dict', 'box'"),
        ({"actions": "pairs"}, "actions must be one of 'flat', 'candidates'"),
        ({"actions": "candidates", "max_candidates": 0}, "max_candidates must be a positive integer"),
        ({"actions": "candidates", "max_candidates": 2.5}, "max_candidates must be a positive integer"),
    ],
)
def test_bad_options_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SwarmRecoveryEnv(**kwargs)


def test_flat_only_helpers_say_so():
    env = SwarmRecoveryEnv(actions="candidates")
    with pytest.raises(ValueError, match="flat actions"):
        env.encode_action(0, 1)
    with pytest.raises(ValueError, match="reset"):
        SwarmRecoveryEnv().candidates()
    obs, _ = env.reset(seed=0)
    assert observe(env.episode.state, env.horizon).keys() < obs.keys()
