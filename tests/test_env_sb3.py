"""Stable-Baselines3 and sb3-contrib take the env as it is (optional libraries: skipped
without them; `pip install -r requirements-examples.txt`)."""

import warnings

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("sb3_contrib")

from sb3_contrib import MaskablePPO
from sb3_contrib.common.maskable.utils import get_action_masks
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

from aus_sim.env import EPISODE_INFO_KEY, SwarmRecoveryEnv, make_vec_env

CANDIDATES = {"actions": "candidates", "max_candidates": 16, "horizon": 8}
QUIET = Logger(None, [])  # SB3 writes nothing, and leaves no SB3-<time> folder in /tmp


@pytest.mark.parametrize("kwargs", [{"observation": "box"}, {"observation": "box", **CANDIDATES}])
def test_sb3s_env_checker_passes_the_box_observation_without_a_warning(kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(SwarmRecoveryEnv(**kwargs), warn=True)


@pytest.mark.parametrize("kwargs", [{}, CANDIDATES])
def test_sb3s_env_checker_passes_the_dict_observation_with_shape_advice_only(kwargs):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(SwarmRecoveryEnv(**kwargs), warn=True)
    assert caught and all("unconventional shape" in str(w.message) for w in caught)


@pytest.mark.parametrize("vec_env_cls", [DummyVecEnv, SubprocVecEnv])
def test_sb3s_vector_envs_play_the_same_episodes_as_make_vec_env(vec_env_cls):
    """SB3's make_vec_env(seed=s) seeds env i with s + i, as aus_sim.env.make_vec_env does."""
    ours = make_vec_env(2, seed=5, **CANDIDATES)
    theirs = sb3_make_vec_env(SwarmRecoveryEnv, n_envs=2, seed=5, env_kwargs=CANDIDATES, vec_env_cls=vec_env_cls)
    try:
        obs_ours, _ = ours.reset()
        obs_theirs = theirs.reset()
        for _ in range(CANDIDATES["horizon"]):
            masks = get_action_masks(theirs)
            np.testing.assert_array_equal(masks, np.stack(ours.call("action_masks")))
            np.testing.assert_array_equal(obs_theirs["candidate_features"], obs_ours["candidate_features"])
            actions = masks.sum(1) - 1  # each env's last filled slot (0: the no-op)
            obs_ours, _, _, _, info_ours = ours.step(actions)
            obs_theirs, _, dones, infos = theirs.step(actions)
        assert dones.all()
        for k, info in enumerate(infos):
            assert info["episode"]["l"] == CANDIDATES["horizon"]  # SB3's Monitor
            assert info[EPISODE_INFO_KEY]["R"] == info_ours[EPISODE_INFO_KEY]["R"][k]
    finally:
        ours.close()
        theirs.close()


def test_maskable_ppo_learns_through_vecnormalize_on_the_box_observation():
    venv = VecNormalize(
        sb3_make_vec_env(SwarmRecoveryEnv, n_envs=2, seed=0, env_kwargs={"observation": "box", **CANDIDATES})
    )
    model = MaskablePPO(
        "MlpPolicy", venv, n_steps=8, batch_size=16, n_epochs=1, seed=0, policy_kwargs={"net_arch": [16]}
    )
    model.set_logger(QUIET)
    model.learn(32)
    assert len(model.ep_info_buffer) >= 2 and all("r" in e for e in model.ep_info_buffer)  # SB3's own summary, intact
    venv.close()


def test_maskable_ppo_takes_the_dict_observation():
    venv = sb3_make_vec_env(SwarmRecoveryEnv, n_envs=1, seed=1, env_kwargs=CANDIDATES)
    model = MaskablePPO(
        "MultiInputPolicy", venv, n_steps=8, batch_size=8, n_epochs=1, seed=1, policy_kwargs={"net_arch": [16]}
    )
    model.set_logger(QUIET)
    model.learn(16)
    obs = venv.reset()
    action, _ = model.predict(obs, action_masks=get_action_masks(venv), deterministic=True)
    assert get_action_masks(venv)[0, action[0]]
    venv.close()
