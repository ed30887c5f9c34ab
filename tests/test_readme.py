"""The README's commands (issue 19, part 3): every command line of its code blocks parses with the
command's own parser (or names a Makefile target, a script and its options that exist), and the
blocks marked `<!-- readme-test: run -->` run as written, in order, from a fresh folder."""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import re
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
VENV_BIN = Path(sys.executable).parent
RUN_MARK = "<!-- readme-test: run -->"
LINKED = ("docs", "models", "training", "examples")  # what the commands read, relative to the checkout


@dataclasses.dataclass
class Block:
    line: int  # of the opening fence
    language: str
    text: str
    run: bool  # marked to run


@dataclasses.dataclass
class Command:
    line: int
    argv: list[str]
    background: bool  # ends with &


def blocks() -> list[Block]:
    out, lines, k = [], README.read_text().splitlines(), 0
    while k < len(lines):
        fence = re.match(r"^```(\w+)", lines[k])
        if fence:
            end = next(j for j in range(k + 1, len(lines)) if lines[j].startswith("```"))
            out.append(
                Block(k + 1, fence.group(1), "\n".join(lines[k + 1 : end]), k > 0 and lines[k - 1].strip() == RUN_MARK)
            )
            k = end
        k += 1
    return out


def commands(block: Block) -> list[Command]:
    """The commands of a bash block: continuations joined, comments dropped, `a & b` split."""
    out, pending, start = [], "", 0
    for number, line in enumerate(block.text.splitlines(), block.line + 1):
        if not pending:
            start = number
        pending += line.rstrip("\\") + " "
        if line.endswith("\\"):
            continue
        words, pending = shlex.split(pending, comments=True), ""
        while words:
            cut = words.index("&") if "&" in words else len(words)
            if words[:cut]:
                out.append(Command(start, words[:cut], cut < len(words)))
            words = words[cut + 1 :]
    return out


def all_commands() -> list[Command]:
    return [c for b in blocks() if b.language == "bash" for c in commands(b)]


def parsers() -> dict:
    from aus_msgs_py import recorder, replay
    from aus_policy import evaluate, policy_node, runner, view_node
    from aus_sim import cli, sim_node

    return {"aus-record": recorder.build_parser, "aus-replay": replay.build_parser, "aus-eval": evaluate.build_parser,
            "aus-policy": policy_node.build_parser, "aus-run": runner.build_parser, "aus-view": view_node.build_parser,
            "aus-topology": cli._topology_parser, "aus-sim": sim_node.build_parser}  # fmt: skip


def checkout_copy(folder: Path) -> Path:
    """A fresh folder in which the README's relative paths resolve: .venv and what the commands read, linked."""
    folder.mkdir(exist_ok=True)
    (folder / ".venv").symlink_to(VENV_BIN.parent)
    for name in LINKED:
        (folder / name).symlink_to(ROOT / name)
    return folder


def test_the_readme_has_commands_to_check_and_blocks_to_run():
    assert len(all_commands()) >= 30
    assert sum(b.run for b in blocks()) >= 4


def test_every_readme_command_parses(tmp_path, monkeypatch, capsys):
    """An option renamed or removed, a bad value, a Makefile target or script that is gone: each fails here."""
    monkeypatch.chdir(checkout_copy(tmp_path / "checkout"))
    builders, targets = parsers(), set(re.findall(r"^([\w.-]+):", (ROOT / "Makefile").read_text(), re.M))
    checked = set()
    for c in all_commands():
        program, args = c.argv[0], c.argv[1:]
        where = f"README.md:{c.line}: {shlex.join(c.argv)}"
        if program == "make":
            assert set(args) <= targets, where
        elif program == ".venv/bin/python":
            check_script_options(Path(args[0]), args[1:], where)
        elif program.startswith(".venv/bin/aus-"):
            name = Path(program).name
            own = args[: args.index("--ros-args")] if "--ros-args" in args else args
            try:
                builders[name]().parse_args(own)
            except SystemExit as exit_:
                pytest.fail(f"{where}: does not parse (exit {exit_.code}): {capsys.readouterr().err}")
            assert "deprecated" not in capsys.readouterr().err, where
        elif program not in (".venv/bin/ray", "kill"):
            pytest.fail(f"{where}: a command this test does not know")
        checked.add(Path(program).name)
    assert {"make", "aus-eval", "aus-run", "aus-sim", "aus-replay", "aus-record", "aus-topology", "python"} <= checked


def check_script_options(script: Path, args: list[str], where: str) -> None:
    """The script exists, and each --option is a field of its Args dataclass (training/cli.py) or in its --help."""
    assert script.is_file(), where
    options = [a.split("=")[0] for a in args if a.startswith("--") and a != "--help"]
    source = script.read_text()
    if "class Args" in source:
        name = f"readme_{script.stem}"
        spec = importlib.util.spec_from_file_location(name, script)
        module = sys.modules[name] = importlib.util.module_from_spec(spec)  # (its dataclasses look their module up)
        sys.path.insert(0, str(script.parent))
        try:
            spec.loader.exec_module(module)
        finally:
            sys.path.remove(str(script.parent))
            del sys.modules[name]
        fields = {f.name for f in dataclasses.fields(module.Args)}
        missing = [o for o in options if o[2:].replace("-", "_") not in fields]
    else:  # its --help
        shown = subprocess.run(
            [sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120
        ).stdout
        missing = [o for o in options if not re.search(rf"{re.escape(o)}\b", shown)]
    assert not missing, f"{where}: {script} has no {', '.join(missing)}"


@pytest.mark.slow
def test_the_marked_readme_blocks_run_as_written_in_order(tmp_path):
    """As a new user who pastes them into one shell: background jobs (`&`) stay up until `kill %1` or the end, a
    command documented as running until Ctrl-C gets one after a few seconds, every other one must exit 0."""
    from ros_helpers import private_domain, ros_env

    home = checkout_copy(tmp_path / "checkout")
    env = ros_env(private_domain(), tmp_path) | {
        "XDG_CONFIG_HOME": str(tmp_path / "config")
    }  # the default key, made on first use
    env.pop("AUS_KEY_FILE", None)
    jobs: list[subprocess.Popen] = []
    logs = tmp_path / "logs"
    logs.mkdir()

    def start(c: Command, k: int) -> subprocess.Popen:
        with open(logs / f"{k}.out", "w") as out, open(logs / f"{k}.err", "w") as err:
            return subprocess.Popen(c.argv, cwd=home, env=env, stdout=out, stderr=err)

    def said(k: int) -> str:
        return f"{(logs / f'{k}.out').read_text()[-2000:]}\n{(logs / f'{k}.err').read_text()[-3000:]}"

    ran = 0
    try:
        for block in (b for b in blocks() if b.run):
            if block.language == "python":
                done = subprocess.run(
                    [sys.executable, "-c", block.text], cwd=home, env=env, capture_output=True, text=True, timeout=120
                )
                assert done.returncode == 0, f"README.md:{block.line}: {done.stderr}"
                ran += 1
                continue
            for c in commands(block):
                k, where = ran, f"README.md:{c.line}: {shlex.join(c.argv)}"
                ran += 1
                if c.argv == ["kill", "%1"]:
                    job = next(j for j in jobs if j.poll() is None)
                    job.send_signal(signal.SIGTERM)
                    assert job.wait(30) == 0, where
                    continue
                proc = start(c, k)
                if c.background:
                    jobs.append(proc)
                elif "until Ctrl-C" in README.read_text().splitlines()[c.line - 1]:
                    try:
                        proc.wait(5)
                        pytest.fail(f"{where}: exited before its Ctrl-C: {said(k)}")
                    except subprocess.TimeoutExpired:
                        proc.send_signal(signal.SIGINT)
                    assert proc.wait(30) == 0, f"{where}: {said(k)}"
                else:
                    try:
                        assert proc.wait(300) == 0, f"{where}: {said(k)}"
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        pytest.fail(f"{where}: still running after 300 s: {said(k)}")
    finally:
        for job in jobs:
            if job.poll() is None:
                job.send_signal(signal.SIGINT)
                try:
                    job.wait(30)
                except subprocess.TimeoutExpired:
                    job.kill()
    assert ran >= 10
    assert sorted(p.name for p in (home / "runs" / "live").glob("episode_*")) == [
        "episode_0000",
        "episode_0001",
        "episode_0002",
    ]
    assert (home / "runs" / "copy" / "episode_0000" / "metadata.yaml").is_file()
    assert os.path.isdir(home / "runs" / "recorded")


def test_the_readme_quotes_its_reports_as_they_are(tmp_path):
    sys.path.insert(0, str(ROOT / "tools"))
    import sync_readme

    readme = (ROOT / "README.md").read_text()
    assert readme.count("<!-- include ") >= 2
    text, stale = sync_readme.synced(readme)
    assert not stale, f"README quotes these reports as they were: {stale} (make readme)"
    report = tmp_path / "docs" / "r.md"  # and a stale block is found and rewritten
    report.parent.mkdir()
    report.write_text("# Title\n\n## Table\n\n| a |\n|---|\n| 2 |\n\n## Next\n\nmore\n")
    quoting = "x\n<!-- include docs/r.md#Table -->\n| a |\n|---|\n| 1 |\n<!-- /include -->\ny\n"
    text, stale = sync_readme.synced(quoting, tmp_path)
    assert (
        stale == ["docs/r.md#Table"]
        and text == "x\n<!-- include docs/r.md#Table -->\n\n| a |\n|---|\n| 2 |\n\n<!-- /include -->\ny\n"
    )
    assert sync_readme.synced(text, tmp_path) == (text, [])
