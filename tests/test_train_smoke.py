"""`make train-smoke`: the whole learning pipeline on a tiny budget (training/pipeline.py --budget smoke).

Checks the plumbing end to end, not the quality: GA's demonstrations are bags every PPO
agent clones, every stage writes its checkpoint, the teacher's rollouts are MCAP bags with
its distribution at every step, every checkpoint loads as a policy, and aus-eval scores
them all next to the heuristics.
"""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from aus_msgs_py.bag import read_episodes
from aus_policy import evaluate
from aus_policy.checkpoint import load_checkpoint
from aus_policy.registry import make_policy

pytestmark = (
    pytest.mark.slow
)  # about 25 s (a smoke run and a failing one): part of make test, skipped by make test-fast

REPO = Path(__file__).resolve().parents[1]
KINDS = ("teacher", "student", "cgppo", "egcn", "wo-mge", "wo-mask", "kd-only", "pac-only")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("train-smoke")
    done = subprocess.run(
        [sys.executable, "training/pipeline.py", "--budget", "smoke", "--seed", "1", "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return out, done.stdout


def test_every_stage_writes_a_loadable_checkpoint(smoke):
    out, stdout = smoke
    for kind in KINDS:
        path = out / kind / "best.ckpt"
        assert path.is_file(), f"{kind}: no checkpoint"
        assert str(path) in stdout  # the pipeline says where it wrote everything
        assert make_policy(f"{kind}:{path}").name == kind
        assert (out / kind / "progress.csv").stat().st_size > 0
        assert list((out / kind / "tb").iterdir()), f"{kind}: no TensorBoard events"


def test_demonstrations_are_ga_bags_the_ppo_agents_cloned(smoke):
    out, stdout = smoke
    episodes = read_episodes(out / "demos")
    assert len(episodes) == 2 and not episodes.warnings
    for episode in episodes:
        assert episode.complete and not episode.teacher
        assert {a.policy for a in episode.actions} == {"ga"} and episode.summary.extra["policy"] == "ga"
    assert stdout.count(f"--warm-start-bags {out / 'demos'}") == 5  # the teacher and the four PPO baselines
    assert stdout.count("warm start: imitated") == 5


def test_the_baselines_train_in_a_second_lane(smoke):
    out, stdout = smoke
    assert f"=== baselines: in a second process, log {out / 'baselines.log'}" in stdout
    log = (out / "baselines.log").read_text()
    for method in ("cgppo", "egcn", "wo-mge", "wo-mask"):
        assert f"=== {method} done in" in log and f"[baselines] === {method} done in" in stdout
    assert "=== teacher done in" not in log  # the other stages stay in the first lane


def test_a_failing_lane_stops_the_pipeline_with_its_log(smoke, tmp_path):
    out, _ = smoke
    shutil.copytree(
        out / "student" / "bags", tmp_path / "student" / "bags"
    )  # the ablations can run; the baselines have no demonstrations
    done = subprocess.run([sys.executable, "training/pipeline.py", "--budget", "smoke", "--only", "ablations,baselines", "--out", str(tmp_path)],
                          cwd=REPO, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode != 0
    assert f"the baselines lane failed (exit 2); its output is in {tmp_path / 'baselines.log'}" in done.stderr
    assert "=== pac-only done in" in done.stdout  # the first lane finished its stages
    assert "demos" in (tmp_path / "baselines.log").read_text()


def test_a_second_run_into_the_same_folder_is_refused_before_any_work(smoke):
    out, _ = smoke
    done = subprocess.run([sys.executable, "training/pipeline.py", "--budget", "smoke", "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 2 and "already holds bags from an earlier run" in done.stderr
    assert "=== " not in done.stdout  # no stage started


def test_teacher_bags_carry_the_distribution(smoke):
    out, _ = smoke
    episodes = read_episodes(out / "student" / "bags")
    assert len(episodes) >= 4 and not episodes.warnings and episodes.malformed == 0
    for episode in episodes:
        horizon = episode.graphs[0].horizon
        assert episode.complete and [t.step for t in episode.teacher] == list(range(1, horizon + 1))
        assert [a.step for a in episode.actions] == list(range(1, horizon + 1))


def test_expert_iteration_distils_the_planner_from_the_stage_2_student(smoke):
    out, stdout = smoke
    expert = out / "expert"
    assert (
        f"--init {out / 'student' / 'best.ckpt'}" in stdout and f"--encoder {out / 'teacher' / 'best.ckpt'}" in stdout
    )
    rounds = list(csv.DictReader(open(expert / "rounds.csv")))
    assert [(r["round"], r["actor"]) for r in rounds] == [("0", "rollout"), ("1", "student")]
    for k, actor in ((0, "rollout"), (1, "student+rollout")):
        episodes = read_episodes(expert / "bags" / f"round-{k}")
        assert len(episodes) == 2 and all(e.complete and len(e.teacher) == e.graphs[0].horizon for e in episodes)
        assert {e.summary.extra["policy"] for e in episodes} == {actor} and {
            t.policy for e in episodes for t in e.teacher
        } == {"rollout"}
    assert make_policy(f"student:{expert / 'student.ckpt'}").name == "student"


def test_evaluation_scores_learned_and_heuristic_policies(smoke):
    out, _ = smoke
    with open(out / "eval" / "results.csv") as f:
        rows = list(csv.DictReader(f))
    students = {
        f"student:{out / 'expert' / 'student.ckpt'}",
        f"student:{out / 'student' / 'best.ckpt'}",
    }  # two students: full names
    assert {r["policy"] for r in rows} == {
        *students,
        *(set(KINDS) - {"student"}),
        "sr",
        "rn",
        "mdn",
        "greedy",
        "kcom",
        "ga",
        "rollout",
    }
    assert not [r for r in rows if r["error"]]
    summary = (out / "eval" / "summary.md").read_text()
    assert "student" in summary and "greedy" in summary


def test_shortlist_sweep_scores_every_size_on_validation_topologies(smoke, tmp_path, capsys):
    sys.path.insert(0, str(REPO / "training"))
    import shortlist_sweep

    out, _ = smoke
    student = out / "student" / "best.ckpt"
    mean_R = shortlist_sweep.main(["--student", str(student), "--sizes", "1", "--nodes", "40", "--validation-seeds", "1",
                                   "--workers", "1", "--out", str(tmp_path)])  # fmt: skip
    rows = list(csv.DictReader(open(tmp_path / "results.csv")))
    assert len(rows) == 2 * 12 and {r["seed"] for r in rows} == {"990000"}  # the first validation topology, every cell
    for size, label in ((1, "shortlist 1"), (0, "every node")):
        assert mean_R[size] == pytest.approx(sum(float(r["R"]) for r in rows if r["policy"] == label) / 12)
    summary = (tmp_path / "summary.md").read_text()
    assert "| shortlist 1 |" in summary and "Reference: **every node**" in summary
    assert "recommended: " in capsys.readouterr().out
    assert_mergeable(tmp_path, rows, "swarm: generated, 40 nodes")


def assert_mergeable(run: Path, rows: list[dict], swarm: str) -> None:
    """A training script's evaluation folder is an aus-eval run: --merge reads it back whole."""
    assert (
        f"- {swarm}" in (run / "summary.md").read_text()
        and "- command: `python training/" in (run / "summary.md").read_text()
    )
    assert evaluate.main(["--merge", str(run), "--out", str(run / "merged")]) == 0
    assert (run / "merged" / "results.csv").read_text() == (run / "results.csv").read_text()
    assert (run / "merged" / "traces.csv").read_text() == (run / "traces.csv").read_text()
    merged = evaluate.read_run(run / "merged")
    assert len(merged) == len(rows) and all(len(row["trace"]) == row["steps"] + 1 for row in merged)


def test_lambda_grid_trains_one_student_per_point_and_pairs_them_against_the_default(smoke, tmp_path):
    """training/lambda_grid.py (the paper's Fig. 5) on the smoke run's student bags, compiled."""
    out, _ = smoke
    grid = tmp_path / "grid"
    done = subprocess.run(
        [sys.executable, "training/lambda_grid.py", "--bags", str(out / "student" / "bags"), "--grid", "1:0,1:0.5",
         "--epochs", "1", "--validation-seeds", "1", "--eval-seeds", "1", "--nodes", "40", "--compile", "true", "--out", str(grid)],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    for run, weights in (("kd1-pac0", (1.0, 0.0)), ("kd1-pac0.5", (1.0, 0.5))):
        config = json.loads((grid / run / "config.json").read_text())["args"]
        assert (config["lambda_kd"], config["lambda_pac"], config["bags"]) == (*weights, str(out / "student" / "bags"))
        assert config["compile"] is True  # the students' encoders compiled (train_student.py --compile)
        assert make_policy(f"student:{grid / run / 'best.ckpt'}").name == "student"
    rows = list(csv.DictReader(open(grid / "results.csv")))
    assert sorted({r["policy"] for r in rows}) == ["1:0", "1:0.5"] and len(rows) == 2 * 12
    table = (grid / "grid.md").read_text().splitlines()
    assert table[2].startswith("| 1:0.5 | 2 |") and table[2].endswith("| +0.0000 ± 0.0000 |")
    assert table[3].startswith("| 1:0 | inf |")
    assert (grid / "lambda-grid.png").read_bytes()[:4] == b"\x89PNG"
    assert "Reference: **1:0.5** (--reference)" in (grid / "summary.md").read_text()
    assert_mergeable(grid, rows, "swarm: generated, 40 nodes")


def test_lambda_grid_records_its_teacher_bags_once(smoke, tmp_path):
    """lambda_grid.py --teacher: the rollouts are recorded into OUT/bags, reused by a rerun with
    the same recording, and another recording into the same folder is refused."""
    sys.path.insert(0, str(REPO / "training"))
    import lambda_grid

    out, _ = smoke
    teacher = str(out / "teacher" / "best.ckpt")
    args = lambda_grid.Args(teacher=teacher, teacher_episodes=2, nodes=40, out=str(tmp_path))
    lambda_grid.record_bags(args)
    bags = tmp_path / "bags"
    episodes = read_episodes(bags)
    assert sorted(p.name for p in bags.glob("episode_*")) == ["episode_00000", "episode_00001"]
    assert len(episodes) == 2 and not episodes.warnings and all(len(e.teacher) == e.graphs[0].horizon for e in episodes)
    written = {p: p.stat().st_mtime_ns for p in bags.rglob("*.mcap")}
    lambda_grid.record_bags(lambda_grid.Args(teacher=teacher, teacher_episodes=2, nodes=40, out=str(tmp_path)))
    assert {p: p.stat().st_mtime_ns for p in bags.rglob("*.mcap")} == written
    with pytest.raises(ValueError, match="already holds other bags"):
        lambda_grid.Args(teacher=teacher, teacher_episodes=2, nodes=40, seed=2, out=str(tmp_path))


def test_mge_pretraining_on_bags_raises_the_held_out_auc_and_starts_a_teacher(smoke, tmp_path):
    """training/pretrain_mge.py on the smoke run's bags (GA demonstrations and teacher
    rollouts: any bag serves), then train_teacher.py --init from its encoder.ckpt."""
    sys.path.insert(0, str(REPO / "training"))
    import pretrain_mge

    out, _ = smoke
    ckpt = pretrain_mge.main(
        [
            "--bags",
            str(out / "student" / "bags"),
            "--epochs",
            "3",
            "--batch-graphs",
            "16",
            "--out",
            str(tmp_path / "pre"),
        ]
    )
    rows = list(csv.DictReader(open(tmp_path / "pre" / "progress.csv")))
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2, 3] and rows[0]["train_loss"] == "nan"
    held_out = [float(r["held_out_loss"]) for r in rows]
    assert held_out[-1] < 0.7 * held_out[0]  # the untrained encoder's loss on the held-out episodes, cut
    assert all(0.5 < float(r["held_out_auc"]) <= 1 for r in rows)  # pairs of E_k score above random non-pairs
    best = int(np.argmin(held_out))
    assert load_checkpoint(ckpt).extra["pretrained"]["epoch"] == best
    assert make_policy(f"teacher:{ckpt}").name == "teacher"
    teacher = tmp_path / "teacher"
    done = subprocess.run(
        [sys.executable, "training/train_teacher.py", "--init", str(ckpt), "--nodes", "40", "--episodes", "2", "--envs", "2",
         "--update-epochs", "1", "--validation-seeds", "0", "--out", str(teacher)],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert (teacher / "best.ckpt").is_file()
