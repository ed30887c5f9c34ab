"""/aus/applied: what the simulator applied in each step, recorded, required for `complete`, and what training uses."""

import dataclasses

import numpy as np
import pytest

from aus_msgs_py import codecs
from aus_msgs_py.bag import read_episodes, write_episode
from aus_msgs_py.messages import (
    ActionList,
    AppliedActions,
    EpisodeSummary,
    Failure,
    FailureBatch,
    Rejection,
    StepMetrics,
)
from aus_policy.registry import make_policy
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.snapshot import snapshot_of
from aus_sim.topology import generate

T0, DT = 1_700_000_000_000_000_000, 100_000_000


def episode_with_two_answers(applied=True, answers=("greedy", "noop"), nodes=60, seed=3, horizon=12):
    """A Greedy episode as the live system publishes it when two policies answer every step: the
    simulator applies the first answer (Greedy's) and counts the second (a no-op) as a duplicate.
    `answers` picks which of the two are in the bag; `applied` whether /aus/applied is (a bag
    from before that topic has none, and its summary does not name it)."""
    spec = EpisodeSpec(generate(nodes, seed), "MA", 0.5, seed, horizon)
    run, policy = Episode(spec), make_policy("greedy")
    policy.reset(spec)
    out = [snapshot_of(run.state, 0, T0, horizon)]
    while not run.done:
        t, action = run.t + 1, policy.act(run.state)
        sent = {
            "greedy": ActionList.of(0, t, T0 + t * DT, action, "greedy", 1000),
            "noop": ActionList.of(0, t, T0 + t * DT + 1, None, "rogue"),
        }
        out += [sent[name] for name in answers]
        report = run.step(action)
        if applied:
            done = list(zip([] if action is None else [action], report.outcomes))
            kept = [pair for pair, o in done if o.applied]
            rejected = tuple(Rejection(v, u, o.reason) for (v, u), o in done if not o.applied)
            out.append(
                AppliedActions(
                    0, t, T0 + t * DT + 2, tuple(v for v, _ in kept), tuple(u for _, u in kept), "greedy", rejected
                )
            )
        if len(report.removed):
            out.append(
                FailureBatch(
                    0,
                    t,
                    T0 + t * DT + 3,
                    tuple(Failure(int(n), spec.topology.names[n], "attack MA") for n in report.removed),
                )
            )
        out.append(StepMetrics(0, t, T0 + t * DT + 4, float(report.f), float(run.f0), float(run.resilience_so_far())))
        out.append(snapshot_of(run.state, 0, T0 + t * DT + 5, horizon))
    r, c = run.result(), run.counts
    extra = {"policy": "greedy", **({"applied_topic": "/aus/applied"} if applied else {})}
    out.append(EpisodeSummary(0, "MA", 0.5, seed, r.R, r.R_auc, run.t, c.applied, c.rejected, 0, 0, extra))
    return out


def read_one(tmp_path, name, messages):
    [record] = read_episodes(write_episode(tmp_path / name, messages))
    return record


# ----- the codec ------------------------------------------------------------------------------
def test_applied_actions_round_trip_with_their_rejections():
    applied = AppliedActions(
        3,
        7,
        123,
        (4, 9),
        (11, 2),
        "greedy",
        (Rejection(5, 6, "u is not a spare"), Rejection(1, 1, "beyond the budget")),
    )
    back = codecs.decode_applied(codecs.encode_applied(applied))
    assert back == applied and back.actions == [(4, 11), (9, 2)]
    assert back.as_answer() == ActionList(3, 7, 123, (4, 9), (11, 2), "greedy", 0)
    missed = AppliedActions(3, 8, 124, (), (), "")
    assert codecs.decode_applied(codecs.encode_applied(missed)) == missed


@pytest.mark.parametrize(
    "change, error",
    [(("count", "3"), "v has 2 entries"), (("rejected", "0"), "announces 0 rejected"), (("episode", "9" * 300), "out of range"),
     (("step", "-1"), "out of range"), (("v", "4 x"), "not a list of integers")],
)  # fmt: skip
def test_a_malformed_applied_message_is_a_decode_error(change, error):
    msg = codecs.encode_applied(AppliedActions(0, 1, 0, (4, 9), (11, 2), "p", (Rejection(5, 6, "no"),)))
    for kv in msg.status[0].values:
        if kv.key == change[0]:
            kv.value = change[1]
    with pytest.raises(codecs.DecodeError, match=error):
        codecs.decode_applied(msg)


def test_a_rejection_out_of_bounds_is_a_decode_error():
    msg = codecs.encode_applied(AppliedActions(0, 1, 0, (), (), "p", (Rejection(5, 6, "no"),)))
    msg.status[1].values[1].value = str(codecs.MAX_NODES)
    with pytest.raises(codecs.DecodeError, match="rejection 0: v="):
        codecs.decode_applied(msg)


# ----- bags and training ------------------------------------------------------------------------
def test_a_bag_reads_back_what_was_applied_and_training_uses_it(tmp_path):
    """Both answers of every step are in the bag, and what was applied; training uses the applied
    actions (the first answer's), not the last answer sent."""
    from aus_policy.agent import Agent
    from aus_policy.config import METHODS
    from aus_policy.distill import load_episode
    from aus_policy.training_data import demonstration_of

    both = read_one(tmp_path, "both", episode_with_two_answers(applied=True))
    assert both.complete and [a.step for a in both.applied] == list(range(1, 13)) and len(both.actions) == 24
    assert [a.actions for a in both.applied_answers] == [
        a.actions for a in both.actions[0::2]
    ]  # the simulator applied the first
    assert any(a.actions for a in both.applied_answers)
    first = read_one(tmp_path, "first", episode_with_two_answers(applied=False, answers=("greedy",)))
    last = read_one(tmp_path, "last", episode_with_two_answers(applied=False, answers=("noop",)))
    small = {"dim": 16, "hidden": 16, "gru_hidden": 16}
    teacher, student = (Agent(dataclasses.replace(METHODS[m], **small)) for m in ("teacher", "student"))
    assert (
        demonstration_of(both, teacher).actions
        == demonstration_of(first, teacher).actions
        != demonstration_of(last, teacher).actions
    )
    probs = [np.concatenate(load_episode(r, student, encoder=teacher).teacher_probs) for r in (both, first, last)]
    assert np.array_equal(probs[0], probs[1]) and not np.array_equal(probs[0], probs[2])


def test_a_bag_without_the_applied_topic_uses_the_first_answer_of_each_step(tmp_path):
    old = read_one(tmp_path, "old", episode_with_two_answers(applied=False))
    assert old.applied == [] and not old.has_applied and old.complete  # today's rule for bags from before /aus/applied
    assert old.applied_answers == old.actions[0::2]


# ----- complete -------------------------------------------------------------------------------
@pytest.mark.parametrize("lost", [[4], [1, 2, 3, 12], list(range(1, 13))])
def test_an_episode_missing_applied_actions_is_incomplete_and_says_which(tmp_path, lost):
    messages = [m for m in episode_with_two_answers() if not (isinstance(m, AppliedActions) and m.step in lost)]
    record = read_one(tmp_path, "lossy", messages)
    assert not record.complete and record.has_applied  # the summary names /aus/applied even when none was recorded
    shown = {(4,): "4", (1, 2, 3, 12): "1..3, 12", tuple(range(1, 13)): "1..12"}[tuple(lost)]
    assert record.gaps == f"no applied actions of step {shown} (of 1..12)"


def test_gaps_name_missing_graphs_and_applied_actions_together(tmp_path):
    messages = [
        m
        for m in episode_with_two_answers()
        if not (type(m).__name__ in ("GraphSnapshot", "AppliedActions") and m.step == 5)
    ]
    assert (
        read_one(tmp_path, "both", messages).gaps
        == "no graph of step 5 (of 0..12); no applied actions of step 5 (of 1..12)"
    )


# ----- live -------------------------------------------------------------------------------------
def test_the_live_simulator_publishes_what_it_applied_and_the_bag_has_it(tmp_path):
    """aus-run --record with a budget of 3 (Greedy-B): every step's applied actions and rejections are
    in the bag, signed (the recorder refused none), and they add up to the summary's counts."""
    pytest.importorskip("rclpy")
    from ros_helpers import Proc, private_domain, ros_env

    argv = ["aus-run", "--quiet", "--policy", "greedy", "--nodes", "60", "--horizon", "10", "--budget", "3", "--episodes", "2",
            "--record", "--out", str(tmp_path / "bags")]  # fmt: skip
    run = Proc("run", argv, ros_env(private_domain(), tmp_path), tmp_path)
    assert run.wait(120) == 0, run.stderr()
    rows = run.summaries()
    records = read_episodes(tmp_path / "bags")
    assert len(records) == len(rows) == 2 and "unauthenticated" not in run.stderr()
    for record, row in zip(records, rows):
        assert record.complete and row["applied_topic"] == "/aus/applied"
        assert [a.step for a in record.applied] == list(range(1, 11))
        assert sum(len(a.v) for a in record.applied) == row["actions_applied"] > 0
        assert sum(len(a.rejected) for a in record.applied) == row["actions_rejected"]
        for sent, applied in zip(
            record.actions, record.applied
        ):  # one policy: the applied actions are the answer's, less the rejected ones
            assert sent.step == applied.step and set(applied.actions) | {(r.v, r.u) for r in applied.rejected} == set(
                sent.actions
            )
