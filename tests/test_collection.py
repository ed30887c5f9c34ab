"""PPO rollouts on worker processes (`aus_policy.collection`, issue 20): one worker plays what
`ppo.collect` plays in this process, worker processes add nothing to what their chunks give
when played here, their bags are the trajectories, a lost worker costs only its chunk, and the
compiled encoder is the eager one (`tests/test_ray_backend.py` has the Ray backend)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from aus_msgs_py.bag import read_episodes
from aus_policy.agent import Agent
from aus_policy.batching import collate
from aus_policy.collection import Collector, compile_encoder, play_chunk
from aus_policy.config import METHODS
from aus_policy.ppo import collect
from aus_policy.training_data import sample_specs
from aus_sim.episode import Episode
from aus_sim.observation import observe


@pytest.fixture(scope="module")
def teacher() -> Agent:
    torch.manual_seed(0)
    return Agent(METHODS["teacher"]).eval()


@pytest.fixture(scope="module")
def specs():
    return sample_specs(np.random.default_rng(4), 5, nodes=40)


def played(trajectories) -> list[tuple]:
    return [(t.spec.seed, t.actions, t.log_probs, t.values, t.rewards, t.R, t.R_auc) for t in trajectories]


def test_one_worker_plays_what_collect_plays_in_this_process(teacher, specs):
    here = torch.Generator().manual_seed(7)
    expected = played(collect(teacher, specs, here))
    generator = torch.Generator().manual_seed(7)
    with Collector(1) as rollouts:
        assert played(rollouts.collect(teacher, specs, generator)) == expected
    assert torch.equal(generator.get_state(), here.get_state())  # the next iteration samples as it would have


def test_worker_processes_give_what_their_chunks_give_here_and_write_the_bags(teacher, specs, tmp_path):
    rollouts = Collector(2)
    chunks = rollouts.chunks(teacher, specs, torch.Generator().manual_seed(7))
    assert [len(c.specs) for c in chunks] == [3, 2] and [c.first_episode_id for c in chunks] == [0, 3]
    assert not torch.equal(chunks[0].generator_state, chunks[1].generator_state)
    expected = played(trajectory for chunk in chunks for trajectory in play_chunk(chunk)[0])
    with rollouts:
        got = rollouts.collect(teacher, specs, torch.Generator().manual_seed(7), bags=tmp_path, first_episode_id=10)
        assert played(got) == expected
        assert played(rollouts.collect(teacher, specs, torch.Generator().manual_seed(7))) == expected  # workers reused
    episodes = read_episodes(tmp_path)
    assert not episodes.warnings and [e.episode for e in episodes] == list(range(10, 15))
    for episode, trajectory in zip(episodes, got):
        assert episode.complete and episode.summary.R == pytest.approx(trajectory.R)
        assert episode.summary.seed == trajectory.spec.seed and trajectory.log is None
        taken = [
            ((int(o.pv[a - 1]),), (int(o.pu[a - 1]),)) if a else ((), ())
            for o, a in zip(trajectory.observations, trajectory.actions)
        ]
        assert [(a.v, a.u) for a in episode.applied_answers] == taken
        assert len(episode.teacher) == len(trajectory.actions)  # the distributions, for distillation


def test_a_collector_needs_a_worker():
    with pytest.raises(ValueError, match="workers must be at least 1"):
        Collector(0)


def first_states(teacher: Agent, specs, k: int):
    """A batch of the states after the first step of the first k episodes."""
    runs = [Episode(spec) for spec in specs[:k]]
    for run in runs:
        run.step(None)
    return collate([observe(run.state, run.spec.horizon, teacher.config) for run in runs])


@pytest.mark.slow
def test_the_compiled_encoder_gives_the_eager_encoders_distribution(teacher, specs):
    batch = first_states(teacher, specs, 3)
    compiled = compile_encoder(Agent(teacher.config).eval())
    compiled.load_state_dict(teacher.state_dict())
    assert compiled.state_dict().keys() == teacher.state_dict().keys()
    with torch.no_grad():
        (eager, eager_values, _), (fast, fast_values, _) = teacher(batch), compiled(batch)
        for k in (1, 2):  # other sizes reuse the compiled graph, one graph runs eagerly
            other = first_states(teacher, specs, k)
            assert torch.allclose(compiled(other)[0].pairs, teacher(other)[0].pairs, atol=1e-4)
    assert torch.allclose(fast.pairs, eager.pairs, atol=1e-4) and torch.allclose(fast.noop, eager.noop, atol=1e-4)
    assert torch.allclose(fast_values, eager_values, atol=1e-4)


@pytest.mark.slow
def test_the_compiled_encoder_gives_the_eager_encoders_gradients(teacher, specs):
    """train_teacher.py --compile compiles the learner too: PPO's backward runs through it."""
    batch = first_states(teacher, specs, 3)
    actions = torch.tensor([1, 2, 0])
    gradients = []
    for agent in (Agent(teacher.config), compile_encoder(Agent(teacher.config))):
        agent.load_state_dict(teacher.state_dict())
        dist, values, _ = agent(batch)
        (dist.log_prob(actions).sum() + values.pow(2).sum() - dist.entropy().sum()).backward()
        gradients.append({name: p.grad for name, p in agent.named_parameters() if p.grad is not None})
    eager, compiled = gradients
    assert eager.keys() == compiled.keys() and any(name.startswith("encoder.") for name in eager)
    for name, grad in eager.items():
        assert torch.allclose(compiled[name], grad, rtol=1e-3, atol=1e-5), name


def _dies_on_its_first_chunk(chunk):
    """A worker's task: the chunk of episode 0 kills its worker process the first time (as the
    OOM killer would), then plays."""
    marker = Path(chunk.bags) / "died-once"
    if chunk.first_episode_id == 0 and not marker.exists():
        marker.touch()
        os._exit(1)
    return play_chunk(chunk)


class _DyingCollector(Collector):
    task = staticmethod(_dies_on_its_first_chunk)


def test_a_lost_worker_costs_only_its_chunk_which_plays_the_same_episodes_again(teacher, specs, tmp_path, capsys):
    expected = played(Collector(2).collect(teacher, specs, torch.Generator().manual_seed(7)))
    with _DyingCollector(2) as rollouts:
        got = rollouts.collect(teacher, specs, torch.Generator().manual_seed(7), bags=tmp_path)
    assert (tmp_path / "died-once").exists() and played(got) == expected
    episodes = read_episodes(tmp_path)  # a rerun chunk replaces what its first try wrote
    assert (
        not episodes.warnings and [e.episode for e in episodes] == list(range(5)) and all(e.complete for e in episodes)
    )
    assert "a worker process died: rerunning chunk 1 of 2" in capsys.readouterr().err
