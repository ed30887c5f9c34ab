"""Command lines from hyper-parameter dataclasses (CleanRL's `tyro.cli`, in 40 lines of
argparse), the seeded set-up every training script starts with (`start_run`, `create_output`),
and how a long run stops on Ctrl-C (`GracefulStop`).

Every field becomes `--field-name` with its type, default and the comment-free help from
the dataclass's `help` metadata; values are validated by the dataclass's `__post_init__`
before any work starts, and a bad value exits with a clear message.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import shlex
import signal
import sys
import time
import typing
from pathlib import Path

import numpy as np
import torch

from aus_msgs_py.bag import BagError, bag_files
from aus_policy.checkpoint import CheckpointError, check_checkpoint
from aus_sim.cli import EXIT_INTERRUPTED, list_items
from aus_sim.outputs import OutputError, check_output_dir


def _parser_type(kind):
    if kind is bool:
        return boolean
    origin = typing.get_origin(kind)
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        inner = next(a for a in typing.get_args(kind) if a is not type(None))
        return lambda text: None if text.lower() == "none" else inner(text)
    return kind


def boolean(text: str) -> bool:
    if text.lower() in ("1", "true", "yes"):
        return True
    if text.lower() in ("0", "false", "no"):
        return False
    raise ValueError(f"not a boolean: {text!r}")


def parse_args(cls, description: str, argv=None, epilog: str | None = None):
    """An instance of the dataclass `cls` from the command line; `epilog` ends the help."""
    parser = argparse.ArgumentParser(description=description, epilog=epilog)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        text = f.metadata.get("help", "")
        if (
            f.default not in (None, "") and "default" not in text
        ):  # an empty or None default means "off": the help says what
            text += " (default: %(default)s)"
        parser.add_argument(
            f"--{f.name.replace('_', '-')}", dest=f.name, type=_parser_type(hints[f.name]), default=f.default,
            help=text, metavar=hints[f.name].__name__.upper() if isinstance(hints[f.name], type) else "VALUE",
        )  # fmt: skip
    namespace = parser.parse_args(argv)
    try:
        if "out" in vars(namespace):  # every script's output folder, before any work (aus_sim.outputs)
            try:
                check_output_dir(namespace.out)
            except OutputError as error:
                raise ValueError(f"--out: {error}") from None
        return cls(**vars(namespace))
    except ValueError as error:
        parser.exit(2, f"{parser.prog}: error: {error}\n")


def command_line(script: str, argv=None) -> str:
    """How a training script was invoked (`python training/NAME.py ...`), for a report's context."""
    return shlex.join(["python", f"training/{Path(script).name}", *(sys.argv[1:] if argv is None else argv)])


def die(message: str) -> typing.NoReturn:
    """Exit with status 2 and one line, prefixed like argparse's errors (`train_student.py: error: ...`)."""
    print(f"{Path(sys.argv[0]).name}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


class RunLog:
    """One run's log, a dict of scalars per step (CleanRL's `writer.add_scalar` calls and
    print, in one place): `log(row)` writes the row to the CSV file `path` (its `columns`
    fixed here, a missing value empty, flushed at once so that a running or an interrupted
    run's log is whole up to its last step) and, with `tensorboard` (a folder), every number
    of the row but the `counters` as the scalar `group/key` (validation_R_SA-50 as validation/R_SA-50) at
    step `row[step]`; `line` is printed as it is."""

    def __init__(self, path: Path, columns: typing.Sequence[str], tensorboard: Path | None = None, group: str = "",
                 step: str = "", counters: typing.Sequence[str] = ()):  # fmt: skip
        self.columns, self.group, self.step, self.counters = list(columns), group, step, {step, *counters}
        self._file = open(path, "w", newline="")
        self._csv = csv.writer(self._file)
        self._csv.writerow(self.columns)
        self._file.flush()
        self._writer = None
        if tensorboard is not None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(tensorboard))

    def log(self, row: dict, line: str | None = None) -> None:
        unknown = set(row) - set(self.columns)
        if unknown:
            raise KeyError(f"not a column of this log: {sorted(unknown)}")
        self._csv.writerow([_cell(row.get(column, "")) for column in self.columns])
        self._file.flush()
        if self._writer is not None:
            for key, value in row.items():
                if key not in self.counters and isinstance(value, (int, float)):
                    tag = (
                        f"validation/{key.removeprefix('validation_')}"
                        if key.startswith("validation_R")
                        else f"{self.group}/{key}"
                    )
                    self._writer.add_scalar(tag, value, row[self.step])
        if line is not None:
            print(line, flush=True)

    def close(self) -> None:
        self._file.close()
        if self._writer is not None:
            self._writer.close()


def _cell(value) -> str:
    """A CSV cell: a float with 6 significant digits (enough for R and the losses), anything else as it is."""
    return f"{value:.6g}" if isinstance(value, float) else str(value)


class KeepBest:
    """The checkpoint at `path` is the model at its best score so far: `offer(score, save)`
    calls `save(path)` when `score` beats every earlier one (higher is better; lower with
    `minimise`), and keeps `info` of it. `kept` is false until something was offered."""

    def __init__(self, path: Path, what: str = "validation R", minimise: bool = False):
        self.path, self.what, self.minimise = path, what, minimise
        self.score: float | None = None
        self.info: dict = {}

    @property
    def kept(self) -> bool:
        return self.score is not None

    def offer(self, score: float, save: typing.Callable[[Path], None], **info) -> bool:
        better = self.score is None or (score < self.score if self.minimise else score > self.score)
        if better:
            self.score, self.info = score, info
            save(self.path)
        return better

    def describe(self) -> str:
        """How the checkpoint was chosen, for a script's last line."""
        return f"{self.what} {self.score:.4f}" if self.kept else f"no {self.what} was measured: the last one"


WORKERS_HELP = "parallel processes (1: in this one); with --backend ray, the CPUs of its local instance"


def backend_field():
    """--backend of a script whose episodes run on aus-eval's engine (with `address_field`, `check_engine`)."""
    from aus_policy.evaluate import BACKENDS, RAY_INSTALL

    return dataclasses.field(
        default="local",
        metadata={"help": f"where the episodes run: {' or '.join(BACKENDS)} (Ray tasks; needs Ray: {RAY_INSTALL})"},
    )


def address_field():
    return dataclasses.field(
        default="",
        metadata={
            "help": "--backend ray: the head of a running Ray cluster to join (HOST:PORT; default: RAY_ADDRESS if set, else a new local instance)"
        },
    )


def check_engine(args) -> None:
    """--backend and --address of `args` (ValueError): aus-eval's rules."""
    from aus_policy.evaluate import BACKENDS, UsageError, check_backend

    if args.backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {args.backend!r}")
    try:
        check_backend(argparse.Namespace(backend=args.backend, address=args.address or None))
    except UsageError as error:
        raise ValueError(str(error)) from None


def engine_options(args) -> list[str]:
    """--backend and --address of `args` as a command line passes them on (none for the local backend)."""
    if args.backend == "local":
        return []
    return ["--backend", args.backend, *(["--address", args.address] if args.address else [])]


def play_episodes(jobs: typing.Sequence, task: typing.Callable, workers: int, backend: str = "local",
                  address: str | None = None, indent: str = "") -> list[float]:  # fmt: skip
    """`task(job)` (an episode, returning its R) for every job with aus-eval's engine
    (`aus_policy.evaluate.completed`: in this process, worker processes or Ray), with a progress
    line every 8 episodes; the R values in the order the episodes finished. Ctrl-C: the episodes
    in progress finish, then KeyboardInterrupt."""
    from aus_policy.evaluate import completed

    started, results = time.monotonic(), []
    for _, R in completed(jobs, task, workers, backend, address):
        results.append(R)
        if len(results) % 8 == 0 or len(results) == len(jobs):
            print(f"{indent}{len(results)}/{len(jobs)} episodes  mean R {np.mean(results):.4f}  "
                  f"{time.monotonic() - started:.0f} s", flush=True)  # fmt: skip
    return results


def bags_in(folder: Path) -> int:
    """The episode bags written into `folder` (one MCAP file per episode folder)."""
    return sum(1 for _ in Path(folder).glob("*/*.mcap"))


class GracefulStop:
    """Ctrl-C or SIGTERM during a training loop, turned into a request: `requested` becomes
    true, the loop finishes the `step` in progress (an iteration, an epoch) and stops, and
    the script writes its checkpoints and logs as at the end, then exits 130 (EXIT_INTERRUPTED). A
    second Ctrl-C stops at once (KeyboardInterrupt): only what was written before remains.
    A repeated SIGTERM changes nothing (a pipeline stopping its second lane sends one)."""

    def __init__(self, step: str):
        self.step = step
        self.requested = False
        self._previous: dict = {}

    @staticmethod
    def help(step: str) -> str:
        """What a script using GracefulStop(step) does on Ctrl-C, for its --help."""
        return (f"Ctrl-C or SIGTERM: the {step} in progress finishes, the checkpoints and logs are written, exit status "
                f"{EXIT_INTERRUPTED}; a second Ctrl-C stops at once.")  # fmt: skip

    def __enter__(self) -> GracefulStop:
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc_info) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)

    def _handle(self, signum, frame) -> None:
        if self.requested:
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            return
        self.requested = True
        again = "; Ctrl-C again to stop at once" if signum == signal.SIGINT else ""
        print(f"{Path(sys.argv[0]).name}: {signal.Signals(signum).name}: stopping after this {self.step}, then writing the checkpoints{again}",
              file=sys.stderr, flush=True)  # fmt: skip

    def exit_if_requested(self) -> None:
        """Exit 130 (EXIT_INTERRUPTED) if a stop was requested (call it once everything is written)."""
        if self.requested:
            raise SystemExit(EXIT_INTERRUPTED)


def finished_training(run: Path, options: list[str]) -> bool:
    """Whether `run` holds a finished training with these `--option value` pairs (a rerun after
    an interruption keeps it): its config.json's arguments are theirs, its progress.csv reached
    the last epoch (or episode, for PPO) and its checkpoints are written."""
    try:
        config = json.loads((run / "config.json").read_text())["args"]
        rows = list(csv.DictReader(open(run / "progress.csv")))
    except (OSError, KeyError, ValueError):
        return False

    def same(kept, given: str) -> bool:
        if isinstance(kept, bool):
            return kept == boolean(given)
        return str(kept) == given or (isinstance(kept, (int, float)) and kept == float(given))

    if not all(
        same(config.get(option[2:].replace("-", "_")), value) for option, value in zip(options[::2], options[1::2])
    ):
        return False
    if not rows or not all((run / name).is_file() for name in ("best.ckpt", "last.ckpt")):
        return False
    column, target = ("epoch", "epochs") if "epoch" in rows[-1] else ("episodes", "episodes")
    return int(rows[-1][column]) >= int(config[target])


def run_script(main: typing.Callable[[], object]) -> None:
    """A training script's entry point: Ctrl-C outside its training loop (while it reads
    bags, say) ends it with one line and status 130 rather than a traceback."""
    try:
        main()
    except KeyboardInterrupt:
        print(f"{Path(sys.argv[0]).name}: interrupted", file=sys.stderr)
        raise SystemExit(EXIT_INTERRUPTED) from None


def start_run(seed: int, threads: int) -> tuple[np.random.Generator, torch.Generator]:
    """Seed torch and set its threads; the run's numpy and torch generators."""
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    return np.random.default_rng(seed), torch.Generator().manual_seed(seed)


def create_output(out: str) -> Path:
    """The output folder, created. Scripts call this once their inputs are read, so a run
    refused for unreadable input leaves no folder behind."""
    path = Path(out)
    path.mkdir(parents=True, exist_ok=True)
    return path


def check_no_bags(path: Path | str, option: str = "--out") -> None:
    """Bags are never overwritten: exit with a clear message, before any work, if `path`
    already holds some (an earlier run's)."""
    path = Path(path)
    if path.is_dir() and any(path.iterdir()):
        die(f"{path} already holds bags from an earlier run: remove it or choose another {option}")


def require_checkpoint(path: str, option: str, kind: str | None = None, hint: str = "") -> None:
    """For a dataclass's __post_init__: ValueError naming `option` unless `path` is a
    checkpoint of this build (of `kind`, if given), from its header alone
    (`checkpoint.check_checkpoint`: no weights read), so the script stops before any work."""
    try:
        check_checkpoint(path, kind)
    except CheckpointError as error:
        raise ValueError(f"{option} {path}: {error.reason}{hint}") from None


def items(text: str, option: str) -> list[str]:
    """For a dataclass's __post_init__: the items of a comma-separated option; ValueError
    naming `option` for an empty list or an empty item ("0.5,,0.7")."""
    try:
        return list_items(text)
    except argparse.ArgumentTypeError as error:
        raise ValueError(f"{option}: {error}") from None


def swarm_sizes(text: str, option: str) -> list[int]:
    """For a dataclass's __post_init__: the swarm sizes of a comma-separated option ("185,1000"),
    each at least MIN_NODES; ValueError naming `option` otherwise."""
    texts = items(text, option)
    if not all(t.isdigit() for t in texts):
        raise ValueError(f"{option}: swarm sizes are whole numbers, got {text!r}")
    sizes = [int(t) for t in texts]
    if min(sizes) < MIN_NODES:
        raise ValueError(
            f"{option}: each swarm size must be at least {MIN_NODES} (the generator needs every type), got {text}"
        )
    return sizes


def require_bags(path: str, option: str, hint: str = "") -> None:
    """For a dataclass's __post_init__: ValueError naming `option` unless `path` holds MCAP
    bags (an .mcap file, a bag, or a folder of bags)."""
    try:
        bag_files(path)
    except BagError as error:
        raise ValueError(f"{option} {error}{hint}") from None


def read_bags(read, path: str, agent):
    """What `read(path, agent, progress)` (a reader of aus_policy: items and skipped lines)
    recovers, printing its progress and each skipped episode; exits with a clear message when
    nothing is readable."""
    started = time.monotonic()

    def progress(done: int, total: int) -> None:
        if done % 8 == 0 or done == total:
            print(f"  read {done}/{total} episodes of {path}  {time.monotonic() - started:.0f} s", flush=True)

    try:
        items, skipped = read(path, agent, progress)
    except BagError as error:
        die(str(error))
    for line in skipped:
        print(f"skipped: {line}")
    return items


MIN_NODES = 20  # the topology generator needs every node type


def require_at_least(args, minimum: int, *names: str, why: str = "") -> None:
    """For a dataclass's __post_init__: ValueError naming the first option in `names` below `minimum`."""
    for name in names:
        value = getattr(args, name)
        if value < minimum:
            raise ValueError(f"--{name.replace('_', '-')} must be at least {minimum}{why}, got {value}")


def require_positive(args, *names: str) -> None:
    """For a dataclass's __post_init__: ValueError naming the first option in `names` that is not above 0."""
    for name in names:
        value = getattr(args, name)
        if value <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {value}")
