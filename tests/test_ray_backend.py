"""`aus-eval --backend ray`: the same episodes as the local backend on a new local Ray instance
and on a running two-node cluster of this machine, a worker process killed mid-episode costs
only its rerun, and the argument errors; record_demos.py's and train_teacher.py's rollouts as
Ray tasks. The Ray runs are aus-eval subprocesses: ray.init
would move this process into a new process group and take over its SIGTERM handler."""

from __future__ import annotations

import csv
import importlib.util
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from aus_policy import evaluate

needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is not installed (make setup-ray)")
BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
GRID = ["--nodes", "40", "--seeds", "2", "--policies", "greedy,rn", "--scenarios", "MA", "--damage", "0.5"]
LONG_GRID = ["--nodes", "185", "--policies", "greedy", "--scenarios", "MA", "--damage", "0.5"]  # ~0.5 s episodes
RAY_ENV = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}  # Ray sends no usage report from a test
RUN_TIMEOUT = 300  # s, one aus-eval run


def episodes(out: Path) -> tuple[list[dict], str]:
    """results.csv's rows without the wall-clock columns, and traces.csv's text."""
    with open(out / "results.csv", newline="") as f:
        rows = [{k: v for k, v in row.items() if k not in evaluate.TIMING_COLUMNS} for row in csv.DictReader(f)]
    return rows, (out / "traces.csv").read_text()


def local_episodes(grid: list[str], out: Path) -> tuple[list[dict], str]:
    assert evaluate.main([*grid, "--workers", "1", "--out", str(out)]) == 0
    return episodes(out)


def aus_eval(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(BIN / "aus-eval"), *args], env=RAY_ENV, capture_output=True, text=True, timeout=RUN_TIMEOUT
    )


@pytest.fixture(scope="module")
def local_run(tmp_path_factory) -> tuple[list[dict], str]:
    return local_episodes(GRID, tmp_path_factory.mktemp("local"))


@needs_ray
@pytest.mark.slow
def test_a_local_ray_instance_gives_the_episodes_of_the_local_backend(local_run, tmp_path):
    run = aus_eval(*GRID, "--backend", "ray", "--workers", "1", "--out", str(tmp_path))
    assert run.returncode == 0, run.stderr
    assert episodes(tmp_path) == local_run
    assert "4/4 episodes" in run.stderr  # progress as with the local pool


@needs_ray
@pytest.mark.slow
def test_sigterm_keeps_the_finished_episodes_and_resume_runs_the_others(tmp_path):
    """Rows stream back as they finish: an interrupted Ray run writes those, and --resume
    (on Ray too) completes the local backend's episodes."""
    command = [
        str(BIN / "aus-eval"),
        *LONG_GRID,
        "--seeds",
        "12",
        "--backend",
        "ray",
        "--workers",
        "1",
        "--out",
        str(tmp_path / "ray"),
    ]
    run = subprocess.Popen(command, env=RAY_ENV, stderr=subprocess.PIPE, text=True)
    lines = []
    for line in run.stderr:  # a line per finished episode (12 episodes: a line per tenth)
        lines.append(line)
        if line.startswith("aus-eval: 1/12 episodes"):
            run.terminate()
            break
    lines += run.communicate(timeout=RUN_TIMEOUT)[1].splitlines(keepends=True)
    assert run.returncode == evaluate.EXIT_INTERRUPTED, "".join(lines)
    kept = len(episodes(tmp_path / "ray")[0])
    assert 1 <= kept < 12
    resumed = subprocess.run([*command, "--resume"], env=RAY_ENV, capture_output=True, text=True, timeout=RUN_TIMEOUT)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{kept} of 12 episodes kept, {12 - kept} to run" in resumed.stderr
    assert episodes(tmp_path / "ray") == local_episodes([*LONG_GRID, "--seeds", "12"], tmp_path / "local")


# ----- a two-node cluster of this machine ------------------------------------------------
def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:  # gone
        return []
    return [int(child) for child in text.split()]


def _descendants(pid: int) -> list[int]:
    found, todo = [], [pid]
    while todo:
        for child in _children(todo.pop()):
            found.append(child)
            todo.append(child)
    return found


def _command(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


class RayNode:
    """`ray start --block`, stopped by its pid and its descendants' (never `ray stop`, which
    stops every Ray instance on the machine)."""

    STARTED = "Ray runtime started."

    def __init__(self, *args: str, timeout: float = 120):
        self.process = subprocess.Popen([str(BIN / "ray"), "start", "--block", "--num-cpus", "1", *args], env=RAY_ENV,
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)  # fmt: skip
        self.lines: list[str] = []
        started = threading.Event()

        def read() -> None:
            for line in self.process.stdout:
                self.lines.append(line)
                if self.STARTED in line:
                    started.set()

        threading.Thread(target=read, daemon=True).start()
        if not started.wait(timeout):
            self.stop()
            raise RuntimeError(f"ray start did not start in {timeout:.0f} s:\n{''.join(self.lines)[-2000:]}")

    def stop(self, timeout: float = 45) -> None:
        """SIGTERM to `ray start`, which stops the node's processes (signalled too, the GCS
        would be gone before the node had drained), then SIGKILL to whatever is left."""
        processes = [self.process.pid, *_descendants(self.process.pid)]
        self.process.terminate()
        try:
            self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            pass
        for pid in processes:  # workers may sit in sessions of their own
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.process.wait(10)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster() -> tuple[str, list[RayNode]]:
    """A head and a worker node of one CPU each, their files in a fresh short folder
    (Ray's socket paths must stay under 108 characters); the head's address."""
    folder = tempfile.mkdtemp(prefix="aus-ray-", dir="/tmp")
    address = f"127.0.0.1:{_free_port()}"
    nodes: list[RayNode] = []
    try:
        nodes.append(
            RayNode("--head", "--port", address.rpartition(":")[2], "--temp-dir", folder, "--include-dashboard=false")
        )
        nodes.append(RayNode("--address", address))
        yield address, nodes
    finally:
        for node in reversed(nodes):  # the worker first, while the head can still let it drain
            node.stop()
        shutil.rmtree(folder, ignore_errors=True)


@needs_ray
@pytest.mark.slow
def test_a_ray_cluster_gives_the_episodes_of_the_local_backend(cluster, local_run, tmp_path):
    address, _ = cluster
    run = aus_eval(*GRID, "--backend", "ray", "--address", address, "--out", str(tmp_path))
    assert run.returncode == 0, run.stderr
    assert episodes(tmp_path) == local_run


@needs_ray
@pytest.mark.slow
def test_a_worker_killed_mid_episode_costs_only_its_rerun(cluster, tmp_path):
    """Ray reruns the task of a worker process that died (max_retries): every episode comes
    back, each as the local backend plays it."""
    address, nodes = cluster
    run = subprocess.Popen([str(BIN / "aus-eval"), *LONG_GRID, "--seeds", "4", "--backend", "ray", "--address", address, "--out", str(tmp_path / "ray")],
                           env=RAY_ENV, stderr=subprocess.PIPE, text=True)  # fmt: skip
    killed = None
    deadline = time.monotonic() + RUN_TIMEOUT
    while killed is None and run.poll() is None and time.monotonic() < deadline:
        playing = [
            pid
            for node in nodes
            for pid in _descendants(node.process.pid)
            if _command(pid).startswith("ray::_in_ray_worker")
        ]
        if playing:
            os.kill(playing[0], signal.SIGKILL)
            killed = playing[0]
        time.sleep(0.02)
    stderr = run.communicate(timeout=RUN_TIMEOUT)[1]
    assert killed is not None, "no worker was caught playing an episode"
    assert run.returncode == 0, stderr
    assert episodes(tmp_path / "ray") == local_episodes([*LONG_GRID, "--seeds", "4"], tmp_path / "local")


@needs_ray
@pytest.mark.slow
def test_demonstrations_recorded_as_ray_tasks_are_the_local_backends_bags(tmp_path):
    """record_demos.py --backend ray: the workers write the bags into --out, episode by episode those of the local backend."""
    from aus_msgs_py.bag import read_episodes

    def record(out: Path, *backend: str) -> dict:
        argv = ["training/record_demos.py", "--policy", "greedy", "--episodes", "4", "--nodes", "40", "--seed", "3"]
        run = subprocess.run([sys.executable, *argv, *backend, "--out", str(out)], cwd=REPO, env=RAY_ENV,
                             capture_output=True, text=True, timeout=RUN_TIMEOUT)  # fmt: skip
        assert run.returncode == 0, run.stderr
        assert "recorded 4 greedy episodes" in run.stdout, run.stdout
        episodes = read_episodes(out)
        assert not episodes.warnings and all(e.complete for e in episodes)
        return {e.episode: (e.summary.R, [(a.v, a.u) for a in e.applied], len(e.graphs)) for e in episodes}

    local = record(tmp_path / "local", "--workers", "1")
    assert len(local) == 4
    assert record(tmp_path / "ray", "--backend", "ray", "--workers", "2") == local


@needs_ray
@pytest.mark.slow
def test_teacher_rollouts_on_a_ray_cluster_are_the_local_workers(cluster, tmp_path):
    """train_teacher.py --workers 2 --backend ray on the two-node cluster: the PPO iterations'
    episodes and their bags (written by the workers) are those of two local worker processes."""
    from aus_msgs_py.bag import read_episodes

    def train(out: Path, *backend: str) -> tuple[str, dict]:
        argv = ["training/train_teacher.py", "--nodes", "40", "--episodes", "8", "--envs", "4", "--validation-seeds", "0",
                "--workers", "2", "--threads", "1", "--bags", "true", *backend, "--out", str(out)]  # fmt: skip
        run = subprocess.run([sys.executable, *argv], cwd=REPO, env=RAY_ENV, capture_output=True, text=True,
                             timeout=RUN_TIMEOUT)  # fmt: skip
        assert run.returncode == 0, run.stderr
        episodes = read_episodes(out / "bags")
        assert not episodes.warnings and all(e.complete for e in episodes)
        bags = {e.episode: (e.summary.R, [(a.v, a.u) for a in e.applied_answers]) for e in episodes}
        return (out / "episodes.csv").read_text(), bags

    local = train(tmp_path / "local")
    assert len(local[1]) == 8
    assert train(tmp_path / "ray", "--backend", "ray", "--address", cluster[0]) == local


@needs_ray
def test_the_pipeline_passes_the_ray_backend_to_every_stage_that_plays_episodes(tmp_path, monkeypatch, capsys):
    """pipeline.py --backend ray --address A: the demonstrations, the PPO stages, expert iteration
    and the evaluation get both; distillation (no episodes on the engine) gets neither; the hint
    to go on after an interruption keeps them."""
    sys.path.insert(0, str(REPO / "training"))
    import pipeline

    given: dict[str, list[str]] = {}

    def record(name: str, status: int = 0):
        def main(argv):
            given[name] = argv
            return status

        return main

    for module, name in ((pipeline.record_demos, "demos"), (pipeline.train_teacher, "ppo"), (pipeline.train_student, "student"),
                         (pipeline.expert_iteration, "expert"), (pipeline.evaluate, "eval")):  # fmt: skip
        monkeypatch.setattr(module, "main", record(name, 130 if name == "eval" else 0))
    address = f"127.0.0.1:{_free_port()}"
    with socket.socket() as listening:  # check_backend only needs something to answer there
        listening.bind(("127.0.0.1", int(address.rpartition(":")[2])))
        listening.listen()
        with pytest.raises(SystemExit):
            pipeline.main(
                ["--budget", "smoke", "--lanes", "1", "--backend", "ray", "--address", address, "--out", str(tmp_path)]
            )
    for name in ("demos", "ppo", "expert", "eval"):
        assert " ".join(given[name]).count(f"--backend ray --address {address}") == 1, name
    assert (
        "--backend" not in given["student"] and "--workers" not in given["ppo"]
    )  # one rollout worker: the local run's episodes
    assert f"--backend ray --address {address} --only eval" in capsys.readouterr().out


# ----- argument errors ------------------------------------------------------------------
def test_address_needs_the_ray_backend(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        evaluate.main([*GRID, "--address", "127.0.0.1:6379", "--out", str(tmp_path / "out")])
    assert stop.value.code == 2
    assert capsys.readouterr().err == "aus-eval: error: --address joins a Ray cluster: it needs --backend ray\n"
    assert not (tmp_path / "out").exists()


def test_the_ray_backend_without_ray_says_how_to_install_it(monkeypatch, tmp_path, capsys):
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *rest: None if name == "ray" else find_spec(name, *rest)
    )
    with pytest.raises(SystemExit) as stop:
        evaluate.main([*GRID, "--backend", "ray", "--out", str(tmp_path / "out")])
    assert stop.value.code == 2
    assert capsys.readouterr().err == (
        "aus-eval: error: --backend ray: Ray is not installed; pip install -e ros2_ws/src/aus_policy[ray] (or make setup-ray)\n"
    )
    assert not (tmp_path / "out").exists()


@needs_ray
@pytest.mark.parametrize(("address", "message"), [
    ("6379", "--address: expected HOST:PORT, the head's address as `ray start --head` prints it, got '6379'"),
    ("127.0.0.1:{free}", "--address 127.0.0.1:{free}: no Ray cluster answers there (Connection refused)"),
])  # fmt: skip
def test_an_address_where_no_cluster_answers_is_refused_up_front(address, message, tmp_path, capsys):
    free = _free_port()
    with pytest.raises(SystemExit) as stop:
        evaluate.main(
            [*GRID, "--backend", "ray", "--address", address.format(free=free), "--out", str(tmp_path / "out")]
        )
    assert stop.value.code == 2
    assert capsys.readouterr().err == f"aus-eval: error: {message.format(free=free)}\n"
    assert not (tmp_path / "out").exists()


def test_merge_refuses_the_backend_options(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        evaluate.main(["--merge", str(tmp_path), "--backend", "ray", "--out", str(tmp_path / "out")])
    assert stop.value.code == 2
    assert "--backend cannot be used with it" in capsys.readouterr().err
