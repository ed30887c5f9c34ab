"""Expert iteration: the rollout planner's episodes and labels as bags the student distils from."""

import dataclasses

import numpy as np
import pytest
import torch

from aus_msgs_py.bag import read_episodes
from aus_policy.agent import Agent
from aus_policy.config import METHODS
from aus_policy.baselines import Greedy
from aus_policy.distill import load_episode
from aus_policy.expert import labelled_episode
from aus_policy.ppo import sample_specs
from aus_policy.rollout import RolloutPlanner

torch.set_num_threads(1)
SMALL = {"dim": 16, "hidden": 16, "gru_hidden": 16}


@pytest.fixture(scope="module")
def encoder():
    torch.manual_seed(0)
    return Agent(dataclasses.replace(METHODS["teacher"], **SMALL)).eval()


@pytest.fixture(scope="module")
def spec():
    return sample_specs(np.random.default_rng(2), 1, nodes=60)[0]


def test_the_planners_own_episode_carries_its_choices(encoder, spec, tmp_path):
    planner = RolloutPlanner(candidates=3)
    log = labelled_episode(planner, planner, spec, 7, encoder)
    (record,) = read_episodes(log.write_into(tmp_path))
    assert record.complete and record.episode == 7 and len(record.teacher) == spec.horizon
    for step, action in zip(record.teacher, record.actions):
        assert abs(float(step.probs.sum()) - 1) < 1e-4 and step.policy == "rollout"
        chosen = 0 if action.is_noop else 1 + int(np.flatnonzero((step.pv == action.v[0]) & (step.pu == action.u[0]))[0])
        assert step.probs[chosen] == step.probs.max()  # the played action is a most likely one
        assert 1 <= np.count_nonzero(step.probs) <= 3 + 2  # the scored candidates only: K, the base's choice, the no-op
    replanner = RolloutPlanner(candidates=3)
    again = labelled_episode(replanner, replanner, spec, 7, encoder)
    assert again.run.trace == log.run.trace and [(a.v, a.u) for a in again.messages if hasattr(a, "latency_ns")] == [(a.v, a.u) for a in record.actions]


def test_dagger_labels_the_actors_states_and_the_student_reads_them(encoder, spec, tmp_path):
    """Greedy acts, the planner labels: the actions are Greedy's, the distributions the planner's on Greedy's states."""
    planner = RolloutPlanner(candidates=2)
    log = labelled_episode(Greedy(), planner, spec, 0, encoder)
    (record,) = read_episodes(log.write_into(tmp_path))
    greedy_alone = labelled_episode(Greedy(), RolloutPlanner(candidates=2), spec, 0, encoder)
    assert log.run.trace == greedy_alone.run.trace and record.summary.extra["policy"] == "greedy+rollout"
    student = Agent(dataclasses.replace(METHODS["student"], **SMALL))
    episode = load_episode(record, student)
    assert len(episode.teacher_probs) == spec.horizon and episode.teacher_codes.shape == (spec.horizon, 4 * 16)
