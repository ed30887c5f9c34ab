"""Learning: GAE, candidate indices, collecting (and recording) episodes, the PPO update,
behaviour cloning, and distillation from recorded bags (episodes, loss, buffer)."""

import copy
import dataclasses

import numpy as np
import pytest
import torch

from aus_msgs_py.bag import read_episodes, write_episode
from aus_msgs_py.messages import ActionList, TeacherStep
from aus_policy.agent import Agent
from aus_policy.batching import collate
from aus_policy.config import METHODS
from aus_policy.distill import (
    DistillConfig,
    EpisodeBuffer,
    EpisodeError,
    StudentEpisode,
    TeacherCode,
    bag_episodes,
    distillation_loss,
    load_episode,
    shortlist_recall,
    support_nll,
)
from aus_policy.distributions import ActionLogProbs
from aus_policy.episode_log import play_episode
from aus_policy.ppo import PPOConfig, behaviour_cloning, collect, gae, ppo_update, reconstruction_term
from aus_policy.registry import make_policy
from aus_policy.training_data import action_index, bag_demonstrations, demonstrations, sample_specs
from aus_sim.env import DEFAULT_SHAPING_WEIGHT
from aus_sim.episode import Episode
from aus_sim.metapaths import METAPATHS
from aus_sim.observation import observe

torch.set_num_threads(1)  # the machine's cores are shared: one thread is also the fastest here

SMALL = {"dim": 16, "hidden": 16, "gru_hidden": 16}
K = len(METAPATHS)


def small(method: str):
    return dataclasses.replace(METHODS[method], **SMALL)


def make_agent(method: str, seed: int = 0) -> Agent:
    torch.manual_seed(seed)
    return Agent(small(method))


def parameters(agent) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in agent.state_dict().items()}


@pytest.fixture(scope="module")
def specs():
    return sample_specs(np.random.default_rng(0), 2, nodes=60)


@pytest.fixture(scope="module")
def teacher():
    return make_agent("teacher")


@pytest.fixture(scope="module")
def recorded(teacher, specs, tmp_path_factory):
    """Two teacher episodes collected with record=True, each written as a bag under one folder."""
    trajectories = collect(teacher, specs, torch.Generator().manual_seed(0), record=True)
    folder = tmp_path_factory.mktemp("bags")
    paths = [traj.log.write(folder / f"episode{k}") for k, traj in enumerate(trajectories)]
    return trajectories, folder, paths


@pytest.fixture(scope="module")
def student():
    return make_agent("student")


# ----- GAE and candidate indices ---------------------------------------------------------------
def test_gae_by_hand():
    rewards, values = np.array([1.0, 0.0, 2.0]), np.array([0.5, 0.2, 0.1])
    gamma, lam = 0.9, 0.8
    delta = [1.0 + 0.9 * 0.2 - 0.5, 0.0 + 0.9 * 0.1 - 0.2, 2.0 - 0.1]  # the last step has no successor
    a2 = delta[2]
    a1 = delta[1] + gamma * lam * a2
    a0 = delta[0] + gamma * lam * a1
    advantages, returns = gae(rewards, values, gamma, lam)
    np.testing.assert_allclose(advantages, [a0, a1, a2], rtol=1e-6)
    np.testing.assert_allclose(advantages, [1.58576, 1.258, 1.9], rtol=1e-5)
    np.testing.assert_allclose(returns, np.array([a0, a1, a2]) + values, rtol=1e-6)
    # lambda = 1 and zero values: the discounted returns
    _, discounted = gae(rewards, np.zeros(3), gamma, 1.0)
    np.testing.assert_allclose(discounted, [1.0 + 0.81 * 2.0, 0.9 * 2.0, 2.0], rtol=1e-6)


def test_action_index(specs):
    run = Episode(specs[0])
    while len(run.state.feasible_pairs()[0]) < 3:
        run.step(None)
    obs = observe(run.state, specs[0].horizon, small("teacher"))
    assert action_index(obs, None) == 0
    for i in (0, 1, obs.n_pairs - 1):
        assert action_index(obs, (int(obs.pv[i]), int(obs.pu[i]))) == i + 1
    feasible = set(zip(obs.pv.tolist(), obs.pu.tolist()))
    v = int(obs.pv[0])
    infeasible = next((v, u) for u in range(len(obs.x)) if (v, u) not in feasible)
    with pytest.raises(KeyError, match="not a feasible pair"):
        action_index(obs, infeasible)
    with pytest.raises(KeyError):
        action_index(obs, (len(obs.x) - 1, len(obs.x) - 1))  # past the last pair


# ----- collect and the recorded bags ----------------------------------------------------------
def test_collect_returns_whole_trajectories(recorded, specs):
    trajectories, _, _ = recorded
    assert len(trajectories) == 2
    for traj, spec in zip(trajectories, specs):
        horizon = spec.horizon
        assert traj.spec is spec
        for name in ("observations", "actions", "log_probs", "values", "rewards"):
            assert len(getattr(traj, name)) == horizon, name
        assert all(0 <= a <= obs.n_pairs for a, obs in zip(traj.actions, traj.observations))
        assert np.isfinite(traj.rewards).all() and np.isfinite(traj.values).all()
        assert all(lp <= 1e-6 for lp in traj.log_probs) and np.isfinite(traj.log_probs).all()
        assert np.isfinite(traj.R) and np.isfinite(traj.R_auc) and 0 <= traj.R <= 1.0 + 1e-9
        assert sum(a != 0 for a in traj.actions) > 0


def test_recorded_bags_read_back_with_the_teacher_outputs(recorded):
    trajectories, _, paths = recorded
    for k, (traj, path) in enumerate(zip(trajectories, paths)):
        horizon = traj.spec.horizon
        (record,) = read_episodes(path)
        assert record.complete and record.episode == k
        assert [g.step for g in record.graphs] == list(range(horizon + 1))
        assert [t.step for t in record.teacher] == list(range(1, horizon + 1))
        assert [a.step for a in record.actions] == list(range(1, horizon + 1))
        assert record.summary.R == pytest.approx(traj.R)
        for t, (step, action, obs) in enumerate(zip(record.teacher, record.actions, traj.observations)):
            assert step.probs.sum() == pytest.approx(1.0, abs=1e-5)
            assert np.array_equal(step.pv, obs.pv) and np.array_equal(step.pu, obs.pu)
            assert step.path_embeddings.shape == (K, 16) and 0 <= step.active_path < K
            assert step.value == pytest.approx(traj.values[t], abs=1e-5)
            if action.is_noop:
                index = 0
            else:
                v, u = action.as_action()
                (hits,) = np.nonzero((step.pv == v) & (step.pu == u))
                assert len(hits) == 1
                index = int(hits[0]) + 1
            assert index == traj.actions[t]
            assert step.probs[index] > 0
            assert step.probs[index] == pytest.approx(np.exp(traj.log_probs[t]), rel=1e-4, abs=1e-6)


def test_rewards_telescope_to_the_change_in_f_plus_the_shaping(recorded):
    trajectories, _, paths = recorded
    for traj, path in zip(trajectories, paths):
        (record,) = read_episodes(path)
        f0, f_end = record.metrics[0].f0, record.metrics[-1].f
        shaping = DEFAULT_SHAPING_WEIGHT * sum(m.r_t for m in record.metrics)
        assert sum(traj.rewards) == pytest.approx((f_end - f0) / f0 + shaping, abs=1e-6)


# ----- PPO ------------------------------------------------------------------------------------
def updated(teacher, trajectories, seed=0, config=PPOConfig(update_epochs=2, minibatch_states=50)):  # noqa: B008 (frozen)
    agent = copy.deepcopy(teacher)
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-3)
    stats = ppo_update(agent, optimizer, trajectories, config, np.random.default_rng(seed))
    return agent, stats


def test_ppo_update_changes_the_parameters_and_reports_finite_statistics(teacher, recorded):
    trajectories, _, _ = recorded
    before = parameters(teacher)
    agent, stats = updated(teacher, trajectories)
    assert set(stats) >= {
        "policy_loss",
        "value_loss",
        "entropy",
        "approx_kl",
        "clip_fraction",
        "explained_variance",
        "epochs",
    }
    for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction"):
        assert np.isfinite(stats[key]), key
    assert stats["entropy"] > 0 and stats["value_loss"] >= 0 and 0 <= stats["clip_fraction"] <= 1
    returns = np.concatenate([gae(np.array(t.rewards), np.array(t.values), 0.99, 0.95)[1] for t in trajectories])
    assert np.isfinite(stats["explained_variance"]) or np.var(returns) == 0
    assert 1 <= stats["epochs"] <= 2
    after = parameters(agent)
    assert any(not torch.equal(before[k], after[k]) for k in before)
    assert all(torch.isfinite(v).all() for v in after.values())
    assert all(
        torch.equal(before[k], v) for k, v in parameters(teacher).items()
    )  # the copy was updated, not the original


def test_reconstruction_term_trains_the_encoder(teacher, recorded):
    """With reconstruction_coef > 0 the update also minimises MGE's contrastive reconstruction
    loss: the encoder moves differently than without it; a GCN encoder has no such term."""
    trajectories = recorded[0]
    without, with_term = (
        updated(teacher, trajectories, config=PPOConfig(update_epochs=1, reconstruction_coef=c))[0].state_dict()
        for c in (0.0, 1.0)
    )
    assert any(not torch.equal(without[k], with_term[k]) for k in without if k.startswith("encoder."))
    agent = make_agent("wo-mge")
    batch = collate([observe(Episode(t.spec).state, t.spec.horizon, agent.config) for t in trajectories])
    term = reconstruction_term(
        agent, batch, agent(batch)[2], PPOConfig(reconstruction_coef=1.0), torch.Generator().manual_seed(0)
    )
    assert term.item() == 0.0


def test_ppo_update_is_deterministic(teacher, recorded):
    trajectories, _, _ = recorded
    first, stats_first = updated(teacher, trajectories, seed=1)
    second, stats_second = updated(teacher, trajectories, seed=1)
    assert stats_first == stats_second
    a, b = parameters(first), parameters(second)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_collect_is_deterministic_by_generator(teacher, specs, recorded):
    trajectories, _, _ = recorded
    again = collect(teacher, specs, torch.Generator().manual_seed(0))
    assert [t.actions for t in again] == [t.actions for t in trajectories]
    assert all(t.log is None for t in again)


# ----- behaviour cloning ----------------------------------------------------------------------
def accuracy(agent, trajectories) -> float:
    observations = [obs for t in trajectories for obs in t.observations]
    actions = torch.tensor([a for t in trajectories for a in t.actions])
    with torch.no_grad():
        dist, _, _ = agent(collate(observations))
    return float((dist.mode() == actions).float().mean())


def test_behaviour_cloning_fits_greedy(specs):
    agent = make_agent("teacher", seed=2)
    demos = demonstrations(make_policy("greedy"), specs, agent)
    assert [len(t.observations) for t in demos] == [s.horizon for s in specs]
    assert all(0 <= a <= obs.n_pairs for t in demos for a, obs in zip(t.actions, t.observations))
    assert sum(a != 0 for t in demos for a in t.actions) > 0  # Greedy repairs something
    before = accuracy(agent.eval(), demos)
    optimizer = torch.optim.Adam(agent.parameters(), lr=3e-3)
    passes = []
    stats = behaviour_cloning(agent, optimizer, demos, 20, PPOConfig(minibatch_states=50), np.random.default_rng(0),
                              on_epoch=lambda epoch, epoch_stats: passes.append((epoch, epoch_stats)))  # fmt: skip
    after = accuracy(agent.eval(), demos)
    assert np.isfinite(stats["loss"]) and 0 <= stats["accuracy"] <= 1
    assert [epoch for epoch, _ in passes] == list(range(1, 21)) and passes[-1][1] == stats  # progress after every pass
    print(f"behaviour cloning accuracy {before:.3f} -> {after:.3f}")
    assert after > before, (before, after)


# ----- distillation: episodes from bags -------------------------------------------------------
def test_load_episode_rebuilds_the_students_view(recorded, student, teacher):
    trajectories, _, paths = recorded
    (record,) = read_episodes(paths[0])
    episode = load_episode(record, student)
    horizon = trajectories[0].spec.horizon
    assert len(episode.observations) == horizon == len(episode.teacher_probs)
    assert episode.R == pytest.approx(trajectories[0].R) and str(paths[0]) in episode.source
    assert episode.teacher_codes.shape == (horizon, K * 16)
    for t, (obs, probs, teacher_obs) in enumerate(
        zip(episode.observations, episode.teacher_probs, trajectories[0].observations)
    ):
        assert len(probs) == obs.n_pairs + 1
        assert np.array_equal(obs.pv, teacher_obs.pv) and np.array_equal(obs.pu, teacher_obs.pu)
        assert np.array_equal(obs.x, teacher_obs.x) and obs.time == teacher_obs.time  # the snapshot restores the state
        blocks = episode.teacher_codes[t].reshape(K, 16)
        nonzero = np.flatnonzero(np.abs(blocks).sum(1) > 0)
        assert nonzero.tolist() == [record.teacher[t].active_path]
        np.testing.assert_array_equal(blocks[nonzero[0]], record.teacher[t].path_embeddings[nonzero[0]])
    # z_t is the teacher's own: e_k masked by its largest beta_k, recomputed from the teacher
    with torch.no_grad():
        out = teacher(collate(trajectories[0].observations))[2]
    np.testing.assert_allclose(episode.teacher_codes, teacher.path_code_input(out).numpy(), atol=1e-5)


def greedy_bag(spec, path):
    """A Greedy episode as a bag: graphs, actions and metrics, no teacher steps."""
    return play_episode(make_policy("greedy"), spec, 7).write(path)


def test_bag_demonstrations_match_playing_the_policy(specs, tmp_path):
    """A Greedy bag (as recorded live) gives the same observations, actions and rewards as
    playing Greedy in the core; a cut bag is skipped with its reason."""
    agent = make_agent("teacher")
    path = greedy_bag(specs[0], tmp_path / "greedy")
    (from_bag,), skipped = bag_demonstrations(path, agent)
    (played,) = demonstrations(make_policy("greedy"), [specs[0]], agent)
    assert skipped == []
    assert from_bag.actions == played.actions and any(from_bag.actions)
    assert np.allclose(from_bag.rewards, played.rewards) and from_bag.R == pytest.approx(played.R)
    for a, b in zip(from_bag.observations, played.observations):
        assert np.array_equal(a.x, b.x) and np.array_equal(a.pv, b.pv) and np.array_equal(a.features, b.features)
    (record,) = read_episodes(path)
    write_episode(tmp_path / "cut", [m for m in record.messages() if getattr(m, "step", 0) < 10])
    trajectories, skipped = bag_demonstrations(tmp_path / "cut", agent)
    assert (
        trajectories == []
        and f"incomplete (no graph of step 10..{record.summary.steps} (of 0..{record.summary.steps}))" in skipped[0]
    )
    write_episode(
        tmp_path / "no-actions", [m for m in record.messages() if not (isinstance(m, ActionList) and m.step >= 10)]
    )
    trajectories, skipped = bag_demonstrations(tmp_path / "no-actions", agent)
    assert trajectories == [] and "no action answers the graph of step 9" in skipped[0]


def test_a_bag_without_teacher_steps_is_for_behaviour_cloning_only(specs, student, tmp_path):
    path = greedy_bag(specs[0], tmp_path / "greedy")
    (record,) = read_episodes(path)
    assert record.complete and not record.teacher
    with pytest.raises(EpisodeError, match="behaviour cloning"):
        load_episode(record, student)


def test_tampered_teacher_candidates_are_refused(recorded, student, tmp_path):
    trajectories, _, _ = recorded
    messages = list(trajectories[0].log.messages)
    at = next(i for i, m in enumerate(messages) if isinstance(m, TeacherStep) and len(m.pv) > 1)
    step = messages[at]
    pv = step.pv.copy()
    pv[0] += 1  # the same count (the probs stay valid), another candidate
    messages[at] = dataclasses.replace(step, pv=pv)
    path = write_episode(tmp_path / "tampered", [*messages, trajectories[0].log.summary()])
    (record,) = read_episodes(path)
    assert np.array_equal(record.teacher[step.step - 1].pv, pv) and not np.array_equal(pv, step.pv)
    with pytest.raises(EpisodeError, match=f"step {step.step - 1}: the teacher's candidates"):
        load_episode(record, student)


def test_bag_episodes_skips_with_reasons(recorded, specs, student, tmp_path):
    _, folder, paths = recorded
    mixed = tmp_path / "mixed"
    for k, path in enumerate(paths):
        (record,) = read_episodes(path)
        write_episode(mixed / f"teacher{k}", record)
    greedy_bag(specs[1], mixed / "greedy")
    episodes, skipped = bag_episodes(mixed, student)
    assert len(episodes) == 2 and all(len(e.observations) == specs[0].horizon for e in episodes)
    assert len(skipped) == 1 and "episode 7" in skipped[0] and "behaviour cloning" in skipped[0]
    only_good, none_skipped = bag_episodes(folder, student)
    assert len(only_good) == 2 and none_skipped == []


# ----- distillation: the loss -----------------------------------------------------------------
@pytest.fixture(scope="module")
def student_episodes(recorded, student):
    _, folder, _ = recorded
    episodes, skipped = bag_episodes(folder, student)
    assert not skipped
    return episodes


@pytest.mark.parametrize("method", ["student", "student-joint"])
def test_distillation_loss_is_finite_with_finite_gradients(student_episodes, method):
    student, code = make_agent(method, seed=3), TeacherCode(K * 16, hidden=16)
    loss, stats = distillation_loss(student, code, student_episodes, DistillConfig())
    assert torch.isfinite(loss) and loss.ndim == 0
    assert stats["kl"] >= 0 and np.isfinite(stats["info_nce"]) and 0 <= stats["agreement"] <= 1
    assert stats["loss"] == pytest.approx(stats["kl"] + stats["node_ce"] + 0.5 * stats["info_nce"], rel=1e-5)
    if method == "student":  # the shortlist head's node scorer has its own term
        assert stats["node_ce"] > 0 and 0 <= stats["shortlist_recall"] <= 1
    else:
        assert stats["node_ce"] == 0 and np.isnan(stats["shortlist_recall"])
    loss.backward()
    grads = [p.grad for p in [*student.parameters(), *code.parameters()] if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert any(p.grad.abs().sum() > 0 for p in code.parameters() if p.grad is not None)
    assert all(p.grad is not None for p in code.gru.parameters())


def stats_before_and_after_distilling(episodes, config: DistillConfig, steps: int = 15) -> tuple[dict, dict]:
    """The loss statistics of a fresh student before and after `steps` AdamW steps on `episodes`."""
    student, code = make_agent("student", seed=3), TeacherCode(K * 16, hidden=16)
    optimizer = torch.optim.AdamW([*student.parameters(), *code.parameters()], lr=3e-3)
    student.train()
    with torch.no_grad():
        before = distillation_loss(student, code, episodes, config)[1]
    for _ in range(steps):
        loss, _ = distillation_loss(student, code, episodes, config)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        after = distillation_loss(student, code, episodes, config)[1]
    return before, after


def test_distillation_reduces_the_kl(student_episodes):
    before, after = stats_before_and_after_distilling(student_episodes, DistillConfig())
    assert after["kl"] < before["kl"], (before, after)


def test_distillation_teaches_the_shortlist_where_the_teacher_acts(student_episodes):
    before, after = stats_before_and_after_distilling(student_episodes, DistillConfig())
    assert after["node_ce"] < before["node_ce"], (before, after)


def test_support_nll_by_hand():
    # state 0: candidates with p = 0.5, 0.3, 0.2, the last two in the support; state 1: no member
    log_probs = torch.tensor([0.5, 0.3, 0.2, 0.9, 0.1]).log().requires_grad_()
    group, member = torch.tensor([0, 0, 0, 1, 1]), torch.tensor([False, True, True, False, False])
    nll = support_nll(log_probs, group, member, 2)
    assert nll.item() == pytest.approx(-np.log(0.5))  # averaged over state 0 only
    nll.backward()
    assert log_probs.grad[[0, 3, 4]].abs().sum() == 0 and (log_probs.grad[1:3] < 0).all()
    # a member the student rules out (log p = -inf) adds nothing and keeps the gradient finite
    log_probs = torch.tensor([0.0, -torch.inf, -1.0], requires_grad=True)
    nll = support_nll(log_probs, torch.tensor([0, 0, 1]), torch.tensor([True, True, False]), 2)
    nll.backward()
    assert nll.item() == pytest.approx(0.0) and torch.isfinite(log_probs.grad).all()


def test_support_target_is_the_cross_entropy_of_a_one_hot_teacher(student_episodes):
    one_hot = [dataclasses.replace(e, teacher_probs=[np.eye(len(p), dtype=np.float32)[int(np.argmax(p))] for p in e.teacher_probs])
               for e in student_episodes]  # fmt: skip
    student, code = make_agent("student", seed=3), TeacherCode(K * 16, hidden=16)
    with torch.no_grad():
        kl = distillation_loss(student, code, one_hot, DistillConfig())[1]
        support = distillation_loss(student, code, one_hot, DistillConfig(kd_target="support"))[1]
    assert support["kl"] == pytest.approx(kl["kl"], rel=1e-4)  # KL to a point mass is its -log p
    assert support["node_ce"] > 0


def test_support_target_moves_mass_onto_the_teachers_best_actions(student_episodes):
    """A teacher uniform over several actions: the support target raises the student's mass on
    them without asking for it to be spread evenly."""

    def uniform_over_best(p, k=3):
        q = np.zeros_like(p)
        q[np.argsort(-p, kind="stable")[:k]] = 1.0
        return q / q.sum()

    tied = [
        dataclasses.replace(e, teacher_probs=[uniform_over_best(p) for p in e.teacher_probs]) for e in student_episodes
    ]
    before, after = stats_before_and_after_distilling(tied, DistillConfig(kd_target="support"))
    assert before["kl"] > 0.1 and after["kl"] < before["kl"] and after["node_ce"] < before["node_ce"], (before, after)
    with pytest.raises(ValueError, match="kd_target must be one of"):
        DistillConfig(kd_target="argmax")


def test_shortlist_recall_by_hand():
    # two states: state 0 has nodes a (score -1), b (-2), c (-0.5); state 1 has nodes d (-3), e (-0.1)
    node_log_probs = np.array([-1.0, -2.0, -0.5, -3.0, -0.1])
    node_of_pair = np.array([0, 1, 1, 2, 3, 4])  # pairs: a, b, b, c | d, e
    log_probs = ActionLogProbs(torch.zeros(2), torch.zeros(6), torch.tensor([0, 0, 0, 0, 1, 1]), torch.tensor([0, 4]))
    teacher_on = lambda k, m: np.eye(m + 1)[k]  # noqa: E731  one-hot on candidate index k (0: the no-op)
    # state 0: the teacher picks a pair of b (rank 3 of 3); state 1: a pair of d (rank 2 of 2)
    probs = [teacher_on(2, 4), teacher_on(1, 2)]
    assert shortlist_recall(node_log_probs, node_of_pair, log_probs, probs, k=1) == 0.0
    assert shortlist_recall(node_log_probs, node_of_pair, log_probs, probs, k=2) == 0.5
    assert shortlist_recall(node_log_probs, node_of_pair, log_probs, probs, k=3) == 1.0
    # a teacher no-op does not count; node c is the best of state 0
    assert shortlist_recall(node_log_probs, node_of_pair, log_probs, [teacher_on(4, 4), teacher_on(0, 2)], k=1) == 1.0
    assert np.isnan(
        shortlist_recall(node_log_probs, node_of_pair, log_probs, [teacher_on(0, 4), teacher_on(0, 2)], k=1)
    )


def test_without_pac_the_teacher_code_gets_no_gradient(student_episodes):
    student, code = make_agent("student", seed=3), TeacherCode(K * 16, hidden=16)
    loss, stats = distillation_loss(student, code, student_episodes, DistillConfig(lambda_pac=0.0))
    assert stats["loss"] == pytest.approx(stats["kl"] + stats["node_ce"], rel=1e-6)
    loss.backward()
    for p in code.parameters():
        assert p.grad is None or not p.grad.any()
    assert any(p.grad is not None and p.grad.any() for p in student.parameters())


def test_distillation_needs_equal_episode_lengths(student_episodes):
    student, code = make_agent("student", seed=3), TeacherCode(K * 16, hidden=16)
    short = dataclasses.replace(student_episodes[1], observations=student_episodes[1].observations[:-1])
    with pytest.raises(ValueError, match="same number of steps"):
        distillation_loss(student, code, [student_episodes[0], short], DistillConfig())


# ----- the buffer -----------------------------------------------------------------------------
def dummy_episode(k: int) -> StudentEpisode:
    return StudentEpisode([], [], np.zeros((0, K * 16), np.float32), float(k), f"episode {k}")


def test_episode_buffer_replaces_the_oldest_first():
    buffer = EpisodeBuffer(3)
    buffer.add([dummy_episode(k) for k in range(2)])
    assert len(buffer) == 2
    buffer.add([dummy_episode(k) for k in range(2, 5)])
    assert len(buffer) == 3
    assert [e.source for e in buffer.episodes] == ["episode 2", "episode 3", "episode 4"]
    batches = buffer.batches(2, np.random.default_rng(0))
    assert [len(b) for b in batches] == [2, 1]
    assert sorted(e.source for b in batches for e in b) == ["episode 2", "episode 3", "episode 4"]


def test_episode_buffer_replacement_count_and_capacity():
    assert EpisodeBuffer(8).replacement_count(0.25) == 2
    assert EpisodeBuffer(8).replacement_count() == 2
    assert EpisodeBuffer(2).replacement_count(0.25) == 1  # at least one fresh episode
    with pytest.raises(ValueError, match="capacity"):
        EpisodeBuffer(0)
