"""The training scripts refuse bad arguments with a clear message before any work starts, and
a rerun keeps only the trainings finished with the same options."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "training"))

import curve_report
import lambda_grid
import pipeline
import pretrain_mge
import record_demos
import shortlist_sweep
import train_student
import train_teacher
from cli import finished_training

CASES = [
    (
        train_teacher,
        ["--warm-start-bags", "/no/such/bags"],
        "--warm-start-bags /no/such/bags: no such file or directory",
    ),
    (
        train_teacher,
        ["--warm-start-bags", "docs"],
        "--warm-start-bags docs: no MCAP bag found (no *.mcap file under it) (record some",
    ),
    (train_teacher, ["--init", "/no/such.ckpt"], "--init /no/such.ckpt: no such file"),
    (
        train_teacher,
        ["--init", "models/student.ckpt"],
        "--init models/student.ckpt: holds a 'student' checkpoint, expected 'teacher'",
    ),
    (train_teacher, ["--method", "student"], "--method must be one of"),
    (train_teacher, ["--damages", "0.5,1.5"], "--damages must be comma-separated fractions in (0, 1)"),
    (train_student, ["--bags", "/no/such/bags"], "--bags /no/such/bags: no such file or directory"),
    (train_student, ["--bags", "docs"], "--bags docs: no MCAP bag found"),
    (train_student, ["--teacher", "/no/such.ckpt"], "--teacher /no/such.ckpt: no such file"),
    (train_student, ["--teacher", "README.md"], "--teacher README.md: not an aus-checkpoint file"),
    (
        train_student,
        ["--init", "models/teacher.ckpt"],
        "--init models/teacher.ckpt: holds a 'teacher' checkpoint, expected 'student'",
    ),
    (train_student, ["--agent", "teacher"], "--agent must be one of student, student-joint, student-factored"),
    (train_student, ["--validation-seeds", "-2"], "--validation-seeds must be at least 0, got -2"),
    (train_student, ["--learning-rate", "0"], "--learning-rate must be positive, got 0.0"),
    (train_student, ["--teacher-updates", "maybe"], "argument --teacher-updates: invalid boolean value: 'maybe'"),
    (train_teacher, ["--warm-start-lr", "-1"], "--warm-start-lr must be positive, got -1.0"),
    (train_teacher, ["--validate-every", "-1"], "--validate-every must be at least 0, got -1"),
    (record_demos, ["--policy", "nope"], "unknown policy 'nope'"),
    (record_demos, ["--backend", "spark"], "--backend must be one of local, ray, got 'spark'"),
    (record_demos, ["--address", "127.0.0.1:6379"], "--address joins a Ray cluster: it needs --backend ray"),
    (shortlist_sweep, ["--sizes", "8,-1"], "--sizes must be 0 (every node) or positive"),
    (shortlist_sweep, ["--student", "/no/such.ckpt"], "--student /no/such.ckpt: no such file"),
    (
        shortlist_sweep,
        ["--student", "models/teacher.ckpt"],
        "--student models/teacher.ckpt: holds a 'teacher' checkpoint, expected 'student'",
    ),
    (shortlist_sweep, ["--sizes", "8,,16"], "--sizes: empty item in '8,,16'"),
    (lambda_grid, ["--bags", "/no/such/bags"], "--bags /no/such/bags: no such file or directory"),
    (lambda_grid, ["--bags", "docs"], "--bags docs: no MCAP bag found"),
    (lambda_grid, [], "give the teacher's episodes either as --bags DIR or as --teacher CKPT"),
    (lambda_grid, ["--teacher", "/no/such.ckpt"], "--teacher /no/such.ckpt: no such file"),
    (lambda_grid, ["--teacher", "README.md"], "--teacher README.md: not an aus-checkpoint file"),
    (lambda_grid, ["--bags", "docs", "--grid", "1:0.5,"], "--grid: empty item in '1:0.5,'"),
    (
        lambda_grid,
        ["--teacher", "models/teacher.ckpt", "--teacher-episodes", "1"],
        "--teacher-episodes must be at least 2",
    ),
    (lambda_grid, ["--grid", "1:0,2"], "--grid: each point needs two non-negative weights"),
    (lambda_grid, ["--grid", "1:0,0:0.5"], "--grid must contain the default weights 1:0.5"),
    (pretrain_mge, ["--bags", "/no/such/bags"], "--bags /no/such/bags: no such file or directory"),
    (pretrain_mge, ["--bags", "docs"], "--bags docs: no MCAP bag found"),
    (pretrain_mge, [], "--bags is required"),
    (pretrain_mge, ["--bags", "docs", "--method", "cgppo"], "--method must be one of teacher, wo-mask"),
    (pretrain_mge, ["--bags", "docs", "--epochs", "0"], "--epochs must be at least 1"),
    (pipeline, ["--lanes", "3"], "--lanes must be 1 or 2, got 3"),
    (pipeline, ["--only", "teacher,nope"], "--only: unknown stages nope"),
    (pipeline, ["--budget", "huge"], "--budget must be one of full, smoke"),
    (pipeline, ["--only", "teacher,,eval"], "--only: empty item in 'teacher,,eval'"),
]


@pytest.mark.parametrize("script, argv, message", CASES, ids=[f"{c[0].__name__} {' '.join(c[1])}" for c in CASES])
def test_bad_arguments_exit_2_with_a_message_and_write_nothing(script, argv, message, tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        script.main([*argv, "--out", str(out)])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(
    "script, option", [(pretrain_mge, "--bags"), (train_student, "--bags"), (train_teacher, "--warm-start-bags")]
)
def test_bags_with_nothing_readable_exit_2_with_the_reason_and_leave_no_output(script, option, tmp_path, capsys):
    junk = tmp_path / "bags" / "episode_00000" / "episode_00000.mcap"
    junk.parent.mkdir(parents=True)
    junk.write_bytes(b"not a bag" * 100)
    with pytest.raises(SystemExit) as exit_info:
        script.main([option, str(tmp_path / "bags"), "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    assert f"{junk}: not an MCAP file" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "script", [train_teacher, train_student, pretrain_mge, pipeline, record_demos], ids=lambda s: s.__name__
)
def test_help_says_what_ctrl_c_does(script, capsys):
    with pytest.raises(SystemExit) as exit_info:
        script.main(["--help"])
    assert exit_info.value.code == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert "Ctrl-C" in help_text and "exit status 130" in help_text


SCRIPTS = [train_teacher, train_student, pretrain_mge, pipeline, record_demos, lambda_grid, shortlist_sweep]
OUTPUT_CASES = {  # --out given as: the problem named
    "empty": ("", "--out: empty path (it would write into the current folder"),
    "a file": ("FILE", "--out: FILE is a file, not a folder"),
    "under a file": ("FILE/run", "--out: cannot create FILE/run: FILE is a file, not a folder"),
}


@pytest.mark.parametrize("case", OUTPUT_CASES)
@pytest.mark.parametrize("script", SCRIPTS, ids=lambda s: s.__name__)
def test_an_unusable_output_folder_is_refused_before_any_work(script, case, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # an empty --out would be this folder
    (tmp_path / "FILE").write_text("keep me\n")
    out, message = OUTPUT_CASES[case]
    with pytest.raises(SystemExit) as exit_info:
        script.main(["--out", out])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FILE"] and (tmp_path / "FILE").read_text() == "keep me\n"


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda s: s.__name__)
def test_a_read_only_output_folder_is_refused_before_any_work(script, read_only_dir, capsys):
    for out in (read_only_dir, read_only_dir / "run"):
        with pytest.raises(SystemExit) as exit_info:
            script.main(["--out", str(out)])
        assert exit_info.value.code == 2
        what = (
            f"{out} is not writable"
            if out == read_only_dir
            else f"cannot create {out}: {read_only_dir} is not writable"
        )
        assert f"--out: {what}" in capsys.readouterr().err
    assert not any(read_only_dir.iterdir())


def test_the_curve_report_names_what_a_run_started_from():
    assert curve_report.starting_point({"init": "models/teacher.ckpt"}) == "`models/teacher.ckpt`"
    assert "`runs/demos`" in curve_report.starting_point({"init": "", "warm_start_bags": "runs/demos"})
    clone = {"init": "", "warm_start_bags": "", "warm_start_episodes": 64, "warm_start_policy": "ga"}
    assert curve_report.starting_point(clone) == "the behaviour clone of 64 ga episodes"
    assert curve_report.starting_point({"init": "", "warm_start_episodes": 0}) == "an untrained agent"


def test_the_curve_report_fits_the_validation_slope_and_scores_the_references(tmp_path):
    import json

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"args": {"method": "teacher", "nodes": 30, "envs": 4, "seed": 1, "init": "",
                                                          "validation_seeds": 1, "validate_every": 1}}))  # fmt: skip
    rows = [(500 * k, 0.60 + 0.01 * k) for k in range(1, 6)]  # +0.02 per 1,000 episodes, exactly
    (run / "progress.csv").write_text("episodes,validation_R\n" + "".join(f"{e},{v}\n" for e, v in rows) + "2600,\n")
    (run / "episodes.csv").write_text("episode,R\n" + "".join(f"{k},0.5\n" for k in range(2600)))
    slope, se = curve_report.slope_per_1000(*map(np.array, zip(*rows)))
    assert slope == pytest.approx(0.02) and se == pytest.approx(0.0, abs=1e-9)
    curve_report.main(["--run", str(run), "--reference", "greedy", "--out", str(tmp_path / "report" / "curve")])
    text = (tmp_path / "report" / "curve.md").read_text()
    assert "**+0.0200 +- 0.0000 per 1,000 episodes** (5 points)" in text and "greedy on the same episodes:" in text
    assert "| 1..1,000 | 2 | 0.6150 | 0.5000 |" in text and (tmp_path / "report" / "curve.png").stat().st_size > 0
    with pytest.raises(SystemExit):
        curve_report.main(["--run", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")])

    later = tmp_path / "later"  # 1,000 more episodes from the run's last.ckpt, on at the same slope
    later.mkdir()
    (later / "config.json").write_text(json.dumps({"args": {"method": "teacher", "nodes": 30, "envs": 4, "seed": 2, "init": str(run / "last.ckpt"),
                                                            "validation_seeds": 1, "validate_every": 1, "learning_rate": 4e-5}}))  # fmt: skip
    (later / "progress.csv").write_text(
        "episodes,validation_R\n" + "".join(f"{e},{0.652 + 0.02 * e / 1000}\n" for e in (0, 500, 1000))
    )
    (later / "episodes.csv").write_text("episode,R\n" + "".join(f"{k},0.7\n" for k in range(1000)))
    curve_report.main(["--run", str(run), "--continued-by", str(later), "--out", str(tmp_path / "report" / "both")])
    text = (tmp_path / "report" / "both.md").read_text()
    assert "continued by" in text and "1000 more PPO episodes, seed 2" in text and "(8 points)" in text, text
    assert "**+0.0200 +- 0.0000 per 1,000 episodes**" in text and "| 3,001..3,600 | 2 |" in text and "| 3600 |" in text
    assert "| 2,001..3,000 | 2 | 0.6510 | 0.5800 |" in text and "| 3,001..3,600 | 2 | 0.6670 | 0.7000 |" in text
    (later / "config.json").write_text(json.dumps({"args": {"init": "models/teacher.ckpt"}}))
    with pytest.raises(SystemExit):
        curve_report.main(["--run", str(run), "--continued-by", str(later), "--out", str(tmp_path / "x")])


def test_a_training_counts_as_finished_only_with_the_same_options_and_its_last_epoch_or_episode(tmp_path):
    """A rerun (lambda_grid.py's points, make reproduce's Fig 6 lanes) keeps a run whose
    config.json has the options asked for (a boolean such as --compile true matches its recorded
    True), whose progress.csv reached the last epoch (PPO: episode) and whose checkpoints exist."""
    run = tmp_path / "kd1-pac0.5"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"args": {"epochs": 2, "lambda_kd": 1.0, "compile": True}}))
    (run / "progress.csv").write_text("epoch,episodes,loss\n1,64,0.5\n2,80,0.4\n")
    for name in ("best.ckpt", "last.ckpt"):
        (run / name).write_bytes(b"")
    options = ["--lambda-kd", "1", "--epochs", "2"]
    assert finished_training(run, [*options, "--compile", "true"])
    assert not finished_training(run, [*options, "--compile", "false"])
    assert not finished_training(run, [*options[:-1], "3", "--compile", "true"])
    (run / "progress.csv").write_text("epoch,episodes,loss\n1,64,0.5\n")
    assert not finished_training(run, [*options, "--compile", "true"])

    ppo = tmp_path / "teacher"
    ppo.mkdir()
    (ppo / "config.json").write_text(json.dumps({"args": {"episodes": 16, "learning_rate": 0.0001}}))
    (ppo / "progress.csv").write_text("iteration,episodes\n0,0\n2,16\n")
    (ppo / "best.ckpt").write_bytes(b"")
    assert not finished_training(ppo, ["--learning-rate", "1e-4"])  # no last.ckpt
    (ppo / "last.ckpt").write_bytes(b"")
    assert finished_training(ppo, ["--learning-rate", "1e-4"])
    assert not finished_training(ppo, ["--episodes", "24"])
