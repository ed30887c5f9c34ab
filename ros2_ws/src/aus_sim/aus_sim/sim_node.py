"""`aus-sim`: the simulator as a ROS 2 node (a thin shell around `aus_sim.episode.Episode`).

The node follows the step protocol of `aus_msgs_py.topics` exactly:

1. Before each episode it waits until a policy is there: a subscriber matched on
   /aus/graph and a publisher matched on /aus/action, and then an authenticated answer to
   the episode's graph of step 0 (any matched publisher is no proof of a policy: a rogue
   one would be); the step clock (the lockstep timeout, the real-time timer) starts with
   that answer. ``--start-timeout`` seconds at most for all of it, then it exits with status
   1; 0 starts the clock at once.
2. Episode k (id k, 0-based) uses seed ``seed + k`` and the topology
   ``generate(nodes, seed + k)`` unless ``--topology FILE`` is given: the same episodes as
   ``aus-eval --seed SEED``, so R matches aus-eval for a deterministic policy.
   It publishes the graph at step 0 (alone: every metrics message carries f_0).
3. Step t applies the answer for step t, an ordered list of up to B = ``--budget``
   actions (SPEC 2.7; the graph tells the policy B): lockstep waits for it up to
   ``--step-timeout`` s (then a no-op counted as missed); real time applies what
   arrived by the tick of a ``--rate`` Hz timer (else a no-op counted as missed). The core
   applies the actions in order (`Episode.step`), each against the state the previous
   ones left; an infeasible one, or one beyond B, is rejected with its reason, logged and
   counted, and the rest still apply. Then the core removes that step's attacked nodes, and the node publishes what it
   applied on /aus/applied (every step: the applied actions in order, the rejected ones with their reasons; a missed
   step as an empty list; signed like the rest: the record bags and training use), the failure batch
   (when nodes failed; cause "attack <scenario>"), the metrics and the graph of step t.
   The graph at the horizon is published too (the final state; it carries the horizon,
   so a policy knows that no action is asked for it).
4. After the horizon: the episode summary on /aus/episode and one JSON line on stdout
   (`codecs.summary_dict`). With ``--episodes N`` the node exits after N episodes.
   Besides the counts, the line gives the end-to-end step latency (graph of step s
   published to the action for s + 1 received, p50/p99 ms) and the policy's own decision
   time (the actions' latency_ns, p50/p99 ms).

Lockstep runs at the pace of the slowest reliable reader of /aus/graph: every GRAPH_ACK_EVERY
graphs (half the history, `topics.GRAPH_DEPTH`) the node waits until every reader has
acknowledged the graphs so far, so a recorder that lags, even one stopped for seconds, misses
no graph; ``--graph-ack-timeout`` s at most, after which it no longer waits while the same
readers are matched (a reader that is gone but not yet unmatched costs one wait). Real time
never waits: a reader more than the history behind loses the oldest graphs.

Every message it publishes is signed and every answer checked (`aus_msgs_py.auth`; the
`auth` given, from --key-file / $AUS_KEY_FILE / the default key, or --insecure): an unsigned,
forged, replayed or expired answer is logged (rate-limited), counted by reason
(``messages_unauthenticated`` in the episode's JSON line and summary) and dropped; a gap in
a policy's sequence numbers is counted as ``messages_lost``. Of two authenticated
answers for one step (two policies) the first is applied and the other counted
(``actions_duplicate``). Answers for another episode or step are stale: counted and
dropped. Messages that do not decode are logged (rate-limited), counted as malformed and dropped. B = 1 (the default) is the paper's setting: one action per step, as before.
Logs go to stderr, JSON lines to stdout.

Settings are command-line options and read-only ROS parameters of the same names
(underscores): an option sets the parameter's default, ``--ros-args -p name:=value``
overrides it. Everything is validated before the first episode (exit status 2), also
an unknown parameter (`refuse_unknown_parameters`), a swarm file no episode can run on
(`topology_io.check_mission`: no operation loop, a type without active nodes) and a
latency_log that cannot be written (`aus_sim.outputs`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.task import Future

from aus_msgs_py import auth, codecs, topics
from aus_msgs_py.messages import (
    ActionList,
    AppliedActions,
    EpisodeSummary,
    Failure,
    FailureBatch,
    Rejection,
    StepMetrics,
)
from aus_msgs_py.options import REMOVED_IN, add_renamed
from aus_msgs_py.runtime import (
    CommandError,
    Session,
    add_auth_arguments,
    add_executor_argument,
    run_command,
    split_argv,
)

from . import topology_io
from .attacks import SCENARIOS, validate_scenario
from .budget import HELP as BUDGET_HELP
from .budget import parse_budget, resolve_budget
from .cli import EXIT_INTERRUPTED, MIN_NODES, budget_arg
from .episode import DEFAULT_HORIZON, Episode, EpisodeSpec, StepReport
from .outputs import OutputError, check_output_file
from .seeds import EVAL_SEED_START
from .snapshot import snapshot_of
from .topology import DEMO_NODES, Topology, generate

PROG = "aus-sim"
MODES = ("lockstep", "realtime")
GRAPH_ACK_EVERY = topics.GRAPH_DEPTH // 2  # lockstep: graphs published between two waits for their readers' acks
SLOW_READER_S = 0.5  # a wait for the graph readers this long is logged
REJECTIONS_LOGGED = 5  # rejections of one step named in its log line (all are counted)

# The simulator's settings: name -> (default, type, help). One table for the command-line
# options (--name-with-dashes), the ROS parameters (name_with_underscores) and validation.
SETTINGS: dict[str, tuple[object, type, str]] = {
    "scenario": ("MA", str, f"attack: {', '.join(SCENARIOS)} (sensors, decision, influencers, all types)"),
    "damage": (0.5, float, "damage ratio in [0, 1]: the share of each attacked type's active nodes removed"),
    "seed": (EVAL_SEED_START, int, "seed of episode 0; episode k uses seed + k for its topology and attack"),
    "horizon": (DEFAULT_HORIZON, int, "episode length in steps, up to B recovery actions per step"),
    "budget": (1, budget_arg, BUDGET_HELP),
    "nodes": (DEMO_NODES, int, f"swarm size of the generated topology (>= {MIN_NODES}; ignored with --topology)"),
    "topology": ("", str, "a .json or .graphml swarm to use for every episode instead of generated ones"),
    "episodes": (1, int, "number of episodes before exiting; 0 runs until interrupted"),
    "mode": ("lockstep", str, "lockstep: each step waits for its action; realtime: a fixed-rate timer"),
    "rate": (10.0, float, "steps per second in realtime mode"),
    "step_timeout": (2.0, float, "lockstep: seconds to wait for the action of a step before a no-op (missed)"),
    "start_timeout": (
        30.0,
        float,
        "seconds to wait for a policy before an episode, then exit with status 1; 0: do not wait",
    ),
    "policies": (
        1,
        int,
        "policies to wait for before an episode (publishers matched on /aus/action): 2 or more for a standby",
    ),
    "latency_log": ("", str, "append every step's end-to-end latency and decision time (ms) to this CSV file"),
    "graph_ack_timeout": (
        5.0,
        float,
        f"lockstep: seconds to wait, every {GRAPH_ACK_EVERY} graphs, for every reliable reader of /aus/graph to have"
        " acknowledged the graphs before, so none falls further behind than the graph history (a recorder misses"
        " nothing); after a timeout no more waiting while the same readers are matched; 0: never wait",
    ),
}


METAVARS = {"scenario": "NAME", "damage": "RATIO", "seed": "S", "horizon": "T", "budget": "N|auto", "nodes": "N", "topology": "FILE",
            "episodes": "N", "rate": "HZ", "step_timeout": "SECONDS", "start_timeout": "SECONDS",
            "policies": "N", "latency_log": "FILE", "graph_ack_timeout": "SECONDS"}  # fmt: skip


RENAMED = {"action_timeout": "step_timeout", "wait_policy": "start_timeout"}  # old setting -> new (aus_msgs_py.options)


class ConfigError(CommandError):
    """A setting that cannot be used; the message names it."""


@dataclass(frozen=True)
class SimConfig:
    scenario: str
    damage: float
    seed: int
    horizon: int
    budget: int | str  # as given: N or "auto" (resolved per episode for its swarm)
    nodes: int
    topology: str
    episodes: int
    mode: str
    rate: float
    step_timeout: float
    start_timeout: float
    policies: int
    latency_log: str
    graph_ack_timeout: float
    topology_file: Topology | None = None  # loaded from `topology`
    warnings: tuple[str, ...] = ()  # what is legal but likely a mistake (topology_io.check_mission), logged at start

    @classmethod
    def from_values(cls, values: dict) -> SimConfig:
        """Coerce and check every setting (from options or parameters); ConfigError if one is bad."""
        v = {name: _coerce(name, values.get(name, SETTINGS[name][0])) for name in SETTINGS}
        v["scenario"] = v["scenario"].strip().upper()
        v["mode"] = v["mode"].strip().lower()
        try:
            validate_scenario(v["scenario"], v["damage"])
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        for name, minimum in (("seed", 0), ("horizon", 1), ("nodes", MIN_NODES), ("episodes", 0), ("policies", 1)):
            if v[name] < minimum:
                raise ConfigError(f"{name} must be at least {minimum}, got {v[name]}")
        if v["mode"] not in MODES:
            raise ConfigError(f"unknown mode {v['mode']!r}: choose {' or '.join(MODES)}")
        for name in ("rate", "step_timeout"):
            if not v[name] > 0:
                raise ConfigError(f"{name} must be positive, got {v[name]}")
        for name in ("start_timeout", "graph_ack_timeout"):
            if v[name] < 0:
                raise ConfigError(f"{name} must be 0 (do not wait) or positive, got {v[name]}")
        if v["latency_log"]:
            try:
                check_output_file(v["latency_log"])
            except OutputError as exc:
                raise ConfigError(f"latency_log: {exc}") from None
        loaded, warnings = None, ()
        if v["topology"]:
            try:
                loaded, warnings = topology_io.load_swarm(v["topology"])
            except topology_io.TopologyError as exc:
                raise ConfigError(f"topology: {exc}") from None
            except OSError as exc:
                raise ConfigError(f"topology: cannot read {v['topology']}: {exc.strerror or exc}") from None
        return cls(**v, topology_file=loaded, warnings=tuple(warnings))

    def spec(self, k: int) -> EpisodeSpec:
        """Episode k: seed + k, and the topology file or generate(nodes, seed + k) (as aus-eval)."""
        seed = self.seed + k
        topology = self.topology_file if self.topology_file is not None else generate(self.nodes, seed)
        return EpisodeSpec(
            topology, self.scenario, self.damage, seed, self.horizon, resolve_budget(self.budget, topology.n_nodes)
        )


def _coerce(name: str, value):
    kind = SETTINGS[name][1]
    if value is None:
        value = SETTINGS[name][0]
    if kind is budget_arg:
        try:
            return parse_budget(value)
        except ValueError as exc:
            raise ConfigError(f"budget: {exc}") from None
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name} must be a string, got {value!r}")
        return value
    if isinstance(value, bool):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    if isinstance(value, str):
        try:
            value = float(value) if kind is float else int(value)
        except ValueError:
            raise ConfigError(
                f"{name} must be {'a number' if kind is float else 'an integer'}, got {value!r}"
            ) from None
    if kind is int:
        if isinstance(value, float) and not value.is_integer():
            raise ConfigError(f"{name} must be an integer, got {value!r}")
        return int(value)
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    return value


def _percentiles(values_ms: list[float]) -> tuple[float | None, float | None]:
    """(p50, p99) in ms, rounded to microseconds; None when there are no samples."""
    if not values_ms:
        return None, None
    p50, p99 = np.percentile(values_ms, [50, 99]).tolist()
    return round(p50, 3), round(p99, 3)


def option_name(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    """The simulator's options (shared by aus-sim and aus-run); dests are the setting names."""
    group = parser.add_argument_group("simulator")
    for name, (default, kind, text) in SETTINGS.items():
        shown = "none" if default == "" else default
        extra = {"choices": MODES} if name == "mode" else {}
        metavar = None if extra else METAVARS[name]
        group.add_argument(option_name(name), dest=name, type=kind, default=default, metavar=metavar,
                           help=f"{text} (default: {shown})", **extra)  # fmt: skip
    for old, name in RENAMED.items():
        add_renamed(group, option_name(old), option_name(name), name, type=SETTINGS[name][1], metavar=METAVARS[name])


def unknown_parameters(*nodes: Node) -> list[str]:
    """The ROS parameters given to these nodes (`--ros-args -p name:=value`, a params file)
    that none of them declares: misspelt or meant for another command, so an error rather
    than silently ignored. A process's nodes share global overrides (`-p name:=value`), so a
    name is unknown only if no node of the process takes it."""
    given = dict.fromkeys(
        name for node in nodes for name in node._parameter_overrides
    )  # rclpy keeps them there, declared or not
    return [name for name in given if not any(node.has_parameter(name) for node in nodes)]


def refuse_unknown_parameters(*nodes: Node) -> None:
    """ConfigError naming the unknown ROS parameters (`unknown_parameters`) and the known ones."""
    unknown = unknown_parameters(*nodes)
    if unknown:
        declared = {name for node in nodes for name in node.list_parameters([], 0).names}
        known = sorted(
            declared - {"use_sim_time", "start_type_description_service"} - set(RENAMED)
        )  # rclpy's own, the deprecated
        names = ", ".join(map(repr, unknown))
        raise ConfigError(
            f"unknown ROS parameter{'s' * (len(unknown) > 1)} {names} (this command's are: {', '.join(known)})"
        )


def settings_of(args: argparse.Namespace) -> dict:
    return {name: getattr(args, name) for name in SETTINGS}


def emit_summary(summary: EpisodeSummary) -> None:
    """The JSON line of one episode, on stdout."""
    print(json.dumps(codecs.summary_dict(summary)), flush=True)


@dataclass(frozen=True)
class StepEvent:
    """What happened in one step (for progress displays)."""

    episode: int
    report: StepReport
    action: ActionList | None  # the answer applied (report.outcomes: one per action); None: missed
    f0: int
    horizon: int
    names: tuple[str, ...]


class SimulatorNode(Node):
    """Runs episodes of `Episode` over ROS topics (see the module docstring).

    `auth` signs what it publishes and checks the answers (`aus_msgs_py.auth`: one per node).
    `ready` (optional) returns None when extra subscribers (e.g. an in-process recorder)
    are there, or a text saying what is still missing; `on_step` and `on_episode` are
    called after each step and each finished episode (summary, episode).
    """

    def __init__(
        self,
        settings: dict | None = None,
        *,
        auth: auth.Authenticator,
        ready: Callable[[], str | None] | None = None,
        on_step: Callable[[StepEvent], None] | None = None,
        on_episode: Callable[[EpisodeSummary, Episode], None] | None = None,
        node_name: str = "aus_sim",
        **kwargs,
    ):
        super().__init__(node_name, **kwargs)
        settings = {**{k: d for k, (d, _, _) in SETTINGS.items()}, **(settings or {})}
        values = {}
        for name, (_, _, text) in SETTINGS.items():
            descriptor = ParameterDescriptor(description=text, read_only=True, dynamic_typing=True)
            values[name] = self.declare_parameter(name, settings[name], descriptor).value
        for old, name in RENAMED.items():  # the old names, for one release: a value given wins, with a warning
            descriptor = ParameterDescriptor(description=f"deprecated: use {name}", read_only=True, dynamic_typing=True)
            if (value := self.declare_parameter(old, None, descriptor).value) is not None:
                self.get_logger().warning(
                    f"the parameter {old} is deprecated and will be removed in {REMOVED_IN}: use {name}"
                )
                values[name] = value
        self.config = SimConfig.from_values(values)  # ConfigError: the caller exits with 2
        for warning in self.config.warnings:
            self.get_logger().warning(f"topology: {warning}")
        self._ready, self._on_step, self._on_episode = ready, on_step, on_episode
        self.auth = auth

        self.pubs = {
            name: self.create_publisher(topics.TOPICS[name].msg_type, name, topics.TOPICS[name].qos)
            for name in (topics.GRAPH, topics.APPLIED, topics.FAILURES, topics.METRICS, topics.EPISODE)
        }
        action = topics.TOPICS[topics.ACTION]
        self.action_sub = self.create_subscription(action.msg_type, action.name, self._on_action, action.live_qos)

        c = self.config
        self.lockstep = c.mode == "lockstep"
        self.done = Future()
        self.exit_code: int | None = None
        self.k = 0  # index and id of the current (or next) episode
        self.episode: Episode | None = None
        self.spec: EpisodeSpec | None = None
        self.running = False
        self.awaiting_policy = False  # graph 0 published, no authenticated answer yet: the step clock waits
        self._pending: ActionList | None = None  # realtime: the answer for the next tick
        self._applied: tuple[int, int] | None = None  # (episode, step) of the last answer applied
        self._graph_sent_ns = 0
        self._graphs_unacked = 0  # graphs published since the last wait for their acks (lockstep)
        self._stalled_readers: int | None = None  # the graph readers matched when a wait timed out
        self._reset_counters()
        self._wait_timer = self.create_timer(0.1, self._check_ready, autostart=False)
        period = c.step_timeout if self.lockstep else 1.0 / c.rate
        self._step_timer = self.create_timer(period, self._on_step_timer, autostart=False)
        self._begin_waiting(check_now=False)  # the first check runs in the executor

    # ----- episodes -------------------------------------------------------------------
    def spec_for(self, episode: int) -> EpisodeSpec | None:
        """The spec of episode `episode` if it is the current one (for an in-process policy)."""
        return self.spec if self.spec is not None and episode == self.k else None

    def _reset_counters(self) -> None:
        self.missed = self.stale = self.malformed = self.duplicate = self.lost = 0
        self.unauthenticated = Counter(dict.fromkeys(auth.REASONS, 0))
        self.latencies_ms: list[float] = []  # graph published -> action received, per accepted action
        self.decisions_ms: list[float] = []  # the policy's own decision time (the action's latency_ns)
        self.policy_name = ""

    def _begin_waiting(self, check_now: bool = True) -> None:
        self._wait_since = time.monotonic()
        self._wait_reported = None
        self._wait_timer.reset()
        if check_now:
            self._check_ready()

    def _not_ready(self) -> str | None:
        if self.config.start_timeout == 0:
            return None
        wanted = self.config.policies
        if (matched := self.pubs[topics.GRAPH].get_subscription_count()) < wanted:
            return f"{matched} of {wanted} subscriber(s) matched on {topics.GRAPH}"
        if (matched := self.action_sub.get_publisher_count()) < wanted:
            return f"{matched} of {wanted} publisher(s) matched on {topics.ACTION}"
        return self._ready() if self._ready is not None else None

    def _check_ready(self) -> None:
        if self.done.done() or (self.running and not self.awaiting_policy):
            self._wait_timer.cancel()
            return
        reason = self._not_ready() if not self.running else self._no_answer_yet()
        if reason is None and not self.running:
            self._start_episode()
            return
        waited = time.monotonic() - self._wait_since
        if self._wait_reported is None or waited - self._wait_reported >= 5.0:
            limit = self.config.start_timeout
            self.get_logger().info(
                f"waiting for a policy before episode {self.k}: {reason} ({waited:.0f} of {limit:g} s)"
            )
            self._wait_reported = waited
        if waited > self.config.start_timeout:
            self.get_logger().error(
                f"no policy within {self.config.start_timeout:g} s ({reason}); start one, e.g. `aus-policy --policy greedy` "
                "with the same ROS_DOMAIN_ID and key file, or raise --start-timeout"
            )
            self._complete(1)

    def _no_answer_yet(self) -> str:
        refused = ", ".join(f"{n} {reason}" for reason, n in self.unauthenticated.items() if n)
        return "no authenticated answer to graph 0 yet" + (
            f"; dropped {refused} (another key, or --insecure?)" if refused else ""
        )

    def _start_episode(self) -> None:
        c = self.config
        self.spec = c.spec(self.k)
        self.episode = Episode(self.spec)
        self._pending = None
        self.running = True
        self._started = time.monotonic()
        self.get_logger().info(
            f"episode {self.k}: {c.scenario} at {100 * c.damage:g} % damage, seed {self.spec.seed}, "
            f"{self.spec.topology.n_nodes} nodes, horizon {c.horizon}, budget {self.spec.budget}, {c.mode}"
            + (f" at {c.rate:g} Hz" if not self.lockstep else f", step timeout {c.step_timeout:g} s")
        )
        self._publish_step(None)
        self.awaiting_policy = self.config.start_timeout > 0  # the clock starts with the first authenticated answer
        if not self.awaiting_policy:
            self._step_timer.reset()

    def _publish_step(
        self, report: StepReport | None, action: ActionList | None = None, stamp: int | None = None
    ) -> None:
        """What was applied, failures (if any), metrics and graph of the current step, in the
        protocol's order (step 0: the graph alone); `action` is the answer the step applied,
        `stamp` when the step was taken (default: now), which a policy's time budget counts from."""
        ep, k = self.episode, self.k
        stamp = self.get_clock().now().nanoseconds if stamp is None else stamp
        if report is not None:
            pairs = [] if action is None else action.actions
            done = list(zip(pairs, report.outcomes))
            applied = [pair for pair, o in done if o.applied]
            rejected = tuple(Rejection(v, u, o.reason or "rejected") for (v, u), o in done if not o.applied)
            record = AppliedActions(k, ep.t, stamp, tuple(v for v, _ in applied), tuple(u for _, u in applied),
                                    "" if action is None else action.policy, rejected)  # fmt: skip
            self._publish(topics.APPLIED, codecs.encode_applied(record))
        if report is not None and len(report.removed):
            names, cause = self.spec.topology.names, f"attack {self.spec.scenario}"
            failures = tuple(Failure(int(v), names[v], cause) for v in report.removed.tolist())
            self._publish(topics.FAILURES, codecs.encode_failures(FailureBatch(k, ep.t, stamp, failures)))
        if report is not None:  # step 0 is the graph alone (protocol item 1); f_0 rides on every metrics message
            metrics = StepMetrics(k, ep.t, stamp, float(ep.trace[-1]), float(ep.f0), float(ep.resilience_so_far()))
            self._publish(topics.METRICS, codecs.encode_metrics(metrics))
        graph = self.auth.seal(
            topics.GRAPH, codecs.encode_graph(snapshot_of(ep.state, k, stamp, self.spec.horizon, self.spec.budget))
        )
        self._pace_graph_readers()
        self._graph_sent_ns = time.perf_counter_ns()
        self.pubs[topics.GRAPH].publish(graph)
        self._graphs_unacked += 1

    def _pace_graph_readers(self) -> None:
        """Lockstep: every GRAPH_ACK_EVERY graphs, wait (up to graph_ack_timeout) until every
        reliable reader of /aus/graph has acknowledged the graphs so far, so no reader falls
        further behind than the publisher's history (topics.GRAPH_DEPTH) and loses one: the
        simulator runs at the pace of its slowest reader. A reader that acknowledges nothing
        within the timeout (stopped, or dead and not yet unmatched by DDS) costs one wait: then
        no more waiting while the same number of readers is matched. Real time never waits."""
        timeout = self.config.graph_ack_timeout
        if not self.lockstep or timeout == 0 or self._graphs_unacked < GRAPH_ACK_EVERY:
            return
        graph = self.pubs[topics.GRAPH]
        readers = graph.get_subscription_count()
        if readers == self._stalled_readers:
            return
        started = time.monotonic()
        if graph.wait_for_all_acked(Duration(nanoseconds=int(timeout * 1e9))):
            self._graphs_unacked, self._stalled_readers = 0, None
            if (waited := time.monotonic() - started) >= SLOW_READER_S:
                self.get_logger().info(f"waited {waited:.1f} s for the readers of {topics.GRAPH} to catch up")
            return
        self._stalled_readers = readers
        self.get_logger().warning(
            f"a reader of {topics.GRAPH} acknowledged none of the last {self._graphs_unacked} graphs within"
            f" {timeout:g} s (stopped, or gone): not waiting again while {readers} reader(s) are matched; it may"
            " miss graphs"
        )

    def _publish(self, topic: str, msg) -> None:
        self.pubs[topic].publish(self.auth.seal(topic, msg))

    def _on_action(self, msg) -> None:
        try:
            envelope = self.auth.verify(topics.ACTION, msg)
            action = codecs.decode_action(msg)
        except auth.AuthError as exc:
            self.unauthenticated[exc.reason] += 1
            self.get_logger().warning(f"action dropped: {exc}", throttle_duration_sec=1.0)
            return
        except codecs.DecodeError as exc:
            self.malformed += 1
            self.get_logger().warning(f"malformed action dropped: {exc}", throttle_duration_sec=1.0)
            return
        self.lost += envelope.lost if envelope is not None else 0
        pending = self._pending
        if (action.episode, action.step) in (
            self._applied,
            (pending.episode, pending.step) if pending is not None else None,
        ):
            # a second answer for a step (another policy's): the first one counts
            self.duplicate += 1
            self.get_logger().info(f"second answer for episode {action.episode} step {action.step} dropped (from {action.policy!r})",
                                   throttle_duration_sec=1.0)  # fmt: skip
            return
        if not self.running or action.episode != self.k or action.step != self.episode.t + 1:
            self.stale += 1
            now = f"episode {self.k} step {self.episode.t + 1}" if self.running else "no running episode"
            self.get_logger().info(
                f"stale action dropped: episode {action.episode} step {action.step} ({now})", throttle_duration_sec=1.0
            )
            return
        self.latencies_ms.append((time.perf_counter_ns() - self._graph_sent_ns) / 1e6)
        self.decisions_ms.append(action.latency_ns / 1e6)
        if self.lockstep:
            self._advance(action)
            return
        self._pending = action
        if self.awaiting_policy:  # real time: the answer to graph 0 starts the clock, applied at once
            self.awaiting_policy = False
            self._step_timer.reset()
            self._on_step_timer()

    def _on_step_timer(self) -> None:
        if not self.running:
            self._step_timer.cancel()
            return
        action, self._pending = self._pending, None
        if action is None:
            self.missed += 1
            why = f"within {self.config.step_timeout:g} s" if self.lockstep else "by the tick"
            self.get_logger().warning(
                f"episode {self.k}: no action for step {self.episode.t + 1} {why}: no-op (missed)",
                throttle_duration_sec=1.0,
            )
        self._advance(action)

    def _advance(self, action: ActionList | None) -> None:
        stamp = self.get_clock().now().nanoseconds  # the step's messages carry when it was taken (the tick)
        ep = self.episode
        self.awaiting_policy = False
        if action is not None:
            self.policy_name = action.policy
            self._applied = (action.episode, action.step)
        pairs = [] if action is None else action.actions
        report = ep.step(pairs)  # [] is the no-op; B = 1 steps exactly as one action did
        rejected = [
            f"{i + 1}. ({v}, {u}): {o.reason}"
            for i, ((v, u), o) in enumerate(zip(pairs, report.outcomes))
            if not o.applied
        ]
        if rejected:  # one line per step, every rejection in it (the first few of a long list)
            (v, u), shown = (
                pairs[0],
                "; ".join(rejected[:REJECTIONS_LOGGED]) + ("; ..." if len(rejected) > REJECTIONS_LOGGED else ""),
            )
            which = f"action ({v}, {u}) from {action.policy!r} rejected: {report.outcomes[0].reason}" if len(pairs) == 1 else (
                f"{len(rejected)} of {len(pairs)} actions from {action.policy!r} rejected: {shown}")  # fmt: skip
            self.get_logger().warning(f"episode {self.k} step {report.t}: {which}", throttle_duration_sec=1.0)
        self._publish_step(report, action, stamp)
        if self._on_step is not None:
            self._on_step(StepEvent(self.k, report, action, ep.f0, self.spec.horizon, self.spec.topology.names))
        if report.done:
            self._finish_episode()
        elif self.lockstep:
            self._step_timer.reset()

    def _append_latencies(self, path: str) -> None:
        """One CSV row per accepted action of this episode: episode, latency_ms, decision_ms."""
        new = not Path(path).exists()
        Path(path).parent.mkdir(parents=True, exist_ok=True)  # checked before the first episode (SimConfig)
        with open(path, "a") as out:
            if new:
                out.write("episode,policy,nodes,latency_ms,decision_ms\n")
            n = self.spec.topology.n_nodes
            out.writelines(
                f"{self.k},{self.policy_name},{n},{a:.4f},{d:.4f}\n"
                for a, d in zip(self.latencies_ms, self.decisions_ms)
            )

    def _finish_episode(self) -> None:
        self._step_timer.cancel()
        self.running = False
        ep, spec = self.episode, self.spec
        result = ep.result()
        latency, decision = _percentiles(self.latencies_ms), _percentiles(self.decisions_ms)
        extra = {
            "actions_stale": self.stale,
            "actions_duplicate": self.duplicate,
            "messages_unauthenticated": dict(self.unauthenticated),
            "messages_lost": self.lost,
            "restored": bool(result.restored),
            "latency_p50_ms": latency[0],
            "latency_p99_ms": latency[1],
            "decision_p50_ms": decision[0],
            "decision_p99_ms": decision[1],
            "policy": self.policy_name,
            "noops": ep.counts.noops,
            "f0": result.f0,
            "fmin": result.fmin,
            "t_restored": result.t_restored,
            "nodes": spec.topology.n_nodes,
            "horizon": spec.horizon,
            "budget": spec.budget,
            "mode": self.config.mode,
            "wall_s": round(time.monotonic() - self._started, 3),
            "first_rejection": ep.counts.rejections[0] if ep.counts.rejections else None,
            "applied_topic": topics.APPLIED,  # what was applied in each step is there: a bag of this episode needs it to be complete
        }
        summary = EpisodeSummary(
            episode=self.k, scenario=spec.scenario, damage=spec.damage, seed=spec.seed, R=result.R, R_auc=result.R_auc,
            steps=ep.t, actions_applied=ep.counts.applied, actions_rejected=ep.counts.rejected,
            actions_missed=self.missed, messages_malformed=self.malformed, extra=extra,
        )  # fmt: skip
        self._publish(topics.EPISODE, codecs.encode_summary(summary))
        if self.config.latency_log:
            self._append_latencies(self.config.latency_log)
        if self._on_episode is not None:
            self._on_episode(summary, ep)
        self.get_logger().info(
            f"episode {self.k} done: R {result.R:.4f}, R_auc {result.R_auc:.4f}, applied {ep.counts.applied}, "
            f"rejected {ep.counts.rejected}, missed {self.missed}, stale {self.stale}, duplicate {self.duplicate}, "
            f"malformed {self.malformed}, unauthenticated {sum(self.unauthenticated.values())}, lost {self.lost}"
        )
        self._reset_counters()  # what arrives between episodes counts for the next one
        self.k += 1
        if self.config.episodes and self.k >= self.config.episodes:
            self._complete(0)
        else:
            self._begin_waiting()

    def _complete(self, code: int) -> None:
        self._wait_timer.cancel()
        self._step_timer.cancel()
        self.running = False
        self.exit_code = code
        if not self.done.done():
            self.done.set_result(code)

    def describe_position(self) -> str:
        if self.running:
            return f"episode {self.k} at step {self.episode.t} of {self.spec.horizon}"
        return f"before episode {self.k}"

    def close(self, ack_timeout: float = 1.0) -> None:
        """Stop the timers and give remote subscribers a moment to acknowledge the last messages."""
        self._wait_timer.cancel()
        self._step_timer.cancel()
        if rclpy.ok(context=self.context):
            for pub in self.pubs.values():
                if pub.get_subscription_count():
                    pub.wait_for_all_acked(Duration(seconds=ack_timeout))


# ----- command line -----------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="The AUS swarm simulator as a ROS 2 node: publishes /aus/graph, /aus/failures, /aus/metrics and "
        "/aus/episode, applies the recovery actions of /aus/action.",
        epilog="Every simulator option is also a read-only ROS parameter (underscores), e.g. "
        "`aus-sim --ros-args -p scenario:=SA -p step_timeout:=1.0`; a -p value wins over the option. "
        "One JSON line per episode goes to stdout, logs to stderr. Exit status: 0 done, 1 no policy "
        "within --start-timeout, 2 bad settings, 130 interrupted.",
    )
    add_sim_arguments(parser)
    add_auth_arguments(parser)
    add_executor_argument(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    own, full = split_argv(PROG, sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(own)

    def body(ros: Session) -> int:
        node = ros.add(
            SimulatorNode(
                settings_of(args), auth=ros.authenticator(), on_episode=lambda summary, _: emit_summary(summary)
            )
        )
        ros.on_close(node.close)
        refuse_unknown_parameters(node)
        if not ros.spin(node.done):
            print(f"{PROG}: interrupted {node.describe_position()}", file=sys.stderr)
            return EXIT_INTERRUPTED
        return node.exit_code

    return run_command(PROG, args, full, body)


if __name__ == "__main__":
    sys.exit(main())
