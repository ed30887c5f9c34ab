"""The decision-time benchmarks run, report what they say, and leave the code as they found it
(their figures are not asserted: speed is for `make bench`, not for tests)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

import bench_breakdown  # noqa: E402
import bench_codecs  # noqa: E402
import bench_policies  # noqa: E402

STUDENT = f"student:{REPO / 'models' / 'student.ckpt'}"


def test_breakdown_times_the_parts_inside_act_and_restores_them(tmp_path):
    originals = {label: getattr(owner, name) for label, (owner, name) in bench_breakdown.PARTS.items()}
    bench_breakdown.main(
        ["--sizes", "30", "--episodes", "1", "--policies", f"{STUDENT},greedy", "--out", str(tmp_path)]
    )
    assert {label: getattr(owner, name) for label, (owner, name) in bench_breakdown.PARTS.items()} == originals
    student, greedy = json.loads((tmp_path / "bench_breakdown.json").read_text())
    assert student["policy"] == "student" and student["decision_ms"] > 0
    for label in bench_breakdown.PARTS:
        assert 0 <= student[label] <= student["decision_ms"], label
    assert student["observation"] >= student["node features"] and student["encoder (MGE + orphan attention)"] > 0
    assert (
        greedy["encoder (MGE + orphan attention)"] == 0 and greedy["pair previews"] > 0
    )  # Greedy runs no network, previews every pair


def test_policy_benchmark_ratios_are_medians_of_the_same_run(tmp_path, capsys):
    bench_policies.main(["--sizes", "30", "--episodes", "1", "--policies", f"greedy,mdn,{STUDENT}", "--baselines", "greedy,teacher",
                         "--out", str(tmp_path)])  # fmt: skip
    rows = {r["policy"]: r for r in json.loads((tmp_path / "bench_policies.json").read_text())}
    progress = capsys.readouterr().err.splitlines()  # one line per episode played, as it ends
    assert [line.split(": ")[2].split()[0] for line in progress if line.startswith("bench_policies: 30 nodes")] == [
        "greedy", "mdn", "student"
    ]  # fmt: skip
    assert set(rows) == {"greedy", "mdn", "student"} and all(r["decisions"] == 50 for r in rows.values())
    for row in rows.values():
        assert row["x_greedy"] == pytest.approx(row["median_ms"] / rows["greedy"]["median_ms"])
        assert "x_teacher" not in row  # a baseline that was not measured gives no column
    report = (tmp_path / "bench_policies.md").read_text()
    assert "| x greedy |" in report
    assert (
        f"Made by `python benchmarks/bench_policies.py --sizes 30 --episodes 1 --policies greedy,mdn,{STUDENT}"
        in report
    )
    assert "CPU cores" in report.splitlines()[-1]  # and on what machine


def test_policy_benchmark_with_a_budget_times_whole_action_lists(tmp_path):
    bench_policies.main(["--sizes", "60,400", "--episodes", "1", "--policies", f"greedy,{STUDENT}", "--budget", "auto", "--baselines", "greedy",
                         "--out", str(tmp_path)])  # fmt: skip
    rows = json.loads((tmp_path / "bench_policies.json").read_text())
    assert [(r["nodes"], r["budget"]) for r in rows] == [(60, 1), (60, 1), (400, 3), (400, 3)]
    assert "| nodes | B |" in (tmp_path / "bench_policies.md").read_text()
    from aus_policy.evaluate import Job, run_episode

    greedy_b = run_episode(
        Job("greedy", "MA", 0.5, 1_000_000, 50, 400, budget=3)
    )  # the episode it timed, as aus-eval plays it
    assert rows[2]["mean_R"] == pytest.approx(greedy_b["R"])


@pytest.mark.parametrize("script", [bench_policies, bench_breakdown])
def test_bad_arguments_stop_before_any_timing(script, tmp_path, capsys):
    for argv, message in ((["--sizes", "30,x"], "--sizes must be comma-separated integers"), (["--policies", "greedy,nope"], "unknown policy 'nope'"),
                          (["--episodes", "0"], "--episodes must be at least 1")):  # fmt: skip
        with pytest.raises(SystemExit) as exit_info:
            script.main([*argv, "--out", str(tmp_path / "out")])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("script", [bench_policies, bench_breakdown])
def test_an_unusable_out_stops_before_any_timing(script, tmp_path, capsys):
    (tmp_path / "file").write_text("keep\n")
    for out, message in (
        ("", "argument --out: empty path"),
        (str(tmp_path / "file"), f"argument --out: {tmp_path / 'file'} is a file, not a folder"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            script.main(["--sizes", "30", "--out", out])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
    assert (tmp_path / "file").read_text() == "keep\n" and [p.name for p in tmp_path.iterdir()] == ["file"]


def test_budget_benchmark_compares_greedy_b_with_the_naive_loop_on_the_same_decisions(tmp_path):
    import bench_budget

    bench_budget.main(["--sizes", "60,400", "--episodes", "1", "--steps", "12", "--out", str(tmp_path)])
    small, large = json.loads((tmp_path / "bench_budget.json").read_text())
    assert (small["budget"], large["budget"]) == (1, 3)  # auto: ceil(N / 185)
    assert small["decisions"] == large["decisions"] == 12 and small["naive_decisions"] == 0 < large["naive_decisions"]
    assert large["actions"] > 12 and large["x_lookahead_median"] > 0 and large["naive_over_greedy_b_median"] > 0
    assert "| Greedy-B / lookahead median (p99) |" in (tmp_path / "bench_budget.md").read_text()


@pytest.mark.slow
def test_latency_benchmark_measures_signed_against_insecure_in_the_same_run(tmp_path):
    """Two processes over DDS per half: signed, insecure, signed, insecure; one row per mode and their difference."""
    import bench_latency

    bench_latency.main(
        ["--sizes", "40", "--policies", "greedy", "--steps", "20", "--auth", "both", "--out", str(tmp_path)]
    )
    rows = json.loads((tmp_path / "bench_latency.json").read_text())
    assert [(r["auth"], r["steps"]) for r in rows] == [
        ("on", 100),
        ("off", 100),
    ]  # 2 halves x 1 episode x 50 steps each
    assert all(r["e2e_p50_ms"] >= r["decision_p50_ms"] > 0 for r in rows), rows
    assert sorted(p.name for p in tmp_path.glob("latency-*.csv")) == [
        f"latency-40-greedy-{k}-{a}.csv" for k, a in enumerate(("on", "off", "on", "off"))
    ]
    assert "| 40 | greedy |" in (tmp_path / "bench_latency.md").read_text().split("What authentication costs")[1]


@pytest.mark.slow
def test_latency_benchmark_measures_a_veth_link_against_the_same_host_in_the_same_run(tmp_path):
    """--link both: halves on this host and across two network namespaces, alternating, and what the link adds;
    where namespaces cannot be made, this host only, and the report says why."""
    import bench_latency
    from netns import namespaces, netns_unavailable

    before = set(namespaces()) if netns_unavailable() is None else set()
    bench_latency.main(
        ["--sizes", "40", "--policies", "greedy", "--steps", "20", "--link", "both", "--out", str(tmp_path)]
    )
    rows = json.loads((tmp_path / "bench_latency.json").read_text())
    report = (tmp_path / "bench_latency.md").read_text()
    if why := netns_unavailable():
        assert [(r["link"], r["steps"]) for r in rows] == [("host", 50)] and why in report
        return
    assert [(r["link"], r["steps"]) for r in rows] == [("host", 100), ("veth", 100)]
    assert all(r["e2e_p50_ms"] >= r["decision_p50_ms"] > 0 for r in rows), rows
    assert sorted(p.name for p in tmp_path.glob("latency-*.csv")) == [
        f"latency-40-greedy-{k}-{link}.csv" for k, link in enumerate(("host", "veth", "host", "veth"))
    ]
    assert "| 40 | greedy | on |" in report.split("What the link adds")[1]
    assert set(namespaces()) == before  # the benchmark's two namespaces are gone


def test_codec_benchmark_times_every_topic_and_the_action_lists_of_a_budget(tmp_path):
    """/aus/action and /aus/applied with one action and with B = auto's (3 at 400 nodes), every other topic once."""
    bench_codecs.main(["--sizes", "40,400", "--repeats", "3", "--out", str(tmp_path)])
    rows = json.loads((tmp_path / "bench_codecs.json").read_text())
    listed = [(r["nodes"], r["topic"], r["actions"]) for r in rows]
    for nodes, budget in ((40, 1), (400, 3)):
        lists = [
            (nodes, topic, count) for topic in ("/aus/action", "/aus/applied") for count in dict.fromkeys((1, budget))
        ]
        assert set(lists) <= set(listed), listed
        assert {(nodes, topic) for topic in ("/aus/graph", "/aus/failures", "/aus/metrics")} <= {
            (n, t) for n, t, _ in listed
        }
    assert all(r["bytes"] > 0 and r["median_ms"] > 0 for r in rows), rows
    assert "| 400 | /aus/applied (3 actions) |" in (tmp_path / "bench_codecs.md").read_text()


def test_collection_benchmark_rates_every_collector_against_the_baseline_of_the_same_run(tmp_path):
    import bench_collect

    bench_collect.main(["--nodes", "30", "--workers", "1,2", "--envs", "2", "--compile", "off", "--repeats", "2",
                        "--out", str(tmp_path)])  # fmt: skip
    rows = json.loads((tmp_path / "bench-collect.json").read_text())
    updates = [r for r in rows if "update" in r]
    rows = [r for r in rows if "collector" in r]
    assert [(r["workers"], r["envs_per_worker"], r["compiled"]) for r in rows] == [
        (1, 8, False),
        (1, 2, False),
        (2, 2, False),
    ]
    baseline = rows[0]["steps_per_s"]
    assert rows[0]["vs_baseline"] is None and all(r["calls"] == 2 for r in rows)
    for row in rows[1:]:
        assert row["slowest"] <= row["steps_per_s"] <= row["fastest"]
        assert row["vs_baseline"] == pytest.approx(row["steps_per_s"] / baseline)
    (update,) = updates  # the learner's PPO update, eager only here
    assert (update["compiled"], update["episodes"], update["calls"], update["vs_eager"]) == (False, 8, 2, 1.0)
    assert update["fastest_s"] <= update["median_s"] <= update["slowest_s"]
    assert update["s_per_episode"] == pytest.approx(update["median_s"] / 8)
    assert "load average" in (tmp_path / "bench-collect.md").read_text().splitlines()[-1]  # the conditions it ran in
    with pytest.raises(SystemExit):
        bench_collect.main(["--compile", "maybe", "--out", str(tmp_path / "bad")])
    assert not (tmp_path / "bad").exists()
