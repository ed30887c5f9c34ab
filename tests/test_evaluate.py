"""`aus-eval` (aus_policy.evaluate): outputs, determinism across workers, errors, --help."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import subprocess
import sys
import time
from concurrent.futures import Future
from pathlib import Path

import pytest

from aus_policy import evaluate
from aus_sim.topology import generate
from aus_sim.topology_io import save

AUS_EVAL = Path(sys.executable).with_name("aus-eval")
TINY = ["--policies", "sr,rn", "--scenarios", "MA", "--damage", "0.5", "--seeds", "2", "--nodes", "60"]
REQUIRED_COLUMNS = (
    "policy,scenario,damage,seed,budget,R,R_auc,f0,fmin,restored,t_restored,steps,applied,rejected,noops,act_ms,plan_s,error"
).split(",")


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def without_timing(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k not in evaluate.TIMING_COLUMNS} for row in rows]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """One in-process run on the tiny grid: (output dir, exit code, stdout)."""
    out = tmp_path_factory.mktemp("eval")
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = evaluate.main([*TINY, "--workers", "1", "--out", str(out)])
    return out, code, stdout.getvalue()


def test_results_csv_has_one_row_per_episode_in_grid_order(tiny_run):
    out, code, _ = tiny_run
    assert code == 0
    rows = read_csv(out / "results.csv")
    assert list(rows[0]) == REQUIRED_COLUMNS
    assert [(r["policy"], r["scenario"], r["damage"], r["seed"]) for r in rows] == [
        ("sr", "MA", "0.5", "1000000"),
        ("sr", "MA", "0.5", "1000001"),
        ("rn", "MA", "0.5", "1000000"),
        ("rn", "MA", "0.5", "1000001"),
    ]
    for r in rows:
        assert r["error"] == ""
        assert r["steps"] == "50"
        assert int(r["applied"]) + int(r["rejected"]) + int(r["noops"]) == 50
        assert 0.0 <= float(r["R"]) <= 1.0 and 0.0 <= float(r["R_auc"]) <= 1.0
        assert float(r["act_ms"]) >= 0.0 and float(r["plan_s"]) == 0.0
    assert all(r["applied"] == "0" for r in rows[:2])  # SR never acts


def test_traces_csv_has_every_step_of_every_episode(tiny_run):
    out, _, _ = tiny_run
    traces = read_csv(out / "traces.csv")
    assert len(traces) == 4 * 51
    assert list(traces[0]) == ["policy", "scenario", "damage", "seed", "t", "f", "f_over_f0"]
    assert all(float(r["f_over_f0"]) == 1.0 for r in traces if r["t"] == "0")


def test_two_workers_give_the_same_rows(tiny_run, tmp_path):
    out, _, _ = tiny_run
    assert evaluate.main([*TINY, "--workers", "2", "--out", str(tmp_path)]) == 0
    assert without_timing(read_csv(tmp_path / "results.csv")) == without_timing(read_csv(out / "results.csv"))
    assert (tmp_path / "traces.csv").read_text() == (out / "traces.csv").read_text()


def test_summary_bolds_the_best_mean_and_records_the_run(tiny_run):
    out, _, stdout = tiny_run
    rows = read_csv(out / "results.csv")
    mean = {p: sum(float(r["R"]) for r in rows if r["policy"] == p) / 2 for p in ("sr", "rn")}
    best = max(mean, key=mean.get)
    summary = (out / "summary.md").read_text()
    section = summary.split("## Resilience R")[1].split("##")[0]
    r_table = "\n".join(line for line in section.splitlines() if line.startswith("|"))
    assert "| policy | MA-50 | all |" in r_table
    best_row = next(line for line in r_table.splitlines() if line.startswith(f"| {best} |"))
    assert f"**{mean[best]:.3f} ± " in best_row
    assert "aus-eval --policies sr,rn --scenarios MA" in summary
    assert "1000000..1000001" in summary
    assert "Paired per-seed differences" in summary and "cells won" in summary
    assert "median act_ms" in summary
    assert "results.csv" in stdout and r_table in stdout


def test_a_single_seed_shows_means_without_a_spread(tmp_path):
    assert (
        evaluate.main(
            [*TINY[:-4], "--seeds", "1", "--nodes", "40", "--horizon", "12", "--workers", "1", "--out", str(tmp_path)]
        )
        == 0
    )
    section = (tmp_path / "summary.md").read_text().split("## Resilience R")[1].split("##")[0]
    rows = [line for line in section.splitlines() if line.startswith("| sr |") or line.startswith("| rn |")]
    assert len(rows) == 2 and not any("±" in row for row in rows)


def test_the_summary_counts_the_actions_each_policy_applied(tmp_path):
    """SR never acts (0.0 in every cell), RN does; the counts are the episodes' means, not bolded."""
    assert evaluate.main([*TINY, "--workers", "1", "--out", str(tmp_path)]) == 0
    rows = read_csv(tmp_path / "results.csv")
    section = (tmp_path / "summary.md").read_text().split("## Recovery actions applied per episode")[1].split("##")[0]
    lines = {
        line.split(" | ")[0]: line
        for line in section.splitlines()
        if line.startswith("| sr |") or line.startswith("| rn |")
    }
    rn_mean = sum(int(r["applied"]) for r in rows if r["policy"] == "rn") / sum(r["policy"] == "rn" for r in rows)
    assert lines["| sr"].endswith("| 0.0 |") and lines["| rn"].endswith(f"| {rn_mean:.1f} |") and rn_mean > 0
    assert "**" not in section


def test_paired_differences_against_a_chosen_reference(tmp_path):
    """--reference sr: every other policy's paired ΔR is taken against SR (which never acts,
    so RN's differences are all >= 0); a reference outside --policies is refused."""
    assert evaluate.main([*TINY, "--workers", "1", "--reference", "sr", "--out", str(tmp_path)]) == 0
    rows = read_csv(tmp_path / "results.csv")
    delta = [
        float(a["R"]) - float(b["R"])
        for a, b in zip([r for r in rows if r["policy"] == "rn"], [r for r in rows if r["policy"] == "sr"])
    ]
    section = (tmp_path / "summary.md").read_text().split("## Paired per-seed differences")[1].split("##")[0]
    assert "Reference: **sr** (--reference)" in section
    rn_row = next(line for line in section.splitlines() if line.startswith("| rn |"))
    mean = sum(delta) / len(delta)
    std = (sum((d - mean) ** 2 for d in delta) / (len(delta) - 1)) ** 0.5
    assert f"| {mean:+.4f} ± {std / len(delta) ** 0.5:.4f} | {std:.4f} |" in rn_row
    relative = (tmp_path / "summary.md").read_text().split("## The reference's mean R relative")[1].split("##")[0]
    r_mean = {p: sum(float(r["R"]) for r in rows if r["policy"] == p) / 2 for p in ("sr", "rn")}
    assert f"| rn | {100 * (r_mean['sr'] / r_mean['rn'] - 1):+.1f} % |" in relative
    with pytest.raises(SystemExit):
        evaluate.main([*TINY, "--reference", "greedy", "--out", str(tmp_path)])


def test_a_labelled_policy_runs_under_its_label(tmp_path):
    """LABEL=NAME: the same greedy under two labels gives two identical columns of episodes."""
    assert evaluate.main(["--policies", "mine=greedy,greedy", "--scenarios", "SA", "--damage", "0.5", "--seeds", "1", "--nodes", "40",
                          "--horizon", "12", "--workers", "1", "--reference", "mine", "--out", str(tmp_path)]) == 0  # fmt: skip
    rows = read_csv(tmp_path / "results.csv")
    assert [r["policy"] for r in rows] == ["mine", "greedy"] and rows[0]["R"] == rows[1]["R"]
    assert "Reference: **mine** (--reference)" in (tmp_path / "summary.md").read_text()


def test_a_reference_is_named_as_in_policies_or_by_its_label():
    labels = evaluate.policy_labels(["student:a.ckpt", "greedy"])
    assert evaluate.reference_label("student:a.ckpt", labels) == "student"
    assert evaluate.reference_label("student", labels) == "student"
    assert evaluate.reference_label(None, labels) is None
    with pytest.raises(evaluate.UsageError, match=r"'student:b.ckpt' is not one of the policies \(student, greedy\)"):
        evaluate.reference_label("student:b.ckpt", labels)


def test_curves_png_is_written(tiny_run):
    out, _, _ = tiny_run
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_topology_file_replaces_the_generator(tmp_path):
    path = tmp_path / "swarm.json"
    save(generate(60, seed=7), path)
    args = ["--policies", "sr", "--scenarios", "SA", "--damage", "0.5", "--seeds", "2", "--workers", "1"]
    assert evaluate.main([*args, "--topology", str(path), "--out", str(tmp_path / "out")]) == 0
    rows = read_csv(tmp_path / "out" / "results.csv")
    assert len(rows) == 2 and {r["f0"] for r in rows} == {rows[0]["f0"]}  # one swarm, two attacks
    assert "swarm.json" in (tmp_path / "out" / "summary.md").read_text()


class _Scripted:
    """A stand-in policy: no-ops, raises from step `fail_at` on, reports planning time."""

    def __init__(self, name, fail_at=None):
        self.name, self.fail_at = name, fail_at

    def reset(self, spec):
        self.planning_seconds = 0.5

    def act(self, state):
        if self.fail_at is not None and state.t >= self.fail_at:
            raise RuntimeError(f"boom at t={state.t}")
        return None


def patch_make_policy(monkeypatch, fake) -> None:
    """make_policy where aus-eval looks it up: plan_jobs (cli) checks every policy, each episode (running) makes its own."""
    for module in (evaluate.cli, evaluate.running):
        monkeypatch.setattr(module, "make_policy", fake)


def test_a_failing_policy_keeps_the_other_episodes(monkeypatch, tmp_path, capsys):
    real = evaluate.running.make_policy
    patch_make_policy(monkeypatch, lambda name, **kw: _Scripted(name, 2) if name == "boom" else real(name, **kw))
    code = evaluate.main(["--policies", "sr,boom", *TINY[2:], "--workers", "1", "--out", str(tmp_path)])
    assert code == 1
    rows = read_csv(tmp_path / "results.csv")
    assert [r["policy"] for r in rows] == ["sr", "sr", "boom", "boom"]
    assert all(r["error"] == "" and r["R"] != "" for r in rows[:2])
    for r in rows[2:]:
        assert r["error"] == "RuntimeError: boom at t=2"
        assert r["R"] == "" and r["steps"] == "2" and r["noops"] == "2"
    assert "boom MA-50 seed 1000000 failed: RuntimeError: boom at t=2" in capsys.readouterr().err
    assert "2 failed" in (tmp_path / "summary.md").read_text()


def test_ga_options_reach_make_policy(monkeypatch, tmp_path):
    calls = []

    def fake(name, seed=0, **options):
        calls.append((name, options))
        return _Scripted(name)

    patch_make_policy(monkeypatch, fake)
    args = ["--policies", "ga,sr", "--scenarios", "SA", "--damage", "0.25", "--seeds", "1", "--nodes", "60"]
    assert (
        evaluate.main(
            [*args, "--ga-population", "4", "--ga-generations", "3", "--workers", "1", "--out", str(tmp_path)]
        )
        == 0
    )
    assert ("ga", {"population": 4, "generations": 3}) in calls and ("sr", {}) in calls
    assert [r["plan_s"] for r in read_csv(tmp_path / "results.csv")] == ["0.5", "0.5"]


def _bad_json(tmp_path: Path) -> str:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"format": "aus-topology", "version": 1, "nodes": "nope", "edges": []}))
    return str(path)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--policies", "sr,nosuch"], "nosuch"),
        (["--policies", "student"], "a learned policy is a checkpoint, student:PATH"),
        (["--scenarios", "sa,SA"], "repeated entries in 'SA,SA'"),
        (["--policies", "ga", "--ga-population", "0"], "population"),
        (["--scenarios", "SA,XA"], "XA"),
        (["--damage", "0.5,1.5"], "[0, 1]"),
        (["--damage", "half"], "--damage"),
        (["--seeds", "0"], "--seeds"),
        (["--seed", "5"], "--seed"),
        (["--topology", "/nonexistent/swarm.json"], "--topology"),
        (["--topology", "BAD_JSON"], "nodes must be a list"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(args, message, tmp_path, capsys):
    args = [_bad_json(tmp_path) if a == "BAD_JSON" else a for a in args]
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main([*args, "--workers", "1", "--out", str(out)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("aus-eval: error: ") and err.count("\n") == 1 and message in err
    assert not (out / "results.csv").exists()


def test_help_runs_as_a_command():
    done = subprocess.run([str(AUS_EVAL), "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    for option in ("--policies", "--scenarios", "--damage", "--seeds", "--seed", "--nodes", "--topology",
                   "--horizon", "--ga-population", "--ga-generations", "--workers", "--backend", "--address", "--out", "--merge", "--resume"):  # fmt: skip
        assert option in done.stdout
    assert (
        "seed k of a cell is S + k" in done.stdout and "EVAL_SEED_START" in done.stdout and "0..999999" in done.stdout
    )


def test_topology_without_loops_is_refused_up_front(tmp_path, capsys):
    from conftest import hand_topology

    from aus_policy.evaluate import main
    from aus_sim.topology_io import save

    path = tmp_path / "no_loops.json"
    save(
        hand_topology(
            [("T0", "T", "active"), ("S0", "S", "active"), ("D0", "D", "active"), ("I0", "I", "active")],
            [("T0", "S0"), ("S0", "D0")],
        ),
        path,
    )
    with pytest.raises(SystemExit) as exit_info:
        main(["--policies", "sr", "--topology", str(path), "--seeds", "1", "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert "no operation loop" in capsys.readouterr().err


def test_in_process_episodes_use_one_torch_thread_and_restore_it(monkeypatch, tmp_path):
    """--workers 1 decides with one torch thread, as worker processes do, and leaves the
    caller's setting as it was."""
    import torch

    seen = []

    class CountsThreads(_Scripted):
        def act(self, state):
            seen.append(torch.get_num_threads())
            return None

    patch_make_policy(monkeypatch, lambda name, **kw: CountsThreads(name))
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert evaluate.main(["--policies", "sr", *TINY[2:], "--workers", "1", "--out", str(tmp_path)]) == 0
        assert set(seen) == {1} and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_merge_of_one_run_reproduces_its_outputs(tiny_run, tmp_path):
    out, _, _ = tiny_run
    assert evaluate.main(["--merge", str(out), "--out", str(tmp_path)]) == 0
    assert (tmp_path / "results.csv").read_text() == (out / "results.csv").read_text()
    assert (tmp_path / "traces.csv").read_text() == (out / "traces.csv").read_text()
    original, merged = ((d / "summary.md").read_text() for d in (out, tmp_path))
    assert merged.split("## Resilience R")[1] == original.split("## Resilience R")[1]
    assert f"from {out}: 4 episodes; its command: `aus-eval --policies sr,rn" in merged
    assert "- swarm: generated, 60 nodes, one realization per seed; horizon 50 steps" in merged
    assert (tmp_path / "curves.png").read_bytes()[:4] == b"\x89PNG"


def test_merge_replaces_the_episodes_of_a_rerun(tiny_run, tmp_path):
    """A later run's episode replaces the earlier one with the same policy, cell and seed;
    the grid order of the first run is kept and the others' rows follow."""
    out, _, _ = tiny_run
    rerun = tmp_path / "rerun"
    assert evaluate.main(["--policies", "rn,mdn", *TINY[2:], "--workers", "1", "--out", str(rerun)]) == 0
    rows = read_csv(rerun / "results.csv")
    rows[0]["R"] = "0.123456"  # as if rn had changed
    with open(rerun / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, REQUIRED_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    merged_dir = tmp_path / "merged"
    assert evaluate.main(["--merge", f"{out},{rerun}", "--reference", "sr", "--out", str(merged_dir)]) == 0
    merged = read_csv(merged_dir / "results.csv")
    assert [(r["policy"], r["seed"]) for r in merged] == [
        ("sr", "1000000"), ("sr", "1000001"), ("rn", "1000000"), ("rn", "1000001"), ("mdn", "1000000"), ("mdn", "1000001"),
    ]  # fmt: skip
    assert merged[2]["R"] == "0.123456" and merged[3] == rows[1]
    summary = (merged_dir / "summary.md").read_text()
    assert f"from {rerun}: 4 episodes, replacing 2 of the runs before" in summary
    assert "Reference: **sr** (--reference)" in summary


def test_merge_keeps_failed_episodes(monkeypatch, tmp_path):
    patch_make_policy(monkeypatch, lambda name, **kw: _Scripted(name, 2))
    assert evaluate.main(["--policies", "boom", *TINY[2:], "--workers", "1", "--out", str(tmp_path / "run")]) == 1
    assert evaluate.main(["--merge", str(tmp_path / "run"), "--out", str(tmp_path / "merged")]) == 1
    assert (tmp_path / "merged" / "results.csv").read_text() == (tmp_path / "run" / "results.csv").read_text()


def _truncate_results(run: Path, tmp_path: Path) -> str:
    copy = tmp_path / "truncated"
    copy.mkdir()
    (copy / "traces.csv").write_text((run / "traces.csv").read_text())
    text = (run / "results.csv").read_text()
    (copy / "results.csv").write_text(text[: len(text) - 40])  # the last row cut short
    return str(copy)


def _only_headers(run: Path, tmp_path: Path) -> str:
    copy = tmp_path / "empty"
    copy.mkdir()
    for name in ("results.csv", "traces.csv"):
        (copy / name).write_text((run / name).read_text().splitlines(keepends=True)[0])
    return str(copy)


def _lose_a_trace_point(run: Path, tmp_path: Path) -> str:
    copy = tmp_path / "short-trace"
    copy.mkdir()
    (copy / "results.csv").write_text((run / "results.csv").read_text())
    (copy / "traces.csv").write_text("".join((run / "traces.csv").read_text().splitlines(keepends=True)[:-1]))
    return str(copy)


def _another_horizon(run: Path, tmp_path: Path) -> str:
    other = tmp_path / "horizon-30"
    assert evaluate.main([*TINY, "--horizon", "30", "--workers", "1", "--out", str(other)]) == 0
    return f"{run},{other}"


@pytest.mark.parametrize(
    "make_args, message",
    [
        (lambda run, tmp: ["--merge", run, "--seeds", "3"], "--seeds cannot be used with it"),
        (lambda run, tmp: ["--merge", _another_horizon(Path(run), tmp)], "ran on different swarms or horizons"),
        (lambda run, tmp: ["--merge", run, "--out", run], "would replace its results"),
        (lambda run, tmp: ["--merge", str(tmp / "nowhere")], "cannot read"),
        (lambda run, tmp: ["--merge", run, "--reference", "greedy"], "is not one of the policies (sr, rn)"),
        (lambda run, tmp: ["--merge", _truncate_results(Path(run), tmp)], "results.csv line 5: expected 18 fields"),
        (lambda run, tmp: ["--merge", _only_headers(Path(run), tmp)], "hold no episodes"),
        (
            lambda run, tmp: ["--merge", _lose_a_trace_point(Path(run), tmp)],
            "50 points for rn MA-50 seed 1000001, which ran 50 steps",
        ),
    ],
)
def test_merge_refuses_bad_input_with_one_line(tiny_run, make_args, message, tmp_path, capsys):
    run = str(tiny_run[0])
    args = make_args(run, tmp_path)
    capsys.readouterr()  # what making the arguments printed
    if "--out" not in args:
        args += ["--out", str(tmp_path / "out")]
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main(args)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("aus-eval: error: ") and err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "out" / "results.csv").exists()
    assert (tiny_run[0] / "results.csv").exists()


def _interrupted_copy(run: Path, tmp_path: Path, keep: tuple[int, ...]) -> Path:
    """`run` as if interrupted with only the results rows `keep` written (traces.csv as written)."""
    copy = tmp_path / "interrupted"
    copy.mkdir()
    lines = (run / "results.csv").read_text().splitlines(keepends=True)
    (copy / "results.csv").write_text(lines[0] + "".join(lines[1 + k] for k in keep))
    for name in ("traces.csv", "summary.md"):
        (copy / name).write_text((run / name).read_text())
    return copy


def test_resume_runs_only_the_missing_episodes_and_gives_the_same_results(tiny_run, tmp_path, capsys):
    run = tiny_run[0]
    resumed = _interrupted_copy(run, tmp_path, keep=(0, 3))
    assert evaluate.main([*TINY, "--workers", "1", "--resume", "--out", str(resumed)]) == 0
    assert "aus-eval: resuming " + str(resumed) + ": 2 of 4 episodes kept, 2 to run" in capsys.readouterr().err
    assert without_timing(read_csv(resumed / "results.csv")) == without_timing(read_csv(run / "results.csv"))
    assert read_csv(resumed / "results.csv")[3] == read_csv(run / "results.csv")[3]  # kept as written, timing too
    assert (resumed / "traces.csv").read_text() == (run / "traces.csv").read_text()
    summary = (resumed / "summary.md").read_text()
    assert (
        "- episodes: 4, 2 of them kept from the interrupted run (--resume)" in summary and "incomplete" not in summary
    )


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--policies", "sr"], "holds 2 episodes this command does not plan (such as rn MA-50 seed 1000000)"),
        (["--nodes", "70"], "is a run on another swarm (generated, 60 nodes"),
    ],
)
def test_resume_refuses_a_run_of_other_options(tiny_run, tmp_path, capsys, extra, message):
    resumed = _interrupted_copy(tiny_run[0], tmp_path, keep=(0, 2, 3))
    before = (resumed / "results.csv").read_text()
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main([*TINY, *extra, "--workers", "1", "--resume", "--out", str(resumed)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("aus-eval: error: --resume: ") and message in err, err
    assert (resumed / "results.csv").read_text() == before


def test_resume_needs_a_run_to_resume(tmp_path, capsys):
    with pytest.raises(SystemExit):
        evaluate.main([*TINY, "--resume", "--out", str(tmp_path)])
    assert (
        "--resume: " + str(tmp_path) + " holds no results.csv (nothing to resume; run without --resume)"
        in capsys.readouterr().err
    )


def _row(policy, scenario, damage, seed, R, error=""):
    return {"policy": policy, "scenario": scenario, "damage": damage, "seed": seed, "R": R, "error": error}


def test_paired_table_counts_the_cells_a_policy_is_clearly_ahead_or_behind_in():
    ahead = [0.1, 0.12, 0.11]  # SA-50: a steady gain, far beyond two standard errors
    noisy = [0.3, -0.3, 0.05]  # DA-50: a positive mean inside the noise
    behind = [-0.2, -0.21, -0.19]  # MA-50
    rows = [_row("b", sc, 0.5, seed, 0.5) for sc in ("SA", "DA", "MA") for seed in range(3)]
    rows += [
        _row("a", sc, 0.5, seed, 0.5 + d)
        for sc, diffs in (("SA", ahead), ("DA", noisy), ("MA", behind))
        for seed, d in enumerate(diffs)
    ]
    table = evaluate.report._paired_table(evaluate.paired(rows, "b"))
    assert table.splitlines()[-1].endswith("| 2 / 3 | 1 / 1 of 3 |"), table  # won in SA and DA, clearly only in SA
    one_seed = [row for row in rows if row["seed"] == 0]
    assert (
        evaluate.report._paired_table(evaluate.paired(one_seed, "b")).splitlines()[-1].endswith("| 2 / 3 | — |")
    )  # no spread to test


def test_robustness_series_is_mean_and_std_per_damage_in_order():
    rows = [
        _row("a", "SA", 0.5, 1, 0.4), _row("a", "SA", 0.5, 2, 0.6), _row("a", "SA", 0.25, 1, 0.9), _row("a", "SA", 0.25, 2, 0.9),
        _row("a", "MA", 0.5, 1, 0.2), _row("a", "MA", 0.5, 2, 0.0, error="boom"),
        _row("b", "SA", 0.25, 1, 0.8),
    ]  # fmt: skip
    series = evaluate.robustness_series(rows)
    assert list(series) == ["SA", "MA"]
    (d1, m1, s1), (d2, m2, s2) = series["SA"]["a"]
    assert (d1, d2) == (0.25, 0.5) and m1 == pytest.approx(0.9) and s1 == 0.0
    assert m2 == pytest.approx(0.5) and s2 == pytest.approx(0.1414, abs=1e-4)
    assert series["MA"]["a"] == [(0.5, 0.2, 0.0)]  # the failed episode is left out
    assert series["SA"]["b"] == [(0.25, 0.8, 0.0)] and series["MA"]["b"] == []


def test_robustness_png_only_with_several_damage_ratios(tiny_run, tmp_path):
    assert not (tiny_run[0] / "robustness.png").exists()  # one damage ratio
    args = [
        "--policies",
        "sr",
        "--scenarios",
        "MA",
        "--damage",
        "0.25,0.5",
        "--seeds",
        "1",
        "--nodes",
        "60",
        "--workers",
        "1",
    ]
    assert evaluate.main([*args, "--out", str(tmp_path)]) == 0
    assert (tmp_path / "robustness.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_progress_in_a_log_is_a_line_per_tenth_of_the_episodes(monkeypatch, capsys):
    """stderr not a terminal (a log file, CI): plain lines, not a progress bar's carriage returns."""
    monkeypatch.setattr(evaluate.running, "completed", lambda jobs, *engine: ((i, {"i": i}) for i in range(len(jobs))))
    rows = evaluate.run_jobs([None] * 25, workers=2)
    assert rows == [{"i": i} for i in range(25)]
    lines = capsys.readouterr().err.splitlines()
    assert [line.split(",")[0] for line in lines] == [
        f"aus-eval: {done}/25 episodes" for done in (2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 25)
    ]
    assert "\r" not in "".join(lines)


def test_ctrl_c_in_run_jobs_keeps_the_finished_rows_in_job_order(monkeypatch):
    def completed(jobs, *engine):
        yield 3, {"i": 3}
        yield 1, {"i": 1}
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate.running, "completed", completed)
    with pytest.raises(evaluate.Interrupted) as stop:
        evaluate.run_jobs([None] * 5, workers=2)
    assert stop.value.rows == [{"i": 1}, {"i": 3}] and stop.value.total == 5
    assert isinstance(stop.value, KeyboardInterrupt)  # callers that do not keep the rows stop as on Ctrl-C
    assert str(stop.value) == "interrupted after 2 of 5 episodes"


def test_as_finished_keeps_at_most_capacity_episodes_in_flight():
    """No episode waits in a backend's queue: one is submitted only when another finished."""
    submitted, rows, most = 0, [], 0

    def submit(job):
        nonlocal submitted, most
        submitted += 1
        most = max(most, submitted - len(rows))
        future = Future()
        future.set_result({"job": job})
        return future

    for row in evaluate.running.as_finished(list("abcde"), submit, capacity=2):
        rows.append(row)
    assert sorted(rows) == [(k, {"job": job}) for k, job in enumerate("abcde")] and most == 2


def test_time_left_is_the_mean_pace_times_the_steps_left():
    now = time.monotonic()
    assert evaluate.time_left(now - 60, 1, 4) == "eta 3 min"  # 60 s a step, 3 to go
    assert evaluate.time_left(now - 30, 3, 4) == "eta 10 s"
    assert evaluate.time_left(now, 4, 4) == "eta 0 s"


def test_scenarios_are_taken_in_any_case(tmp_path):
    """As aus-sim and aus-run take them: `ma` is MA, the same attack and the same episode."""
    for name, scenarios in (("lower", "ma"), ("upper", "MA")):
        assert evaluate.main(["--policies", "mdn", "--scenarios", scenarios, "--damage", "0.5", "--seeds", "1", "--nodes", "40",
                              "--horizon", "12", "--workers", "1", "--out", str(tmp_path / name)]) == 0  # fmt: skip
    lower, upper = (read_csv(tmp_path / name / "results.csv") for name in ("lower", "upper"))
    assert [r["scenario"] for r in lower] == ["MA"] and [r["R"] for r in lower] == [r["R"] for r in upper]


@pytest.mark.slow  # a subprocess run: seconds
def test_workers_do_not_outlive_a_parent_killed_outright(tmp_path):
    """The workers ignore SIGINT and SIGTERM (their parent stops the run), so after a SIGKILL of aus-eval
    they would wait for work forever: the kernel kills them with it (PR_SET_PDEATHSIG)."""
    import os
    import signal

    run = subprocess.Popen([sys.executable, "-m", "aus_policy.evaluate", "--nodes", "185", "--policies", "greedy", "--seeds", "20",
                            "--scenarios", "MA", "--damage", "0.5", "--workers", "2", "--out", str(tmp_path / "out")],
                           stderr=subprocess.PIPE, text=True)  # fmt: skip

    def children() -> list[int]:
        path = Path(f"/proc/{run.pid}/task/{run.pid}/children")
        return [int(p) for p in path.read_text().split()] if path.exists() else []

    deadline = time.monotonic() + 60
    while len(workers := children()) < 2 and time.monotonic() < deadline and run.poll() is None:
        time.sleep(0.05)
    assert len(workers) >= 2, f"no worker pool seen: {run.poll()}"
    os.kill(run.pid, signal.SIGKILL)
    run.wait(10)
    deadline = time.monotonic() + 10
    while any(
        Path(f"/proc/{pid}").exists() and "Z" not in Path(f"/proc/{pid}/stat").read_text().split()[2] for pid in workers
    ):
        assert time.monotonic() < deadline, f"workers {workers} outlived their parent"
        time.sleep(0.05)


def _dies_on_its_first_try(job: tuple[str, int]) -> int:
    """A worker's task: job 2 kills its worker process the first time (as the OOM killer would)."""
    folder, k = job
    marker = Path(folder) / f"{k}.tried"
    if k == 2 and not marker.exists():
        marker.touch()
        os._exit(1)
    return 10 * k


def test_a_lost_local_worker_costs_only_the_episodes_in_flight(tmp_path, capsys):
    jobs = [(str(tmp_path), k) for k in range(6)]
    assert sorted(evaluate.completed(jobs, _dies_on_its_first_try, 2)) == [(k, 10 * k) for k in range(6)]
    assert "a worker process died: rerunning episode 3 of 6" in capsys.readouterr().err
