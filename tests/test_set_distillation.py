"""Distilling action lists (SPEC 2.7, issue 16): episodes at several sizes and budgets, and
behaviour cloning of every choice of a demonstrator's lists, the later choices on the
states the earlier ones left."""

import dataclasses

import numpy as np
import pytest
import torch

from aus_msgs_py.bag import read_episodes
from aus_policy.agent import Agent
from aus_policy.baselines import Greedy
from aus_policy.config import METHODS
from aus_policy.distill import DistillConfig, EpisodeError, TeacherCode, distillation_loss, load_episode
from aus_policy.episode_log import play_episode
from aus_policy.learned_policy import LearnedPolicy
from aus_policy.training_data import sample_specs, validation_specs
from aus_sim.budget import auto_budget
from aus_sim.episode import EpisodeSpec
from aus_sim.snapshot import state_of
from aus_sim.topology import generate

torch.set_num_threads(1)

SMALL = {"dim": 16, "hidden": 16, "gru_hidden": 16}
BUDGET = 3


def make_agent(method: str, seed: int = 0) -> Agent:
    torch.manual_seed(seed)
    return Agent(dataclasses.replace(METHODS[method], **SMALL)).eval()


@pytest.fixture(scope="module")
def encoder():
    return make_agent("teacher")


@pytest.fixture(scope="module")
def greedy_records(tmp_path_factory):
    """Greedy-B's episodes (B = 3) at two sizes, written as bags and read back."""
    folder = tmp_path_factory.mktemp("greedy-b")
    specs = [EpisodeSpec(generate(n, seed), "MA", 0.5, seed, budget=BUDGET) for n, seed in ((60, 11), (90, 12))]
    paths = [play_episode(Greedy(), spec, k).write_into(folder) for k, spec in enumerate(specs)]
    return [read_episodes(path)[0] for path in paths]


def test_episodes_of_several_sizes_take_the_budget_of_their_size():
    specs = sample_specs(np.random.default_rng(0), 40, [60, 90, 200], budget="auto")
    sizes = [s.topology.n_nodes for s in specs]
    assert set(sizes) == {60, 90, 200}
    assert all(s.budget == auto_budget(s.topology.n_nodes) for s in specs) and {s.budget for s in specs} == {1, 2}
    one, listed = (
        sample_specs(np.random.default_rng(5), 6, 60),
        sample_specs(np.random.default_rng(5), 6, [60]),
    )  # one size draws no size
    assert [(s.seed, s.scenario, s.damage, s.budget) for s in one] == [
        (s.seed, s.scenario, s.damage, s.budget) for s in listed
    ]
    validation = validation_specs([60, 90], 1, budget=2)
    assert (
        len(validation) == 24
        and {s.topology.n_nodes for s in validation} == {60, 90}
        and {s.budget for s in validation} == {2}
    )


def test_a_demonstrators_lists_become_one_target_per_choice(greedy_records, encoder):
    student = make_agent("student")
    for record in greedy_records:
        episode = load_episode(record, student, encoder)
        graphs = {g.step: g for g in record.graphs}
        lists = {a.step: a.actions for a in record.actions}
        assert any(len(actions) > 1 for actions in lists.values())  # the budget was used
        expected_later = 0
        for step, (obs, probs) in enumerate(zip(episode.observations, episode.teacher_probs)):
            actions = lists[step + 1]
            assert probs.sum() == pytest.approx(1.0)
            if not actions:
                assert probs[0] == 1.0
                continue
            hit = np.flatnonzero((obs.pv == actions[0][0]) & (obs.pu == actions[0][1]))[0]
            assert probs[hit + 1] == probs.max() > 0 and probs[0] == 0
            expected_later += min(len(actions) + 1, BUDGET) - 1
        assert len(episode.later) == expected_later and episode.teacher_codes.shape[0] == len(episode.observations)
        by_step: dict[int, list] = {}
        for choice in episode.later:
            by_step.setdefault(choice.step, []).append(choice)
        for (
            step,
            choices,
        ) in by_step.items():  # each on the state its step's earlier actions left, rebuilt here independently
            actions, virtual = lists[step + 1], state_of(graphs[step])
            for k, choice in enumerate(choices, start=1):
                assert virtual.apply(*actions[k - 1]).applied
                pv, pu = virtual.feasible_pairs()
                assert np.array_equal(choice.obs.pv, pv) and np.array_equal(choice.obs.pu, pu)
                assert (
                    choice.obs.x is episode.observations[step].x
                )  # the step's encoder inputs: its embeddings are reused
                if k < len(actions):
                    hit = np.flatnonzero((pv == actions[k][0]) & (pu == actions[k][1]))[0]
                    assert choice.probs[hit + 1] == choice.probs.max() > 0
                else:
                    assert choice.probs[0] == 1.0  # Greedy-B stopped before its budget: the no-op


def test_a_bag_without_teacher_outputs_needs_an_encoder(greedy_records):
    with pytest.raises(EpisodeError, match="behaviour cloning only"):
        load_episode(greedy_records[0], make_agent("student"))


def test_a_student_cloning_its_own_lists_agrees_with_them_on_every_choice(tmp_path, encoder):
    """The training rollout scores each later choice as `act_list` decides it (the step's
    embeddings and GRU code, the pairs and previews of the state the earlier choices left), so
    a network distilled from its own lists already agrees with every choice."""
    agent = make_agent("student-joint", seed=1)
    spec = EpisodeSpec(generate(90, 13), "MA", 0.5, 13, budget=BUDGET)
    path = play_episode(LearnedPolicy(agent), spec, 0).write_into(tmp_path)
    episode = load_episode(read_episodes(path)[0], agent, encoder)
    assert len(episode.later) > 5
    with torch.no_grad():
        _, stats = distillation_loss(
            agent, TeacherCode(episode.teacher_codes.shape[1], 16), [episode], DistillConfig(lambda_pac=0.0)
        )
    assert stats["agreement"] == 1.0
