"""`aus-eval`: run recovery policies over scenarios x damage ratios x seeds, without ROS.

One episode (`run_episode`) is one topology (`generate(nodes, seed)` or a `--topology`
file), one seeded attack, and one policy deciding every step (up to `--budget` actions per
step, SPEC 2.7: B resolved for the swarm's size, `auto` = ceil(N / 185)); episodes run in
parallel processes, or with `--backend ray` as Ray tasks on a local instance or a cluster
(`_ray_cluster`), with the same rows. Outputs in `--out`:

- results.csv: one row per episode (R, R_auc, restoration, action counts, timing, error),
  in grid order (policy as given, then scenario, damage, seed) whatever the worker count;
- traces.csv: f_t and f_t / f_0 for every step of every episode (long format);
- summary.md: mean +- std tables per policy and scenario-damage cell, timing, paired
  per-seed differences against the reference (default the best policy; R is bimodal,
  SPEC 2.5) with their standard errors, and the reference's R relative to each policy;
- curves.png: mean f_t / f_0 over time per policy for the first cell;
- robustness.png (with two or more damage ratios): mean R +- std against the damage ratio,
  a panel per scenario.

`--merge` writes the same outputs from earlier runs' results.csv and traces.csv (one
policy rerun after a change, say) without running an episode.

Nothing is lost by mistake: --out is checked before any episode runs (`aus_sim.outputs`),
a folder holding a run is refused unless --resume, --overwrite or (an earlier merge's
outputs) --merge says what to do with it, and every file is written atomically; if --out
fails anyway after the run, the outputs go to a new temporary folder, named in the error.
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import os
import shlex
import signal
import socket
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import partial
from itertools import islice, product
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tqdm import tqdm

from aus_msgs_py.options import add_renamed
from aus_sim import metrics
from aus_sim.attacks import FIRST_ATTACK_STEP, LAST_ATTACK_STEP, SCENARIOS, validate_scenario
from aus_sim.budget import AUTO, resolve_budget
from aus_sim.budget import HELP as BUDGET_HELP
from aus_sim.cli import EXIT_INTERRUPTED, budget_arg, int_at_least, list_items, node_count
from aus_sim.episode import DEFAULT_HORIZON, Episode, EpisodeSpec
from aus_sim.outputs import atomic_write, output_dir_arg, save_figure, write_atomically
from aus_sim.seeds import EVAL_SEED_START, TRAIN_SEEDS, eval_seeds
from aus_sim.topology import DEMO_NODES, Topology, generate
from aus_sim.topology_io import TopologyError, load_swarm

from .policy import play
from .registry import POLICY_NAMES, check_policy_name, make_policy
from .rollout import BASE_POLICIES

PROG = "aus-eval"
BACKENDS = ("local", "ray")  # where the episodes run: --backend
RAY_INSTALL = "pip install -e ros2_ws/src/aus_policy[ray] (or make setup-ray)"
KEY_COLUMNS = ("policy", "scenario", "damage", "seed")
COLUMNS = (
    *KEY_COLUMNS, "budget",
    "R", "R_auc", "f0", "fmin", "restored", "t_restored",
    "steps", "applied", "rejected", "noops",
    "act_ms", "plan_s",
    "error",
)  # fmt: skip
TIMING_COLUMNS = ("act_ms", "plan_s")  # the only columns that differ between identical runs
_TIE = 1e-12  # R differences below this count as ties in the paired comparison


@dataclass(frozen=True)
class Job:
    """One episode to run; picklable, so it can go to a worker process."""

    policy: str  # a make_policy name
    scenario: str
    damage: float
    seed: int
    horizon: int
    nodes: int
    topology: Topology | None = None  # a user swarm (--topology); None: generate(nodes, seed)
    options: dict = field(default_factory=dict)  # make_policy options
    label: str = ""  # the name in the outputs (default: policy)
    budget: int = 1  # B, actions per step (resolved for the swarm's size)

    @property
    def key(self) -> tuple:
        """(policy label, scenario, damage, seed): its row's KEY_COLUMNS."""
        return self.label or self.policy, self.scenario, self.damage, self.seed


def row_key(row: dict) -> tuple:
    """A results row's KEY_COLUMNS: which episode it is."""
    return tuple(row[k] for k in KEY_COLUMNS)


def describe_episode(key: tuple) -> str:
    """ "greedy SA-25 seed 1000000" for a row key."""
    policy, scenario, damage, seed = key
    return f"{policy} {cell_label(scenario, damage)} seed {seed}"


# ----- one episode ----------------------------------------------------------------------
def run_episode(job: Job) -> dict:
    """Play one episode and return its results.csv row plus "trace" (f_0..f_t).

    Never raises: an exception from the policy (or anything else) is recorded in the
    row's "error" column, with the counts and trace up to the failing step.
    """
    row = {
        "policy": job.label or job.policy,
        "scenario": job.scenario,
        "damage": job.damage,
        "seed": job.seed,
        "budget": job.budget,
        "error": "",
        "trace": [],
    }
    try:
        _play(job, row)
    except Exception as exc:  # one failing episode must not lose the others
        row["error"] = f"{type(exc).__name__}: {exc}"
    return row


def _play(job: Job, row: dict) -> None:
    policy = make_policy(job.policy, seed=job.seed, **job.options)
    topology = job.topology if job.topology is not None else generate(job.nodes, job.seed)
    spec = EpisodeSpec(topology, job.scenario, job.damage, job.seed, job.horizon, job.budget)
    episode, decision_ms = Episode(spec), []
    try:
        play(policy, episode, lambda answer, report, decision_s: decision_ms.append(1000.0 * decision_s))
    finally:
        row["plan_s"] = round(float(getattr(policy, "planning_seconds", 0.0)), 4)
        counts = episode.counts
        row.update(steps=episode.t, applied=counts.applied, rejected=counts.rejected, noops=counts.noops)
        row["act_ms"] = round(float(np.median(decision_ms)), 4) if decision_ms else ""
        row["trace"] = list(episode.trace)
    result = episode.result()
    row.update(R=result.R, R_auc=result.R_auc, f0=result.f0, fmin=result.fmin, restored=result.restored)
    row["t_restored"] = "" if result.t_restored is None else result.t_restored


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during `run_jobs`: `rows` are the finished episodes' rows (in job order) of
    `total` jobs. A KeyboardInterrupt, so a caller that does not keep the rows stops as on Ctrl-C."""

    def __init__(self, rows: list[dict], total: int):
        super().__init__(f"interrupted after {len(rows)} of {total} episodes")
        self.rows, self.total = rows, total


@contextmanager
def _sigterm_as_ctrl_c() -> Iterator[None]:
    """SIGTERM (a service manager, `kill`) ends a run as Ctrl-C does; restored afterwards."""

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_jobs(jobs: Sequence[Job], workers: int, backend: str = "local", address: str | None = None) -> list[dict]:
    """Rows in job order, with progress on stderr; Ctrl-C or SIGTERM raises `Interrupted`
    with the rows of the episodes that finished (the episodes in progress finish)."""
    rows: list[dict | None] = [None] * len(jobs)
    try:
        with _sigterm_as_ctrl_c(), _progress(len(jobs)) as advance:
            for index, row in completed(jobs, run_episode, workers, backend, address):
                rows[index] = row
                advance()
    except KeyboardInterrupt:
        raise Interrupted([row for row in rows if row is not None], len(jobs)) from None
    return rows


def time_left(started: float, done: int, total: int) -> str:
    """ "eta 12 min" (or "eta 40 s") for a loop begun at `started` (time.monotonic()) that
    has done `done` of its `total` steps, at its mean pace so far."""
    left = (time.monotonic() - started) / max(done, 1) * (total - done)
    return f"eta {left / 60:.0f} min" if left >= 90 else f"eta {left:.0f} s"


@contextmanager
def _progress(total: int) -> Iterator:
    """A function to call per finished episode: a progress bar on a terminal, and in a log
    (stderr not a terminal) a plain line at every tenth of the episodes."""
    if sys.stderr.isatty():
        with tqdm(total=total, desc=PROG, unit="episode", file=sys.stderr) as bar:
            yield bar.update
        return
    started, done, every = time.monotonic(), 0, max(1, total // 10)

    def advance() -> None:
        nonlocal done
        done += 1
        if done % every == 0 or done == total:
            print(
                f"{PROG}: {done}/{total} episodes, {time.monotonic() - started:.0f} s, {time_left(started, done, total)}",
                file=sys.stderr,
                flush=True,
            )

    yield advance


def completed(
    jobs: Sequence, task: Callable, workers: int, backend: str = "local", address: str | None = None
) -> Iterator[tuple[int, object]]:
    """(job index, `task(job)`) as the episodes finish: in this process (the local backend
    with workers == 1), in `workers` local processes, or as Ray tasks (`_ray_cluster`); `task`
    is a module-level function of one episode (`run_episode`, or record_demos.py's). On
    Ctrl-C the episodes in progress finish and are yielded, then KeyboardInterrupt is raised."""
    if not jobs or (backend == "local" and workers == 1):  # no jobs: a --resume of a finished run
        with _one_torch_thread_here():
            yield from enumerate(map(task, jobs))
        return
    engine = _ray_cluster(workers, address, task) if backend == "ray" else _process_pool(min(workers, len(jobs)), task)
    with engine as (submit, capacity):
        yield from _as_finished(jobs, submit, capacity)


Submit = Callable[[object], Future]  # starts one episode's task; the Future's result is what it returns


def _as_finished(jobs: Sequence, submit: Submit, capacity: int) -> Iterator[tuple[int, object]]:
    """(job index, row) as episodes finish, with `capacity` episodes in flight: no more,
    so that none waits in a queue when Ctrl-C comes and every one in flight is in progress."""
    queued = iter(enumerate(jobs))
    in_flight: dict[Future, int] = {}

    def refill() -> None:
        for index, job in islice(queued, capacity - len(in_flight)):
            in_flight[submit(job)] = index

    try:
        refill()
        while in_flight:
            done, _ = wait(in_flight, return_when=FIRST_COMPLETED)
            for future in done:
                yield in_flight.pop(future), future.result()
            refill()
    except KeyboardInterrupt:
        program = Path(sys.argv[0]).name  # aus-eval, or a script using this engine (record_demos.py)
        print(f"{program}: interrupted: finishing the episodes in progress", file=sys.stderr, flush=True)
        for future in wait(in_flight).done:
            if future.exception() is None:  # a worker lost meanwhile: its episode is lost
                yield in_flight[future], future.result()
        raise


@contextmanager
def _process_pool(workers: int, task: Callable) -> Iterator[tuple[Submit, int]]:
    pool = ProcessPoolExecutor(max_workers=workers, initializer=_worker_setup)
    try:
        yield partial(pool.submit, task), workers
    finally:
        pool.shutdown(cancel_futures=True)


RAY_TASK_RETRIES = 3  # reruns of an episode whose Ray worker process died (a node lost, the OOM killer)


@contextmanager
def _ray_cluster(workers: int, address: str | None, task: Callable) -> Iterator[tuple[Submit, int]]:
    """Episodes as Ray tasks of one CPU each, as many in flight as the cluster has CPUs:
    on a new local Ray instance of `workers` CPUs (no dashboard, no usage report), or on
    the running cluster at `address` (--address, else RAY_ADDRESS). A task whose worker
    process dies mid-episode is rerun by Ray (`max_retries`, RAY_TASK_RETRIES times), so
    a lost worker costs only its episodes' time; an episode's own failure is its row's
    error, as locally."""
    import ray

    sigterm = signal.getsignal(signal.SIGTERM)  # ray.init installs its own
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, logging_level="WARNING")
    else:
        os.environ.setdefault(
            "RAY_USAGE_STATS_ENABLED", "0"
        )  # an instance of ours sends no usage report unless asked to
        ray.init(address="local", num_cpus=workers, include_dashboard=False, logging_level="WARNING")
    signal.signal(signal.SIGTERM, sigterm)
    try:
        remote = ray.remote(num_cpus=1, max_retries=RAY_TASK_RETRIES)(_in_ray_worker)
        yield (lambda job: remote.remote(task, job).future()), max(1, int(ray.cluster_resources().get("CPU", 1)))
    finally:
        ray.shutdown()


def _in_ray_worker(task: Callable, job):
    """`task(job)` in a Ray worker process, set up as a local worker (Ray itself sets
    OMP_NUM_THREADS=1 for a one-CPU task, which holds for torch imported by the episode)."""
    _worker_setup()
    return task(job)


def _worker_setup() -> None:
    """Worker processes already run in parallel: one torch thread each (when torch is in
    use). They ignore Ctrl-C and SIGTERM: the parent stops the run, and their episodes in
    progress finish."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


@contextmanager
def _one_torch_thread_here() -> Iterator[None]:
    """Episodes run in this process use one torch thread too, as workers do; restored afterwards."""
    torch = sys.modules.get("torch")  # imported by make_policy for learned policies only
    if torch is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def policy_labels(names: Sequence[str]) -> dict[str, str]:
    """Output names: "LABEL=NAME" is shown as LABEL; a learned "kind:PATH" as its kind,
    unless two share a kind."""
    given = {name: split_label(name)[0] for name in names}
    short = {name: name.partition(":")[0].strip().lower() if ":" in name else name for name in names if not given[name]}
    counts = Counter(short.values())
    return {name: given[name] or (short[name] if counts[short[name]] == 1 else name) for name in names}


def split_label(name: str) -> tuple[str, str]:
    """("LABEL", "NAME") of "LABEL=NAME" (e.g. expert=student:runs/x.ckpt); ("", name) without one."""
    label, sep, policy = name.partition("=")
    return (label.strip(), policy.strip()) if sep and ":" not in label else ("", name)


# ----- outputs --------------------------------------------------------------------------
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


def _table(rows: list[dict], column: str, show, bold_best: bool = True) -> str:
    """Markdown table of `column` per policy (rows) and cell (columns) plus "all".

    `show(mean, std)` formats a cell (std is NaN for a single seed); with `bold_best` the
    best mean of each column is in bold (ties too, unless every policy ties).
    """
    policies, cells = _grid(rows)
    columns = [*cells, None]
    stats = {}  # (policy, column index) -> (mean, std) over seeds
    for p, (c, cell) in product(policies, enumerate(columns)):
        values = [float(r[column]) for r in _select(rows, p, cell)]
        if values:
            stats[p, c] = (float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else float("nan"))
    bold = {}  # column index -> the best mean, or None when every policy ties
    for c in range(len(columns)):
        means = {stats[q, c][0] for q in policies if (q, c) in stats}
        bold[c] = max(means) if len(means) > 1 and bold_best else None
    lines = [
        "| policy | " + " | ".join([cell_label(*cell) for cell in cells] + ["all"]) + " |",
        "|---" * (len(columns) + 1) + "|",
    ]
    for p in policies:
        entries = []
        for c in range(len(columns)):
            if (p, c) not in stats:
                entries.append("—")
            elif stats[p, c][0] == bold[c]:
                entries.append(f"**{show(*stats[p, c])}**")
            else:
                entries.append(show(*stats[p, c]))
        lines.append(f"| {p} | " + " | ".join(entries) + " |")
    return "\n".join(lines)


def _mean_std(mean: float, std: float) -> str:
    return f"{mean:.3f}" if np.isnan(std) else f"{mean:.3f} ± {std:.3f}"  # one seed: no spread to show


def _percent(mean: float, std: float) -> str:
    return f"{100 * mean:.0f}%"


def _one_decimal(mean: float, std: float) -> str:
    return f"{mean:.1f}"


def _timing_table(rows: list[dict]) -> str:
    policies, _ = _grid(rows)
    lines = ["| policy | median act_ms | median plan_s | episodes | failed |", "|---|---|---|---|---|"]
    for p in policies:
        mine = [r for r in rows if r["policy"] == p]
        act = [r["act_ms"] for r in mine if r.get("act_ms", "") != ""]
        plan = [r["plan_s"] for r in mine if "plan_s" in r]
        act_text = f"{np.median(act):.3f}" if act else "—"
        plan_text = f"{np.median(plan):.3f}" if plan else "—"
        failed = sum(1 for r in mine if r["error"])
        lines.append(f"| {p} | {act_text} | {plan_text} | {len(mine)} | {failed} |")
    return "\n".join(lines)


class Paired(NamedTuple):
    """Every policy's episodes next to the reference's: {policy: {(scenario, damage, seed): (R, R(reference))}}."""

    reference: str
    why: str  # why it is the reference
    pairs: dict[str, dict[tuple, tuple[float, float]]]
    cells: list[tuple[str, float]]

    def differences(self, policy: str) -> np.ndarray:
        """R(policy) − R(reference) per paired episode."""
        return np.array([r - ref for r, ref in self.pairs[policy].values()])


def standard_error(values: np.ndarray) -> float:
    """Of the mean: std / sqrt(n) (0 for fewer than two values)."""
    return float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1 else 0.0


def paired(rows: list[dict], reference: str | None) -> Paired | None:
    """The episodes every policy and `reference` (default: the best mean R) both played; None: no episodes."""
    policies, cells = _grid(rows)
    r_of = {(r["policy"], r["scenario"], r["damage"], r["seed"]): float(r["R"]) for r in _ok(rows)}
    means = {p: np.mean([v for k, v in r_of.items() if k[0] == p]) for p in policies if any(k[0] == p for k in r_of)}
    if not means:
        return None
    best = reference if reference in means else max(means, key=means.get)
    pairs = {
        p: {k[1:]: (v, r_of[(best, *k[1:])]) for k, v in r_of.items() if k[0] == p and (best, *k[1:]) in r_of}
        for p in policies
        if p != best
    }
    return Paired(best, "--reference" if best == reference else "best mean R", pairs, cells)


def _clear_cells(cell_diffs: list[np.ndarray]) -> str:
    """ "ahead / behind" over the cells with at least two paired episodes: how many have a mean
    ΔR above +2 or below -2 standard errors ("—" if no cell has two episodes)."""
    tested = [d for d in cell_diffs if len(d) > 1]
    if not tested:
        return "—"
    ahead = sum(1 for d in tested if d.mean() > max(2 * standard_error(d), _TIE))
    behind = sum(1 for d in tested if d.mean() < -max(2 * standard_error(d), _TIE))
    return f"{ahead} / {behind} of {len(tested)}"


def _paired_table(paired: Paired) -> str:
    """Per-seed R differences of every policy against the reference, with the standard error of their mean."""
    best = paired.reference
    lines = [
        f"Reference: **{best}** ({paired.why}). ΔR = R(policy) − R({best}) on the same topology, attack and seed; "
        "± the standard error of the mean ΔR (std / sqrt(episodes)). Cells won: the mean ΔR of the cell is above 0; "
        "clearly ahead / behind: above 2 standard errors of the cell's mean ΔR, or below −2 (about a 95 % interval).",
        "",
        "| policy | mean ΔR ± s.e. | std ΔR | episodes better / tied / worse | cells won | cells clearly ahead / behind |",
        "|---|---|---|---|---|---|",
    ]
    for p, mine in paired.pairs.items():
        if not mine:
            lines.append(f"| {p} | — | — | — | — | — |")
            continue
        diffs = paired.differences(p)
        spread = float(np.std(diffs, ddof=1)) if len(diffs) > 1 else 0.0
        better, worse = int(np.sum(diffs > _TIE)), int(np.sum(diffs < -_TIE))
        cell_diffs = [np.array([r - ref for k, (r, ref) in mine.items() if k[:2] == cell]) for cell in paired.cells]
        cell_diffs = [d for d in cell_diffs if len(d)]
        won = sum(1 for d in cell_diffs if d.mean() > _TIE)
        lines.append(
            f"| {p} | {np.mean(diffs):+.4f} ± {standard_error(diffs):.4f} | {spread:.4f} "
            f"| {better} / {len(diffs) - better - worse} / {worse} | {won} / {len(cell_diffs)} | {_clear_cells(cell_diffs)} |"
        )
    return "\n".join(lines)


def _relative_table(paired: Paired) -> str:
    """Per cell, the reference's mean R relative to each policy's, R(reference) / R(policy) − 1,
    over the episodes both played (the form of "within 3 % of Greedy")."""
    cells = paired.cells
    lines = [
        f"| {paired.reference} relative to | " + " | ".join([cell_label(*cell) for cell in cells] + ["all"]) + " |",
        "|---" * (len(cells) + 2) + "|",
    ]
    for p, mine in paired.pairs.items():
        entries = []
        for cell in [*cells, None]:
            values = np.array([v for k, v in mine.items() if cell in (None, k[:2])]).reshape(-1, 2)
            policy_mean, reference_mean = values.mean(axis=0) if len(values) else (0.0, 0.0)
            percent = round(100 * (reference_mean / policy_mean - 1), 1) + 0.0 if policy_mean > 0 else None  # no "-0.0"
            entries.append("—" if percent is None else f"{percent:+.1f} %")
        lines.append(f"| {p} | " + " | ".join(entries) + " |")
    return "\n".join(lines)


def write_summary(path: Path, rows: list[dict], context: list[str], reference: str | None = None) -> str:
    """Write summary.md (with `context` lines on top; paired differences against `reference`,
    default the best policy); return its R table, for the terminal."""
    r_table = _table(rows, "R", _mean_std)
    pairing = paired(rows, reference)
    sections = [
        "# aus-eval summary",
        "\n".join(f"- {line}" for line in context),
        "## Resilience R (mean ± std over seeds; best mean per column in bold)",
        r_table,
        "## Area resilience R_auc (mean ± std)",
        _table(rows, "R_auc", _mean_std),
        "## Restoration rate (share of episodes reaching f_b)",
        _table(rows, "restored", _percent),
        "## Recovery actions applied per episode (mean; acting more is not better: a policy that acts where another waits spends spares)",
        _table(rows, "applied", _one_decimal, bold_best=False),
        "## Paired per-seed differences in R",
        _paired_table(pairing) if pairing else "No successful episodes.",
        "R is bimodal (its factors switch at f_b), so compare the paired counts, not only the means.",
        "## The reference's mean R relative to each policy, per cell (R(reference) / R(policy) − 1, paired episodes)",
        _relative_table(pairing) if pairing else "No successful episodes.",
        "## Decision time (median wall time of one step's decision, all its actions, ms) and planning time (s)",
        _timing_table(rows),
    ]
    write_atomically(path, "\n\n".join(sections) + "\n")
    return r_table


def plot_curves(path: Path, rows: list[dict]) -> None:
    """Mean f_t / f_0 over time per policy, for the first scenario-damage cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    policies, cells = _grid(rows)
    cell = cells[0]
    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=120)
    n_seeds = 0
    for p in policies:
        traces = np.array([r["trace"] for r in _select(rows, p, cell)], dtype=float)
        if len(traces):
            n_seeds = len(traces)
            ax.plot((traces / traces[:, :1]).mean(axis=0), linewidth=2, label=p)
    baseline = metrics.BASELINE_RATIO
    ax.axhline(baseline, color="0.3", linestyle="--", linewidth=1.2, label=f"$f_b = {baseline:g}\\, f_0$")
    ax.axvspan(FIRST_ATTACK_STEP, LAST_ATTACK_STEP, color="0.9", zorder=0, label="attack steps")
    horizon = max(len(r["trace"]) for r in rows) - 1
    ax.set(xlim=(0, horizon), ylim=(0, 1.05), xlabel="step $t$", ylabel="mean $f_t / f_0$")
    ax.set_title(f"{cell_label(*cell)}: mean performance over {n_seeds} seeds")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def robustness_series(rows: list[dict]) -> dict[str, dict[str, list[tuple[float, float, float]]]]:
    """{scenario: {policy: [(damage, mean R, std R), ...] in damage order}} over the successful episodes."""
    policies, cells = _grid(rows)
    series: dict[str, dict[str, list[tuple[float, float, float]]]] = {}
    for scenario in dict.fromkeys(c[0] for c in cells):
        damages = sorted(d for c, d in cells if c == scenario)
        for p in policies:
            points = []
            for damage in damages:
                values = [float(r["R"]) for r in _select(rows, p, (scenario, damage))]
                if values:
                    points.append(
                        (damage, float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else 0.0)
                    )
            series.setdefault(scenario, {})[p] = points
    return series


def plot_robustness(path: Path, rows: list[dict]) -> bool:
    """Mean R ± std against the damage ratio, one panel per scenario (the paper's Fig. 4
    layout); written only when some scenario has two or more damage ratios."""
    series = robustness_series(rows)
    if not any(len(points) > 1 for per_policy in series.values() for points in per_policy.values()):
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    policies, _ = _grid(rows)
    colours = {p: plt.get_cmap("tab10")(i % 10) for i, p in enumerate(policies)}
    fig, axes = plt.subplots(
        1, len(series), figsize=(3.2 * len(series) + 2.2, 3.6), dpi=120, sharey=True, squeeze=False
    )
    for ax, (scenario, per_policy) in zip(axes[0], series.items()):
        for p, points in per_policy.items():
            if not points:
                continue
            damage, mean, std = (np.array(column) for column in zip(*points))
            ax.plot(100 * damage, mean, "o-", color=colours[p], linewidth=1.6, markersize=3.5, label=p)
            ax.fill_between(100 * damage, mean - std, mean + std, color=colours[p], alpha=0.10, linewidth=0)
        ax.set(title=scenario, xlabel="damage (%)", ylim=(0, 1.02))
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("resilience R (mean ± std over seeds)")
    axes[0][-1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return True


def write_run(out: Path, rows: list[dict], context: list[str], reference: str | None = None) -> tuple[str, list[str]]:
    """Write every output of a run to `out` (results.csv, traces.csv, summary.md, curves.png
    and, with two or more damage ratios, robustness.png; each atomically), so any run, also
    a training script's, can be merged; return summary.md's R table and the names written."""
    write_results(out / "results.csv", rows)
    write_traces(out / "traces.csv", rows)
    r_table = write_summary(out / "summary.md", rows, context, reference)
    plot_curves(out / "curves.png", rows)
    written = ["results.csv", "traces.csv", "summary.md", "curves.png"]
    if plot_robustness(out / "robustness.png", rows):
        written.append("robustness.png")
    else:
        (out / "robustness.png").unlink(missing_ok=True)  # an earlier run's, which these rows do not give
    return r_table, written


def swarm_line(
    nodes: int, horizon: int, topology: str | None = None, budget: int = 1, budget_given: int | str = 1
) -> str:
    """The "swarm:" context line of summary.md, which --merge compares between runs (the
    budget is named only when it is not the paper's one action per step, so B = 1 runs
    merge with runs of earlier versions)."""
    swarm = (
        f"topology file {topology} (seeds vary the attack only)"
        if topology
        else f"generated, {nodes} nodes, one realization per seed"
    )
    line = f"swarm: {swarm}; horizon {horizon} steps; f_b = {metrics.BASELINE_RATIO:g} f_0"
    if budget != 1:
        line += f"; budget {budget} actions per step" + (f" ({AUTO}: ceil(N / 185))" if budget_given == AUTO else "")
    return line


# ----- command line ---------------------------------------------------------------------
class UsageError(Exception):
    """A bad argument, found before any episode runs."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, no usage dump: each message names its option
        self.exit(2, f"{self.prog}: error: {message}\n")


_positive_int = int_at_least(1)


def _names(text: str) -> list[str]:
    items = list_items(text)
    if len(set(items)) < len(items):
        raise argparse.ArgumentTypeError(f"repeated entries in {text!r}")
    return items


def _scenarios(text: str) -> list[str]:
    return _names(text.upper())  # any case, as aus-sim and aus-run take them


def _ratios(text: str) -> list[float]:
    try:
        return [float(item) for item in _names(text)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers in [0, 1], got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Evaluate recovery policies over scenarios x damage ratios x seeds (no ROS needed).",
        epilog=(
            "Writes results.csv (one row per episode), traces.csv (f_t / f_0 per step), "
            "summary.md (tables of R, R_auc, restoration rate, timing, paired differences), "
            "curves.png (f_t / f_0 over time in the first cell) and, with two or more --damage ratios, "
            "robustness.png (R against damage per scenario) to --out. Exit codes: 0 success, 1 some episodes failed "
            "(see the error column), 2 bad arguments, 130 interrupted (Ctrl-C or SIGTERM: the episodes in progress "
            "finish, the finished ones are written, and the same command with --resume runs the others)."
        ),
    )
    add = parser.add_argument
    add(
        "--policies",
        type=_names,
        default=list(POLICY_NAMES),
        metavar="LIST",
        help=f"comma-separated policies, any name make_policy understands: {', '.join(POLICY_NAMES)} "
        "or a learned one such as student:PATH (default: all of those); LABEL=NAME names one in the outputs "
        "(e.g. expert=student:runs/expert/student.ckpt)",
    )
    add(
        "--scenarios",
        type=_scenarios,
        default=list(SCENARIOS),
        metavar="LIST",
        help=f"comma-separated attacks: {', '.join(SCENARIOS)} (sensors, decision, influencers, all types) (default: all)",
    )
    add(
        "--damage",
        type=_ratios,
        default=[0.25, 0.5, 0.75],
        metavar="LIST",
        help="comma-separated damage ratios in [0, 1]: the share of each attacked type's active nodes removed "
        "(default: 0.25,0.5,0.75)",
    )
    add(
        "--seeds",
        type=_positive_int,
        default=10,
        metavar="N",
        help="number of seeds per scenario-damage cell: topology realizations (and attacks) (default: 10)",
    )
    add(
        "--seed",
        type=int,
        default=EVAL_SEED_START,
        metavar="S",
        help=f"first seed: seed k of a cell is S + k (default: {EVAL_SEED_START}, EVAL_SEED_START); evaluation seeds "
        f"start there, disjoint from the training seeds {TRAIN_SEEDS.start}..{TRAIN_SEEDS.stop - 1}",
    )
    add_renamed(parser, "--seed-start", "--seed", "seed", type=int, metavar="S")
    add(
        "--nodes",
        type=node_count,
        default=DEMO_NODES,
        metavar="N",
        help=f"swarm size for the topology generator (default: {DEMO_NODES}, the paper's demo network; "
        "ignored with --topology)",
    )
    add(
        "--topology",
        metavar="FILE",
        help="evaluate on this swarm instead of generated ones; the seeds then only vary the attack",
    )
    add(
        "--horizon",
        type=_positive_int,
        default=DEFAULT_HORIZON,
        metavar="T",
        help=f"episode length in steps (default: {DEFAULT_HORIZON})",
    )
    add(
        "--budget",
        type=budget_arg,
        default=1,
        metavar="N|auto",
        help=f"{BUDGET_HELP}; each policy answers an ordered list of up to B actions (default: 1, the paper's setting)",
    )
    add("--ga-population", type=int, metavar="N", help="GA population size (default: the GA's own)")
    add("--ga-generations", type=int, metavar="N", help="GA generations (default: the GA's own)")
    add(
        "--rollout-candidates",
        type=int,
        metavar="K",
        help="rollout: the base policy's top K actions scored each step (default: the planner's own)",
    )
    add(
        "--rollout-base",
        choices=BASE_POLICIES,
        help="rollout: the base policy it improves on, and whose actions it ranks (default: greedy)",
    )
    add(
        "--rollout-samples",
        type=int,
        metavar="S",
        help="rollout: sampled future failures per decision, from the attack model given the episode's scenario and damage (default: 0, none)",
    )
    add(
        "--rollout-depth",
        type=int,
        metavar="D",
        help="rollout: base-policy steps per simulation (default: to the horizon)",
    )
    add(
        "--reference",
        metavar="POLICY",
        help="the policy the paired per-seed differences are taken against, one of --policies as given there or "
        "its label (student for student:PATH; default: the best mean R)",
    )
    add(
        "--workers",
        type=_positive_int,
        default=os.cpu_count() or 1,
        metavar="N",
        help=f"parallel worker processes, 1 running in this process; with --backend ray, the CPUs of its local instance "
        f"(default: {os.cpu_count() or 1}, the number of CPUs)",
    )
    add(
        "--backend",
        choices=BACKENDS,
        default="local",
        help="where the episodes run: local worker processes, or Ray tasks (needs Ray: " + RAY_INSTALL + "), "
        "on a new local Ray instance of --workers CPUs or, with --address, on a running Ray cluster (default: local)",
    )
    add(
        "--address",
        metavar="HOST:PORT",
        help="--backend ray: the head of a running Ray cluster to join (as `ray start --head` prints it; default: "
        "RAY_ADDRESS if set, else a new local instance); the cluster's CPUs then set the parallelism, not --workers",
    )
    add(
        "--out",
        type=output_dir_arg,
        default="runs/eval",
        metavar="DIR",
        help="output directory, created if needed (default: runs/eval); a folder that already holds a run is refused "
        "unless --resume, --overwrite or (for an earlier --merge's outputs) --merge is given",
    )
    add(
        "--overwrite",
        action="store_true",
        help="replace the run --out holds (its results.csv, traces.csv, summary.md and plots) by this one",
    )
    add(
        "--merge",
        type=_names,
        metavar="DIRS",
        help="run nothing: combine the results of earlier runs (comma-separated --out directories) into one set of "
        "outputs in --out; a later run's episode replaces an earlier one with the same policy, cell and seed "
        "(e.g. one policy rerun after a change). Takes --reference; the other run options are refused",
    )
    add(
        "--resume",
        action="store_true",
        help="finish an interrupted run: give its options again; the episodes --out's results.csv holds are kept "
        "(failed ones are rerun) and only the others run. Refused if --out holds episodes this command does not plan",
    )
    return parser


def policy_options(name: str, args: argparse.Namespace) -> dict:
    """make_policy options from the command line: only the GA and the rollout planner take any."""
    given = {
        "ga": {"population": args.ga_population, "generations": args.ga_generations},
        "rollout": {
            "base": args.rollout_base,
            "candidates": args.rollout_candidates,
            "samples": args.rollout_samples,
            "depth": args.rollout_depth,
        },
    }.get(name, {})
    return {key: value for key, value in given.items() if value is not None}


def plan_jobs(args: argparse.Namespace) -> list[Job]:
    """Validate every argument (raising UsageError) and list the episodes, in row order.
    The cheap checks come first, loading the learned policies last; --out is created only
    once everything passed."""
    for scenario, damage in product(args.scenarios, args.damage):
        try:
            validate_scenario(scenario, damage)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    try:
        seeds = list(eval_seeds(args.seeds, start=args.seed))
    except ValueError as exc:
        raise UsageError(f"--seed: {exc}") from None
    check_backend(args)
    check_out(args)
    topology = None
    if args.topology:
        topology = load_topology(args.topology)
    else:
        try:
            generate(args.nodes, seeds[0])
        except ValueError as exc:
            raise UsageError(f"--nodes: {exc}") from None
    labels = policy_labels(args.policies)
    reference_label(args.reference, labels)
    for name in args.policies:  # every learned policy's checkpoint path and header, before any weights load
        try:
            if ":" in split_label(name)[1]:
                check_policy_name(split_label(name)[1])
        except ValueError as exc:
            raise UsageError(f"policy {name!r}: {exc}") from None
    for name in args.policies:
        try:
            make_policy(split_label(name)[1], seed=0, **policy_options(split_label(name)[1], args))
        except Exception as exc:  # whatever the registry raises for a name or file it cannot use
            raise UsageError(f"policy {name!r}: {exc}") from None
    create_out(args.out)
    budget = run_budget(args, topology)
    return [
        Job(
            split_label(policy)[1],
            scenario,
            damage,
            seed,
            args.horizon,
            args.nodes,
            topology,
            policy_options(split_label(policy)[1], args),
            labels[policy],
            budget,
        )
        for policy, scenario, damage, seed in product(args.policies, args.scenarios, args.damage, seeds)
    ]


def check_backend(args: argparse.Namespace) -> None:
    """--backend and --address go together, --backend ray needs Ray installed, and a
    cluster's address (--address, else RAY_ADDRESS) must answer (UsageError)."""
    if args.address and args.backend != "ray":
        raise UsageError("--address joins a Ray cluster: it needs --backend ray")
    if args.backend != "ray":
        return
    if importlib.util.find_spec("ray") is None:
        raise UsageError(f"--backend ray: Ray is not installed; {RAY_INSTALL}")
    address, option = (args.address, "--address") if args.address else (os.environ.get("RAY_ADDRESS"), "RAY_ADDRESS")
    if not address:
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise UsageError(
            f"{option}: expected HOST:PORT, the head's address as `ray start --head` prints it, got {address!r}"
        )
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as exc:  # Ray itself would retry for minutes
        raise UsageError(f"{option} {address}: no Ray cluster answers there ({exc.strerror or exc})") from None


def load_topology(path: str) -> Topology:
    """--topology: the swarm file, checked for a mission (UsageError); its warnings on stderr."""
    try:
        topology, warnings = load_swarm(path)
    except TopologyError as exc:
        raise UsageError(f"--topology: {exc}") from None
    except OSError as exc:
        raise UsageError(f"--topology: cannot read {path}: {exc.strerror or exc}") from None
    for warning in warnings:
        print(f"{PROG}: warning: --topology: {warning}", file=sys.stderr)
    return topology


RUN_FILES = ("results.csv", "traces.csv", "summary.md")  # what makes a folder an aus-eval run's


def check_out(args: argparse.Namespace) -> None:
    """--out may hold an earlier run only if told what to do with it: --resume finishes it,
    --overwrite replaces it; --merge may replace an earlier merge's outputs (they are
    derived from runs kept elsewhere). UsageError otherwise, before anything runs."""
    if args.resume and args.overwrite:
        raise UsageError("--resume keeps the episodes --out holds and --overwrite replaces them: give one of the two")
    held = [name for name in RUN_FILES if (args.out / name).exists()]
    if not held or args.resume or args.overwrite:
        return
    if args.merge and any(
        line.startswith("command: ") and line.endswith("(no episodes run)") for line in _context_lines(args.out)
    ):
        return
    what = "the outputs of a run" if (args.out / "results.csv").exists() else "aus-eval outputs"
    hint = (
        "--overwrite replaces them" if args.merge else "--resume finishes an interrupted run, --overwrite replaces it"
    )
    raise UsageError(f"--out {args.out} already holds {what} ({', '.join(held)}): {hint}; or choose another --out")


def create_out(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create --out {out}: {exc.strerror or exc}") from None


def run_budget(args: argparse.Namespace, topology: Topology | None = None) -> int:
    """B of the run: --budget resolved for the swarm's size (the --topology file's or --nodes)."""
    return resolve_budget(args.budget, topology.n_nodes if topology is not None else args.nodes)


def run_swarm_line(args: argparse.Namespace, jobs: Sequence[Job]) -> str:
    """The "swarm:" line of a run of `jobs` (their budget, resolved by `plan_jobs`)."""
    return swarm_line(args.nodes, args.horizon, args.topology, jobs[0].budget if jobs else 1, args.budget)


def resume_from(out: Path, jobs: list[Job], swarm: str) -> tuple[list[dict], list[Job]]:
    """For --resume: (the successful rows of the run in `out`, the jobs still to run).
    UsageError if `out` holds no run, or a run this command does not continue: another
    swarm, or an episode it does not plan."""
    if not (out / "results.csv").is_file():
        raise UsageError(f"--resume: {out} holds no results.csv (nothing to resume; run without --resume)")
    rows = read_run(out)
    theirs = next((line for line in _context_lines(out) if line.startswith("swarm: ")), swarm)
    if theirs != swarm:
        raise UsageError(
            f"--resume: {out} is a run on another swarm ({theirs.removeprefix('swarm: ')}); give its options again"
        )
    planned = {job.key for job in jobs}
    foreign = [row_key(row) for row in rows if row_key(row) not in planned]
    if foreign:
        raise UsageError(f"--resume: {out} holds {len(foreign)} episode{'s' if len(foreign) > 1 else ''} this command does not plan (such as {describe_episode(foreign[0])}); "
                         "give the interrupted run's options again")  # fmt: skip
    kept = [row for row in rows if not row["error"]]
    done = {row_key(row) for row in kept}
    return kept, [job for job in jobs if job.key not in done]


def reference_label(reference: str | None, labels: dict[str, str]) -> str | None:
    """The output label of --reference, given as in --policies or as its label (student for
    student:PATH); `labels` maps the policies to their labels."""
    if reference is None or reference in labels.values():
        return reference
    if reference in labels:
        return labels[reference]
    raise UsageError(
        f"--reference {reference!r} is not one of the policies ({', '.join(dict.fromkeys(labels.values()))})"
    )


RUN_OPTIONS = ("policies", "scenarios", "damage", "seeds", "seed", "nodes", "topology", "horizon", "budget",
               "ga_population", "ga_generations", "rollout_base", "rollout_candidates", "rollout_samples", "rollout_depth", "workers", "backend",
               "address", "resume")  # fmt: skip


def plan_merge(args: argparse.Namespace, parser: argparse.ArgumentParser) -> tuple[list[dict], list[str], str | None]:
    """Validate a --merge (raising UsageError) and read its runs: (rows, context lines, reference label)."""
    given = [f"--{name.replace('_', '-')}" for name in RUN_OPTIONS if getattr(args, name) != parser.get_default(name)]
    if given:
        raise UsageError(f"--merge runs no episodes: {', '.join(given)} cannot be used with it")
    directories = [Path(d) for d in args.merge]
    if args.out.resolve() in {d.resolve() for d in directories}:
        raise UsageError(f"--out {args.out} is one of the --merge runs: writing there would replace its results")
    check_out(args)
    rows, context = merge_runs(directories)
    if not rows:
        raise UsageError(f"--merge: {', '.join(args.merge)} hold no episodes")
    reference = reference_label(args.reference, {row["policy"]: row["policy"] for row in rows})
    create_out(args.out)
    return rows, context, reference


def describe_run(
    args: argparse.Namespace, argv: list[str], rows: list[dict], planned_jobs: Sequence[Job], kept: int = 0
) -> list[str]:
    """The context lines on top of summary.md: the `planned_jobs` episodes, of which `rows` ran
    (fewer if interrupted), `kept` of them from the run --resume continued."""
    planned = len(planned_jobs)
    first, last = args.seed, args.seed + args.seeds - 1
    failed = sum(1 for row in rows if row["error"])
    return [
        f"command: `{shlex.join([PROG, *argv])}`",
        f"seeds: {first}..{last} ({args.seeds} per cell; disjoint from the training seeds "
        f"{TRAIN_SEEDS.start}..{TRAIN_SEEDS.stop - 1})",
        run_swarm_line(args, planned_jobs),
        f"episodes: {len(rows)}"
        + (f", {failed} failed (see the error column of results.csv)" if failed else "")
        + (f", {kept} of them kept from the interrupted run (--resume)" if kept else "")
        + (
            f"; **incomplete: interrupted (Ctrl-C) with {planned - len(rows)} of {planned} episodes not run** (--resume runs them)"
            if len(rows) < planned
            else ""
        ),
    ]


def rescue(rows: list[dict], context: list[str], reference: str | None) -> str:
    """The outputs written to a new temporary folder instead of --out, when --out failed; what became of them."""
    try:
        folder = Path(tempfile.mkdtemp(prefix=f"{PROG}-"))
        write_run(folder, rows, context, reference)
    except OSError as exc:
        return f"nor into a temporary folder ({exc.strerror or exc}): the {len(rows)} episodes are lost"
    return f"the {len(rows)} episodes are in {folder} instead (aus-eval --merge {folder} --out DIR moves them)"


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.merge:
            rows, runs, reference = plan_merge(args, parser)
            context = [f"command: `{shlex.join([PROG, *argv])}` (no episodes run)", *runs, f"episodes: {len(rows)}"]
        else:
            planned = jobs = plan_jobs(args)
            reference = reference_label(args.reference, policy_labels(args.policies))
            kept: list[dict] = []
            if args.resume:
                kept, jobs = resume_from(args.out, planned, run_swarm_line(args, planned))
                print(
                    f"{PROG}: resuming {args.out}: {len(kept)} of {len(planned)} episodes kept, {len(jobs)} to run",
                    file=sys.stderr,
                )
    except UsageError as exc:
        parser.error(str(exc))
    interrupted = False
    if not args.merge:
        try:
            rows = run_jobs(jobs, args.workers, args.backend, args.address)
        except Interrupted as stop:
            interrupted, rows = True, stop.rows
            print(f"{PROG}: {stop}", file=sys.stderr)
        order = {job.key: k for k, job in enumerate(planned)}
        rows = sorted(kept + rows, key=lambda row: order[row_key(row)])
        if not rows:
            return EXIT_INTERRUPTED
        context = describe_run(args, argv, rows, planned, len(kept))
    out = args.out
    try:
        r_table, written = write_run(out, rows, context, reference)
    except OSError as exc:  # checked before the run, so something changed meanwhile (a full disk, a removed folder)
        print(
            f"{PROG}: error: cannot write {exc.filename or out}: {exc.strerror or exc}; {rescue(rows, context, reference)}",
            file=sys.stderr,
        )
        return 1
    print(f"wrote {out}/{written[0]} ({len(rows)} episodes), {', '.join(written[1:])}")
    print(r_table)
    failed = [row for row in rows if row["error"]]
    for row in failed:
        print(f"{PROG}: {describe_episode(row_key(row))} failed: {row['error']}", file=sys.stderr)
    if interrupted:
        print(
            f"{PROG}: {out} holds {len(rows)} of the {len(planned)} episodes; the same command with --resume runs the others",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
