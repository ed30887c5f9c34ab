"""`aus-replay BAG [--speed X | --fast | --lockstep]`: publish a recorded bag back onto the graph.

Each topic is published with its recorded type and offered QoS (so /aus/graph is transient
local again). Modes:
- default: at the recorded timing (log times), --speed times as fast;
- --fast: as fast as subscribers take it: reliable, and a topic never has more messages
  unacknowledged than its history depth, so the writer cannot overwrite one that a
  subscriber has not received (waiting for every acknowledgement would cost up to Fast
  DDS's 3 s heartbeat period per message on a deep queue);
- --lockstep: like --fast, and after each graph snapshot of step s it waits (up to
  --step-timeout) until a live policy's /aus/action for step s + 1 has been seen.
All modes first wait (up to --start-timeout) for a subscriber on /aus/graph (--lockstep: and for a
publisher on /aus/action); --fast and --lockstep give up with exit code 1 if none comes.
By default every topic but /aus/action is replayed, so a live policy can answer. BAG is a
bag directory, an MCAP file or a directory of bags (messages in log-time order). A bag that
cannot be read exits with code 2 and the `bag.BagError` message; a damaged one is replayed
as far as it reads, with a warning.

Every message is signed anew as it is published (`aus_msgs_py.auth`: this run's id and
sequence numbers; the recorded signatures, if any, are of a run long gone and would be
refused as expired), and in lockstep only authenticated actions count.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
import warnings
from collections import Counter

from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message

from . import bag, codecs
from .auth import Authenticator, AuthError
from .options import add_renamed
from .runtime import CommandError, Session, add_auth_arguments, add_executor_argument, run_command, split_argv
from .topics import ACTION, GRAPH, TEACHER, TOPICS

POLICY_OUTPUTS = (ACTION, TEACHER)  # what a live policy answers with: not replayed by default

PROG = "aus-replay"


def message_class(type_name: str):
    """The rclpy message class of a ROS type name such as std_msgs/msg/String."""
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def ros_qos(recorded: tuple, fallback: QoSProfile, reliable: bool = False) -> QoSProfile:
    """The rclpy profile of a recorded offered QoS (the first one; the fallback if none was recorded)."""
    if not recorded:
        profile = fallback
    else:
        q = recorded[0]

        def policy(kind, value):
            return getattr(kind, value.name, kind.SYSTEM_DEFAULT)

        def duration(t):
            return Duration(nanoseconds=int(t.sec) * 1_000_000_000 + int(t.nsec))

        profile = QoSProfile(
            history=policy(HistoryPolicy, q.history), depth=max(int(q.depth), 1),
            reliability=policy(ReliabilityPolicy, q.reliability), durability=policy(DurabilityPolicy, q.durability),
            deadline=duration(q.deadline), lifespan=duration(q.lifespan), liveliness=policy(LivelinessPolicy, q.liveliness),
            liveliness_lease_duration=duration(q.liveliness_lease_duration),
            avoid_ros_namespace_conventions=bool(q.avoid_ros_namespace_conventions),
        )  # fmt: skip
    if reliable:
        profile = QoSProfile(
            history=profile.history,
            depth=profile.depth,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=profile.durability,
        )
    return profile


class ReplayNode(Node):
    """One publisher per replayed topic (recorded type and QoS), signing what it publishes with `auth`;
    in lockstep, notes the authenticated actions it sees."""

    def __init__(self, topics: dict[str, bag.RawMessage], reliable: bool, lockstep: bool, *, auth: Authenticator, node_name: str = "aus_replay",
                 **node_options):  # fmt: skip
        super().__init__(node_name, **node_options)
        self.auth = auth
        self.topic_publishers = {
            name: self.create_publisher(message_class(m.msgtype), name, ros_qos(m.qos, TOPICS[name].qos if name in TOPICS else QoSProfile(depth=10), reliable))
            for name, m in topics.items()
        }  # fmt: skip
        self.unacked = dict.fromkeys(self.topic_publishers, 0)
        self.seen: set[tuple[int, int]] = set()  # (episode, step) of the actions seen
        self.action_sub = (
            self.create_subscription(TOPICS[ACTION].msg_type, ACTION, self._on_action, TOPICS[ACTION].live_qos)
            if lockstep
            else None
        )

    def _on_action(self, msg) -> None:
        try:
            self.auth.verify(ACTION, msg)
            action = codecs.decode_action(msg)
        except (AuthError, codecs.DecodeError) as error:
            self.get_logger().warning(f"ignoring an action: {error}", throttle_duration_sec=1.0)
            return
        self.seen.add((action.episode, action.step))

    def peers_missing(self, key_topic: str) -> list[str]:
        """What is not matched yet: the key topic's subscriber, and in lockstep the action publisher."""
        missing = [] if self.topic_publishers[key_topic].get_subscription_count() else [f"a subscriber on {key_topic}"]
        if self.action_sub is not None and not self.action_sub.get_publisher_count():
            missing.append(f"a publisher on {ACTION}")
        return missing

    def publish(self, message: bag.RawMessage, ack_timeout_s: float | None = None) -> bool:
        """Publish; with a timeout, first wait for acknowledgements if the topic's history is full."""
        publisher = self.topic_publishers[message.topic]
        acked = True
        if ack_timeout_s is not None and self.unacked[message.topic] >= max(publisher.qos_profile.depth, 1):
            acked = self.wait_acked(message.topic, ack_timeout_s)
        publisher.publish(self._signed(message))
        self.unacked[message.topic] += 1
        return acked

    def _signed(self, message: bag.RawMessage):
        """The message signed anew (an AUS topic's), or as recorded if it is not of its type's CDR (receivers count it)."""
        if message.topic not in TOPICS:
            return message.data
        try:
            msg = deserialize_message(message.data, self.topic_publishers[message.topic].msg_type)
        except Exception:  # rclpy raises assorted errors for bad CDR
            return message.data
        return self.auth.seal(message.topic, msg)

    def wait_acked(self, topic: str | None, timeout_s: float) -> bool:
        names = list(self.topic_publishers) if topic is None else [topic]
        acked = [self.topic_publishers[t].wait_for_all_acked(Duration(nanoseconds=int(timeout_s * 1e9))) for t in names]
        self.unacked.update(dict.fromkeys(names, 0))
        return all(acked)


class Replay:
    """Publishes the messages of a bag through a ReplayNode in one of the three modes."""

    def __init__(self, node: ReplayNode, executor, stop, mode: str, speed: float, step_timeout_s: float):
        self.node, self.executor, self.stop = node, executor, stop
        self.mode, self.speed, self.step_timeout_s = mode, speed, step_timeout_s
        self.sent: Counter = Counter()
        self.timeouts = 0

    def spin_for(self, seconds: float, until=lambda: False) -> bool:
        """Spin up to `seconds` or until `until()`; False if stopped or the time ran out first."""
        deadline = time.monotonic() + seconds
        while not until():
            if self.stop.is_set() or not self.executor.context.ok() or time.monotonic() >= deadline:
                return False
            self.executor.spin_once(timeout_sec=min(0.02, max(deadline - time.monotonic(), 0.0)))
        return True

    def run(self, messages: list[bag.RawMessage]) -> None:
        start, t0 = time.monotonic(), messages[0].log_time if messages else 0
        for m in messages:
            if self.mode == "timed":
                self.spin_for(start + (m.log_time - t0) / 1e9 / self.speed - time.monotonic())
            if self.stop.is_set():
                return
            if not self.node.publish(m, None if self.mode == "timed" else self.step_timeout_s):
                self.node.get_logger().warning(f"{m.topic}: not acknowledged within {self.step_timeout_s} s")
            self.sent[m.topic] += 1
            if self.mode == "lockstep" and m.topic == GRAPH:
                self._await_action(m)

    def _await_action(self, m: bag.RawMessage) -> None:
        try:
            graph = bag.decode(GRAPH, m.data, m.msgtype)
        except codecs.DecodeError:
            return
        if graph.horizon and graph.step >= graph.horizon:  # the final state asks for no action
            return
        want = (graph.episode, graph.step + 1)
        if not self.spin_for(self.step_timeout_s, lambda: want in self.node.seen) and not self.stop.is_set():
            self.timeouts += 1


def _select(raw: bag.RawBag, topics: str | None, parser) -> list[bag.RawMessage]:
    recorded = raw.topics
    chosen = (
        [t for t in recorded if t not in POLICY_OUTPUTS]
        if topics is None
        else [t.strip() for t in topics.split(",") if t.strip()]
    )
    unknown = [t for t in chosen if t not in recorded]
    if unknown:
        parser.error(f"not in the bag: {', '.join(unknown)} (it has {', '.join(recorded)})")
    keep = set(chosen)
    return sorted((m for m in raw.messages if m.topic in keep), key=lambda m: m.log_time)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description="Publish a recorded AUS bag back onto the ROS graph.",
                                     epilog="Exit status: 0 done, 1 no subscriber matched (--fast, --lockstep), 2 unreadable or empty bag, or bad options.")  # fmt: skip
    parser.add_argument("bag", metavar="BAG", help="bag directory, MCAP file or directory of bags")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument(
        "--speed", type=float, default=1.0, metavar="X", help="the recorded timing, X times as fast (default: 1.0)"
    )
    add_renamed(mode, "--rate", "--speed", "speed", type=float, metavar="X")
    mode.add_argument("--fast", action="store_true", help="as fast as subscribers acknowledge")
    mode.add_argument(
        "--lockstep", action="store_true", help="after each graph, wait for the policy's action for the next step"
    )
    parser.add_argument(
        "--topics",
        help=f"comma-separated topics to replay (default: all but the policy's outputs {', '.join(POLICY_OUTPUTS)})",
    )
    parser.add_argument(
        "--start-timeout",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="seconds to wait for subscribers to match (default: 10.0)",
    )
    add_renamed(parser, "--wait", "--start-timeout", "start_timeout", type=float, metavar="SECONDS")
    parser.add_argument(
        "--step-timeout",
        type=float,
        default=5.0,
        metavar="SECONDS",
        help="--lockstep/--fast: seconds to wait per action or acknowledgement (default: 5.0)",
    )
    parser.add_argument("--strict", action="store_true", help="refuse a damaged bag instead of replaying what reads")
    add_auth_arguments(parser)
    add_executor_argument(parser, default="single")
    return parser


def _load(path: str, strict: bool) -> bag.RawBag:
    """The bag's messages, printing a warning per damaged file (BagError if unreadable)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", bag.BagWarning)
        raw = bag.read_messages(path, strict=strict)
    for warning in caught:
        print(f"{PROG}: warning: {warning.message}", file=sys.stderr)
    return raw


def main(argv: list[str] | None = None) -> int:
    args, ros_argv = split_argv(PROG, sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    options = parser.parse_args(args)
    if options.speed <= 0:
        parser.error("--speed must be positive")
    try:
        raw = _load(options.bag, options.strict)
    except bag.BagError as error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
        return 2
    if not raw.messages:  # e.g. a bag cut before its first message (read as empty, with the warning above)
        print(f"{PROG}: error: {options.bag}: no messages to replay", file=sys.stderr)
        return 2
    messages = _select(raw, options.topics, parser)
    chosen = {m.topic for m in messages}
    if options.lockstep and (GRAPH not in chosen or ACTION in chosen):
        parser.error(
            f"--lockstep replays {GRAPH} and waits for a live policy's {ACTION}: select the first, not the second"
        )
    kind = "lockstep" if options.lockstep else "fast" if options.fast else "timed"
    return run_command(PROG, options, ros_argv, lambda ros: _replay(ros, messages, kind, options))


def _replay(ros: Session, messages, kind: str, options) -> int:
    first = {}
    for m in messages:
        first.setdefault(m.topic, m)
    try:
        node = ros.add(
            ReplayNode(first, reliable=kind != "timed", lockstep=kind == "lockstep", auth=ros.authenticator())
        )
    except (ImportError, AttributeError, ValueError) as error:
        raise CommandError(
            f"cannot publish the recorded types ({', '.join(m.msgtype for m in first.values())}): {error}"
        ) from None
    replay = Replay(node, ros.executor, ros.stop, kind, options.speed, options.step_timeout)
    key = GRAPH if GRAPH in first else next(iter(first), None)
    if key is not None and not replay.spin_for(options.start_timeout, lambda: not node.peers_missing(key)):
        missing = node.peers_missing(key)
        if missing and not ros.stop.is_set():
            if kind != "timed":
                print(
                    f"{PROG}: gave up after {options.start_timeout} s waiting for {' and '.join(missing)}",
                    file=sys.stderr,
                )
                return 1
            print(
                f"{PROG}: waited {options.start_timeout} s for {' and '.join(missing)}; replaying anyway (a timed replay does not wait)",
                file=sys.stderr,
            )
    started = time.monotonic()
    replay.run(messages)
    node.wait_acked(None, options.step_timeout)
    counts = ", ".join(f"{t} {n}" for t, n in replay.sent.items())
    lockstep = f"; {replay.timeouts} step timeout(s)" if kind == "lockstep" else ""
    print(
        f"{PROG}: {sum(replay.sent.values())} messages ({counts}) in {time.monotonic() - started:.2f} s{lockstep}",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
