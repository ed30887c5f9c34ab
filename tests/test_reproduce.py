"""make reproduce (training/reproduce.py, reproduction_report.py): the rules its report rests on,
and make reproduce-quick end to end, every experiment on a tiny budget."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "training"))

import reproduce  # noqa: E402
import reproduction_report  # noqa: E402

from aus_policy.checkpoint import load_checkpoint  # noqa: E402
from aus_policy.evaluate.plots import POLICY_STYLES, policy_style  # noqa: E402


def points(values, every=10):
    return [{"episodes": every * k, "R": v} for k, v in enumerate(values)]


def test_convergence_is_the_first_episode_after_which_the_moving_average_stays_within_one_percent():
    rising = [0.1, 0.3, 0.5, 0.6, 0.65, 0.68, 0.69, 0.70, 0.70, 0.70, 0.70, 0.70]
    episode, final = reproduction_report.convergence(points(rising))
    average = np.convolve(rising, np.ones(5) / 5, "valid")
    assert final == pytest.approx(average[-1])
    first = int(np.flatnonzero(np.abs(average - final) > 0.01 * final)[-1]) + 1  # the window after the last one outside
    assert episode == 10 * (first + 4)
    assert reproduction_report.convergence(points([0.5] * 8)) == (40, 0.5)  # flat: converged at its first window
    assert reproduction_report.convergence(points([0.5] * 4)) is None  # too short for one window


def test_a_cell_is_noisy_when_some_policy_standard_error_exceeds_the_threshold():
    rows = [{"policy": p, "scenario": "SA", "damage": 0.5, "seed": s, "R": R, "error": ""}
            for p, values in (("steady", [0.5, 0.51, 0.49, 0.5]), ("bimodal", [0.0, 1.0, 0.0, 1.0])) for s, R in enumerate(values)]  # fmt: skip
    rows += [{"policy": "steady", "scenario": "MA", "damage": 0.5, "seed": s, "R": 0.3, "error": ""} for s in range(4)]
    assert reproduce.noisy_cells(rows) == {("SA", 0.5): pytest.approx(0.5 / np.sqrt(4) * np.sqrt(4 / 3))}
    assert reproduce.noisy_cells(rows, threshold=0.5) == {}


def test_the_full_methods_student_plays_until_the_curves_episodes():
    budget = reproduce.BUDGETS["full"]
    played = budget.student_buffer + (reproduce.student_epochs(budget) - 1) * budget.student_buffer // 4
    assert budget.curve_episodes - budget.snapshot_at <= played < budget.curve_episodes - budget.snapshot_at + 16


def test_every_policy_has_its_own_colour_and_marker():
    colours = [style[0] for style in POLICY_STYLES.values()]
    markers = [style[1] for style in POLICY_STYLES.values()]
    assert len(set(colours)) == len(colours) and len(set(markers)) == len(markers)
    assert {*reproduce.TABLE2, "rollout", "greedy2"} <= set(POLICY_STYLES)
    others = ["student", "mine-a", "mine-b"]
    assert policy_style("mine-a", others) != policy_style("mine-b", others)  # hand-named checkpoints differ too


def test_the_seconds_per_episode_of_the_full_method_weigh_its_two_parts():
    timing = {"teacher": {"s_per_episode": 2.0}, "student": {"s_per_episode": 1.0}}
    assert reproduction_report.seconds_per_episode("full", timing, 1500, 1000) == pytest.approx(
        (1000 * 2 + 500 * 1) / 1500
    )
    assert reproduction_report.seconds_per_episode("full", timing, 800, 1000) == 2.0
    assert reproduction_report.seconds_per_episode("cgppo", timing, 800, 1000) is None


def test_the_wall_time_says_which_experiments_resumed_earlier_work():
    stages = {"table2": {"wall_s": 600.0}, "fig5": {"wall_s": 120.0, "resumed": True}}
    text = reproduction_report.wall_time(stages)
    assert text.startswith("Wall time: 12 min (table2 10.0, fig5 2.0 resumed min).") and "counts only the part" in text
    assert reproduction_report.wall_time({"table2": {"wall_s": 600.0}}) == "Wall time: 10 min (table2 10.0 min)."


def test_fig6s_axis_starts_after_the_demonstrations_and_the_full_method_after_the_snapshot(tmp_path):
    for k in range(3):  # the demonstrations, one bag folder each as record_demos.py writes them
        (tmp_path / "demos" / f"episode_{k:05d}").mkdir(parents=True)
        (tmp_path / "demos" / f"episode_{k:05d}" / f"episode_{k:05d}.mcap").write_bytes(b"")
    for run, rows in (("teacher", "0,0.5\n8,0.6\n16,0.7\n"), ("cgppo", "0,0.4\n"), ("student", "4,0.8\n")):
        (tmp_path / run).mkdir()
        (tmp_path / run / "progress.csv").write_text("episodes,validation_R\n" + rows)
    (tmp_path / "teacher" / "config.json").write_text(json.dumps({"args": {"snapshot_at": 8}}))
    series = reproduction_report.curves(tmp_path)
    assert [p["episodes"] for p in series["teacher"]] == [3, 11, 19] and series["cgppo"][0]["episodes"] == 3
    assert [(p["episodes"], p["R"]) for p in series["full"]] == [(3, 0.5), (11, 0.6), (15, 0.8)]


def test_fig6s_last_models_are_paired_against_the_full_methods():
    """ΔR of each other curve's last model against the full method's, with its standard error
    and the cells where it is clearly ahead or behind."""
    rows = []
    for mode, full, teacher in (("SA", 0.70, 0.60), ("DA", 0.80, 0.80), ("IA", 0.50, 0.52), ("MA", 0.40, 0.30)):
        for seed, noise in enumerate((0.0, 0.01, -0.01, 0.02)):
            for policy, R in (("full", full + noise), ("teacher", teacher + noise), ("cgppo", full + noise - 0.05)):
                rows.append(
                    {"policy": policy, "scenario": mode, "damage": 0.5, "seed": seed, "R": R, "R_auc": R, "error": ""}
                )
    lines, behind = reproduction_report.final_models(rows)
    assert behind["teacher"] == pytest.approx(
        (-0.045, np.std([-0.1] * 4 + [0.0] * 4 + [0.02] * 4 + [-0.1] * 4, ddof=1) / 4)
    )
    assert behind["cgppo"] == pytest.approx((-0.05, 0.0))
    teacher_row = next(line for line in lines if line.startswith("| w/o MPA"))
    assert teacher_row.endswith("| -0.0450 ± 0.0143 | 1 / 2 |")  # ahead under IA, behind under SA and MA


def test_a_fig6_rerun_keeps_the_lanes_that_finished_and_trains_the_rest(tmp_path, monkeypatch):
    """The teacher's and CGPPO's finished runs (their options, last episode and checkpoints) are
    kept; the student, interrupted, is moved aside and trained again from the teacher's snapshot."""
    args, budget, out = reproduce.Args(), reproduce.BUDGETS["quick"], tmp_path / "fig6"
    (out / "demos").mkdir(parents=True)
    for method, extra in (("teacher", {"snapshot_at": budget.snapshot_at}), ("cgppo", {})):
        run = out / method
        run.mkdir()
        options = reproduce.ppo_curve(args, budget, out, method)
        recorded = {option[2:].replace("-", "_"): value for option, value in zip(options[::2], options[1::2])}
        (run / "config.json").write_text(json.dumps({"args": {**recorded, **extra}}))
        (run / "progress.csv").write_text(f"iteration,episodes\n0,0\n9,{budget.curve_episodes}\n")
        for name in ("best.ckpt", "last.ckpt", "snapshot.ckpt"):
            (run / name).write_bytes(b"")
    (out / "student" / "bags" / "episode-0").mkdir(parents=True)  # the interrupted student's
    started = []

    class Finished:
        returncode = 0

        def wait(self):
            return 0

    monkeypatch.setattr(reproduce, "run_script_logged", lambda script, argv, log: started.append(argv) or Finished())
    monkeypatch.setattr(reproduce, "aus_eval", lambda argv: started.append(argv[:2]))
    reproduce.fig6(args, budget, out)
    final = [
        f"full=student:{out}/student/last.ckpt,teacher=teacher:{out}/teacher/last.ckpt,cgppo=cgppo:{out}/cgppo/last.ckpt"
    ]
    assert started == [
        reproduce.student_curve(args, budget, out),
        ["--policies", *final],
    ]  # then the last models, paired
    assert (out / "student.unfinished" / "bags" / "episode-0").is_dir() and not (out / "student").exists()

    class Failed(Finished):  # a teacher that dies before its snapshot: the student never starts
        returncode, args = 1, ["python", "train_teacher.py"]

        def poll(self):
            return 1

        wait = poll

    started.clear()
    (out / "teacher" / "snapshot.ckpt").unlink()
    (out / "teacher" / "last.ckpt").unlink()
    monkeypatch.setattr(reproduce, "run_script_logged", lambda script, argv, log: started.append(script) or Failed())
    with pytest.raises(SystemExit, match="train_teacher.py failed"):
        reproduce.fig6(args, budget, out)
    assert started == ["train_teacher.py"]  # CGPPO was kept: finished earlier


@pytest.mark.slow  # make reproduce-quick: about 3 minutes on 2 cores
def test_reproduce_quick_runs_every_experiment_and_writes_the_report(tmp_path):
    out, report = tmp_path / "run", tmp_path / "docs" / "reproduction.md"
    command = [sys.executable, "training/reproduce.py", "--budget", "quick", "--out", str(out), "--report", str(report)]
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    stages = json.loads((out / "stages.json").read_text())
    assert list(stages) == list(reproduce.STAGES)
    text = report.read_text()
    verdicts = text.split("## Verdicts")[1].split("\n## ")[0]
    assert verdicts.count("\n| ") == 1 + 6  # the header and one row per result
    assert "**missing**" not in verdicts
    for section in ("## Table 2", "## Table 3", "## Fig 4", "## Fig 5", "## Fig 6", "## Table 4"):
        assert section in text
    for policy in reproduce.TABLE2:
        assert f"| {reproduction_report.name(policy)} |" in text
    assert "(paper 0.813)" in text and "1.78 s, 2354, 4190 s, 0.798" in text
    for figure in ("table2.png", "fig4.png", "fig5.png", "fig6.png"):
        assert (report.with_suffix("") / figure).stat().st_size > 10_000
    budget = reproduce.BUDGETS["quick"]
    snapshot = load_checkpoint(out / "fig6" / "teacher" / "snapshot.ckpt")
    assert snapshot.extra["episodes"] == budget.snapshot_at
    timing = json.loads((out / "table4" / "timing.json").read_text())
    assert set(timing) == {"teacher", "cgppo", "student"} and all(t["s_per_episode"] > 0 for t in timing.values())

    again = subprocess.run([*command, "--only", "table2,fig6"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    assert "=== table2: done earlier" in again.stdout and "=== fig6: done earlier" in again.stdout


def test_a_missing_checkpoint_is_refused_before_any_work(tmp_path):
    done = subprocess.run([sys.executable, "training/reproduce.py", "--budget", "quick", "--models", str(tmp_path), "--out", str(tmp_path / "run")],
                          cwd=REPO, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2 and "no student.ckpt" in done.stderr and not (tmp_path / "run").exists()


def test_an_unwritable_report_and_a_missing_run_are_refused_before_any_work(tmp_path):
    done = subprocess.run([sys.executable, "training/reproduce.py", "--budget", "quick", "--report", "README.md/r.md", "--out", str(tmp_path / "run")],
                          cwd=REPO, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2 and "--report: cannot create" in done.stderr and not (tmp_path / "run").exists()
    done = subprocess.run([sys.executable, "training/reproduction_report.py", "--run", str(tmp_path), "--report", str(tmp_path / "r.md")],
                          cwd=REPO, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert (
        done.returncode == 2
        and "no training/reproduce.py run there" in done.stderr
        and not (tmp_path / "r.md").exists()
    )
