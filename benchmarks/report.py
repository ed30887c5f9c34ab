"""What the benchmarks share: their report (NAME.json with the rows and NAME.md with the
table, also printed), the decision-time benchmarks' arguments, and the check of the
common ones before any timing."""

import argparse
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

from aus_sim.outputs import output_dir_arg, write_atomically


def add_out_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out",
        type=output_dir_arg,
        default="runs/bench",
        help="folder for the report: NAME.md and NAME.json (default: runs/bench)",
    )


def machine_facts() -> str:
    """The machine a report was measured on: CPU count and model, OS and Python."""
    model = ""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            model = next((line.split(":", 1)[1].strip() for line in cpuinfo if line.startswith("model name")), "")
    except OSError:
        pass
    cores = f"{os.cpu_count()} CPU cores{f' ({model})' if model else ''}"
    return f"{cores}, {platform.system()} {platform.release()}, Python {platform.python_version()}"


def provenance(script: str, argv: list[str] | None) -> str:
    """The line a report ends with: the command that made it (`argv` None: this process's), when, and on what."""
    command = shlex.join(["python", f"benchmarks/{script}", *(sys.argv[1:] if argv is None else argv)])
    return f"Made by `{command}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {machine_facts()}."


def write_report(out: Path, name: str, rows: list[dict], lines: list[str]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_atomically(out / f"{name}.json", json.dumps(rows, indent=2))
    write_atomically(out / f"{name}.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"\nwrote {out / f'{name}.md'} and {out / f'{name}.json'}")


def publish_section(path: Path, name: str, lines: list[str]) -> None:
    """Write `lines` as the section `name` of the Markdown file `path`, between the comments <!-- name -->
    and <!-- /name -->: that section replaced if the file has it, else appended; the rest of the file kept."""
    begin, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    block = "\n".join([begin, *lines, end])
    text = path.read_text() if path.exists() else ""
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + block + rest.split(end, 1)[1]
    else:
        text = (text.rstrip("\n") + "\n\n" if text.strip() else "") + block + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(path, text)


def checked_sizes_and_policies(
    parser: argparse.ArgumentParser, sizes: str, policies: str
) -> tuple[list[int], list[str]]:
    """--sizes as positive integers and --policies as names every one of which loads (an
    unknown policy or a broken checkpoint is a usage error, not a crash halfway)."""
    from aus_policy.registry import make_policy

    try:
        sizes = [int(s) for s in sizes.split(",")]
    except ValueError:
        parser.error(f"--sizes must be comma-separated integers, got {sizes!r}")
    if min(sizes) < 1:
        parser.error("every size must be at least 1")
    names = policies.split(",")
    for name in names:
        try:
            make_policy(name)
        except ValueError as error:
            parser.error(str(error))
    return sizes, names


MODELS = Path(__file__).resolve().parents[1] / "models"


def shipped_models() -> list[str]:
    """The shipped checkpoints as policy names, e.g. student:.../models/student.ckpt."""
    return [f"{p.stem}:{p}" for p in sorted(MODELS.glob("*.ckpt"))]


def decision_time_arguments(
    parser: argparse.ArgumentParser, policies: str, episodes: int, argv
) -> tuple[argparse.Namespace, list[int], list[str]]:
    """--sizes, --policies, --threads, --episodes and --out, parsed and checked: (args, sizes, policy names)."""
    parser.add_argument("--sizes", default="185,1000", help="comma-separated node counts (default: 185,1000)")
    parser.add_argument(
        "--policies",
        default=policies,
        help="comma-separated policies, learned ones as KIND:PATH (default: %(default)s)",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads for learned policies (default: 1)")
    parser.add_argument(
        "--episodes", type=int, default=episodes, help=f"MA-50 episodes per (size, policy) (default: {episodes})"
    )
    add_out_argument(parser)
    args = parser.parse_args(argv)
    sizes, names = checked_sizes_and_policies(parser, args.sizes, args.policies)
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")
    return args, sizes, names
