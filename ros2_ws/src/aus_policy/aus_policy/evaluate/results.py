"""results.csv and traces.csv: their columns, writing them, and reading earlier runs' back
(`read_run`, `merge_runs`) typed as `run_episode` returns its rows; the rows' keys and cells.
"""

from __future__ import annotations

import csv
from collections.abc import Iterator, Sequence
from pathlib import Path

from aus_sim.outputs import atomic_write

KEY_COLUMNS = ("policy", "scenario", "damage", "seed")
COLUMNS = (
    *KEY_COLUMNS, "budget",
    "R", "R_auc", "f0", "fmin", "restored", "t_restored",
    "steps", "applied", "rejected", "noops",
    "act_ms", "plan_s",
    "error",
)  # fmt: skip
TIMING_COLUMNS = ("act_ms", "plan_s")  # the only columns that differ between identical runs


# Here, not in cli.py, which raises it most: reading an earlier run (--resume, --merge) raises it too.
class UsageError(Exception):
    """A bad argument, found before any episode runs."""


def row_key(row: dict) -> tuple:
    """A results row's KEY_COLUMNS: which episode it is."""
    return tuple(row[k] for k in KEY_COLUMNS)


def describe_episode(key: tuple) -> str:
    """ "greedy SA-25 seed 1000000" for a row key."""
    policy, scenario, damage, seed = key
    return f"{policy} {cell_label(scenario, damage)} seed {seed}"


def cell_label(scenario: str, damage: float) -> str:
    """SA-25 for (SA, 0.25)."""
    return f"{scenario}-{100 * damage:g}"


def write_results(path: Path, rows: list[dict]) -> None:
    with atomic_write(path, "w", newline="") as f:
        writer = csv.DictWriter(f, COLUMNS, restval="", extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def write_traces(path: Path, rows: list[dict]) -> None:
    with atomic_write(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow([*KEY_COLUMNS, "t", "f", "f_over_f0"])
        for row in rows:
            trace = row["trace"]
            for t, value in enumerate(trace):
                ratio = value / trace[0] if trace[0] > 0 else ""
                writer.writerow([*(row[k] for k in KEY_COLUMNS), t, value, ratio])


def _flag(text: str) -> bool:
    if text not in ("True", "False"):
        raise ValueError(f"expected True or False, got {text!r}")
    return text == "True"


_PARSERS = {  # results.csv column -> its type in run_episode's rows ("" stays "": a failed episode)
    "damage": float, "seed": int, "budget": int, "R": float, "R_auc": float, "f0": float, "fmin": float, "restored": _flag,
    "t_restored": int, "steps": int, "applied": int, "rejected": int, "noops": int, "act_ms": float, "plan_s": float,
}  # fmt: skip


def _typed(path: Path, line: int, record: dict, columns: Sequence[str]) -> dict:
    if None in record or None in record.values():
        raise UsageError(f"{path} line {line}: expected {len(columns)} fields (a truncated or edited file?)")
    row = {}
    for column in columns:
        text, parse = record[column], _PARSERS.get(column, str)
        try:
            row[column] = parse(text) if text != "" or column in KEY_COLUMNS else ""
        except ValueError as exc:
            raise UsageError(f"{path} line {line}: column {column}: {exc}") from None
    return row


_DEFAULTS = {"budget": "1"}  # columns that files of earlier versions lack, and their value there


def _read_csv(path: Path, columns: Sequence[str]) -> Iterator[dict]:
    """Typed rows of an aus-eval CSV; UsageError naming the file and line of anything else."""
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in columns if c not in (reader.fieldnames or []) and c not in _DEFAULTS]
            if missing:
                raise UsageError(f"{path}: not an aus-eval file (no column {', '.join(missing)})")
            absent = {c: _DEFAULTS[c] for c in columns if c not in (reader.fieldnames or [])}
            for record in reader:
                yield _typed(path, reader.line_num, {**record, **absent}, columns)
    except OSError as exc:
        raise UsageError(f"cannot read {path}: {exc.strerror or exc}") from None


def read_run(directory: Path) -> list[dict]:
    """An earlier run's results.csv rows, typed as `run_episode` returns them, each with its
    trace from traces.csv."""
    traces: dict[tuple, list[float]] = {}
    for point in _read_csv(directory / "traces.csv", (*KEY_COLUMNS, "t", "f")):
        f = point["f"]  # written as the episode's trace holds it, an int or a float
        traces.setdefault(tuple(point[k] for k in KEY_COLUMNS), []).append(
            int(f) if f.lstrip("-").isdigit() else float(f)
        )
    rows = list(_read_csv(directory / "results.csv", COLUMNS))
    for row in rows:
        row["trace"] = traces.get(row_key(row), [])
        if len(row["trace"]) != (row["steps"] + 1 if row["steps"] != "" else 0):
            raise UsageError(
                f"{directory / 'traces.csv'}: {len(row['trace'])} points for {describe_episode(row_key(row))}, which ran {row['steps']} steps"
            )
    return rows


def _context_lines(directory: Path) -> list[str]:
    """The context lines ("- ...") on top of a run's summary.md, without the dash ([] without one)."""
    summary = directory / "summary.md"
    return [line[2:] for line in summary.read_text().splitlines() if line.startswith("- ")] if summary.exists() else []


def merge_runs(directories: Sequence[Path]) -> tuple[list[dict], list[str]]:
    """The rows of several runs, a later run's episode replacing an earlier one with the same
    policy, scenario, damage and seed; and the context lines: the swarm the runs share (runs
    on other swarms or horizons are refused) and one line per run, with its command."""
    merged: dict[tuple, dict] = {}
    context, swarms = [], {}
    for directory in directories:
        rows = read_run(directory)
        keys = [row_key(row) for row in rows]
        replaced = sum(1 for key in keys if key in merged)
        merged.update(zip(keys, rows))
        lines = _context_lines(directory)
        if (swarm := next((line for line in lines if line.startswith("swarm: ")), None)) is not None:
            swarms[directory] = swarm
        command = next((line for line in lines if line.startswith("command: ")), None)
        context.append(
            f"from {directory}: {len(rows)} episodes"
            + (f", replacing {replaced} of the runs before" if replaced else "")
            + (f"; its {command}" if command else "")
        )
    first, shared = next(iter(swarms.items()), (None, None))
    for directory, swarm in swarms.items():
        if swarm != shared:
            strip = len("swarm: ")
            raise UsageError(
                f"--merge: {first} and {directory} ran on different swarms or horizons ({shared[strip:]} / {swarm[strip:]})"
            )
    return list(merged.values()), ([shared] if shared else []) + context


def _ok(rows: list[dict]) -> list[dict]:
    return [row for row in rows if not row["error"]]


def _grid(rows: list[dict]) -> tuple[list[str], list[tuple[str, float]]]:
    """Policies and (scenario, damage) cells, in the order of the rows."""
    policies = list(dict.fromkeys(row["policy"] for row in rows))
    cells = list(dict.fromkeys((row["scenario"], row["damage"]) for row in rows))
    return policies, cells


def _select(rows: list[dict], policy: str, cell: tuple[str, float] | None) -> list[dict]:
    """The successful episodes of `policy` in `cell` (None: in every cell)."""
    return [r for r in _ok(rows) if r["policy"] == policy and cell in (None, (r["scenario"], r["damage"]))]
