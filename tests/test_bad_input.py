"""Issue 19, parts 1 and 2: no user mistake loses an output or prints a traceback.

Each case of the issue's list (the commands without ROS, and the ROS commands' checks that
come before ROS starts; the ROS ones that need a running node are in test_ros_nodes.py)
asserts the exit status 2, a one-line message naming the problem, and that nothing was
written or lost. Also: the shared output checks and atomic writes (`aus_sim.outputs`), and
the swarm checks every command loading one makes (`topology_io.check_mission`).
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
from pathlib import Path

import pytest
from conftest import hand_topology, loop_topology

from aus_policy import evaluate, policy_node, runner
from aus_sim import outputs
from aus_sim.cli import topology_main
from aus_sim.outputs import OutputError, atomic_write, check_output_dir, check_output_file, write_atomically
from aus_sim.sim_node import SETTINGS, ConfigError, SimConfig
from aus_sim.topology_io import TopologyError, check_mission, save

REPO = Path(__file__).resolve().parents[1]
STUDENT, TEACHER = REPO / "models" / "student.ckpt", REPO / "models" / "teacher.ckpt"
TINY = [
    "--policies",
    "sr,rn",
    "--scenarios",
    "MA",
    "--damage",
    "0.5",
    "--seeds",
    "1",
    "--nodes",
    "40",
    "--workers",
    "1",
]


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under `folder` (relative path -> bytes): what must not change."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def eval_run(*argv) -> int:
    with contextlib.redirect_stdout(io.StringIO()):
        return evaluate.main(list(argv))


def refused(capsys, run, prog: str) -> str:
    """Run `run()` (a main), expecting exit status 2 (returned or raised); its one error line."""
    try:
        code = run()
    except SystemExit as exit_:
        code = exit_.code
    assert code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith(f"{prog}: error: ")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture
def no_episodes(monkeypatch):
    """A refused aus-eval runs no episode and loads no learned policy's weights."""

    def never(*args, **kwargs):
        raise AssertionError("ran episodes or loaded weights although the arguments were refused")

    monkeypatch.setattr(evaluate.cli, "run_jobs", never)
    monkeypatch.setattr("aus_policy.agent.load_agent", never)


@pytest.fixture(scope="module")
def earlier_run(tmp_path_factory):
    """An aus-eval run's folder (two damage ratios, so robustness.png too)."""
    out = tmp_path_factory.mktemp("earlier") / "eval"
    assert eval_run(*TINY, "--damage", "0.25,0.5", "--out", str(out)) == 0
    return out


def copy_of(run: Path, tmp_path: Path) -> Path:
    copy = tmp_path / run.name
    copy.mkdir()
    for name, data in snapshot(run).items():
        (copy / name).write_bytes(data)
    return copy


# ----- results lost or written in the wrong place -----------------------------------------
def test_a_rerun_into_an_existing_run_is_refused_and_keeps_its_episodes(earlier_run, tmp_path, capsys, no_episodes):
    out = copy_of(earlier_run, tmp_path)
    before = snapshot(out)
    line = refused(capsys, lambda: evaluate.main([*TINY, "--out", str(out)]), "aus-eval")
    assert line == (f"aus-eval: error: --out {out} already holds the outputs of a run (results.csv, traces.csv, summary.md): "
                    "--resume finishes an interrupted run, --overwrite replaces it; or choose another --out")  # fmt: skip
    assert snapshot(out) == before


def test_overwrite_replaces_a_run_and_its_stale_plot(earlier_run, tmp_path):
    out = copy_of(earlier_run, tmp_path)
    assert (out / "robustness.png").exists()
    assert (
        eval_run(
            *TINY[:-4],
            "--seeds",
            "1",
            "--nodes",
            "40",
            "--workers",
            "1",
            "--policies",
            "sr",
            "--overwrite",
            "--out",
            str(out),
        )
        == 0
    )
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[1].startswith("sr,MA,0.5,")
    assert not (out / "robustness.png").exists()  # one damage ratio: the earlier run's plot would mislead
    assert sorted(os.listdir(out)) == [
        "curves.png",
        "results.csv",
        "summary.md",
        "traces.csv",
    ]  # no temporary file left


def test_resume_and_overwrite_contradict(earlier_run, tmp_path, capsys, no_episodes):
    out = copy_of(earlier_run, tmp_path)
    line = refused(capsys, lambda: evaluate.main([*TINY, "--resume", "--overwrite", "--out", str(out)]), "aus-eval")
    assert "--resume keeps the episodes --out holds and --overwrite replaces them: give one of the two" in line


def test_a_merge_replaces_an_earlier_merge_but_not_a_run(earlier_run, tmp_path, capsys):
    merged = tmp_path / "merged"
    assert eval_run("--merge", str(earlier_run), "--out", str(merged)) == 0
    assert eval_run("--merge", str(earlier_run), "--out", str(merged)) == 0  # derived outputs: a rerun replaces them
    run = copy_of(earlier_run, tmp_path)
    before = snapshot(run)
    line = refused(capsys, lambda: evaluate.main(["--merge", str(merged), "--out", str(run)]), "aus-eval")
    assert f"--out {run} already holds the outputs of a run" in line and "--overwrite replaces them" in line
    assert snapshot(run) == before
    assert eval_run("--merge", str(merged), "--overwrite", "--out", str(run)) == 0


@pytest.mark.parametrize(
    "out, message",
    [
        ("", "argument --out: empty path (it would write into the current folder; give . if that is meant)"),
        ("FILE", "argument --out: FILE is a file, not a folder"),
        ("FILE/eval", "argument --out: cannot create FILE/eval: FILE is a file, not a folder"),
    ],
    ids=["empty", "a file", "under a file"],
)
def test_an_unusable_out_is_refused_before_any_episode(out, message, tmp_path, monkeypatch, capsys, no_episodes):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "FILE").write_text("keep\n")
    line = refused(capsys, lambda: evaluate.main([*TINY, "--out", out]), "aus-eval")
    assert line == f"aus-eval: error: {message}"
    assert snapshot(tmp_path) == {"FILE": b"keep\n"}


def test_a_read_only_out_is_refused_before_any_episode(read_only_dir, capsys, no_episodes):
    line = refused(capsys, lambda: evaluate.main([*TINY, "--out", str(read_only_dir)]), "aus-eval")
    assert line == f"aus-eval: error: argument --out: {read_only_dir} is not writable"
    line = refused(capsys, lambda: evaluate.main([*TINY, "--out", str(read_only_dir / "eval")]), "aus-eval")
    assert (
        line
        == f"aus-eval: error: argument --out: cannot create {read_only_dir / 'eval'}: {read_only_dir} is not writable"
    )
    assert not any(read_only_dir.iterdir())


def test_a_write_that_fails_after_the_run_puts_the_episodes_in_a_temporary_folder(tmp_path, monkeypatch, capsys):
    out = tmp_path / "eval"
    real = evaluate.report.write_results

    def disk_full_in_out(path, rows):
        if path.parent == out:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, rows)

    monkeypatch.setattr(evaluate.report, "write_results", disk_full_in_out)
    monkeypatch.setattr(evaluate.cli.tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    assert eval_run(*TINY, "--out", str(out)) == 1
    err = capsys.readouterr().err
    [line] = [line for line in err.splitlines() if line.startswith("aus-eval: error: ")]
    assert line.startswith(
        f"aus-eval: error: cannot write {out / 'results.csv'}: No space left on device; the 2 episodes are in "
    )
    [rescued] = (tmp_path / "tmp").iterdir()
    assert len((rescued / "results.csv").read_text().splitlines()) == 3 and "Traceback" not in err


# ----- traps ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "option, value, message",
    [
        ("--damage", "0.5,,0.7", "argument --damage: empty item in '0.5,,0.7' (two commas in a row, or one at an end)"),
        ("--policies", "greedy,", "argument --policies: empty item in 'greedy,'"),
        ("--scenarios", ",SA", "argument --scenarios: empty item in ',SA'"),
        ("--nodes", "0", "argument --nodes: must be at least 8 (one active and one standby node per type), got 0"),
        ("--nodes", "7", "argument --nodes: must be at least 8"),
    ],
)
def test_empty_list_items_and_too_few_nodes_are_errors(option, value, message, tmp_path, capsys, no_episodes):
    out = tmp_path / "eval"
    line = refused(capsys, lambda: evaluate.main([*TINY, option, value, "--out", str(out)]), "aus-eval")
    assert line.startswith(f"aus-eval: error: {message}")
    assert not out.exists()


@pytest.mark.parametrize(
    "policy, message",
    [
        ("student:/no/such.ckpt", "checkpoint /no/such.ckpt: no such file"),
        (f"student:{TEACHER}", f"checkpoint {TEACHER}: holds a 'teacher' checkpoint, expected 'student'"),
        (f"teacher:{REPO / 'README.md'}", f"checkpoint {REPO / 'README.md'}: not an aus-checkpoint file"),
        ("student:", "'student:': give a checkpoint path after 'student:'"),
    ],
)
def test_a_learned_policy_s_path_and_header_are_checked_before_its_weights_load(
    policy, message, tmp_path, capsys, no_episodes
):
    out = tmp_path / "eval"
    line = refused(
        capsys, lambda: evaluate.main([*TINY, "--policies", f"greedy,{policy}", "--out", str(out)]), "aus-eval"
    )
    assert line.startswith(f"aus-eval: error: policy {policy!r}: {message}")
    assert not out.exists()


NO_LOOP = (
    [("T0", "T", "active"), ("S0", "S", "active"), ("D0", "D", "active"), ("I0", "I", "active")],
    [("T0", "S0"), ("S0", "D0")],
)
NO_I = [("T0", "T", "active"), ("S0", "S", "active"), ("D0", "D", "active")], [("T0", "S0"), ("S0", "D0")]
ONLY_STANDBY_I = (
    [("T0", "T", "active"), ("S0", "S", "active"), ("D0", "D", "active"), ("I0", "I", "standby")],
    [("T0", "S0"), ("S0", "D0")],
)
SWARMS = {
    "no loop": (NO_LOOP, "no operation loop T->S->D->I->T (f_0 = 0): resilience is undefined"),
    "no I node": (NO_I, "no I node: every operation loop T->S->D->I->T needs one of each type (f_0 = 0)"),
    "no active I node": (
        ONLY_STANDBY_I,
        "no active I node (only standby or failed ones): no operation loop T->S->D->I->T can close (f_0 = 0)",
    ),
}


@pytest.fixture(params=list(SWARMS))
def bad_swarm(request, tmp_path):
    (nodes, edges), message = SWARMS[request.param]
    path = tmp_path / "swarm.json"
    save(hand_topology(nodes, edges), path)
    return path, f"{path}: {message}"


def stranded_target_swarm(tmp_path: Path, stranded: int = 1) -> Path:
    """A swarm with one loop and `stranded` active targets on none: legal, warned about."""
    topology = loop_topology()
    nodes = [
        (name, "SDIT"[t], ("active", "standby", "failed")[s])
        for name, t, s in zip(topology.names, topology.node_type, topology.node_state)
    ]
    edges = [(topology.names[s], topology.names[d]) for s, d in zip(topology.src, topology.dst)]
    path = tmp_path / f"stranded-{stranded}.json"
    save(hand_topology([*nodes, *((f"T{k}", "T", "active") for k in range(1, stranded + 1))], edges), path)
    return path


def test_check_mission_refuses_swarms_without_a_mission_and_warns_of_stranded_targets(bad_swarm, tmp_path):
    from aus_sim.topology_io import load

    path, message = bad_swarm
    with pytest.raises(TopologyError) as info:
        check_mission(load(path), str(path))
    assert str(info.value) == message
    stranded = stranded_target_swarm(tmp_path)
    assert check_mission(load(stranded), "x.json") == [
        "x.json: 1 active target is on no operation loop (T1): no recovery can make it count toward f"
    ]
    many = load(stranded_target_swarm(tmp_path, 7))
    assert check_mission(many, "y.json") == [
        "y.json: 7 active targets are on no operation loop (T1, T2, T3, T4, T5, ...): no recovery can make them count toward f"
    ]


def test_aus_topology_refuses_a_swarm_without_a_mission_and_saves_nothing(bad_swarm, tmp_path, capsys):
    path, message = bad_swarm
    copy = tmp_path / "copy.json"
    line = refused(capsys, lambda: topology_main(["--file", str(path), "--save", str(copy)]), "aus-topology")
    assert line == f"aus-topology: error: {message}"
    assert not copy.exists()


def test_aus_topology_warns_of_a_target_on_no_loop(tmp_path, capsys):
    path = stranded_target_swarm(tmp_path)
    assert topology_main(["--file", str(path), "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["warnings"] == [
        f"{path}: 1 active target is on no operation loop (T1): no recovery can make it count toward f"
    ]
    assert (
        err
        == f"aus-topology: warning: {path}: 1 active target is on no operation loop (T1): no recovery can make it count toward f\n"
    )


def test_aus_eval_refuses_a_swarm_without_a_mission_and_warns_of_stranded_targets(
    bad_swarm, tmp_path, capsys, monkeypatch
):
    path, message = bad_swarm
    out = tmp_path / "eval"
    monkeypatch.setattr(evaluate.cli, "run_jobs", lambda *a: pytest.fail("ran episodes on a refused swarm"))
    line = refused(capsys, lambda: evaluate.main([*TINY, "--topology", str(path), "--out", str(out)]), "aus-eval")
    assert line == f"aus-eval: error: --topology: {message}"
    assert not out.exists()
    monkeypatch.undo()
    stranded = stranded_target_swarm(tmp_path)
    assert eval_run(*TINY, "--topology", str(stranded), "--out", str(out)) == 0
    assert "aus-eval: warning: --topology: " in capsys.readouterr().err


def test_the_simulator_s_settings_refuse_a_swarm_without_a_mission_and_keep_the_warnings(bad_swarm, tmp_path):
    path, message = bad_swarm
    with pytest.raises(ConfigError) as info:
        SimConfig.from_values({"topology": str(path)})
    assert str(info.value) == f"topology: {message}"
    stranded = stranded_target_swarm(tmp_path)
    assert SimConfig.from_values({"topology": str(stranded)}).warnings == (
        f"{stranded}: 1 active target is on no operation loop (T1): no recovery can make it count toward f",
    )  # logged by the node


def test_the_simulator_s_settings_check_the_latency_log(tmp_path, read_only_dir):
    values = {name: default for name, (default, _, _) in SETTINGS.items()}
    for path, message in [
        (tmp_path, f"latency_log: {tmp_path} is a folder, not a file"),
        (
            read_only_dir / "latency.csv",
            f"latency_log: cannot create {read_only_dir / 'latency.csv'}: {read_only_dir} is not writable",
        ),
    ]:
        with pytest.raises(ConfigError) as info:
            SimConfig.from_values({**values, "latency_log": str(path)})
        assert str(info.value) == message
    assert SimConfig.from_values(
        {**values, "latency_log": str(tmp_path / "new" / "latency.csv")}
    ).latency_log  # created on first write


# ----- aus-run and aus-policy: what they check before ROS starts ---------------------------
@pytest.fixture
def no_ros(monkeypatch):
    """A refused live command starts no ROS and loads no weights."""

    def never(*args, **kwargs):
        raise AssertionError("started ROS or loaded weights although the arguments were refused")

    monkeypatch.setattr("aus_msgs_py.runtime.init_ros", never)  # every command starts ROS there (runtime.run_command)
    monkeypatch.setattr("aus_policy.agent.load_agent", never)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--record", "FILE"], "argument --record: FILE is a file, not a folder"),
        (["--record", "FILE/bags"], "argument --record: cannot create FILE/bags: FILE is a file, not a folder"),
        (["--out", "FILE"], "argument --out: FILE is a file, not a folder"),
        (["--out", ""], "argument --out: empty path (it would write into the current folder; give . if that is meant)"),
        (["--record", ""], "argument --record: empty path"),
        (["--latency-log", "."], "--latency-log: . is a folder, not a file"),
        (
            ["--latency-log", "FILE/latency.csv"],
            "--latency-log: cannot create FILE/latency.csv: FILE is a file, not a folder",
        ),
        (["--policy", "student:/no/such.ckpt"], "checkpoint /no/such.ckpt: no such file"),
        (["--policy", f"teacher:{STUDENT}"], f"checkpoint {STUDENT}: holds a 'student' checkpoint, expected 'teacher'"),
    ],
)
def test_aus_run_checks_its_outputs_and_policy_before_ros_starts(argv, message, tmp_path, monkeypatch, capsys, no_ros):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "FILE").write_text("keep\n")
    line = refused(capsys, lambda: runner.main(argv), "aus-run")
    assert line.startswith(f"aus-run: error: {message}"), line
    assert snapshot(tmp_path) == {"FILE": b"keep\n"}


def test_aus_run_refuses_read_only_outputs_before_ros_starts(read_only_dir, capsys, no_ros):
    for argv, message in [
        (["--out", str(read_only_dir)], f"argument --out: {read_only_dir} is not writable"),
        (
            ["--record", str(read_only_dir / "bags")],
            f"argument --record: cannot create {read_only_dir / 'bags'}: {read_only_dir} is not writable",
        ),
        (
            ["--latency-log", str(read_only_dir / "l.csv")],
            f"--latency-log: cannot create {read_only_dir / 'l.csv'}: {read_only_dir} is not writable",
        ),
    ]:
        assert refused(capsys, lambda: runner.main(argv), "aus-run") == f"aus-run: error: {message}"
    assert not any(read_only_dir.iterdir())


def test_aus_run_s_default_out_is_checked_too(tmp_path, monkeypatch, capsys, no_ros):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").write_text("not a folder\n")
    line = refused(capsys, lambda: runner.main([]), "aus-run")
    assert line == "aus-run: error: --out (default): cannot create runs/aus-run: runs is a file, not a folder"


@pytest.mark.parametrize(
    "policy, message",
    [("student:/no/such.ckpt", "checkpoint /no/such.ckpt: no such file"), ("ga", "not supported live")],
)
def test_aus_policy_checks_its_policy_before_ros_starts(policy, message, capsys, no_ros):
    line = refused(capsys, lambda: policy_node.main(["--policy", policy]), "aus-policy")
    assert message in line


# ----- the shared helpers --------------------------------------------------------------------
def test_output_checks_name_the_path_and_the_reason(tmp_path, read_only_dir):
    (tmp_path / "file").write_text("x")
    cases = [
        (check_output_dir, "", "empty path (it would write into the current folder; give . if that is meant)"),
        (check_output_dir, "  ", "empty path"),
        (check_output_dir, tmp_path / "file", f"{tmp_path / 'file'} is a file, not a folder"),
        (
            check_output_dir,
            tmp_path / "file" / "a" / "b",
            f"cannot create {tmp_path / 'file' / 'a' / 'b'}: {tmp_path / 'file'} is a file, not a folder",
        ),
        (check_output_dir, read_only_dir, f"{read_only_dir} is not writable"),
        (
            check_output_dir,
            read_only_dir / "a" / "b",
            f"cannot create {read_only_dir / 'a' / 'b'}: {read_only_dir} is not writable",
        ),
        (check_output_file, "", "empty path"),
        (check_output_file, tmp_path, f"{tmp_path} is a folder, not a file"),
        (
            check_output_file,
            tmp_path / "file" / "x.csv",
            f"cannot create {tmp_path / 'file' / 'x.csv'}: {tmp_path / 'file'} is a file, not a folder",
        ),
        (
            check_output_file,
            read_only_dir / "x.csv",
            f"cannot create {read_only_dir / 'x.csv'}: {read_only_dir} is not writable",
        ),
        (
            check_output_file,
            read_only_dir / "a" / "x.csv",
            f"cannot create {read_only_dir / 'a'}: {read_only_dir} is not writable",
        ),
    ]
    for check, path, message in cases:
        with pytest.raises(OutputError) as info:
            check(path)
        assert str(info.value).startswith(message), (path, str(info.value))
    assert (
        check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper" and not (tmp_path / "new").exists()
    )
    assert check_output_dir(".") == Path(".")  # the current folder, when said so
    assert check_output_file(tmp_path / "file") == tmp_path / "file"  # appended to


def test_a_failed_atomic_write_leaves_the_earlier_file_and_no_temporary_one(tmp_path):
    path = tmp_path / "results.csv"
    write_atomically(path, "complete, earlier\n")
    with pytest.raises(RuntimeError):
        with atomic_write(path) as file:
            file.write("half of a ")
            raise RuntimeError("interrupted")
    assert path.read_text() == "complete, earlier\n" and os.listdir(tmp_path) == ["results.csv"]
    write_atomically(path, b"new\n")
    assert path.read_bytes() == b"new\n" and os.listdir(tmp_path) == ["results.csv"]
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask  # as an ordinary write would make it, not mkstemp's 0600
    with pytest.raises(FileNotFoundError) as info:
        write_atomically(tmp_path / "missing" / "x.md", "x")
    assert info.value.filename == str(tmp_path / "missing" / "x.md")  # the target, not the temporary file
    assert outputs.save_figure  # the PNG writer goes through atomic_write as well
