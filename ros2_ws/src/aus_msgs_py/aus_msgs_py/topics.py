"""Topic names, message types and QoS profiles: the one table every node, recorder and bag reader uses.

Every topic is reliable, and every publisher offers transient local durability with a keep-last
history (`Topic.qos`): a reader that matches late (a recorder started after the simulator, or one
that discovers a policy's publishers a second after the simulator does) still receives the
messages in that history, and a reliable reader never misses one it was matched for unless it
falls `depth` messages behind. The recorder requests exactly that (`recorder.record_qos`). The
live nodes request `Topic.live_qos`: volatile (only what is published from then on: a restarted
simulator must never be handed the answers a policy gave the previous run), except the
policy's graph subscription and the summaries, which stay transient local.

- /aus/graph: history of GRAPH_DEPTH graphs (two episodes of the paper's 50 steps; at
  10,000 nodes about 100 MB of the simulator's memory once it has published as many), so a
  recorder that lags behind a fast simulator, whatever the swarm size, loses no graph
  (KEEP_LAST 1 lost one mid-run): the recorder keeps every graph it receives until it takes
  it, and in lockstep the simulator waits for every reliable graph reader to acknowledge the
  graphs so far every half history (`aus_sim.sim_node`, graph_ack_timeout), so none falls
  further behind than the history; in real time one that does loses the oldest (counted as
  gaps). A policy reads it with the same depth, transient local
  (with a shallower history, Fast DDS delivered no graph for a while after a late join):
  joining late it gets the current graph at once, after the older ones of that history,
  which it ignores or skips (`aus_policy.policy_node`).
- /aus/failures and /aus/action: depth 1,000, so a burst of failures, or a backlog of
  actions, is never dropped.
- /aus/applied: depth 1,000: what the simulator applied in each step (the actions in
  order, the rejected ones with their reasons), the record of what happened that bags and
  training use.
- /aus/teacher: depth 100: published by a teacher policy for each action it sends
  (the `TeacherStep` behind it, same episode and step), for offline distillation. Optional:
  bags without it serve pre-training and behaviour cloning.
- /aus/metrics: depth 100.
- /aus/episode: depth 10, transient local for every reader: late listeners see recent summaries.

The step protocol (lockstep and real time alike):
1. At the start of episode e the simulator publishes the graph at step 0.
2. A policy answers every graph snapshot of step s < horizon (the snapshot carries the
   horizon and the budget B) with one answer for step s + 1: an ordered list of up to B
   actions (`ActionList`; the empty list is a no-op, an answer too), stamped with its
   decision latency. The graph at the horizon is the final state: no action is asked.
3. The simulator applies the answer for step t (lockstep: it waits for it up to a
   timeout, then applies a no-op and counts it as missed; real time: whatever arrived
   by the tick), its actions in order, each checked against the state the previous ones
   left (an infeasible one, or one beyond B, is rejected with its reason and counted; the
   rest still apply), then that step's removals, and publishes, in this order, what it
   applied in step t (`AppliedActions`, every step, a missed one as an empty list), the
   failure batch of step t (only when nodes failed), the metrics of step t and the graph
   at step t, which asks for the action of step t + 1.
4. After the horizon it publishes the episode summary; the next episode has id e + 1.
Answers for another episode or step are stale: counted and dropped. Messages that do
not decode (`codecs.DecodeError`) are logged, counted as malformed and dropped.
Every message is signed by its publisher and checked by every receiver (`aus_msgs_py.auth`):
unsigned, forged, replayed and expired ones are logged, counted by reason and dropped
before they are decoded; the episode's clock starts with the first authenticated answer
to its graph 0, and a second authenticated answer for a step is counted as a duplicate.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import String, UInt8MultiArray

from . import codecs

NAMESPACE = "/aus"
GRAPH = f"{NAMESPACE}/graph"
FAILURES = f"{NAMESPACE}/failures"
ACTION = f"{NAMESPACE}/action"
TEACHER = f"{NAMESPACE}/teacher"
APPLIED = f"{NAMESPACE}/applied"
METRICS = f"{NAMESPACE}/metrics"
EPISODE = f"{NAMESPACE}/episode"


# graphs a simulator keeps for late or lagging readers: two episodes of the paper's 50 steps (51 graphs each)
GRAPH_DEPTH = 102


def _qos(depth: int, latched: bool = True):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


@dataclass(frozen=True)
class Topic:
    """One topic of the table. Its QoS profiles are rclpy's, made when first asked for: the names,
    types and codecs import without rclpy (reading a bag needs none)."""

    name: str
    msg_type: type
    type_name: str  # the ROS type name, as bags record it
    depth: int  # the history every publisher offers
    encode: Callable
    decode: Callable
    live_latched: bool = False  # whether a live node subscribes transient local (module docstring)

    @cached_property
    def qos(self):
        """What every publisher offers (and the recorder requests): an rclpy QoSProfile."""
        return _qos(self.depth)

    @cached_property
    def live_qos(self):
        """What a live node subscribes with (module docstring): an rclpy QoSProfile."""
        return _qos(self.depth, self.live_latched)


TOPICS: dict[str, Topic] = {
    t.name: t
    for t in (
        Topic(
            GRAPH,
            UInt8MultiArray,
            "std_msgs/msg/UInt8MultiArray",
            GRAPH_DEPTH,
            codecs.encode_graph,
            codecs.decode_graph,
            live_latched=True,
        ),
        Topic(
            FAILURES,
            DiagnosticArray,
            "diagnostic_msgs/msg/DiagnosticArray",
            1000,
            codecs.encode_failures,
            codecs.decode_failures,
        ),
        Topic(
            ACTION,
            DiagnosticArray,
            "diagnostic_msgs/msg/DiagnosticArray",
            1000,
            codecs.encode_action,
            codecs.decode_action,
        ),
        Topic(
            TEACHER, UInt8MultiArray, "std_msgs/msg/UInt8MultiArray", 100, codecs.encode_teacher, codecs.decode_teacher
        ),
        Topic(
            APPLIED,
            DiagnosticArray,
            "diagnostic_msgs/msg/DiagnosticArray",
            1000,
            codecs.encode_applied,
            codecs.decode_applied,
        ),
        Topic(
            METRICS,
            DiagnosticArray,
            "diagnostic_msgs/msg/DiagnosticArray",
            100,
            codecs.encode_metrics,
            codecs.decode_metrics,
        ),
        Topic(
            EPISODE, String, "std_msgs/msg/String", 10, codecs.encode_summary, codecs.decode_summary, live_latched=True
        ),
    )
}
