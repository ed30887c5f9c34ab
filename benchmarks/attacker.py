"""The attacker of issue 17's fault suite (tests/test_faults.py, benchmarks/fault_attacks.py): a flood
of messages every node must refuse, on every /aus topic, and a rogue racing the policy on /aus/action.

`Attacker(domain, key)` is one node on its own rclpy Context on ROS domain `domain`, spun by a
background thread until `close()`; it also keeps every authentic /aus/applied message it
sees (`applied`: what the simulator applied, step by step).

**Flood** (`flood`): `rounds` rounds, each sending on every topic of `topics.TOPICS` one message
of each kind of KINDS, paced at `rate` messages per second:
- unsigned: a well-formed message without a signature;
- forged: the same, signed with another key;
- expired: signed with the system's key, but an hour ago;
- malformed: signed, but it does not decode (an empty carrier: no header, no status, no summary's fields);
- absurd: signed and well-formed, but out of the codecs' bounds (episode id -1 or 10^300);
- replayed: the previous round's malformed message of its topic, again (its sequence number seen).
A receiver counts unsigned, forged, expired and replayed by those reasons (`messages_unauthenticated`),
malformed and absurd as malformed; `expected(topics, rounds)` is what a node reading `topics` must count.

**Race** (`race(True)`): from then on every authentic graph is answered at once, before the
policy can, with three answers for its next step, each a no-op that claims to be "greedy":
unsigned, forged (another key), and the last authentic answer seen on /aus/action replayed.
`raced` counts what was sent by kind.

What the nodes report: `reported` (a closing line), `sim_rejections` (the simulator's episode lines);
what they must reproduce: `core_episode`.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import threading
import time
from collections import Counter

import numpy as np

from aus_msgs_py import codecs, topics
from aus_msgs_py.auth import Authenticator, AuthError
from aus_msgs_py.messages import (
    ActionList,
    AppliedActions,
    EpisodeSummary,
    Failure,
    FailureBatch,
    StepMetrics,
    TeacherStep,
)

KINDS = ("unsigned", "forged", "expired", "malformed", "absurd", "replayed")
REASON_OF = {
    "unsigned": "unsigned",
    "forged": "forged",
    "expired": "expired",
    "replayed": "replayed",
    "malformed": "malformed",
    "absurd": "malformed",
}
OTHER_KEY = b"the attacker's key, not the system's"
HUGE = 10**300
SUBSCRIBED = (topics.GRAPH, topics.ACTION, topics.APPLIED)  # what the attacker reads itself
HEADER_EPISODE = 1  # the episode's place in the int64 header of a graph and of a teacher step (codecs)


def _with_episode(msg, episode: int):
    """A UInt8MultiArray message (graph, teacher) with its header's episode id replaced, as a forger would."""
    data = bytearray(bytes(msg.data))
    data[8 * HEADER_EPISODE : 8 * HEADER_EPISODE + 8] = np.int64(episode).tobytes()
    msg.data = bytes(data)
    return msg


@functools.cache
def _snapshot():
    from aus_sim.snapshot import snapshot_of
    from aus_sim.swarm import SwarmState
    from aus_sim.topology import generate

    return snapshot_of(SwarmState(generate(40, 2)), 0, 1)


def well_formed(topic: str, episode: int = 0):
    """A message of `topic` that decodes (`episode` in range), or is absurd (HUGE: out of range)."""
    stamp, small = 1, episode if episode != HUGE else 0
    if topic == topics.GRAPH:
        msg = codecs.encode_graph(dataclasses.replace(_snapshot(), episode=small))
        return _with_episode(msg, -1) if episode == HUGE else msg
    if topic == topics.TEACHER:
        step = TeacherStep(small, 1, stamp, np.arange(2, dtype=np.int32), np.arange(2, dtype=np.int32), np.full(3, 1 / 3, np.float32),
                           np.zeros((2, 4), np.float32), 0, 0.5, "teacher")  # fmt: skip
        msg = codecs.encode_teacher(step)
        return _with_episode(msg, -1) if episode == HUGE else msg
    if topic == topics.FAILURES:
        return codecs.encode_failures(FailureBatch(episode, 1, stamp, (Failure(3, "S3", "attack MA"),)))
    if topic == topics.ACTION:
        return codecs.encode_action(ActionList.of(episode, 1, stamp, None, "greedy"))
    if topic == topics.APPLIED:
        return codecs.encode_applied(AppliedActions(episode, 1, stamp, (), (), "greedy"))
    if topic == topics.METRICS:
        return codecs.encode_metrics(StepMetrics(episode, 1, stamp, 1.0, 1.0, 0.5))
    if topic == topics.EPISODE:
        return codecs.encode_summary(EpisodeSummary(episode, "MA", 0.5, 1, 0.5, 0.5, 50, 0, 0, 0, 0))
    raise ValueError(f"no message for {topic}")


def empty(topic: str):
    """A carrier of `topic` with nothing a decoder can read."""
    msg = topics.TOPICS[topic].msg_type()
    if topic == topics.EPISODE:
        msg.data = '{"what": "no summary"}'  # a JSON object (the signature rides in one), without a summary's fields
    return msg


def expected(read: tuple[str, ...], rounds: int) -> Counter:
    """What a node reading the topics `read` counts of a flood of `rounds` rounds, by reason."""
    per_topic = Counter({REASON_OF[k]: rounds for k in KINDS if k != "replayed"})
    per_topic["malformed"] = 2 * rounds
    per_topic["replayed"] = rounds - 1
    return Counter({reason: n * len(read) for reason, n in per_topic.items()})


def reported(line: str) -> Counter:
    """The rejections a node's closing line reports (aus-policy's, aus-record's), by reason."""
    return Counter(
        {reason: int(n) for n, reason in re.findall(r"(\d+) (unsigned|forged|replayed|expired|malformed)", line)}
    )


def sim_rejections(summaries: list[dict]) -> Counter:
    """The rejections the simulator reports (its episode lines, summed), by reason."""
    out = Counter()
    for row in summaries:
        out.update(row["messages_unauthenticated"])
        out["malformed"] += row["messages_malformed"]
    return +out


def core_episode(
    nodes: int, horizon: int, seed: int, scenario: str = "MA", damage: float = 0.5
) -> tuple[float, dict[int, list[tuple[int, int]]]]:
    """What the live system must reproduce: the episode of `seed` in the pure core, with Greedy (the policy the
    fault suite runs): its R and the actions applied in each step."""
    from aus_policy.policy import play
    from aus_policy.registry import make_policy
    from aus_sim.episode import Episode, EpisodeSpec
    from aus_sim.topology import generate

    spec = EpisodeSpec(generate(nodes, seed), scenario, damage, seed, horizon)
    applied = {}

    def record(action, report, decision_s) -> None:
        applied[report.t] = [action] if action is not None and report.outcomes[0].applied else []

    return play(make_policy("greedy", seed=seed), Episode(spec), record).result().R, applied


class Attacker:
    """See the module docstring. `key` is the system's key (the attacker has it, to sign malformed and absurd messages)."""

    def __init__(self, domain: int, key: bytes):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import QoSProfile
        from rclpy.signals import SignalHandlerOptions

        self._rclpy, self._context = rclpy, Context()
        rclpy.init(context=self._context, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node("aus_attacker", context=self._context)
        self.signer, self.forger = Authenticator(key), Authenticator(OTHER_KEY)
        self.expirer = Authenticator(key, clock=lambda: time.time_ns() - 3600 * 10**9)
        self.checker = Authenticator(key)  # what the attacker accepts as authentic (graphs, applied, answers)
        self.pubs = {}
        for (
            name,
            t,
        ) in (
            topics.TOPICS.items()
        ):  # the topic's own QoS (transient local: every reader matches), a history no flood outruns
            qos = QoSProfile(
                history=t.qos.history, depth=10_000, reliability=t.qos.reliability, durability=t.qos.durability
            )
            self.pubs[name] = self.node.create_publisher(t.msg_type, name, qos)
        self.sent: Counter = Counter()  # (topic, kind) -> messages sent by the flood
        self.raced: Counter = Counter()  # kind -> answers sent by the race
        self.applied: dict[tuple[int, int], AppliedActions] = {}
        self._racing, self._last_answer, self._lock = False, None, threading.Lock()
        graph, action, applied = (topics.TOPICS[t] for t in (topics.GRAPH, topics.ACTION, topics.APPLIED))
        self.node.create_subscription(graph.msg_type, graph.name, self._on_graph, graph.live_qos)
        self.node.create_subscription(action.msg_type, action.name, self._on_action, action.live_qos)
        self.node.create_subscription(
            applied.msg_type, applied.name, self._on_applied, applied.qos
        )  # transient local: every step since the simulator started
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        while self._context.ok():
            try:
                self._executor.spin_once(timeout_sec=0.05)
            except ExternalShutdownException:  # close()
                return

    def matched(self, topic: str) -> int:
        """The other participants' subscriptions matched to its publisher on `topic` (its own, if any, not counted)."""
        return self.pubs[topic].get_subscription_count() - (topic in SUBSCRIBED)

    def publishers(self, topic: str) -> int:
        """The other participants' publishers on `topic`."""
        return self.node.count_publishers(topic) - 1

    # ----- the flood ------------------------------------------------------------------------
    def flood(self, rounds: int, rate: float) -> int:
        """Send `rounds` rounds of every kind on every topic at `rate` messages/s; the number sent."""
        previous: dict[str, object] = {}
        start, n = time.monotonic(), 0
        for _ in range(rounds):
            for topic, pub in self.pubs.items():
                malformed = self.signer.seal(topic, empty(topic))
                batch = [("unsigned", well_formed(topic)), ("forged", self.forger.seal(topic, well_formed(topic))),
                         ("expired", self.expirer.seal(topic, well_formed(topic))), ("malformed", malformed),
                         ("absurd", self.signer.seal(topic, well_formed(topic, HUGE)))]  # fmt: skip
                if topic in previous:
                    batch.append(("replayed", previous[topic]))
                previous[topic] = malformed
                for kind, msg in batch:
                    pub.publish(msg)
                    self.sent[topic, kind] += 1
                    n += 1
            ahead = start + n / rate - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)  # pacing: the flood's rate, not a wait for anything
        return n

    # ----- the race ---------------------------------------------------------------------------
    def race(self, on: bool) -> None:
        self._racing = on

    def _authentic(self, topic: str, msg):
        try:
            self.checker.verify(topic, msg)
            return topics.TOPICS[topic].decode(msg)
        except (AuthError, codecs.DecodeError):
            return None

    def _on_graph(self, msg) -> None:
        s = self._authentic(topics.GRAPH, msg)
        if not self._racing or s is None or (s.horizon and s.step >= s.horizon):
            return
        pub = self.pubs[topics.ACTION]

        def noop():
            return codecs.encode_action(ActionList.of(s.episode, s.step + 1, 0, None, "greedy"))

        pub.publish(noop())
        pub.publish(self.forger.seal(topics.ACTION, noop()))
        self.raced["unsigned"] += 1
        self.raced["forged"] += 1
        with self._lock:
            last = self._last_answer
        if last is not None:
            pub.publish(last)
            self.raced["replayed"] += 1

    def _on_action(self, msg) -> None:
        if self._authentic(topics.ACTION, msg) is not None:
            with self._lock:
                self._last_answer = msg

    def _on_applied(self, msg) -> None:
        a = self._authentic(topics.APPLIED, msg)
        if a is not None:
            self.applied[a.episode, a.step] = a

    def close(self) -> None:
        self._racing = False
        self._rclpy.try_shutdown(context=self._context)
        self._thread.join(5)
        self.node.destroy_node()
