"""The trained policies shipped in models/ (the student `make run` deploys, its teacher, and
the learned baselines `make eval-learned` compares them with, and Table 3's ablations) load in
this build and act.

A change to the agent, the checkpoint format, the meta-path list or the metric that makes
them unusable fails here: retrain with `make train` and copy the new checkpoints.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from aus_policy.agent import load_agent, parameter_count
from aus_policy.registry import make_policy
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.seeds import EVAL_SEED_START
from aus_sim.topology import generate

MODELS = Path(__file__).resolve().parents[1] / "models"


def play_shipped(kind: str, scenario: str) -> Episode:
    """The shipped checkpoint `kind` on the first evaluation topology at 50 % damage, every action feasible."""
    policy = make_policy(f"{kind}:{MODELS / f'{kind}.ckpt'}")
    assert policy.name == kind
    spec = EpisodeSpec(generate(185, EVAL_SEED_START), scenario, 0.5, EVAL_SEED_START)
    run = Episode(spec)
    policy.reset(spec)
    while not run.done:
        action = policy.act(run.state)
        assert action is None or action in run.state.feasible()
        run.step(action)
    assert run.counts.rejected == 0
    return run


@pytest.mark.parametrize("kind", ["student", "teacher", "cgppo", "egcn"])
def test_shipped_model_plays_a_feasible_episode(kind):
    run = play_shipped(kind, "MA")
    assert run.counts.applied > 0
    assert run.result().R > 0.3  # on this episode SR gets 0.024, RN 0.060, MDN 0.038, Greedy 0.468


@pytest.mark.parametrize("kind", ["wo-mge", "wo-mask", "kd-only", "pac-only"])
def test_shipped_ablation_plays_a_feasible_episode(kind):
    play_shipped(kind, "SA")  # Table 3's checkpoints (make ablations): no R floor, PaC-only is meant to be poor


def test_the_shipped_student_is_lighter_than_its_teacher_and_never_lists_every_pair():
    student, _ = load_agent(MODELS / "student.ckpt", "student")
    teacher, _ = load_agent(MODELS / "teacher.ckpt", "teacher")
    assert parameter_count(student).total < parameter_count(teacher).total
    assert student.config.head == "shortlist" and student.config.recurrent and student.config.gru_hidden == 128
    assert teacher.config.head == "joint" and teacher.config.guide == "metapath"
