"""Topic names, message types and QoS profiles: the one table every node, recorder and bag reader uses.

- /aus/graph: reliable + transient local, depth 1, so a policy that joins late gets the
  current graph at once.
- /aus/failures and /aus/action: reliable with deep queues (1,000), so a burst of a
  hundred failures in one step, or a backlog of actions, is never dropped.
- /aus/teacher: reliable, depth 100: published by a teacher policy for each action it sends
  (the `TeacherStep` behind it, same episode and step), for offline distillation. Optional:
  bags without it serve pre-training and behaviour cloning.
- /aus/applied: reliable, depth 1,000: what the simulator applied in each step (the actions in
  order, the rejected ones with their reasons), the record of what happened that bags and
  training use.
- /aus/metrics: reliable, depth 100.
- /aus/episode: reliable + transient local, depth 10: late listeners see recent summaries.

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

from dataclasses import dataclass
from typing import Callable

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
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


def _qos(depth: int, latched: bool = False) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


@dataclass(frozen=True)
class Topic:
    name: str
    msg_type: type
    type_name: str  # the ROS type name, as bags record it
    qos: QoSProfile
    encode: Callable
    decode: Callable


TOPICS: dict[str, Topic] = {
    t.name: t
    for t in (
        Topic(GRAPH, UInt8MultiArray, "std_msgs/msg/UInt8MultiArray", _qos(1, latched=True), codecs.encode_graph, codecs.decode_graph),
        Topic(FAILURES, DiagnosticArray, "diagnostic_msgs/msg/DiagnosticArray", _qos(1000), codecs.encode_failures, codecs.decode_failures),
        Topic(ACTION, DiagnosticArray, "diagnostic_msgs/msg/DiagnosticArray", _qos(1000), codecs.encode_action, codecs.decode_action),
        Topic(TEACHER, UInt8MultiArray, "std_msgs/msg/UInt8MultiArray", _qos(100), codecs.encode_teacher, codecs.decode_teacher),
        Topic(APPLIED, DiagnosticArray, "diagnostic_msgs/msg/DiagnosticArray", _qos(1000), codecs.encode_applied, codecs.decode_applied),
        Topic(METRICS, DiagnosticArray, "diagnostic_msgs/msg/DiagnosticArray", _qos(100), codecs.encode_metrics, codecs.decode_metrics),
        Topic(EPISODE, String, "std_msgs/msg/String", _qos(10, latched=True), codecs.encode_summary, codecs.decode_summary),
    )
}
