"""R, r_t and R_auc (SPEC 2.4) on hand-computed curves."""

import pytest

from aus_sim.metrics import instantaneous_resilience, resilience


def test_never_restored():
    # f_b = 8 never reached: t_r = t_e, fbar = f_te/f0, tau = 0, kappa = 1/2.
    r = resilience([10, 10, 4, 4, 4, 4], t_attack=2)
    assert not r.restored and r.t_restored is None
    assert r.mean_after_restore == pytest.approx(0.4)
    assert r.recovery_time_factor == 0.0
    assert r.completion == pytest.approx(0.5)
    assert r.R == pytest.approx(0.5 * (0.4 + 0.4 + 0.0) / 3)
    assert r.R_auc == pytest.approx(0.4)


def test_restored_at_once():
    # The minimum 9 is above f_b = 8: restored at t_m = t_a, tau = 1.
    r = resilience([10, 10, 9, 9, 9, 9], t_attack=2)
    assert r.restored and r.t_restored == 2
    assert r.R == pytest.approx((0.9 + 0.9 + 1.0) / 3)
    assert r.R_auc == pytest.approx(0.9)


def test_restored_late():
    r = resilience([10, 10, 2, 4, 6, 8, 10], t_attack=2)
    assert r.t_min == 2 and r.t_restored == 5
    assert r.mean_after_restore == pytest.approx(0.9)
    assert r.recovery_time_factor == pytest.approx(1 - 3 / 4)
    assert r.R == pytest.approx((0.2 + 0.9 + 0.25) / 3)
    assert r.R_auc == pytest.approx(0.6)


def test_overshoot_is_capped_at_f0():
    r = resilience([10, 10, 5, 15, 15], t_attack=2)
    assert r.mean_after_restore == pytest.approx(1.0)
    assert r.R == pytest.approx((0.5 + 1.0 + 0.5) / 3)
    assert r.R_auc == pytest.approx((0.5 + 1 + 1) / 3)
    assert r.R <= 1.0


def test_relapse_below_baseline_at_the_end_halves_completion():
    r = resilience([10, 10, 5, 9, 5], t_attack=2)
    assert r.t_restored == 3 and r.completion == pytest.approx(0.5)
    assert r.R == pytest.approx(0.5 * (0.5 + 0.7 + 0.5) / 3)


def test_first_minimum_is_used():
    r = resilience([10, 10, 3, 9, 3, 9], t_attack=2)
    assert r.t_min == 2 and r.t_restored == 3


def test_no_attack_and_bad_traces():
    assert resilience([5, 5, 5], t_attack=None).R == 1.0
    with pytest.raises(ValueError, match="f_0 must be positive"):
        resilience([0, 0, 0], t_attack=1)
    with pytest.raises(ValueError, match="outside the trace"):
        resilience([5, 5], t_attack=4)


def test_instantaneous_resilience_is_R_of_the_prefix():
    trace = [10, 10, 2, 4, 6, 8, 10]
    assert instantaneous_resilience(trace[:2], t_attack=2) == 1.0  # before the attack
    for t in range(2, len(trace)):
        assert instantaneous_resilience(trace[: t + 1], 2) == pytest.approx(resilience(trace[: t + 1], 2).R)
    # At the attack step itself (t_e = t_a) the recovery-time factor is defined, no division by zero.
    assert instantaneous_resilience([10, 10, 9], 2) == pytest.approx((0.9 + 0.9 + 1) / 3)
