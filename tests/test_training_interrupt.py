"""Ctrl-C and SIGTERM stop a long run cleanly: the training scripts finish the step in
progress and write their checkpoints and logs, aus-eval writes the episodes that finished,
and the pipeline stops at the interrupted stage. Exit status 130 throughout, no traceback."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from aus_msgs_py.bag import read_episodes
from aus_policy.checkpoint import load_checkpoint

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "training"))

import pipeline
import train_teacher

REPO = Path(__file__).resolve().parents[1]
TINY_TEACHER = [
    "--nodes",
    "40",
    "--envs",
    "2",
    "--dim",
    "16",
    "--update-epochs",
    "1",
    "--validation-seeds",
    "0",
    "--threads",
    "1",
]


def start(argv: list[str]) -> subprocess.Popen:
    """A script in its own process group, as a shell runs a command in the foreground: with Ctrl-C's
    default action even where the tests themselves were started with SIGINT ignored (`nohup cmd &`)."""
    return subprocess.Popen([sys.executable, *argv], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip


def press(process: subprocess.Popen, signum: int = signal.SIGINT) -> None:
    """What Ctrl-C in a terminal does: the signal to the whole process group (worker processes too)."""
    os.killpg(process.pid, signum)


def signal_after(process: subprocess.Popen, marker: str, signum: int = signal.SIGINT) -> list[str]:
    """Read the process's lines until one starts with `marker`, signal its process group,
    and return every line it printed by the time it exits."""
    lines = []
    for line in process.stdout:
        lines.append(line)
        if line.startswith(marker):
            press(process, signum)
            break
    else:
        pytest.fail("the process ended before " + marker + ":\n" + "".join(lines))
    lines += process.stdout.readlines()
    process.wait(timeout=120)
    return lines


def data_rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow  # a subprocess run: seconds
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_the_teacher_stops_after_its_iteration_and_writes_its_checkpoints(tmp_path, signum):
    out = tmp_path / "teacher"
    process = start(["training/train_teacher.py", *TINY_TEACHER, "--episodes", "2000", "--out", str(out)])
    text = "".join(signal_after(process, "iter 2/", signum))
    assert process.returncode == 130, text
    assert "Traceback" not in text
    assert f"{signal.Signals(signum).name}: stopping after this step" in text
    done = [line for line in text.splitlines() if line.startswith("interrupted after iteration ")]
    assert len(done) == 1 and done[0].split()[3].endswith("/1000"), text
    completed = int(done[0].split()[3].split("/")[0])
    assert completed >= 2
    assert len(data_rows(out / "progress.csv")) == completed  # flushed row by row: nothing lost
    assert len(data_rows(out / "episodes.csv")) == 2 * completed
    for name in ("last.ckpt", "best.ckpt"):  # no validation ran: best is the last
        assert load_checkpoint(out / name).extra["episodes"] == 2 * completed


@pytest.mark.slow  # a subprocess run: seconds
def test_a_second_ctrl_c_stops_the_teacher_at_once(tmp_path):
    out = tmp_path / "teacher"  # 185-node iterations of 8 episodes: seconds each, so the second Ctrl-C lands inside one
    process = start(["training/train_teacher.py", "--envs", "8", "--dim", "16", "--validation-seeds", "0", "--threads", "1",
                     "--episodes", "2000", "--out", str(out)])  # fmt: skip
    lines = []
    for line in process.stdout:  # the first Ctrl-C after an iteration, the second once the first is acknowledged
        lines.append(line)
        if line.startswith("iter 1/") or line.startswith("train_teacher.py: SIGINT: stopping"):
            press(process)
    process.wait(timeout=120)
    text = "".join(lines)
    assert process.returncode == 130, text
    assert (
        "Traceback" not in text
        and "train_teacher.py: interrupted" in text
        and "interrupted after iteration" not in text
    )


@pytest.fixture(scope="module")
def teacher_bags(tmp_path_factory):
    out = tmp_path_factory.mktemp("teacher")
    done = subprocess.run([sys.executable, "training/train_teacher.py", *TINY_TEACHER, "--episodes", "6", "--bags", "true", "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    return out / "bags"


@pytest.mark.slow  # a subprocess run: seconds
def test_the_teacher_stops_in_its_warm_start_after_the_cloning_epoch(tmp_path, teacher_bags):
    out = tmp_path / "teacher"
    process = start(["training/train_teacher.py", *TINY_TEACHER, "--episodes", "20", "--warm-start-bags", str(teacher_bags),
                     "--warm-start-epochs", "1000", "--out", str(out)])  # fmt: skip
    text = "".join(signal_after(process, "warm start: epoch 2/"))
    assert process.returncode == 130, text
    done = [line for line in text.splitlines() if line.startswith("interrupted after warm-start epoch ")]
    assert len(done) == 1 and "iter 1/" not in text, text
    assert load_checkpoint(out / "last.ckpt").extra["episodes"] == 0


@pytest.mark.slow  # a subprocess run: seconds
def test_the_student_stops_after_its_epoch_and_writes_its_checkpoints(tmp_path, teacher_bags):
    out = tmp_path / "student"
    process = start(["training/train_student.py", "--bags", str(teacher_bags), "--nodes", "40", "--epochs", "1000", "--batch-episodes", "2",
                     "--validation-seeds", "0", "--threads", "1", "--out", str(out)])  # fmt: skip
    text = "".join(signal_after(process, "epoch 2/"))
    assert process.returncode == 130, text
    assert "Traceback" not in text
    done = [line for line in text.splitlines() if line.startswith("interrupted after epoch ")]
    assert len(done) == 1, text
    completed = int(done[0].split()[3].split("/")[0])
    assert len(data_rows(out / "progress.csv")) == completed
    assert load_checkpoint(out / "last.ckpt").extra["epoch"] == completed


@pytest.mark.slow  # a subprocess run: seconds
@pytest.mark.parametrize(
    "workers, signum",
    [(1, signal.SIGINT), (2, signal.SIGINT), (2, signal.SIGTERM)],
    ids=["1 worker", "2 workers", "SIGTERM"],
)
def test_an_interrupted_aus_eval_writes_the_episodes_that_finished_and_resumes(tmp_path, workers, signum):
    out = tmp_path / "eval"
    argv = [
        "-m",
        "aus_policy.evaluate",
        "--policies",
        "greedy,mdn",
        "--seeds",
        "40",
        "--nodes",
        "40",
        "--workers",
        str(workers),
        "--out",
        str(out),
    ]
    process = start(argv)
    text = "".join(signal_after(process, "aus-eval: 96/960 episodes", signum))
    assert process.returncode == 130, text
    assert "Traceback" not in text
    rows = data_rows(out / "results.csv")
    assert 96 <= len(rows) < 960 and all(row["R"] and not row["error"] for row in rows)
    assert f"{out} holds {len(rows)} of the 960 episodes; the same command with --resume runs the others" in text
    assert (
        f"**incomplete: interrupted (Ctrl-C) with {960 - len(rows)} of 960 episodes not run**"
        in (out / "summary.md").read_text()
    )
    resumed = subprocess.run([sys.executable, *argv, "--resume"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming {out}: {len(rows)} of 960 episodes kept, {960 - len(rows)} to run" in resumed.stderr
    assert len(data_rows(out / "results.csv")) == 960 and "incomplete" not in (out / "summary.md").read_text()


@pytest.mark.slow  # a subprocess run: seconds
def test_interrupted_demonstrations_keep_their_finished_bags_whole(tmp_path):
    out = tmp_path / "demos"
    process = start(
        [
            "training/record_demos.py",
            "--policy",
            "greedy",
            "--episodes",
            "400",
            "--nodes",
            "40",
            "--workers",
            "2",
            "--out",
            str(out),
        ]
    )
    text = "".join(signal_after(process, "8/400 episodes"))
    assert process.returncode == 130, text
    assert "Traceback" not in text
    done = [line for line in text.splitlines() if line.startswith("interrupted: ")]
    assert len(done) == 1, text
    recorded = int(done[0].split()[1])
    episodes = read_episodes(out)
    assert 8 <= recorded < 400 and len(episodes) == recorded and not episodes.warnings
    assert all(episode.complete for episode in episodes)


@pytest.mark.slow  # two processes cloning at 185 nodes: seconds
@pytest.mark.parametrize(
    "to_the_group", [True, False], ids=["Ctrl-C to both", "SIGTERM to the first, which stops the second"]
)
def test_a_signal_stops_both_lanes_of_the_pipeline_after_their_step(tmp_path, teacher_bags, to_the_group):
    shutil.copytree(teacher_bags, tmp_path / "demos")  # the full budget's teacher and baselines clone these first
    process = start(["training/pipeline.py", "--budget", "full", "--only", "teacher,baselines", "--out", str(tmp_path)])
    if to_the_group:
        text = "".join(signal_after(process, "[baselines] warm start: epoch 1/"))
    else:
        lines = []
        for line in process.stdout:
            lines.append(line)
            if line.startswith("[baselines] warm start: epoch 1/"):
                process.send_signal(signal.SIGTERM)
        process.wait(timeout=300)
        text = "".join(lines)
        assert "=== baselines: stopping the second process after its current step" in text
    assert process.returncode == 130, text
    assert "Traceback" not in text
    assert "=== teacher interrupted after" in text and "[baselines] === cgppo interrupted after" in text
    assert "egcn" not in text.split("[baselines] === cgppo interrupted")[1]  # the lane stopped too
    # the lane signalled in its warm start stopped there; the teacher's lane may have got past its own by then (a CI run: 8 episodes)
    assert load_checkpoint(tmp_path / "cgppo" / "last.ckpt").extra["episodes"] == 0
    assert (tmp_path / "teacher" / "last.ckpt").exists()


def test_the_pipeline_stops_at_an_interrupted_stage(tmp_path, monkeypatch, capsys):
    ran = []

    def interrupted_teacher(argv):
        ran.append("teacher")
        raise SystemExit(130)

    monkeypatch.setattr(train_teacher, "main", interrupted_teacher)
    monkeypatch.setattr(pipeline.train_student, "main", lambda argv: ran.append("student"))
    with pytest.raises(SystemExit) as exit_:
        pipeline.main(["--budget", "smoke", "--only", "teacher,student", "--lanes", "1", "--out", str(tmp_path)])
    assert exit_.value.code == 130 and ran == ["teacher"]
    text = capsys.readouterr().out
    assert (
        f"=== teacher interrupted after 0 s: the pipeline stops here; what it wrote is under {tmp_path}. To go on from this stage: "
        in text
    )
    python, script, *options = text.split("To go on from this stage: ")[1].split()
    assert Path(python).samefile(sys.executable) and Path(script).samefile(REPO / "training" / "pipeline.py")
    assert options == [
        "--budget",
        "smoke",
        "--seed",
        "1",
        "--lanes",
        "1",
        "--threads",
        "2",
        "--only",
        "teacher,student",
        "--out",
        str(tmp_path),
    ]


def test_going_on_after_an_interrupted_student_removes_its_bags_first(tmp_path, monkeypatch, capsys):
    def interrupted_student(argv):
        (tmp_path / "student" / "bags").mkdir(parents=True)  # the rollouts it had played
        raise SystemExit(130)

    monkeypatch.setattr(pipeline.train_student, "main", interrupted_student)
    with pytest.raises(SystemExit):
        pipeline.main(["--budget", "smoke", "--only", "student,eval", "--out", str(tmp_path)])
    hint = capsys.readouterr().out.split("To go on from this stage: ")[1]
    assert (
        hint.startswith(f"rm -r {tmp_path / 'student' / 'bags'} && ")
        and "pipeline.py --budget smoke" in hint
        and "--only student,eval " in hint
    )


def test_the_pipeline_stops_when_its_evaluation_is_interrupted(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(pipeline.evaluate, "main", lambda argv: 130)
    with pytest.raises(SystemExit) as exit_:
        pipeline.main(["--budget", "smoke", "--only", "eval", "--out", str(tmp_path)])
    assert exit_.value.code == 130
    out = capsys.readouterr().out
    assert "=== evaluation interrupted" in out and "pipeline (smoke" not in out
