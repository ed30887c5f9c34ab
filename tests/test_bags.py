"""Episode bags: write/read round trip, damaged bags, the recorder under signals, record -> replay -> same actions."""

import os
import shutil
import signal
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import TEST_KEY
from rclpy.duration import Duration
from rclpy.serialization import serialize_message
from ros_helpers import Proc, private_domain, replay_to_live_greedy, ros_env, ros_node, wait_until
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability
from rosbags.typesys import Stores, get_typestore

from aus_msgs_py import recorder as recorder_module
from aus_msgs_py.auth import Authenticator
from aus_msgs_py.bag import BagError, BagWarning, bag_qos, read_episodes, write_episode
from aus_msgs_py.messages import (
    ActionList,
    EpisodeSummary,
    Failure,
    FailureBatch,
    GraphSnapshot,
    StepMetrics,
    TeacherStep,
)
from aus_msgs_py.recorder import RecorderNode, record_qos
from aus_msgs_py.topics import ACTION, EPISODE, FAILURES, GRAPH, GRAPH_DEPTH, METRICS, TEACHER, TOPICS
from aus_policy.episode_log import from_bags
from aus_policy.registry import make_policy
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.snapshot import snapshot_of
from aus_sim.topology import generate

TOPIC_OF = {
    GraphSnapshot: GRAPH,
    ActionList: ACTION,
    StepMetrics: METRICS,
    FailureBatch: FAILURES,
    EpisodeSummary: EPISODE,
}


def core_episode(
    nodes=60, seed=3, scenario="MA", damage=0.5, episode=0, t0=1_700_000_000_000_000_000, dt=100_000_000, teacher=False
):
    """A Greedy episode from the core, as the step protocol publishes it (graph 0; [teacher step,] action, failures, metrics, graph; summary)."""
    topology = generate(nodes, seed)
    spec = EpisodeSpec(topology, scenario, damage, seed)
    run, policy = Episode(spec), make_policy("greedy")
    policy.reset(spec)
    out = [snapshot_of(run.state, episode, t0, spec.horizon)]
    while not run.done:
        t, action = run.t + 1, policy.act(run.state)
        if teacher:
            out.append(teacher_step(run, episode, t, t0 + t * dt - 1, action))
        out.append(ActionList.of(episode, t, t0 + t * dt, action, policy.name, 1000))
        report = run.step(action)
        if len(report.removed):
            failures = tuple(Failure(int(n), topology.names[n], f"attack {scenario}") for n in report.removed)
            out.append(FailureBatch(episode, t, t0 + t * dt + 1, failures))
        out.append(
            StepMetrics(episode, t, t0 + t * dt + 2, float(report.f), float(run.f0), float(run.resilience_so_far()))
        )
        out.append(snapshot_of(run.state, episode, t0 + t * dt + 3, spec.horizon))
    r, c = run.result(), run.counts
    out.append(
        EpisodeSummary(
            episode, scenario, damage, seed, r.R, r.R_auc, run.t, c.applied, c.rejected, 0, 0, {"policy": policy.name}
        )
    )
    return out


def teacher_step(run, episode, t, stamp_ns, action, k=3, d=16):
    """A teacher's output over the feasible pairs of run.state: half its mass on the action it sends."""
    pv, pu = (np.asarray(a, np.int32) for a in run.state.feasible_pairs())
    chosen = 0 if action is None else 1 + int(np.flatnonzero((pv == action[0]) & (pu == action[1]))[0])
    probs = np.ones(len(pv) + 1, np.float32)
    probs[chosen] = len(probs)
    embeddings = np.random.default_rng(t).normal(size=(k, d)).astype(np.float32)
    return TeacherStep(
        episode,
        t,
        stamp_ns,
        pv,
        pu,
        probs / probs.sum(),
        embeddings,
        t % k,
        float(np.float32(run.resilience_so_far())),
        "teacher",
    )


@pytest.fixture(scope="module")
def episode_messages():
    return core_episode()


@pytest.fixture(scope="module")
def episode_bag(tmp_path_factory, episode_messages):
    return write_episode(tmp_path_factory.mktemp("bags") / "episode_0000", episode_messages)


def of_type(messages, kind):
    return [m for m in messages if isinstance(m, kind)]


# ----- writer and reader --------------------------------------------------------------------
def test_round_trip_of_a_core_episode(episode_bag, episode_messages):
    [record] = read_episodes(episode_bag)
    assert record.complete and record.episode == 0
    assert record.graphs == of_type(episode_messages, GraphSnapshot) and len(record.graphs) == 51
    assert record.actions == of_type(episode_messages, ActionList) and len(record.actions) == 50
    assert record.failures == of_type(episode_messages, FailureBatch) and record.failures
    assert record.metrics == of_type(episode_messages, StepMetrics)
    assert record.summary == episode_messages[-1]
    assert record.teacher == []  # no teacher: a bag for pre-training and behaviour cloning
    assert record.messages() == episode_messages  # protocol order restored

    typestore = get_typestore(Stores.ROS2_JAZZY)  # any rosbag2 reader: rosbags' AnyReader, standard types
    with AnyReader([episode_bag], default_typestore=typestore) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles[0] for c in reader.connections}
        decoded = [TOPICS[c.topic].decode(reader.deserialize(raw, c.msgtype)) for c, _, raw in reader.messages()]
    assert qos[GRAPH].durability == QosDurability.TRANSIENT_LOCAL and qos[GRAPH].depth == GRAPH_DEPTH
    assert decoded == episode_messages


def test_round_trip_with_teacher_steps(tmp_path):
    messages = core_episode(nodes=40, seed=5, teacher=True)
    bag = write_episode(tmp_path / "teacher", messages)
    episodes = read_episodes(bag)
    [record] = episodes
    assert record.complete and episodes.malformed == 0
    assert record.teacher == of_type(messages, TeacherStep) and len(record.teacher) == len(record.actions) == 50
    assert [s.step for s in record.teacher] == [a.step for a in record.actions]
    assert any(len(s.pv) for s in record.teacher) and record.graphs == of_type(messages, GraphSnapshot)
    assert record.messages() == messages  # each teacher step right before its action
    write_episode(tmp_path / "again", record)  # an EpisodeRecord writes back in the same order
    assert read_episodes(tmp_path / "again")[0].messages() == messages

    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles[0] for c in reader.connections}
        decoded = [TOPICS[c.topic].decode(reader.deserialize(raw, c.msgtype)) for c, _, raw in reader.messages()]
    assert qos[TEACHER].depth == 100 and qos[TEACHER].durability == QosDurability.TRANSIENT_LOCAL
    assert decoded == messages


def test_bag_recorded_before_the_teacher_topic(episode_messages, tmp_path):
    """A bag with no /aus/teacher connection at all (as recorded before the topic existed) reads with teacher == []."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    typestore, kinds = (
        get_typestore(Stores.ROS2_JAZZY),
        {GraphSnapshot: GRAPH, ActionList: ACTION, StepMetrics: METRICS},
    )
    with Writer(tmp_path / "old", version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {
            t: writer.add_connection(
                t, TOPICS[t].type_name, typestore=typestore, offered_qos_profiles=[bag_qos(TOPICS[t].qos)]
            )
            for t in kinds.values()
        }
        for m in of_type(episode_messages, (GraphSnapshot, ActionList, StepMetrics)):
            writer.write(connections[kinds[type(m)]], m.stamp_ns, serialize_message(TOPICS[kinds[type(m)]].encode(m)))
    [record] = read_episodes(tmp_path / "old")
    assert (
        record.teacher == []
        and record.actions == of_type(episode_messages, ActionList)
        and record.graphs == of_type(episode_messages, GraphSnapshot)
    )


def test_cut_bag_is_recovered_or_refused(episode_bag, episode_messages, tmp_path):
    bag = shutil.copytree(episode_bag, tmp_path / "cut")
    mcap = bag / "episode_0000.mcap"
    os.truncate(mcap, mcap.stat().st_size // 2)
    with pytest.raises(
        BagError,
        match=r"episode_0000\.mcap: MCAP file truncated after (\d+) messages.*recovered \1 messages of 1 episode\(s\) \(last one incomplete\)",
    ):
        read_episodes(bag, strict=True)
    with pytest.warns(BagWarning, match="truncated"):
        episodes = read_episodes(bag)
    [record] = episodes
    assert episodes.damaged and record.damaged and not record.complete
    graphs = of_type(episode_messages, GraphSnapshot)
    assert 10 < len(record.graphs) < len(graphs) and record.graphs == graphs[: len(record.graphs)]


def test_garbage_and_missing_metadata(episode_bag, tmp_path):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(os.urandom(4096))
    with pytest.raises(BagError, match=r"garbage\.mcap: not an MCAP file.*recovered 0 messages"):
        read_episodes(garbage)
    bag = shutil.copytree(episode_bag, tmp_path / "unclosed")
    (bag / "metadata.yaml").unlink()
    with pytest.raises(BagError, match="missing metadata.yaml"):
        read_episodes(bag, strict=True)
    with pytest.warns(BagWarning, match="missing metadata.yaml"):
        [record] = read_episodes(bag)
    assert record.damaged and record.complete_data


def test_an_episode_missing_graphs_is_incomplete_and_says_which(episode_messages, tmp_path):
    steps = of_type(episode_messages, EpisodeSummary)[0].steps
    kept = [m for m in episode_messages if not (isinstance(m, GraphSnapshot) and (m.step == 7 or m.step > steps - 10))]
    [record] = read_episodes(write_episode(tmp_path / "gaps", kept))
    assert not record.complete and record.summary is not None
    assert record.gaps == f"no graph of step 7, {steps - 9}..{steps} (of 0..{steps})"
    [whole] = read_episodes(write_episode(tmp_path / "whole", episode_messages))
    assert whole.complete and whole.gaps is None
    [unfinished] = read_episodes(write_episode(tmp_path / "unfinished", episode_messages[:-1]))
    assert unfinished.gaps == "no summary" and not unfinished.complete


def test_a_directory_read_leaves_the_stragglers_bag_out_and_says_so(episode_messages, tmp_path):
    write_episode(tmp_path / "rec" / "episode_0000", episode_messages)
    write_episode(tmp_path / "rec" / "stragglers", episode_messages[-3:])  # late messages of a closed episode
    records = read_episodes(tmp_path / "rec")
    assert [r.source.parent.name for r in records] == ["episode_0000"] and records[0].complete
    assert records.left_out == [tmp_path / "rec" / "stragglers"] and not records.damaged
    [late] = read_episodes(tmp_path / "rec" / "stragglers")  # given by itself, it is read
    assert late.messages() == episode_messages[-3:]
    _, skipped = from_bags(tmp_path / "rec", lambda record: record)
    assert skipped == [
        f"{tmp_path / 'rec' / 'stragglers'}: messages of no open episode (aus-record's stragglers), not read"
    ]


def test_reading_a_bag_needs_no_rclpy(episode_bag, episode_messages):
    """aus_msgs_py.topics and .bag import, and a bag reads, in a process where importing rclpy fails."""
    code = (
        "import sys\n"
        "sys.modules['rclpy'] = None  # every import of rclpy (or rclpy.qos, ...) raises ImportError\n"
        "from aus_msgs_py.bag import read_episodes, read_messages\n"
        "from aus_msgs_py.topics import GRAPH, TOPICS\n"
        f"[record] = read_episodes({str(episode_bag)!r}, strict=True)\n"
        f"raw = read_messages({str(episode_bag)!r}, strict=True)\n"
        "print(len(record.messages()), record.complete, len(raw.messages), TOPICS[GRAPH].type_name)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    n = str(len(episode_messages))
    assert done.stdout.split() == [n, "True", n, "std_msgs/msg/UInt8MultiArray"]


def test_recorder_files_graphs_that_lag_several_episodes_behind(tmp_path):
    """Under load the large graphs lag behind the small messages: here each episode's last ten
    graphs arrive after the first messages of the three episodes that follow. Each still goes
    to its own episode's bag, and every bag reads back whole."""
    episodes = [core_episode(nodes=40, episode=k) for k in range(5)]
    late = [[m for m in e if isinstance(m, GraphSnapshot) and m.step > e[-1].steps - 10] for e in episodes]
    early = [[m for m in e if not any(m is g for g in lagging)] for e, lagging in zip(episodes, late)]
    order = []
    for k in range(len(episodes)):
        order += early[k]
        if k >= 3:
            order += late[k - 3]
    order += [m for lagging in late[-3:] for m in lagging]
    with ros_node(private_domain()) as (node, _):
        recorder = RecorderNode(
            tmp_path / "rec", auth=Authenticator(None), context=node.context
        )  # routing; authentication: test_auth.py
        try:
            for m in order:
                recorder._on_message(TOPIC_OF[type(m)], serialize_message(TOPICS[TOPIC_OF[type(m)]].encode(m)))
        finally:
            recorder.close()
            recorder.destroy_node()
    assert sorted(p.name for p in (tmp_path / "rec").iterdir()) == [
        f"episode_{k:04d}" for k in range(5)
    ]  # no stragglers
    records = read_episodes(tmp_path / "rec")
    assert [r.episode for r in records] == list(range(5)) and all(r.complete for r in records)
    assert [r.graphs for r in records] == [of_type(e, GraphSnapshot) for e in episodes]


def recorded(recorder: RecorderNode, message) -> None:
    """`message` as the recorder takes it from its topic (no DDS)."""
    topic = TOPIC_OF[type(message)]
    recorder._on_message(topic, serialize_message(TOPICS[topic].encode(message)))


@pytest.fixture
def offline_recorder(tmp_path, monkeypatch):
    """(a RecorderNode writing into tmp_path / "rec" and fed by `recorded`, its clock [seconds])."""
    clock = [100.0]
    monkeypatch.setattr(recorder_module, "time", SimpleNamespace(monotonic=lambda: clock[0]))
    with ros_node(private_domain()) as (node, _):
        recorder = RecorderNode(
            tmp_path / "rec", auth=Authenticator(None), context=node.context
        )  # authentication: test_auth.py
        try:
            yield recorder, clock
        finally:
            recorder.close()
            recorder.destroy_node()


def test_recorder_closes_a_finished_bag_once_its_messages_stop(episode_messages, offline_recorder, tmp_path):
    recorder, clock = offline_recorder
    *body, last_graph, summary = episode_messages
    for m in [*body, summary]:
        recorded(recorder, m)
    clock[0] += 0.9 * RecorderNode.GRACE_S
    recorder._close_finished()
    recorded(recorder, last_graph)  # after the summary: still its episode's
    clock[0] += 0.9 * RecorderNode.GRACE_S
    recorder._close_finished()
    assert recorder._open, "closed while its messages were still coming"
    clock[0] += 0.2 * RecorderNode.GRACE_S
    recorder._close_finished()
    assert not recorder._open
    recorder.close()
    [record] = read_episodes(tmp_path / "rec")
    assert record.complete and record.graphs == of_type(episode_messages, GraphSnapshot)


@pytest.mark.parametrize("matches", [True, False])
def test_a_finished_bag_waits_for_a_publisher_the_recorder_has_not_matched_yet(
    matches, episode_messages, offline_recorder, tmp_path, monkeypatch
):
    """A policy discovered late (its teacher topic not matched yet) still gets its history into
    the bag: a finished bag stays open until it matches, at most MATCH_WAIT_S after the summary."""
    recorder, clock = offline_recorder
    assert recorder.unmatched() == []  # nobody publishes on this private domain
    unmatched = [TEACHER]
    monkeypatch.setattr(recorder, "unmatched", lambda: unmatched)
    for m in episode_messages:
        recorded(recorder, m)
    clock[0] += 0.99 * RecorderNode.MATCH_WAIT_S
    recorder._close_finished()
    assert recorder._open, "closed while a publisher was still to match"
    if matches:
        unmatched.clear()
    else:
        clock[0] += 0.02 * RecorderNode.MATCH_WAIT_S
    recorder._close_finished()
    assert not recorder._open
    recorder.close()
    [record] = read_episodes(tmp_path / "rec")
    assert record.complete


# ----- live: recorder and replay ------------------------------------------------------------
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_recorder_keeps_every_acknowledged_message(sig, episode_messages, tmp_path):
    domain, out = private_domain(), tmp_path / "rec"
    recorder = Proc("aus-record", ["aus-record", "--out", str(out)], ros_env(domain, tmp_path), tmp_path)
    try:
        with ros_node(domain) as (node, executor):
            # the topics' QoS, with a writer history that keeps every message until it is acknowledged
            pubs = {
                t: node.create_publisher(TOPICS[t].msg_type, t, record_qos(TOPICS[t])) for t in (GRAPH, ACTION, METRICS)
            }
            wait_until(
                lambda: all(p.get_subscription_count() for p in pubs.values()),
                20,
                "the recorder's subscriptions",
                executor,
            )
            stream = [m for m in episode_messages if type(m) in (GraphSnapshot, ActionList, StepMetrics)]
            signer = Authenticator(TEST_KEY)
            for m in stream[:60]:
                pubs[TOPIC_OF[type(m)]].publish(signer.seal(TOPIC_OF[type(m)], TOPICS[TOPIC_OF[type(m)]].encode(m)))
            assert all(p.wait_for_all_acked(Duration(seconds=20)) for p in pubs.values())
            acked = [(TOPIC_OF[type(m)], m.step) for m in stream[:60]]
            recorder.popen.send_signal(sig)
            for m in stream[60:]:  # mid-stream: the recorder may or may not get these
                pubs[TOPIC_OF[type(m)]].publish(signer.seal(TOPIC_OF[type(m)], TOPICS[TOPIC_OF[type(m)]].encode(m)))
    finally:
        rc = recorder.stop(sig, 20)  # (the recorder takes a repeated signal like the first)
    assert rc == 0, recorder.output()
    assert "episode_NNNN" in recorder.stdout() and "1 bag(s)" in recorder.stdout()
    with AnyReader([out / "episode_0000"], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        recorded = [
            (c.topic, TOPICS[c.topic].decode(reader.deserialize(raw, c.msgtype)).step)
            for c, _, raw in reader.messages()
        ]
    assert set(acked) <= set(recorded), f"lost: {sorted(set(acked) - set(recorded))}"
    assert len(recorded) == len(set(recorded))


def test_replay_lockstep_to_a_live_policy_gives_the_same_actions(episode_bag, tmp_path):
    [record] = read_episodes(episode_bag)
    actions = replay_to_live_greedy(episode_bag, len(record.actions), tmp_path)
    expected = [(a.episode, a.step, a.v, a.u) for a in record.actions]
    got = [(a.episode, a.step, a.v, a.u) for a in actions]
    assert got == expected  # and no answer to the final graph, at the horizon
