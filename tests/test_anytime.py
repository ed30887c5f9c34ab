"""Anytime action lists (`aus_policy.policy.Deadline`, aus-policy --time-budget): with a deadline every
policy's list stops growing once another choice would not fit, and keeps the choices made, always the
first; with time to spare it is the list without a deadline. The clock is faked where time matters."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from aus_policy import policy as policy_module
from aus_policy.agent import with_rerank
from aus_policy.learned_policy import LearnedPolicy
from aus_policy.policy import Deadline, choose_actions, sequential_actions, step_deadline
from aus_policy.registry import POLICY_NAMES, make_policy
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.topology import generate

MODELS = Path(__file__).resolve().parents[1] / "models"
LEARNED = [f"student:{MODELS / 'student.ckpt'}", f"teacher:{MODELS / 'teacher.ckpt'}"]
BUDGET = 4


@pytest.fixture(scope="module")
def attacked():
    """A 200-node swarm under MA at 50 %, after the attack's first steps: many feasible pairs."""
    spec = EpisodeSpec(generate(200, 7), "MA", 0.5, 7, budget=BUDGET)
    episode = Episode(spec)
    for _ in range(6):
        episode.step(None)
    return spec, episode.state


class FakeClock:
    """time.monotonic for aus_policy.policy: each read advances it by `step` seconds."""

    def __init__(self, step: float):
        self.ticks = itertools.count()
        self.step = step

    def __call__(self) -> float:
        return next(self.ticks) * self.step


def fresh(name: str, spec: EpisodeSpec):
    policy = make_policy(name, seed=3, **({"population": 4, "generations": 1} if name == "ga" else {}))
    policy.reset(spec)
    return policy


def test_a_deadline_admits_one_more_choice_only_if_one_as_long_as_the_last_still_fits(monkeypatch):
    clock = iter([0.0, 0.010, 0.020, 0.023, 0.026, 0.029, 0.032])
    monkeypatch.setattr(policy_module.time, "monotonic", lambda: next(clock))
    deadline = Deadline(0.034)  # set at 0 (the graph's arrival), due at 0.034
    deadline.begin()  # the list starts at 0.010: decoding the graph took 10 ms
    assert deadline.fits() and not deadline.stopped  # the first choice took 10 ms: 0.020 + 0.010 < 0.034
    assert deadline.fits()  # the second took 3 ms: 0.023 + 0.003 < 0.034
    assert deadline.fits() and deadline.fits()  # 0.029 + 0.003 < 0.034
    assert not deadline.fits() and deadline.stopped  # 0.032 + 0.003 >= 0.034


def test_one_more_after_a_first_choice_is_judged_by_a_later_choice_s_cost_from_an_earlier_list(monkeypatch):
    """A student's first choice is a cheap pick; each later one also applies and rescores. So the
    judgment after the first uses the prior (an earlier list's later choice) when it is longer."""
    clock = iter([0.0, 0.0, 0.0, 0.001, 0.0, 0.001])  # the two set, then each begun and its first choice timed
    monkeypatch.setattr(policy_module.time, "monotonic", lambda: next(clock))
    without, cautious = Deadline(0.010), Deadline(0.010, prior=0.010)  # set at 0, due at 0.010
    for deadline in (without, cautious):
        deadline.begin()
        deadline.fits()
    assert not without.stopped  # 0.001 + 0.001 < 0.010: a second pick would end in time
    assert cautious.stopped  # 0.001 + 0.010 >= 0.010: a second choice, as long as the earlier list's, would not
    assert cautious.next_prior() == pytest.approx(0.005)  # cut after its first: the prior halves, it may be stale


def test_the_next_prior_is_the_longest_later_choice_or_the_same_when_none_was_made(monkeypatch):
    clock = iter([0.0, 0.0, 0.001, 0.011, 0.014, 0.0, 0.0, 0.001])
    monkeypatch.setattr(policy_module.time, "monotonic", lambda: next(clock))
    roomy = Deadline(1.0, prior=0.5)
    roomy.begin()
    assert roomy.fits() and roomy.fits() and roomy.fits()  # choices of 1, 10 and 3 ms
    assert roomy.next_prior() == pytest.approx(0.010)  # the longest after the first (not the prior, not the first)
    single = Deadline(1.0, prior=0.5)
    single.begin()
    single.fits()  # a one-choice list that ended of itself (its budget, or a no-op next)
    assert not single.stopped and single.next_prior() == 0.5


def test_the_naive_loop_stops_at_the_deadline_with_the_choices_it_made(monkeypatch, attacked):
    spec, state = attacked
    monkeypatch.setattr(policy_module.time, "monotonic", FakeClock(0.01))  # each choice takes 10 ms
    full = sequential_actions(fresh("mdn", spec).act, state, BUDGET)
    assert len(full) == BUDGET
    cut = sequential_actions(fresh("mdn", spec).act, state, BUDGET, Deadline(0.035))  # set at 0, due at 0.035
    assert cut == full[:3]  # choices end at 0.01, 0.02, 0.03; a fourth would end at 0.04


@pytest.mark.parametrize("name", [n for n in POLICY_NAMES if n not in ("ga", "sr")] + LEARNED + ["rerank"])
def test_every_list_policy_sends_its_first_choice_when_out_of_time_and_its_whole_list_with_time_to_spare(
    name, attacked
):
    spec, state = attacked

    def policy():
        if name != "rerank":
            return fresh(name, spec)
        learned = LearnedPolicy(with_rerank(make_policy(LEARNED[0]).agent, 4), "student")
        learned.reset(spec)
        return learned

    full = choose_actions(policy(), state, BUDGET)
    assert len(full) > 1, f"{name} lists one action here: the test needs a longer list"
    assert choose_actions(policy(), state, BUDGET, Deadline(0.0)) == full[:1]
    assert choose_actions(policy(), state, BUDGET, Deadline(3600.0)) == full


def test_a_list_policy_s_one_off_work_is_not_taken_for_the_cost_of_one_more_choice(monkeypatch, attacked):
    """Greedy-B's full lookahead takes 0.2 s here and each later choice 0.01 s: with 0.305 s for the list it
    makes the 11 choices that fit after the lookahead (`choices_start`), not one only (as 0.2 s a choice)."""
    from aus_policy import baselines

    spec, state = attacked
    now = [0.0]
    lookahead, update_lookahead = baselines.lookahead, baselines.update_lookahead

    def slow_lookahead(*args):
        now[0] += 0.2
        return lookahead(*args)

    def quick_update(*args):
        now[0] += 0.01
        return update_lookahead(*args)

    monkeypatch.setattr(policy_module.time, "monotonic", lambda: now[0])
    monkeypatch.setattr(baselines, "lookahead", slow_lookahead)
    monkeypatch.setattr(baselines, "update_lookahead", quick_update)
    full = choose_actions(fresh("greedy", spec), state, 50)
    assert len(full) > 11
    assert choose_actions(fresh("greedy", spec), state, 50, Deadline(0.305)) == full[:11]


def test_ga_replays_its_plan_whatever_the_deadline(attacked):
    spec, state = attacked
    planner = fresh("ga", spec)
    assert choose_actions(planner, state, BUDGET, Deadline(0.0)) == choose_actions(planner, state, BUDGET)


def test_without_an_act_list_the_deadline_applies_to_re_observing(attacked):
    spec, state = attacked
    mdn = fresh("mdn", spec)

    class OnlyAct:  # a Policy with no act_list of its own
        name = "only-act"

        def reset(self, spec):
            pass

        def act(self, state):
            return mdn.act(state)

    assert choose_actions(OnlyAct(), state, BUDGET, Deadline(0.0)) == choose_actions(mdn, state, BUDGET)[:1]


def test_a_live_step_s_deadline_counts_from_its_stamp_or_from_the_arrival_if_that_leaves_less(monkeypatch):
    """aus-policy's deadline: the simulator took the step 0.3 s before the graph was read here (the tick, its
    own work, transport), so a 0.45 s budget leaves 0.15 s; a stamp from a clock ahead of ours (a negative
    age) counts from the arrival; a stamp older than the budget leaves no time: the first choice only."""
    monkeypatch.setattr(policy_module.time, "monotonic", lambda: 10.0)
    assert step_deadline(0.45, stamp_age_s=0.3, arrival_age_s=0.01).at == pytest.approx(10.15)
    assert step_deadline(0.45, stamp_age_s=-2.0, arrival_age_s=0.01).at == pytest.approx(10.44)
    assert step_deadline(0.45, stamp_age_s=5.0, arrival_age_s=0.01).at < 10.0


def test_the_stopped_flag_is_set_only_by_a_cut(monkeypatch):
    monkeypatch.setattr(policy_module.time, "monotonic", FakeClock(0.001))
    roomy = Deadline(10.0)
    assert all(roomy.fits() for _ in range(100)) and not roomy.stopped
    assert np.isfinite(roomy.at)


def test_live_a_policy_out_of_time_sends_its_first_choices(tmp_path):
    """aus-policy --time-budget far below one choice's time, against aus-sim --budget 3 (two processes,
    lockstep): each answer is the list's first action only, so the episode is Greedy's with one action per
    step (the core's R at B = 1), and the policy's closing line counts the lists it cut short."""
    pytest.importorskip("rclpy")
    from ros_helpers import Proc, private_domain, ros_env

    from aus_policy.policy import play

    seed, horizon, nodes = 1_000_000, 15, 60
    spec = EpisodeSpec(generate(nodes, seed), "MA", 0.5, seed, horizon)
    expected = play(make_policy("greedy", seed=seed), Episode(spec)).result().R
    env = ros_env(private_domain(), tmp_path)
    policy = Proc("policy", ["aus-policy", "--policy", "greedy", "--time-budget", "1e-9"], env, tmp_path)
    try:
        sim = Proc("sim", ["aus-sim", "--episodes", "1", "--budget", "3", "--nodes", str(nodes), "--horizon", str(horizon),
                           "--seed", str(seed), "--scenario", "MA", "--damage", "0.5"], env, tmp_path)  # fmt: skip
        assert sim.wait() == 0, sim.stderr()
    finally:
        policy.stop()
    [row] = sim.summaries()
    assert row["budget"] == 3 and row["actions_missed"] == 0 and row["R"] == expected, row
    assert row["actions_applied"] == horizon - row["noops"], row  # never more than one action a step
    cut = int(policy.stderr().split(" list(s) cut short")[0].rsplit(" ", 1)[1])
    assert 0 < cut <= horizon, policy.stderr()
