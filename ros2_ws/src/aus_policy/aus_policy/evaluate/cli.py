"""The `aus-eval` command line: its options and their checks (UsageError, before any episode
runs), the episodes it plans, --resume, --merge and `main`.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shlex
import socket
import sys
import tempfile
from collections import Counter
from collections.abc import Sequence
from itertools import product
from pathlib import Path

from aus_msgs_py.options import add_renamed
from aus_sim.attacks import SCENARIOS, validate_scenario
from aus_sim.budget import HELP as BUDGET_HELP
from aus_sim.budget import resolve_budget
from aus_sim.cli import EXIT_INTERRUPTED, budget_arg, int_at_least, list_items, node_count
from aus_sim.episode import DEFAULT_HORIZON
from aus_sim.outputs import output_dir_arg
from aus_sim.seeds import EVAL_SEED_START, TRAIN_SEEDS, eval_seeds
from aus_sim.topology import DEMO_NODES, Topology, generate
from aus_sim.topology_io import TopologyError, load_swarm

from ..registry import POLICY_NAMES, check_policy_name, make_policy
from ..rollout import BASE_POLICIES
from .report import swarm_line, write_run
from .results import UsageError, _context_lines, describe_episode, merge_runs, read_run, row_key
from .running import BACKENDS, PROG, RAY_INSTALL, Interrupted, Job, run_jobs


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
