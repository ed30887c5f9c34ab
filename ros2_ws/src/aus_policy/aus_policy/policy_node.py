"""`aus-policy`: a recovery policy as a ROS 2 node (a thin shell around `choose_actions`).

Per the step protocol of `aus_msgs_py.topics`: every graph snapshot of step s on
/aus/graph is answered with one `ActionList` for step s + 1 on /aus/action: the ordered
actions of `choose_actions(policy, state, B)`, up to the budget B the snapshot carries
(the simulator is the authority on B; an empty list is a no-op, an answer too), stamped
with the decision latency (`time.perf_counter_ns` around the whole choice) and the
policy's name. In real time an answer that arrives after the tick is a missed step.

- /aus/graph is transient local, so a policy that joins late gets the current graph at
  once and answers it; a snapshot of a step already answered (a duplicate) is ignored, and
  so is an older one (counted as old): of the same simulator run, an earlier step or
  episode (the simulator keeps a history of graphs for late readers, `topics.GRAPH_DEPTH`,
  which a late joiner may receive before the current graph); of another run, one signed
  before the current run's first graph (an older run's). The subscription keeps that whole
  history (a shallower one than the simulator's loses the graphs after a late join), so
  before answering a graph the node takes the ones already queued behind it and answers the
  newest (each one checked; the others counted as skipped): a policy slower than the
  simulator, or one handed the history on joining, answers the current state, not a backlog.
- The graph at the horizon (the snapshot says which step that is) is the final state:
  it is not answered.
- A new episode id, a new simulator run (the run id of the graph's signature,
  `aus_msgs_py.auth`: a restarted simulator is answered from its step 0 even where the old
  run stopped at that step) or the step going back calls `policy.reset(spec)`. Online policies ignore the spec's attack: a standalone node gives
  them `EpisodeSpec(topology of the first snapshot, scenario "?", damage 0, seed = --seed +
  episode)`; an in-process runner passes the simulator's real spec (`spec_for`). KCOM
  uses the spec's pre-attack topology, so snapshots are rebuilt against that topology
  (`SwarmState.restore`, as `aus_sim.snapshot.state_of` does) to keep its priorities.
- GA plans offline from the attack, which a live node does not know: refused.
- /aus/failures batches are logged and counted.
- What it publishes is signed and what it receives checked (`auth`): unsigned, forged,
  replayed or expired graphs and failure batches are logged (rate-limited), counted by
  reason and dropped; gaps in the simulator's sequence numbers are counted as lost (e.g.
  graphs a slow policy skipped).
- Malformed messages are logged (rate-limited), counted and dropped; an exception from
  the policy is logged and answered with a no-op. The node keeps serving.
- An action is published once the simulator's subscription is matched (the action topic
  is volatile: a message published before discovery completes would be lost). Discovery is
  not symmetric, so the first answer to a simulator run can still miss its reader (matched
  on the simulator's side, not yet on this one's, while another reader such as a recorder
  is): if no newer graph follows within RESEND_AFTER_S and a reader matched since it was
  sent, that answer is sent once more, signed anew (counted as resent). Later answers need
  no such care: a newer graph shows the simulator reads this node.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from collections.abc import Callable

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

from aus_msgs_py import auth, codecs, topics
from aus_msgs_py.auth import REASONS
from aus_msgs_py.messages import ActionList, GraphSnapshot
from aus_msgs_py.runtime import (
    CommandError,
    Session,
    add_auth_arguments,
    add_executor_argument,
    run_command,
    split_argv,
)
from aus_sim.episode import DEFAULT_HORIZON, EpisodeSpec
from aus_sim.sim_node import refuse_unknown_parameters
from aus_sim.snapshot import state_of
from aus_sim.swarm import SwarmState
from aus_sim.topology import Topology

from .policy import Deadline, choose_actions, step_deadline
from .registry import POLICY_NAMES, check_policy_name, is_learned, make_policy

PROG = "aus-policy"
OFFLINE_POLICIES = {"ga": "GA plans the whole episode offline from the attack plan, which a live node does not know; "
                          "evaluate it with `aus-eval --policies ga`"}  # fmt: skip
LIVE_POLICIES = tuple(name for name in POLICY_NAMES if name not in OFFLINE_POLICIES)
PUBLISH_WAIT_S = 5.0  # how long an action waits for the simulator's subscription before it is sent anyway
RESEND_AFTER_S = 1.0  # the first answer to a run is sent again after this, if no newer graph came (docstring)


def add_torch_threads_argument(parser) -> None:
    parser.add_argument("--torch-threads", type=int, default=1, metavar="N",
                        help="torch threads of a learned policy (default: 1: the simulator shares the cores, and on two "
                        "shared cores a second thread made the student's decisions up to twice as slow)")  # fmt: skip


def limit_torch_threads(policy: str, threads: int) -> None:
    """Give a learned policy's torch `threads` threads (nothing for the other policies)."""
    if threads < 1:
        raise PolicyError(f"--torch-threads must be at least 1, got {threads}")
    if is_learned(policy):
        import torch

        torch.set_num_threads(threads)


class PolicyError(CommandError):
    """A policy that cannot run live (unknown name, offline planner, bad option)."""


def check_live_policy(name: str, seed: int = 0, load: bool = True) -> None:
    """PolicyError unless `name` is a policy that can run live. The name, and a learned
    policy's checkpoint path and header, are checked first (`check_policy_name`: no weights
    read); then, if `load`, the policy is built (a checkpoint's weights loaded)."""
    key = name.strip().lower()
    if key in OFFLINE_POLICIES:  # learned "kind:PATH" policies are all online
        raise PolicyError(f"policy {key!r} is not supported live: {OFFLINE_POLICIES[key]}")
    try:
        check_policy_name(name)
        if load:
            make_policy(name, seed=seed)
    except ValueError as exc:
        raise PolicyError(str(exc)) from None


def _same_topology(topology: Topology, s: GraphSnapshot) -> bool:
    """Can `s` be rebuilt against `topology` (same nodes, capacities and link records)?"""
    return (
        topology.n_nodes == len(s.names)
        and topology.n_edges == len(s.src)
        and topology.capacity.shape == s.capacity.shape
        and np.array_equal(topology.node_type, s.node_type)
        and np.array_equal(topology.edge_type, s.edge_type)
        and np.array_equal(topology.capacity, s.capacity)
        and topology.names == s.names
    )


class PolicyNode(Node):
    """Answers /aus/graph snapshots with /aus/action decisions (see the module docstring).

    seed: the policy's seed; None makes a fresh policy per episode with the episode's seed
    (aus-eval's rule, for a runner that knows the real spec). spec_for(episode) returns the
    real EpisodeSpec of an episode, or None when it is not known. `auth` signs and checks
    its messages (`aus_msgs_py.auth`: one per node).
    """

    def __init__(
        self,
        policy: str = "greedy",
        seed: int | None = 0,
        *,
        auth: auth.Authenticator,
        spec_for: Callable[[int], EpisodeSpec | None] | None = None,
        node_name: str = "aus_policy",
        publish_distribution: bool = False,
        time_budget: float = 0.0,
        **kwargs,
    ):
        super().__init__(node_name, **kwargs)
        descriptor = ParameterDescriptor(read_only=True, dynamic_typing=True)
        policy = self.declare_parameter("policy", policy, descriptor).value
        if seed is not None:
            seed = self.declare_parameter("seed", seed, descriptor).value
            if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
                raise PolicyError(f"seed must be a non-negative integer, got {seed!r}")
        if not isinstance(policy, str):
            raise PolicyError(f"policy must be a name, got {policy!r}")
        check_live_policy(policy, seed or 0, load=False)
        self.policy_key = policy.strip()  # case kept: a learned policy's name holds a path
        self.seed = seed
        self.spec_for = spec_for
        self.auth = auth
        try:
            self.policy = make_policy(policy, seed=seed or 0)
        except ValueError as exc:  # what only loading shows (a checkpoint that is not an agent of this build)
            raise PolicyError(str(exc)) from None
        self.name = self.policy.name
        publish_distribution = self.declare_parameter("publish_distribution", publish_distribution, descriptor).value
        time_budget = self.declare_parameter("time_budget", float(time_budget), descriptor).value
        if isinstance(time_budget, bool) or not isinstance(time_budget, (int, float)) or not 0 <= time_budget < 1e6:
            raise PolicyError(f"time_budget must be a number of seconds >= 0 (0: none), got {time_budget!r}")
        self.time_budget = float(time_budget)
        if publish_distribution and not getattr(self.policy, "has_distribution", False):
            raise PolicyError(f"--publish-distribution needs a learned policy with a joint head (teacher:PATH, cgppo:PATH, ...); "
                              f"{self.name!r} has no distribution over every feasible pair")  # fmt: skip

        graph, failures, action = (topics.TOPICS[t] for t in (topics.GRAPH, topics.FAILURES, topics.ACTION))
        self.action_pub = self.create_publisher(action.msg_type, action.name, action.qos)
        teacher = topics.TOPICS[topics.TEACHER]
        self.teacher_pub = (
            self.create_publisher(teacher.msg_type, teacher.name, teacher.qos) if publish_distribution else None
        )
        self.graph_sub = self.create_subscription(graph.msg_type, graph.name, self._on_graph, graph.live_qos)
        self.failures_sub = self.create_subscription(
            failures.msg_type, failures.name, self._on_failures, failures.live_qos
        )
        self._retry = self.create_timer(0.01, self._publish_pending, autostart=False)
        self._pending = None  # (message, since): an action waiting for the simulator's subscription
        self._resend_timer = self.create_timer(RESEND_AFTER_S / 4, self._resend_unconfirmed)
        self._unconfirmed: _SentAnswer | None = None  # the first answer to the current run until a newer graph came
        self._answers_in_run = 0
        self.resent = 0

        self.episode: int | None = None
        self.run: str | None = None  # the simulator run of the current episode (its signature's run id)
        self.last_step: int | None = None
        self.topology: Topology | None = None
        self.answered = self.duplicates = self.old_graphs = self.skipped = self.malformed = self.errors = self.lost = 0
        self.cut_short = 0  # answers the time budget cut short
        self._choice_prior = 0.0  # seconds: a later choice's cost, by which a deadline judges one more after a first
        self._run_since_ns = 0  # when the current simulator run's first graph seen was signed
        self.unauthenticated = Counter(dict.fromkeys(REASONS, 0))
        self.failure_batches = self.failures_seen = 0
        self.get_logger().info(f"policy {self.name!r} ready on {graph.name} -> {action.name}")

    # ----- episodes and states ----------------------------------------------------------
    def _new_episode(self, s: GraphSnapshot, envelope: auth.Envelope | None) -> None:
        run = envelope.run if envelope is not None else None
        spec = self.spec_for(s.episode) if self.spec_for is not None else None
        if spec is not None and not _same_topology(spec.topology, s):
            spec = None
        if spec is None:
            topology = state_of(s).topology  # the first snapshot seen: pre-attack when it is step 0
            seed = (self.seed or 0) + max(s.episode, 0)
            spec = EpisodeSpec(topology, "?", 0.0, seed, s.horizon or DEFAULT_HORIZON, s.budget)
        if self.seed is None:
            self.policy = make_policy(self.policy_key, seed=spec.seed)
        self.topology = spec.topology
        if run != self.run:
            self._run_since_ns = envelope.time_ns if envelope is not None else 0
            self._answers_in_run = 0
        self.episode, self.run, self.last_step = s.episode, run, None
        try:
            self.policy.reset(spec)
        except Exception as exc:  # a policy bug must not stop the node
            self.errors += 1
            self.get_logger().error(f"{self.name}.reset failed: {type(exc).__name__}: {exc}")
        self.get_logger().info(f"episode {s.episode}: first snapshot at step {s.step}, {len(s.names)} nodes")

    def _state(self, s: GraphSnapshot) -> SwarmState:
        if self.topology is not None and _same_topology(self.topology, s):
            return SwarmState.restore(self.topology, s.node_state, s.src, s.dst, s.share, s.failed_at, s.step)
        return state_of(s)

    # ----- callbacks --------------------------------------------------------------------
    def _verified(self, topic: str, msg, decode, what: str):
        """(the decoded message, its envelope), or None after counting and logging why it was dropped."""
        try:
            envelope = self.auth.verify(topic, msg)
            obj = decode(msg)
        except auth.AuthError as exc:
            self.unauthenticated[exc.reason] += 1
            self.get_logger().warning(f"{what} dropped: {exc}", throttle_duration_sec=1.0)
            return None
        except codecs.DecodeError as exc:
            self._drop(f"malformed {what} dropped: {exc}")
            return None
        self.lost += envelope.lost if envelope is not None else 0
        return obj, envelope

    def _on_graph(self, msg) -> None:
        arrived = time.monotonic()
        received = self._verified(topics.GRAPH, msg, codecs.decode_graph, "graph snapshot")
        while (queued := self._take_queued_graph()) is not None:  # answer the newest graph there is (module docstring)
            newer = self._verified(topics.GRAPH, queued, codecs.decode_graph, "graph snapshot")
            if newer is not None:
                self.skipped += received is not None
                received = newer
        if received is None:
            return
        s, envelope = received
        run = envelope.run if envelope is not None else None
        if self._is_old(s, envelope):
            self.old_graphs += 1
            return
        if s.episode != self.episode or run != self.run or (self.last_step is not None and s.step < self.last_step):
            try:
                self._new_episode(s, envelope)
            except (ValueError, IndexError) as exc:
                self._drop(f"graph snapshot of episode {s.episode} step {s.step} dropped: {exc}")
                return
        elif s.step == self.last_step:
            self.duplicates += 1
            return
        self._unconfirmed = None  # a newer graph: the simulator read the answer before it (or moved on without it)
        if s.horizon and s.step >= s.horizon:  # the final state: no action is asked for
            self.last_step = s.step
            return
        deadline = self._deadline(s, arrived)
        try:
            state = self._state(s)
        except (ValueError, IndexError) as exc:
            self._drop(f"graph snapshot of episode {s.episode} step {s.step} dropped: {exc}")
            return
        start = time.perf_counter_ns()
        try:
            actions = choose_actions(self.policy, state, s.budget, deadline)
        except Exception as exc:
            actions = []
            self.errors += 1
            self.get_logger().error(f"{self.name} failed to choose at step {s.step}: {type(exc).__name__}: {exc}; no-op",
                                    throttle_duration_sec=1.0)  # fmt: skip
        latency = time.perf_counter_ns() - start
        if deadline is not None:
            self.cut_short += deadline.stopped
            self._choice_prior = deadline.next_prior()
        stamp = self.get_clock().now().nanoseconds
        self.last_step = s.step
        self.answered += 1
        output = self.policy.output(s.episode, s.step + 1, stamp) if self.teacher_pub is not None else None
        if output is not None:  # before the action, as the step protocol orders them
            self.teacher_pub.publish(self.auth.seal(topics.TEACHER, codecs.encode_teacher(output)))
        answer = codecs.encode_action(ActionList.of(s.episode, s.step + 1, stamp, actions, self.name, latency))
        self._answers_in_run += 1
        if self._answers_in_run == 1:
            self._unconfirmed = _SentAnswer(answer, s.episode, s.step + 1)
        self._publish(self.auth.seal(topics.ACTION, answer))

    def _deadline(self, s: GraphSnapshot, arrived: float) -> Deadline | None:
        """The time budget counted from the graph's stamp (the step's tick), or None without one."""
        if not self.time_budget:
            return None
        stamp_age = (self.get_clock().now().nanoseconds - s.stamp_ns) / 1e9
        if stamp_age > max(self.time_budget, 1.0):
            self.get_logger().warning(
                f"graph of step {s.step} stamped {stamp_age:.1f} s ago on this clock: lists are cut to their first "
                "choice (is the simulator's clock another host's? sync the clocks, or run without --time-budget)",
                throttle_duration_sec=10.0,
            )
        return step_deadline(self.time_budget, stamp_age, time.monotonic() - arrived, self._choice_prior)

    def _take_queued_graph(self):
        """The next graph already delivered to the subscription, or None (taken as the executor takes it)."""
        with self.graph_sub.handle:
            taken = self.graph_sub.handle.take_message(self.graph_sub.msg_type, self.graph_sub.raw)
        return None if taken is None else taken[0]

    def _is_old(self, s: GraphSnapshot, envelope: auth.Envelope | None) -> bool:
        """Whether a graph is older than what this node already answered (module docstring): of the
        current run, an earlier episode or step; of another run, signed before the current run's
        first graph. Unsigned graphs (--insecure) carry no run: there a step going back is a
        restarted simulator, answered."""
        if envelope is None or self.run is None:
            return False
        if envelope.run == self.run:
            return (s.episode, s.step) < (self.episode, -1 if self.last_step is None else self.last_step)
        return envelope.time_ns < self._run_since_ns

    def _on_failures(self, msg) -> None:
        received = self._verified(topics.FAILURES, msg, codecs.decode_failures, "failure batch")
        if received is None:
            return
        batch, _ = received
        self.failure_batches += 1
        self.failures_seen += len(batch.failures)
        causes = sorted({f.cause for f in batch.failures})
        self.get_logger().info(
            f"episode {batch.episode} step {batch.step}: {len(batch.failures)} node(s) failed ({', '.join(causes)})",
            throttle_duration_sec=0.5,
        )

    def _drop(self, text: str) -> None:
        self.malformed += 1
        self.get_logger().warning(text, throttle_duration_sec=1.0)

    # ----- publishing -------------------------------------------------------------------
    def _publish(self, msg) -> None:
        if self.action_pub.get_subscription_count() > 0:
            self._send(msg)
            return
        self._pending = (msg, time.monotonic())  # a newer action replaces an older one
        self._retry.reset()

    def _publish_pending(self) -> None:
        if self._pending is None:
            self._retry.cancel()
            return
        msg, since = self._pending
        if self.action_pub.get_subscription_count() > 0 or time.monotonic() - since > PUBLISH_WAIT_S:
            self._send(msg)
            self._pending = None
            self._retry.cancel()

    def _send(self, msg) -> None:
        self.action_pub.publish(msg)
        if self._unconfirmed is not None and self._unconfirmed.readers is None:
            self._unconfirmed.sent(self.action_pub.get_subscription_count())

    def _resend_unconfirmed(self) -> None:
        """The first answer to a run once more, newly signed, if no newer graph followed it within
        RESEND_AFTER_S and a reader matched since it was sent (module docstring)."""
        answer = self._unconfirmed
        if answer is None or answer.readers is None or time.monotonic() - answer.at < RESEND_AFTER_S:
            return
        if (readers := self.action_pub.get_subscription_count()) <= answer.readers:
            return
        answer.sent(readers)
        self.resent += 1
        self.get_logger().info(
            f"no graph after the answer for episode {answer.episode} step {answer.step} and {readers} reader(s) now "
            "matched on the action topic: sent again (a reader discovered late misses a volatile message)"
        )
        self.action_pub.publish(self.auth.seal(topics.ACTION, answer.encoded))

    def stats(self) -> str:
        refused = ", ".join(f"{n} {reason}" for reason, n in self.unauthenticated.items() if n) or "none"
        return (
            f"answered {self.answered} snapshot(s), {self.duplicates} duplicate(s) and {self.old_graphs} older one(s) ignored, "
            f"{self.skipped} skipped for a newer one, {self.malformed} malformed "
            f"message(s) dropped, {sum(self.unauthenticated.values())} unauthenticated message(s) dropped ({refused}), "
            f"{self.lost} message(s) lost, {self.failures_seen} failure(s) in {self.failure_batches} batch(es), "
            f"{self.errors} policy error(s), {self.resent} answer(s) resent"
            + (f", {self.cut_short} list(s) cut short by the time budget" if self.time_budget else "")
        )


# ----- command line -----------------------------------------------------------------------
class _SentAnswer:
    """An encoded answer (unsigned), and when and to how many matched readers it was last sent."""

    def __init__(self, encoded, episode: int, step: int):
        self.encoded, self.episode, self.step = encoded, episode, step
        self.readers: int | None = None  # not sent yet (waiting for a reader)
        self.at = 0.0

    def sent(self, readers: int) -> None:
        self.readers, self.at = readers, time.monotonic()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="A recovery policy as a ROS 2 node: answers every /aus/graph snapshot with one /aus/action, an ordered "
        "list of up to B actions (B, the action budget, is the simulator's: aus-sim --budget, carried by every snapshot).",
        epilog="--policy, --seed and --time-budget are also read-only ROS parameters (policy, seed, time_budget). Runs until Ctrl-C/SIGTERM. "
        "Exit status: 0 stopped, 2 bad settings.",
    )
    parser.add_argument(
        "--policy",
        default="greedy",
        metavar="NAME",
        help=f"policy name for make_policy: {', '.join(LIVE_POLICIES)}, or a checkpoint as student:PATH, teacher:PATH, "
        "cgppo:PATH, ... (ga is offline only) (default: greedy)",
    )
    parser.add_argument("--seed", type=int, default=0, metavar="S",
                        help="the first seed, as aus-sim's --seed: episode e's policy (RN's draws) and spec get seed S + e; give the simulator's to reproduce aus-eval (default: 0)")  # fmt: skip
    parser.add_argument(
        "--publish-distribution",
        action="store_true",
        help="with a learned policy: also publish its action distribution over the feasible pairs and its "
        "meta-path embeddings on /aus/teacher (joint heads: teacher, cgppo, egcn, wo-*; record them with aus-record to distil a student from a live run)",
    )
    parser.add_argument(
        "--time-budget",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="answer within this long of the step's stamp (when the simulator took it: its tick in real time; "
        "from the graph's arrival if that is later): a list of several actions (B > 1) stops growing once "
        "another choice would not fit, and is sent with the choices made (always the first); for aus-sim --mode "
        "realtime, a little under 1 / --rate (default: 0, no limit)",
    )
    add_torch_threads_argument(parser)
    add_auth_arguments(parser)
    add_executor_argument(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    own, full = split_argv(PROG, sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(own)
    try:  # before ROS starts: the name and a checkpoint's header (a -p policy:=... is checked by the node)
        check_live_policy(args.policy, load=False)
        limit_torch_threads(args.policy, args.torch_threads)
        if not 0 <= args.time_budget < 1e6:
            raise PolicyError(f"--time-budget must be a number of seconds >= 0 (0: none), got {args.time_budget}")
    except PolicyError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2

    def body(ros: Session) -> int:
        node = ros.add(
            PolicyNode(
                args.policy,
                args.seed,
                auth=ros.authenticator(),
                publish_distribution=args.publish_distribution,
                time_budget=args.time_budget,
            )  # fmt: skip
        )
        refuse_unknown_parameters(node)  # refused before serving: no statistics to print
        ros.on_close(lambda: print(f"{PROG}: {node.stats()}", file=sys.stderr))
        ros.spin()  # until Ctrl-C or SIGTERM
        return 0

    return run_command(PROG, args, full, body)


if __name__ == "__main__":
    sys.exit(main())
