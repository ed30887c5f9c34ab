"""Expert iteration: the rollout planner's episodes and labels as bags the student distils from."""

import dataclasses

import numpy as np
import pytest
import torch

from aus_msgs_py.bag import read_episodes
from aus_policy.agent import Agent, with_rerank
from aus_policy.baselines import Greedy, TwoStepGreedy, greedy_order, lookahead, next_step_features
from aus_policy.config import METHODS
from aus_policy.distill import load_episode
from aus_policy.episode_log import EpisodeError
from aus_policy.expert import labelled_episode
from aus_policy.learned_policy import LearnedPolicy
from aus_policy.rollout import RolloutPlanner
from aus_policy.training_data import sample_specs
from aus_sim.episode import Episode
from aus_sim.observation import GAIN_FEATURE, N_PAIR_FEATURES, observe
from aus_sim.snapshot import state_of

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
        chosen = (
            0 if action.is_noop else 1 + int(np.flatnonzero((step.pv == action.v[0]) & (step.pu == action.u[0]))[0])
        )
        assert step.probs[chosen] == step.probs.max()  # the played action is a most likely one
        assert 1 <= np.count_nonzero(step.probs) <= 3 + 2  # the scored candidates only: K, the base's choice, the no-op
    replanner = RolloutPlanner(candidates=3)
    again = labelled_episode(replanner, replanner, spec, 7, encoder)
    assert again.run.trace == log.run.trace and [(a.v, a.u) for a in again.messages if hasattr(a, "latency_ns")] == [
        (a.v, a.u) for a in record.actions
    ]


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


def greedy_top(state, k):
    looked = lookahead(state)
    return {(int(looked.pv[i]), int(looked.pu[i])) for i in greedy_order(looked, k)}


def test_a_reranking_student_distils_the_planners_options_only(encoder, spec, tmp_path):
    """With rerank = K the student's candidates at a state are Greedy's top K pairs (best
    first) and the no-op: the planner's options, the teacher's mass renormalised over them."""
    planner = RolloutPlanner(candidates=3)
    (record,) = read_episodes(labelled_episode(planner, planner, spec, 0, encoder).write_into(tmp_path))
    student = with_rerank(Agent(dataclasses.replace(METHODS["student"], **SMALL)), 3)
    episode = load_episode(record, student)
    for step, (obs, probs, teacher) in enumerate(zip(episode.observations, episode.teacher_probs, record.teacher)):
        state = state_of(next(g for g in record.graphs if g.step == step))
        assert set(zip(obs.pv.tolist(), obs.pu.tolist())) == greedy_top(state, 3) and len(probs) == obs.n_pairs + 1
        full = observe(state, spec.horizon, student.config)
        rows = [int(np.flatnonzero((full.pv == v) & (full.pu == u))[0]) for v, u in zip(obs.pv, obs.pu)]
        assert np.array_equal(
            obs.features[:, :N_PAIR_FEATURES], full.features[rows]
        )  # the same previews, in Greedy's order
        looked = lookahead(state)
        assert np.array_equal(
            obs.features[:, N_PAIR_FEATURES:], next_step_features(state, looked, greedy_order(looked, 3))
        )
        assert np.allclose(
            probs,
            np.concatenate([teacher.probs[:1], teacher.probs[1:][rows]])
            / (teacher.probs[0] + teacher.probs[1:][rows].sum()),
        )
    too_few = with_rerank(Agent(dataclasses.replace(METHODS["student"], **SMALL)), 1)
    with pytest.raises(EpisodeError, match="rerank >= its K"):  # some state where the planner prefers Greedy's second
        for k in range(1, 20):
            spec_k = sample_specs(np.random.default_rng(k), 1, nodes=60)[0]
            (record_k,) = read_episodes(
                labelled_episode(
                    RolloutPlanner(candidates=3), RolloutPlanner(candidates=3), spec_k, k, encoder
                ).write_into(tmp_path / str(k))
            )
            load_episode(record_k, too_few)


def test_a_reranking_student_clones_greedy2s_own_action_among_greedys_top_k(encoder, tmp_path):
    """Without /aus/teacher a reranking student clones each step's action itself, not every pair of the same preview:
    greedy2 breaks Greedy's ties by the next step, which the student's next-step features can tell apart."""
    spec = sample_specs(np.random.default_rng(4), 1, nodes=60)[
        0
    ]  # an MA-75 episode in which greedy2 departs from Greedy
    log = labelled_episode(TwoStepGreedy(), RolloutPlanner(candidates=1), spec, 0, encoder)
    (record,) = read_episodes(log.write_into(tmp_path))
    demonstrations = dataclasses.replace(record, teacher=[])  # greedy2's own bag, as record_demos.py writes it
    student = with_rerank(Agent(dataclasses.replace(METHODS["student"], **SMALL)), TwoStepGreedy.TOP_K)
    episode = load_episode(demonstrations, student, encoder)
    departures = 0
    for step, (obs, probs, action) in enumerate(zip(episode.observations, episode.teacher_probs, record.actions)):
        state = state_of(next(g for g in record.graphs if g.step == step))
        assert (
            set(zip(obs.pv.tolist(), obs.pu.tolist())) == greedy_top(state, TwoStepGreedy.TOP_K)
            and np.count_nonzero(probs) == 1
        )
        played = 0 if action.is_noop else 1 + int(np.flatnonzero((obs.pv == action.v[0]) & (obs.pu == action.u[0]))[0])
        assert probs[played] == 1.0
        departures += played not in (0, 1)  # not Greedy's top pair (listed first)
    assert departures > 0
    with pytest.raises(EpisodeError, match="rerank >= its K"):  # greedy2 chose Greedy's second (or later) somewhere
        load_episode(demonstrations, with_rerank(Agent(dataclasses.replace(METHODS["student"], **SMALL)), 1), encoder)
    with pytest.raises(EpisodeError, match="give an encoder"):
        load_episode(demonstrations, student)


def test_a_reranking_student_acts_among_greedys_top_k_at_every_state_and_budget(spec):
    """Every choice, the later ones of a budget too, is one of Greedy's top K on the state the
    earlier ones left (or the no-op); the shortlist student's pair head is kept."""
    shortlist = Agent(dataclasses.replace(METHODS["student"], **SMALL))
    student = with_rerank(shortlist, 2)
    assert student.config.head == "joint" and student.nodes is None
    for key, value in student.state_dict().items():  # kept; the next-step feature columns start at 0
        old = shortlist.state_dict().get(key)
        assert key == "greedy_bias" or (
            torch.equal(value[..., : old.shape[-1]], old) and not value[..., old.shape[-1] :].any()
        )
    policy = LearnedPolicy(student)
    for budget in (1, 3):
        run = Episode(dataclasses.replace(spec, budget=budget))
        policy.reset(run.spec)
        acted = 0
        while not run.done:
            chosen = policy.act_list(run.state, budget)
            virtual = run.state.copy()
            for action in chosen:
                assert action in greedy_top(virtual, 2)
                virtual.apply(*action)
            acted += len(chosen)
            assert all(o.applied for o in run.step(chosen).outcomes)
        assert acted > 0
    with pytest.raises(ValueError, match="joint head"):
        dataclasses.replace(METHODS["student"], rerank=2)


def test_the_greedy_bias_goes_to_greedys_own_action_and_a_large_one_is_greedy(spec):
    student = with_rerank(Agent(dataclasses.replace(METHODS["student"], **SMALL)), 3)
    # graph 0: its first pair gains; graph 1: no pair; graph 2: its first does not
    gains = torch.tensor([1.0, 0.0, 2.0, 0.0, -1.0, 1.0])
    features = torch.zeros(6, 6)
    features[:, GAIN_FEATURE] = gains
    noop, logits = student.with_greedy_bias(
        torch.zeros(3), torch.zeros(6), features, torch.tensor([0, 0, 0, 2, 2, 2]), torch.tensor([0, 3, 3])
    )
    bias = float(student.greedy_bias.detach())
    assert noop.tolist() == [0.0, bias, bias] and logits.tolist() == [bias, 0, 0, 0, 0, 0]
    with torch.no_grad():
        student.greedy_bias.fill_(1e4)
    assert played(LearnedPolicy(student), spec) == played(Greedy(), spec)


def played(policy, spec) -> list:
    run = Episode(spec)
    policy.reset(spec)
    actions = []
    while not run.done:
        actions.append(policy.act(run.state))
        run.step(actions[-1])
    return actions


def test_next_step_features_are_greedys_lookahead_on_the_state_each_action_leaves(spec):
    run = Episode(spec)
    while run.t < 4:
        run.step(Greedy().act(run.state))
    state, looked = run.state, lookahead(run.state)
    rows = greedy_order(looked, 5)
    features = next_step_features(state, looked, rows)
    gaining_now = np.sum(looked.gain > 0)
    for row, (best, lost) in zip(rows, features):
        after = state.copy()
        after.apply(int(looked.pv[row]), int(looked.pu[row]))
        gain = lookahead(after).gain
        top = gain.max() if len(gain) else 0.0
        gone = gaining_now - (looked.gain[row] > 0) - np.sum(gain > 0)  # gaining actions lost besides this one
        assert best == pytest.approx(np.sign(top) * np.log1p(abs(top))) and lost == pytest.approx(
            np.sign(gone) * np.log1p(abs(gone))
        )
    assert all(np.array_equal(a, b) for a, b in zip(looked, lookahead(state)))  # left as it was
