"""QoS for late and lagging readers: the simulator's history of graphs, a policy that joins late
ignores the old ones, a recorder that starts late records from the first step or marks the episode incomplete."""

import time

import pytest

rclpy = pytest.importorskip("rclpy")

from conftest import TEST_KEY  # noqa: E402
from rclpy.qos import DurabilityPolicy  # noqa: E402
from ros_helpers import private_domain, ros_node, wait_until  # noqa: E402

from aus_msgs_py import codecs, topics  # noqa: E402
from aus_msgs_py.auth import Authenticator  # noqa: E402
from aus_policy.policy_node import RESEND_AFTER_S, PolicyNode  # noqa: E402
from aus_sim.snapshot import snapshot_of  # noqa: E402
from aus_sim.swarm import SwarmState  # noqa: E402
from aus_sim.topology import generate  # noqa: E402


def test_every_publisher_keeps_a_history_for_late_readers_and_live_nodes_take_only_what_is_new():
    for topic in topics.TOPICS.values():
        assert topic.qos.durability == DurabilityPolicy.TRANSIENT_LOCAL and topic.qos.depth >= topic.live_qos.depth, (
            topic.name
        )
    assert topics.TOPICS[topics.GRAPH].qos.depth == topics.GRAPH_DEPTH >= 2 * 51  # two episodes of the paper's horizon
    live = {name for name, t in topics.TOPICS.items() if t.live_qos.durability == DurabilityPolicy.TRANSIENT_LOCAL}
    assert (
        live == {topics.GRAPH, topics.EPISODE} and topics.TOPICS[topics.GRAPH].live_qos.depth == topics.GRAPH_DEPTH
    )  # a shallower reader stalls


def test_a_late_policy_answers_the_current_graph_and_ignores_older_ones(tmp_path):
    """Graphs of episodes 0 and 1 are published before the policy exists (the simulator's
    history); the policy joins, and never answers a graph older than one it answered. Later an
    old graph of the same run, and one of another run signed before this run began, are ignored;
    the current run's next graph is answered."""
    topology = generate(40, 5)
    state = SwarmState(topology)
    with ros_node(private_domain(), "history") as (node, executor):
        graph, action = topics.TOPICS[topics.GRAPH], topics.TOPICS[topics.ACTION]
        answers, run = [], Authenticator(TEST_KEY)
        node.create_subscription(
            action.msg_type, action.name, lambda m: answers.append(codecs.decode_action(m)), action.live_qos
        )
        pub = node.create_publisher(graph.msg_type, graph.name, graph.qos)
        for episode, step in [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]:
            state.t = step
            pub.publish(run.seal(graph.name, codecs.encode_graph(snapshot_of(state, episode, 1 + step))))
        policy = PolicyNode("mdn", 0, auth=Authenticator(TEST_KEY), context=node.context)
        executor.add_node(policy)
        try:
            wait_until(
                lambda: answers and answers[-1].episode == 1 and answers[-1].step == 3,
                20,
                "the answer to the current graph",
                executor,
            )
            for _ in range(20):
                executor.spin_once(timeout_sec=0.02)
            keys = [(a.episode, a.step) for a in answers]
            assert keys == sorted(set(keys)) and keys[-1] == (1, 3)  # nothing answered twice, nothing older after newer
            assert (
                policy.answered + policy.skipped + policy.old_graphs + policy.duplicates == 6
                and policy.answered == len(answers)
            )
            before, old = len(answers), policy.old_graphs
            state.t = 1
            pub.publish(run.seal(graph.name, codecs.encode_graph(snapshot_of(state, 0, 9))))  # an old graph of this run
            wait_until(
                lambda: policy.old_graphs == old + 1, 20, "the old graph of this run to be ignored", executor
            )  # (the policy reads the newest graph: one at a time)
            past = time.time_ns() - 30 * 10**9
            older_run = Authenticator(TEST_KEY, clock=lambda: past)  # a run that signed before this one began
            pub.publish(older_run.seal(graph.name, codecs.encode_graph(snapshot_of(state, 5, 9))))
            wait_until(lambda: policy.old_graphs == old + 2, 20, "the older run's graph to be ignored", executor)
            assert len(answers) == before, policy.stats()
            state.t = 3
            pub.publish(run.seal(graph.name, codecs.encode_graph(snapshot_of(state, 1, 9))))
            wait_until(lambda: len(answers) == before + 1, 20, "the answer to the current run's next graph", executor)
            assert (answers[-1].episode, answers[-1].step) == (1, 4)
        finally:
            executor.remove_node(policy)
            policy.destroy_node()


def test_the_first_answer_to_a_run_is_sent_again_to_a_reader_that_matched_after_it():
    """Discovery is not symmetric: the simulator's reader can be matched on its side while the
    policy's publisher knows only a recorder's, and the volatile answer to graph 0 never reaches
    it. A reader matched after that answer, with no newer graph since, gets it once more, signed
    anew; a reader that matches after a later answer does not (a newer graph showed the
    simulator reads the policy)."""
    state = SwarmState(generate(40, 5))
    with ros_node(private_domain(), "resend") as (node, executor):
        graph, action = topics.TOPICS[topics.GRAPH], topics.TOPICS[topics.ACTION]
        sim_auth = Authenticator(TEST_KEY)

        def reader():
            got, checker = [], Authenticator(TEST_KEY)  # one per reader: each sees every sequence number once
            node.create_subscription(
                action.msg_type, action.name, lambda m: got.append((checker.verify(action.name, m), m)), action.live_qos
            )
            return got

        recorder = reader()
        pub = node.create_publisher(graph.msg_type, graph.name, graph.qos)
        policy = PolicyNode("mdn", 0, auth=Authenticator(TEST_KEY), context=node.context)
        executor.add_node(policy)
        try:
            pub.publish(sim_auth.seal(graph.name, codecs.encode_graph(snapshot_of(state, 0, 1))))
            wait_until(lambda: recorder, 20, "the answer to graph 0", executor)
            sim = reader()  # discovered after the answer was sent
            wait_until(lambda: sim, 20, "the answer sent again", executor)
            first, again = (codecs.decode_action(m) for _, m in (recorder[0], sim[0]))
            assert (
                (again.episode, again.step, again.actions)
                == (first.episode, first.step, first.actions)
                == ((0, 1, first.actions))
            )
            assert policy.resent == 1 and sim[0][0].seq > recorder[0][0].seq  # signed anew: no replay
            state.t = 1
            pub.publish(sim_auth.seal(graph.name, codecs.encode_graph(snapshot_of(state, 0, 2))))
            wait_until(lambda: len(sim) == 2, 20, "the answer to graph 1", executor)
            late = reader()
            end = time.monotonic() + 3 * RESEND_AFTER_S
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
            assert not late and policy.resent == 1 and len(sim) == 2, policy.stats()
        finally:
            executor.remove_node(policy)
            policy.destroy_node()


def test_a_recorder_started_mid_episode_records_it_from_its_first_step(tmp_path):
    """aus-sim (real time, 1 Hz) and aus-policy run; aus-record starts once the episode is past
    step 4. The publishers' histories give it what it missed: the bag of that episode is
    complete from step 0, graphs, answers and applied actions, as are the next episodes'."""
    from ros_helpers import Proc, ros_env

    from aus_msgs_py.bag import read_episodes

    domain = private_domain()
    env = ros_env(domain, tmp_path)
    horizon = 15
    # 1 Hz: a recorder slow to start on busy cores, whose /aus/action matched the policy 2.7 s after the rest (topics
    # match one by one), got episode 0's answers after that bag had closed at 5 Hz (into stragglers, in a CI run)
    small = [
        "--nodes",
        "60",
        "--horizon",
        str(horizon),
        "--seed",
        "1000000",
        "--mode",
        "realtime",
        "--rate",
        "1",
        "--episodes",
        "3",
    ]
    procs = []
    try:
        procs.append(Proc("policy", ["aus-policy", "--policy", "mdn"], env, tmp_path))
        procs.append(sim := Proc("sim", ["aus-sim", *small], env, tmp_path))
        with ros_node(domain, "watcher") as (node, executor):
            graph = topics.TOPICS[topics.GRAPH]
            seen = []
            node.create_subscription(
                graph.msg_type, graph.name, lambda m: seen.append(codecs.decode_graph(m).step), graph.live_qos
            )
            wait_until(lambda: seen and seen[-1] >= 4, 60, "the episode to pass step 4", executor)
        procs.append(recorder := Proc("record", ["aus-record", "--out", str(tmp_path / "bags")], env, tmp_path))
        assert sim.wait(120) == 0, sim.stderr()
        wait_until(
            lambda: "closed" in recorder.stderr() and recorder.stderr().count("closed") >= 3,
            20,
            "the recorder to close every bag",
        )
        started_at = seen[-1]
    finally:
        for proc in procs:
            proc.stop()
    rows = sim.summaries()
    records = read_episodes(tmp_path / "bags")
    assert [r.episode for r in records] == [0, 1, 2] and started_at >= 4, recorder.stderr()
    for record, row in zip(records, rows):
        assert record.complete, record.gaps
        assert [g.step for g in record.graphs] == list(range(horizon + 1)) and [a.step for a in record.applied] == list(
            range(1, horizon + 1)
        )
        assert {a.step for a in record.actions} == set(range(1, horizon + 1)) and record.summary.R == row["R"]


def test_a_recorder_that_missed_the_start_of_an_episode_marks_it_incomplete(tmp_path):
    """Beyond the publishers' histories (a recorder started more than GRAPH_DEPTH graphs late) the
    first steps are gone: the bag holds the episode from where its messages arrived, and reads as
    not complete, saying what it lacks."""
    from rclpy.serialization import serialize_message
    from test_applied import episode_with_two_answers

    from aus_msgs_py.bag import _topic_of, read_episodes
    from aus_msgs_py.recorder import RecorderNode

    late = [m for m in episode_with_two_answers() if getattr(m, "step", 99) >= 4]
    with ros_node(private_domain()) as (node, _):
        rec = RecorderNode(tmp_path / "rec", auth=Authenticator(None), context=node.context)
        try:
            for m in late:
                topic = _topic_of(m)
                rec._on_message(topic, serialize_message(topics.TOPICS[topic].encode(m)))
        finally:
            rec.close()
            rec.destroy_node()
    [record] = read_episodes(tmp_path / "rec")
    assert not record.complete and record.summary is not None and min(g.step for g in record.graphs) == 4
    assert record.gaps == "no graph of step 0..3 (of 0..12); no applied actions of step 1..3 (of 1..12)"


@pytest.mark.parametrize("transport", ["default", "UDPv4"])
def test_a_stopped_recorder_slows_the_lockstep_simulator_down_and_misses_no_graph(transport, tmp_path):
    """aus-record is matched, then stopped (SIGSTOP) before the policy starts an episode of 600
    lockstep steps, far more than the simulator's graph history: the simulator publishes
    GRAPH_ACK_EVERY graphs, then waits for the recorder's acknowledgements; once the recorder
    continues, so does the episode, and its bag holds every graph, answer and applied action.
    Over UDP alone (no shared memory) what the stopped recorder missed comes from the history."""
    import os
    import signal

    from ros_helpers import Proc, ros_env

    from aus_msgs_py.bag import read_episodes
    from aus_sim.sim_node import GRAPH_ACK_EVERY

    domain, horizon = private_domain(), 600
    env = ros_env(domain, tmp_path)
    if transport != "default":
        env["FASTDDS_BUILTIN_TRANSPORTS"] = transport
    procs = []
    try:
        procs.append(recorder := Proc("record", ["aus-record", "--out", str(tmp_path / "bags")], env, tmp_path))
        procs.append(sim := Proc("sim", ["aus-sim", "--nodes", "60", "--horizon", str(horizon), "--episodes", "1",
                                         "--graph-ack-timeout", "60"], env, tmp_path))  # fmt: skip
        with ros_node(domain, "watcher") as (node, executor):
            graph = topics.TOPICS[topics.GRAPH]
            seen = [-1]
            node.create_subscription(
                graph.msg_type, graph.name, lambda m: seen.append(codecs.decode_graph(m).step), graph.live_qos
            )
            action = topics.TOPICS[topics.ACTION]
            node.create_publisher(action.msg_type, action.name, action.qos)  # matched: the simulator publishes graph 0
            wait_until(lambda: "recording into" in recorder.stderr(), 60, "the recorder's bag of graph 0", executor)
            os.kill(recorder.popen.pid, signal.SIGSTOP)
            try:
                procs.append(Proc("policy", ["aus-policy", "--policy", "greedy"], env, tmp_path))
                wait_until(lambda: max(seen) >= GRAPH_ACK_EVERY - 1, 60, "the episode's first graphs", executor)
                time.sleep(1.0)  # the stimulus: the recorder takes nothing while the simulator could run on
                for _ in range(20):
                    executor.spin_once(timeout_sec=0.05)
                reached = max(seen)
            finally:
                os.kill(recorder.popen.pid, signal.SIGCONT)
        assert sim.wait(120) == 0, sim.stderr()
        wait_until(lambda: "closed" in recorder.stderr(), 30, "the recorder to close the bag")
    finally:
        for proc in procs:
            proc.stop()
    assert reached == GRAPH_ACK_EVERY - 1, reached  # graphs 0..50 published, the next one waits
    assert "for the readers of /aus/graph to catch up" in sim.stderr(), sim.stderr()
    [row] = sim.summaries()
    [record] = read_episodes(tmp_path / "bags")
    assert record.complete, record.gaps
    assert [g.step for g in record.graphs] == list(range(horizon + 1))
    assert [a.step for a in record.applied] == list(range(1, horizon + 1)) and record.summary.R == row["R"]
