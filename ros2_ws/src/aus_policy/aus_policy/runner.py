"""`aus-run`: simulator, policy, (with --record) recorder and (with --foxglove) view nodes in one process, one executor.

The nodes talk over the same ROS topics as separate processes do (`aus-sim` + `aus-policy`
+ `aus-record`); the in-process policy is given the simulator's real episode spec, and a
fresh policy per episode seeded with the episode's seed, as `aus-eval` does, so the same
seed gives the same R in lockstep as aus-eval and as two processes.

Output: the JSON line of every episode on stdout (the same as aus-sim); live progress on
stderr (step, f_t / f_0, the action taken, or with a budget B > 1 the count of actions
applied and rejected) unless --quiet; at the end R, R_auc, the bag
path and a PNG of f_t / f_0 over time. Everything goes to --out (default runs/aus-run):
the PNG, and with --record one bag folder per episode.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import rclpy
from rclpy.logging import LoggingSeverity

from aus_msgs_py import topics
from aus_msgs_py.messages import EpisodeSummary
from aus_msgs_py.options import deprecation
from aus_msgs_py.runtime import Session, add_auth_arguments, add_executor_argument, drain, run_command, split_argv
from aus_sim.cli import EXIT_INTERRUPTED
from aus_sim.episode import Episode
from aus_sim.outputs import OutputError, check_output_dir, check_output_file, output_dir_arg, save_figure
from aus_sim.sim_node import (
    ConfigError,
    SimulatorNode,
    StepEvent,
    add_sim_arguments,
    emit_summary,
    refuse_unknown_parameters,
    settings_of,
)

from .evaluate.plots import performance_axes
from .policy_node import (
    LIVE_POLICIES,
    PolicyError,
    PolicyNode,
    add_torch_threads_argument,
    check_live_policy,
    limit_torch_threads,
)
from .view_node import DEFAULT_HOST, DEFAULT_PORT, FOXGLOVE_MISSING, ViewNode, host_arg, port_arg, start_view

PROG = "aus-run"
DEFAULT_OUT = Path("runs/aus-run")
PLOT_NAME = "performance.png"
SIM_NODE, POLICY_NODE, RECORDER_NODE, VIEW_NODE = "aus_sim", "aus_policy", "aus_recorder", "aus_view"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Run the simulator, a policy and optionally the recorder and the live view (Foxglove) as ROS 2 nodes in one process.",
        epilog="Simulator options are also ROS parameters of the aus_sim node (--ros-args -p scenario:=SA). "
        "Exit status: 0 done, 1 the policy never matched, 2 bad settings, 130 interrupted.",
    )
    add_sim_arguments(parser)
    group = parser.add_argument_group("policy and outputs")
    group.add_argument(
        "--policy",
        default="greedy",
        metavar="NAME",
        help=f"recovery policy: {', '.join(LIVE_POLICIES)}, or a checkpoint as student:PATH, teacher:PATH, cgppo:PATH, ... (default: greedy)",
    )
    group.add_argument(
        "--record",
        nargs="?",
        const=True,
        type=output_dir_arg,
        metavar="DIR",
        help="record every /aus topic to MCAP bags in --out (aus_msgs_py.recorder), one bag folder per episode "
        "(--record DIR, the old spelling: bags in DIR)",
    )
    group.add_argument(
        "--foxglove",
        nargs="?",
        const=DEFAULT_PORT,
        type=port_arg,
        metavar="PORT",
        help=f"serve the live view (aus-view) on PORT (default: {DEFAULT_PORT}; 0: a free one): Foxglove app -> "
        f"Open connection -> ws://localhost:PORT, layout docs/foxglove-layout.json (needs foxglove-sdk: make setup-foxglove)",
    )
    group.add_argument(
        "--foxglove-host",
        type=host_arg,
        default=DEFAULT_HOST,
        metavar="HOST",
        help=f"the address the view listens on (default: {DEFAULT_HOST})",
    )
    group.add_argument(
        "--out",
        type=output_dir_arg,
        metavar="DIR",
        help=f"the output folder: the PNG of f_t / f_0, and with --record the bags (default: {DEFAULT_OUT})",
    )
    shown = group.add_mutually_exclusive_group()
    shown.add_argument(
        "--progress",
        dest="progress",
        action="store_true",
        default=True,
        help="live progress on stderr: step, f_t / f_0, the action taken (the default)",
    )
    shown.add_argument("--quiet", dest="progress", action="store_false", help="no live progress")  # fmt: skip
    add_torch_threads_argument(group)
    add_auth_arguments(parser)
    add_executor_argument(parser)
    return parser


class Progress:
    """One line per step on stderr (rewritten in place on a terminal)."""

    def __init__(self, enabled: bool, stream=sys.stderr):
        self.enabled = enabled
        self.stream = stream
        self.tty = stream.isatty()

    def step(self, event: StepEvent) -> None:
        if not self.enabled:
            return
        r, names = event.report, event.names
        ratio = r.f / event.f0 if event.f0 else 0.0
        bar = "#" * round(20 * min(ratio, 1.0))
        if event.action is None:
            what = "missed: no-op"
        elif event.action.is_noop:
            what = "no-op"
        elif len(event.action) == 1:
            (v, u), o = event.action.actions[0], r.outcomes[0]
            pair = f"{self._name(names, v)}->{self._name(names, u)}"
            if o.applied:
                what = f"{pair} ({'replacement' if o.replacement else 'cooperation'}, {o.links} link{'s' * (o.links != 1)})"
            else:
                what = f"{pair} rejected: {o.reason}"
        else:
            applied = [o for o in r.outcomes if o.applied]
            rejected = [o for o in r.outcomes if not o.applied]
            links = sum(o.links for o in applied)
            what = f"{len(r.outcomes)} actions: {len(applied)} applied ({links} link{'s' * (links != 1)})"
            what += f", {len(rejected)} rejected (first: {rejected[0].reason})" if rejected else ""
        failed = f"  attack: {len(r.removed)} node{'s' * (len(r.removed) != 1)} lost" if len(r.removed) else ""
        line = f"ep {event.episode} step {r.t:>3}/{event.horizon}  f/f0 {ratio:5.3f} |{bar:<20}|  {what}{failed}"
        if self.tty:
            self.stream.write("\r\033[K" + line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    @staticmethod
    def _name(names, index: int) -> str:
        return names[index] if 0 <= index < len(names) else str(index)

    def end_episode(self, summary: EpisodeSummary) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
        if self.enabled:
            restored = "restored" if summary.extra.get("restored") else "not restored"
            self.stream.write(f"episode {summary.episode}: R {summary.R:.4f}, R_auc {summary.R_auc:.4f} ({restored})\n")
            self.stream.flush()


def plot_performance(path: Path, results: list[tuple[EpisodeSummary, list[int]]], policy: str) -> None:
    """f_t / f_0 over time, one line per episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=120)
    horizon = 1
    for summary, trace in results:
        f = np.asarray(trace, float)
        horizon = max(horizon, len(f) - 1)
        label = f"episode {summary.episode} (seed {summary.seed}): R {summary.R:.3f}"
        ax.plot(np.arange(len(f)), f / f[0] if f[0] else f, linewidth=2, label=label)
    first = results[0][0]
    performance_axes(ax, horizon, f"{first.scenario} at {100 * first.damage:g} % damage, {policy}")
    ax.set_ylabel("$f_t / f_0$")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path)
    plt.close(fig)


def _bag_paths(recorder, record_dir: Path) -> str:
    """The bags the recorder wrote (one per episode), or its directory."""
    bags = [str(p) for p in getattr(recorder, "bags", []) if Path(p).name != "stragglers"]
    if not bags:
        return str(record_dir)
    return (
        bags[0] if len(bags) == 1 else f"{record_dir} ({len(bags)} bags: {Path(bags[0]).name} .. {Path(bags[-1]).name})"
    )


def _remove_if_empty(folder: Path) -> None:
    try:
        folder.rmdir()
    except OSError:
        pass  # not empty, or gone: leave it


def main(argv: list[str] | None = None) -> int:
    own, full = split_argv(PROG, sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(own)
    if isinstance(args.record, Path):
        print(deprecation(PROG, "--record DIR", "--record --out DIR"), file=sys.stderr)
    # Every output path (--out and --record: their argparse types) and the policy's name (a checkpoint's
    # header) before ROS starts; the weights load in the node. A -p latency_log:=... is the simulator node's to check.
    checks = (
        [("--out (default)", check_output_dir, DEFAULT_OUT)]
        if args.out is None and not isinstance(args.record, Path)
        else []
    )
    args.out = args.out or (args.record if isinstance(args.record, Path) else DEFAULT_OUT)
    args.record = args.out if args.record is True else args.record  # the bag folder, or None
    checks += [("--latency-log", check_output_file, args.latency_log)] if args.latency_log else []
    for option, check, path in checks:
        try:
            check(path)
        except OutputError as exc:
            print(f"{PROG}: error: {option}: {exc}", file=sys.stderr)
            return 2
    if args.foxglove is not None and FOXGLOVE_MISSING is not None:
        print(f"{PROG}: error: --foxglove: {FOXGLOVE_MISSING}", file=sys.stderr)
        return 2
    try:
        check_live_policy(args.policy, load=False)
        limit_torch_threads(args.policy, args.torch_threads)
    except PolicyError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    record_existed = args.record is not None and args.record.exists()
    progress = Progress(args.progress)
    results: list[tuple[EpisodeSummary, list[int]]] = []
    recorder = None

    def on_episode(summary: EpisodeSummary, episode: Episode) -> None:
        emit_summary(summary)
        results.append((summary, list(episode.trace)))
        progress.end_episode(summary)

    def body(ros: Session) -> int:
        """The nodes talk over ROS topics as separate processes do: each signs and checks with its own authenticator."""
        nonlocal recorder
        view = None

        def ready() -> str | None:
            """Also the in-process policy's actions (and every topic of the recorder and the view, if there) matched, before an episode."""
            wanted = 1 + (recorder is not None)
            if policy.action_pub.get_subscription_count() < wanted:
                return f"{topics.ACTION} not matched to {'the simulator and the recorder' if recorder else 'the simulator'}"
            listeners = [("the policy", (topics.GRAPH,))] + [(what, node_topics) for what, node, node_topics in
                                                             (("the recorder", recorder, topics.TOPICS), ("the view", view, ViewNode.TOPICS)) if node is not None]  # fmt: skip
            for name, pub in sim.pubs.items():
                readers = [what for what, node_topics in listeners if name in node_topics]
                if pub.get_subscription_count() < len(readers):
                    return f"{name} not matched to {' and '.join(readers)}"
            return None

        if "--log-level" not in full:  # progress and the final lines say it all; keep warnings and errors
            for name in (SIM_NODE, POLICY_NODE, RECORDER_NODE, VIEW_NODE):
                rclpy.logging.set_logger_level(name, LoggingSeverity.WARN)
        try:
            sim = ros.add(
                SimulatorNode(
                    settings_of(args),
                    auth=ros.authenticator(),
                    node_name=SIM_NODE,
                    ready=ready,
                    on_step=progress.step,
                    on_episode=on_episode,
                )
            )
            policy = ros.add(
                PolicyNode(
                    args.policy, seed=None, auth=ros.authenticator(), spec_for=sim.spec_for, node_name=POLICY_NODE
                )
            )
            if args.record is not None:
                from aus_msgs_py.recorder import RecorderNode  # only when asked: it needs the bag writer

                args.record.mkdir(parents=True, exist_ok=True)
                recorder = ros.add(RecorderNode(args.record, auth=ros.authenticator(), node_name=RECORDER_NODE))
                ros.on_close(recorder.close)
            if args.foxglove is not None:
                view = start_view(ros, PROG, args.foxglove_host, args.foxglove, node_name=VIEW_NODE)
            refuse_unknown_parameters(
                sim, policy, *(node for node in (recorder, view) if node is not None)
            )  # every node of the process is known by now
        except (ConfigError, PolicyError):
            if recorder is not None and not record_existed:
                recorder.close()
                _remove_if_empty(args.record)  # a refused run leaves no folder behind
            raise
        completed = ros.spin(sim.done)
        if (
            recorder is not None or view is not None
        ):  # stop the simulator and the policy, let the others take the last messages
            ros.executor.remove_node(sim)
            ros.executor.remove_node(policy)
            if recorder is not None:
                recorder.drain(ros.executor)  # the view's messages too: one executor
            else:
                drain(ros.executor, view.messages)
        if not completed:
            print(f"\n{PROG}: interrupted {sim.describe_position()}", file=sys.stderr)
            return EXIT_INTERRUPTED
        return sim.exit_code

    code = run_command(PROG, args, full, body)
    if results:
        plot = args.out / PLOT_NAME
        try:
            plot_performance(plot, results, args.policy)
        except OSError as exc:  # checked before the run: something changed meanwhile
            print(f"{PROG}: error: cannot write {exc.filename or plot}: {exc.strerror or exc}", file=sys.stderr)
            plot = None
        mean_r = float(np.mean([s.R for s, _ in results]))
        mean_auc = float(np.mean([s.R_auc for s, _ in results]))
        first = results[0][0]
        which = f"mean of {len(results)} episodes" if len(results) > 1 else f"seed {first.seed}"
        budget = first.extra.get("budget", 1)
        which += f", budget {budget} actions per step" if budget != 1 else ""
        print(f"{PROG}: R {mean_r:.4f}  R_auc {mean_auc:.4f}  ({args.policy}, {first.scenario} at "
              f"{100 * first.damage:g} % damage, {which})", file=sys.stderr)  # fmt: skip
        if recorder is not None:
            print(f"{PROG}: bag  {_bag_paths(recorder, args.record)}", file=sys.stderr)
        if plot is not None:
            print(f"{PROG}: plot {plot}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
