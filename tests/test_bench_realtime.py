"""benchmarks/bench_realtime.py (`make bench-realtime`): its aggregation and report on synthetic
episode rows, the ladder rule, its argument checks, and one tiny two-process run."""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

import bench_realtime as br  # noqa: E402


def row(policy, scenario, seed, R, missed=0, stale=0, part="fixed", nodes=1000, rate=10.0, latency=(20.0, 30.0)):
    return {"part": part, "nodes": nodes, "rate_hz": rate, "budget": 6, "policy": policy, "scenario": scenario, "damage": 0.5,
            "seed": seed, "episode": seed - 1_000_000, "horizon": 50, "R": R, "R_auc": R / 2, "restored": R > 0.5, "missed": missed,
            "stale": stale, "applied": 50 - missed, "rejected": 0, "malformed": 0, "answers": 50, "decision_p50_ms": math.nan,
            "decision_p99_ms": math.nan, "latency_p50_ms": latency[0], "latency_p99_ms": latency[1], "wall_s": 5.0}  # fmt: skip


def answers(policy, scenario, seed, values, part="fixed", nodes=1000, rate=10.0):
    return [{"part": part, "nodes": nodes, "rate_hz": rate, "policy": policy, "scenario": scenario, "seed": seed, "step": i + 1,
             "actions": 6, "decision_ms": v} for i, v in enumerate(values)]  # fmt: skip


@pytest.fixture
def synthetic():
    """Two policies x 2 scenarios x 2 seeds at 1,000 nodes, a probe episode that must not count,
    and one 10,000-node ladder episode per policy."""
    R = {
        ("student", "SA"): (0.6, 0.8),
        ("student", "MA"): (0.4, 0.2),
        ("greedy", "SA"): (0.5, 0.8),
        ("greedy", "MA"): (0.1, 0.3),
    }
    rows, ans = [], []
    for (policy, scenario), values in R.items():
        for k, r in enumerate(values):
            seed = 1_000_000 + k
            rows.append(
                row(
                    policy,
                    scenario,
                    seed,
                    r,
                    missed=k if policy == "greedy" else 0,
                    stale=k,
                    latency=(10.0 + k, 40.0 + k),
                )
            )
            ans += answers(policy, scenario, seed, [1.0, 2.0, 3.0] if policy == "student" else [100.0 * (k + 1)] * 4)
    rows.append(row("student", "MA", 1_000_000, 0.0, missed=20, part="probe", nodes=10000, rate=5.0))
    ans += answers("student", "MA", 1_000_000, [999.0] * 20, part="probe", nodes=10000, rate=5.0)
    for policy, r, missed in (("student", 0.3, 0), ("greedy", 0.05, 45)):
        rows.append(row(policy, "MA", 1_000_000, r, missed=missed, part="ladder", nodes=10000, rate=2.0))
        ans += answers(
            policy, "MA", 1_000_000, [50.0] if policy == "student" else [4000.0], part="ladder", nodes=10000, rate=2.0
        )
    return rows, ans


def test_aggregate_means_pairs_and_pools(synthetic):
    rows, ans = synthetic
    by = {(s["part"], s["policy"]): s for s in br.aggregate(rows, ans, "student")}
    assert set(by) == {
        ("fixed", "student"),
        ("fixed", "greedy"),
        ("ladder", "student"),
        ("ladder", "greedy"),
    }  # no probe group
    s, g = by[("fixed", "student")], by[("fixed", "greedy")]
    assert s["episodes"] == g["episodes"] == 4 and s["steps"] == 200
    assert s["R_mean"] == pytest.approx(0.5) and g["R_mean"] == pytest.approx(0.425)
    assert s["R_std"] == pytest.approx(np.std([0.6, 0.8, 0.4, 0.2], ddof=1))
    assert s["R_auc_mean"] == pytest.approx(0.25) and s["restored_share"] == pytest.approx(0.5)  # R > 0.5: 0.6 and 0.8
    diffs = np.array([0.5 - 0.6, 0.8 - 0.8, 0.1 - 0.4, 0.3 - 0.2])  # paired by scenario and seed
    assert g["dR_mean"] == pytest.approx(diffs.mean()) and g["dR_se"] == pytest.approx(diffs.std(ddof=1) / 2)
    assert (g["better"], g["tied"], g["worse"], g["paired"]) == (1, 1, 2, 4)
    assert s["dR_mean"] == 0 and (s["better"], s["tied"], s["worse"]) == (0, 4, 0)
    assert (g["missed_total"], g["missed_mean"], g["stale_total"]) == (2, 0.5, 2)
    # decision percentiles pool every answer of the group: 8 answers of 100 ms and 8 of 200 ms
    assert (
        g["answers"] == 16
        and g["decision_p50_ms"] == pytest.approx(150.0)
        and g["decision_p99_ms"] == pytest.approx(200.0)
    )
    assert s["decision_p50_ms"] == pytest.approx(2.0) and s["answers"] == 12
    assert s["latency_p50_ms"] == pytest.approx(10.5) and s["latency_p99_ms"] == pytest.approx(
        41.0
    )  # mean p50, worst p99
    ladder = by[("ladder", "greedy")]
    assert (
        ladder["rate_hz"] == 2.0 and ladder["dR_mean"] == pytest.approx(-0.25) and math.isnan(ladder["dR_se"])
    )  # one pair: no s.e.
    assert ladder["decision_p50_ms"] == 4000.0 and ladder["missed_mean"] == 45


def test_aggregate_per_scenario_and_without_reference_episodes(synthetic):
    rows, ans = synthetic
    cells = {
        (s["part"], s["policy"], s["scenario"]): s
        for s in br.aggregate(rows, ans, "student", ("part", "nodes", "rate_hz", "policy", "scenario"))
    }
    assert cells[("fixed", "greedy", "MA")]["R_mean"] == pytest.approx(0.2) and cells[("fixed", "greedy", "MA")][
        "dR_mean"
    ] == pytest.approx(-0.1)
    assert cells[("fixed", "student", "SA")]["decision_p99_ms"] == pytest.approx(np.percentile([1, 2, 3, 1, 2, 3], 99))
    alone = br.aggregate([r for r in rows if r["policy"] == "greedy"], ans, "student")
    assert all(a["paired"] == 0 and math.isnan(a["dR_mean"]) for a in alone)  # nothing to pair with


def meta(**overrides):
    m = {"command": "python benchmarks/bench_realtime.py", "date": "2026-12-18 21:00 UTC", "wall": "1 h 2 min",
         "machine": "2 CPU cores (AMD EPYC); load average 0.1 / 0.2 / 0.3", "code": "commit abc1234", "domain": 171,
         "reference": "student", "labels": ["student", "greedy"], "scenarios": ["SA", "MA"], "damage": 0.5, "episodes": 2,
         "seed_start": 1_000_000, "horizon": 50, "budget": "auto", "ladder_nodes": 10000, "ladder_rates": [10.0, 5.0, 2.0, 1.0],
         "ladder_rate": 2.0, "ladder_sustained": True, "probe_label": "student", "probe_scenario": "MA", "probe_horizon": 20, "probe_headroom": 0.8,
         "out": "runs/bench-realtime"}  # fmt: skip
    m["ladder"] = [{**row("student", "MA", 1_000_000, 0.1, missed=m_, part="probe", nodes=10000, rate=r), "horizon": 20}
                   for r, m_ in ((10.0, 18), (5.0, 3), (2.0, 0))]  # fmt: skip
    return {**m, **overrides}


def test_report_states_the_rule_the_ladder_and_both_parts(synthetic):
    rows, ans = synthetic
    lines, aggregates = br.render(meta(), rows, ans)
    text = "\n".join(lines)
    for expected in ("- command: `python benchmarks/bench_realtime.py`", "2026-12-18 21:00 UTC", "2 CPU cores", "commit abc1234",
                     "the fastest of 10, 5, 2, 1 Hz at which one probe episode of student (MA at 50 % damage, seed 1000000, 20 steps) "
                     "has no missed step and a step latency p99 within 0.8 of the period", "**2 Hz**", "## The rate ladder at 10,000 nodes", "| 2 | 0 of 20 |", "**the rate**",
                     "Slower rates not tried: 1 Hz.", "## 1,000 nodes at 10 Hz (fixed rate, B = 6)",
                     "## 10,000 nodes at 2 Hz (the ladder's rate, B = 6)", "ΔR vs student"):  # fmt: skip
        assert expected in text, expected
    assert "No rate of the ladder was sustained" not in text and "incomplete" not in text
    fixed = text[text.index("## 1,000 nodes") : text.index("## 10,000 nodes")]
    assert "| greedy | 4 | 0.425 ± 0.299 | -0.0750 ± 0.0854 | 1 / 1 / 2 | 0.213 |" in fixed
    assert "| student | 4 | 0.500 ± 0.258 | (reference) |" in fixed
    assert (
        "| SA-50 | student | 2 | **0.700 ± 0.141** |" in fixed
        and "| MA-50 | student | 2 | **0.300 ± 0.141** |" in fixed
    )
    assert "0.5 (2 of 200)" in fixed  # greedy's missed steps per episode, and of all steps
    assert (
        fixed.index("| SA-50 | student") < fixed.index("| SA-50 | greedy") < fixed.index("| MA-50 | student")
    )  # by scenario, then policy
    assert len(aggregates) == 4 + 6  # per policy (2 parts x 2), per policy and scenario (4 + 2)


def test_report_says_when_no_rate_was_sustained_or_the_run_was_cut(synthetic):
    rows, ans = synthetic
    ladder = [{**r, "missed": 5} for r in meta()["ladder"]]
    text = "\n".join(
        br.render(meta(ladder=ladder, ladder_rate=2.0, ladder_sustained=False, incomplete="interrupted"), rows, ans)[0]
    )
    assert "**No rate of the ladder was sustained**" in text
    assert "use the slowest, 2 Hz" in text and "**incomplete: interrupted**" in text and "**the rate**" not in text


def test_ladder_takes_the_fastest_rate_that_keeps_up_with_headroom_and_stops_there():
    tried = []

    def probe(missed_at, p99_ms=None):
        def run(rate):
            tried.append(rate)
            return {"missed": missed_at.get(rate, 0), "rate_hz": rate, "latency_p99_ms": (p99_ms or {}).get(rate, 10.0)}

        return run

    assert br.climb_ladder([3.0, 10.0, 5.0, 4.0], probe({10.0: 7, 5.0: 1}), 0.8) == (4.0, True)
    assert tried == [10.0, 5.0, 4.0]  # fastest first; 3 Hz is not tried
    tried.clear()
    assert br.climb_ladder([2.0, 1.0], probe({2.0: 3, 1.0: 1}), 0.8) == (1.0, False) and tried == [2.0, 1.0]
    tried.clear()  # no missed step, but a p99 of 0.89 of the period at 2 Hz: not sustained
    assert br.climb_ladder([2.0, 1.0], probe({}, {2.0: 443.0, 1.0: 443.0}), 0.8) == (1.0, True) and tried == [2.0, 1.0]
    assert br.probe_passes({"missed": 0, "rate_hz": 2.0, "latency_p99_ms": 400.0}, 0.8)
    assert not br.probe_passes({"missed": 0, "rate_hz": 2.0, "latency_p99_ms": float("nan")}, 0.8)


@pytest.mark.parametrize("argv, message", [
    (["--policies", "greedy,nope"], "unknown policy 'nope'"),
    (["--policies", "greedy,ga"], "not supported live"),
    (["--scenarios", "SA,XA"], "unknown scenario 'XA'"),
    (["--ladder-rates", "5,0"], "every rate must be a positive number"),
    (["--fixed-rate", "-2"], "every rate must be a positive number"),
    (["--fixed-nodes", "0", "--ladder-nodes", "0"], "nothing to run"),
    (["--ladder-nodes", "5"], "at least 8"),
    (["--episodes", "0"], "--episodes must be at least 1"),
    (["--seed", "10"], "evaluation seeds must start at 1000000"),
    (["--budget", "0"], "--budget"),
    (["--policies", "greedy", "--reference", "kcom"], "--reference 'kcom' is not one of"),
    (["--domain", "300"], "--domain must be a ROS_DOMAIN_ID"),
    (["--time-budget", "1"], "--time-budget must be a fraction of the step period in [0, 1)"),
    (["--probe-headroom", "0"], "--probe-headroom must be a fraction of the step period in (0, 1]"),
])  # fmt: skip
def test_bad_arguments_stop_before_any_run(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        br.main([*argv, "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_tiny_live_run_writes_the_report_and_matches_aus_eval(tmp_path, capsys):
    """185 nodes, Greedy, MA, 1 episode of 5 steps: a fixed part at 10 Hz and a ladder 50, 10 Hz
    (two processes over DDS); with no missed step R is aus-eval's (lockstep) R."""
    from ros_helpers import private_domain

    from aus_policy.evaluate import Job, run_episode

    out, published = tmp_path / "out", tmp_path / "docs" / "realtime.md"
    start = time.monotonic()
    code = br.main(["--fixed-nodes", "185", "--ladder-nodes", "185", "--ladder-rates", "10,50", "--probe-policy", "greedy",
                    "--probe-horizon", "5", "--policies", "greedy", "--scenarios", "MA", "--episodes", "1", "--horizon", "5",
                    "--domain", str(private_domain()), "--out", str(out), "--publish", str(published)])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    assert time.monotonic() - start < 120
    episodes = list(csv.DictReader((out / "episodes.csv").open()))
    parts = [r["part"] for r in episodes]
    probes = [r for r in episodes if r["part"] == "probe"]
    assert parts[0] == "fixed" and parts[-1] == "ladder" and 1 <= len(probes) <= 2 and float(probes[0]["rate_hz"]) == 50
    chosen = float(episodes[-1]["rate_hz"])
    assert chosen == (50 if int(probes[0]["missed"]) == 0 else 10)
    expected = run_episode(Job("greedy", "MA", 0.5, 1_000_000, 5, 185))
    for r in episodes:
        assert (r["policy"], r["scenario"], int(r["seed"]), int(r["budget"]), int(r["horizon"])) == (
            "greedy",
            "MA",
            1_000_000,
            1,
            5,
        )
        assert (
            int(r["answers"]) >= 5 - int(r["missed"]) and float(r["decision_p50_ms"]) > 0
        )  # the listener saw the answers
        if int(r["missed"]) == 0:
            assert float(r["R"]) == pytest.approx(expected["R"], abs=1e-12) and float(r["R_auc"]) == pytest.approx(
                expected["R_auc"], abs=1e-12
            )
    report = (out / "realtime.md").read_text()
    assert (
        published.read_text() == report
        and f"**{chosen:g} Hz**" in report
        and "## 185 nodes at 10 Hz (fixed rate, B = 1)" in report
    )
    answers = list(csv.DictReader((out / "answers.csv").open()))
    assert {a["part"] for a in answers} == set(parts) and all(float(a["decision_ms"]) > 0 for a in answers)
    aggregates = json.loads((out / "realtime.json").read_text())
    assert {(a["part"], a.get("scenario")) for a in aggregates} == {
        ("fixed", None),
        ("ladder", None),
        ("fixed", "MA"),
        ("ladder", "MA"),
    }
    assert (out / "logs" / "fixed-185-10hz-greedy-MA.latency.csv").exists()
