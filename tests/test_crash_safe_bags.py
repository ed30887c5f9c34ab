"""Issue 17, part 1: crash-safe recording, and the recorder against absurd messages (part 4).

- The bag writer flushes (the chunk in progress, the MCAP end records after it, fsync,
  metadata.yaml) at most FLUSH_S after a write and when asked; between flushes nothing
  reaches the file, after one every reader reads it: rosbags' AnyReader, the mcap reader
  and read_episodes (as unclosed, not damaged). A failed write leaves the file as it was.
- Every prefix of a bag reads without an exception, as whole episodes and at most one
  incomplete one.
- The recorder flushes a bag when its episode's summary arrives, files messages of absurd
  ids in stragglers (counted), names no file after a message, and survives errors writing.
- Live: aus-record SIGKILLed mid-episode keeps the finished episode complete and the open
  one readable and incomplete with every message acknowledged a second before the kill;
  aus-record, aus-run and aus-policy count 300-digit episode ids instead of dying.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import threading
import time
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import TEST_KEY
from mcap.reader import make_reader
from rclpy.duration import Duration
from rclpy.serialization import serialize_message
from ros_helpers import Proc, private_domain, ros_env, ros_node, wait_until
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from ruamel.yaml import YAML

from aus_msgs_py import bag, codecs
from aus_msgs_py.auth import Authenticator
from aus_msgs_py.bag import BagWarning, BagWriter, read_episodes, read_messages, write_episode
from aus_msgs_py.messages import ActionList, EpisodeSummary, Failure, FailureBatch, GraphSnapshot, StepMetrics
from aus_msgs_py.recorder import RecorderNode, bag_name, record_qos
from aus_msgs_py.topics import ACTION, EPISODE, FAILURES, GRAPH, METRICS, TOPICS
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
JAZZY = get_typestore(Stores.ROS2_JAZZY)
SIGNER = Authenticator(TEST_KEY)  # what this test process publishes to live nodes is signed, as a node's is


def episode_stream(episode=0, nodes=30, seed=4, horizon=12, t0=1_700_000_000_000_000_000, dt=10_000_000):
    """A Greedy episode from the core in step-protocol order (graph 0; action, failures, metrics, graph; summary)."""
    spec = EpisodeSpec(generate(nodes, seed), "MA", 0.5, seed, horizon)
    run, policy = Episode(spec), make_policy("greedy")
    policy.reset(spec)
    out = [snapshot_of(run.state, episode, t0, horizon)]
    while not run.done:
        t, act = run.t + 1, policy.act(run.state)
        out.append(ActionList.of(episode, t, t0 + t * dt, act, "greedy", 1000))
        report = run.step(act)
        if len(report.removed):
            out.append(
                FailureBatch(
                    episode,
                    t,
                    t0 + t * dt + 1,
                    tuple(Failure(int(n), spec.topology.names[n], "attack MA") for n in report.removed),
                )
            )
        out.append(
            StepMetrics(episode, t, t0 + t * dt + 2, float(report.f), float(run.f0), float(run.resilience_so_far()))
        )
        out.append(snapshot_of(run.state, episode, t0 + t * dt + 3, horizon))
    r, c = run.result(), run.counts
    out.append(
        EpisodeSummary(episode, "MA", 0.5, seed, r.R, r.R_auc, run.t, c.applied, c.rejected, 0, 0, {"policy": "greedy"})
    )
    return out


def cdr(m) -> tuple[str, bytes]:
    topic = TOPIC_OF[type(m)]
    return topic, serialize_message(TOPICS[topic].encode(m))


def readers(bag_dir: Path) -> dict:
    """What each reader makes of a bag directory: message counts (AnyReader, mcap) and read_episodes' records."""
    with AnyReader([bag_dir], default_typestore=JAZZY) as reader:
        anyreader = sum(1 for _ in reader.messages())
    [file] = bag_dir.glob("*.mcap")
    with open(file, "rb") as stream:
        mcap = sum(1 for _ in make_reader(stream).iter_messages())
    return {"anyreader": anyreader, "mcap": mcap, "episodes": read_episodes(bag_dir, strict=True)}


def snapshot_dir(bag_dir: Path, into: Path) -> Path:
    """A copy of a bag as it is on disk now (what a SIGKILL at this moment would leave)."""
    return Path(shutil.copytree(bag_dir, into))


def yaml_of(path: Path):
    return YAML(typ="safe").load(path.read_text())


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


# ----- the writer ---------------------------------------------------------------------------
def test_an_open_bag_is_a_valid_bag_from_the_start(tmp_path):
    writer = BagWriter(tmp_path / "episode_0000", clock=Clock()).open()
    try:
        got = readers(snapshot_dir(writer.path, tmp_path / "at_open"))
        assert got["anyreader"] == got["mcap"] == 0 and list(got["episodes"]) == []
        assert got["episodes"].unclosed == [tmp_path / "at_open" / "episode_0000.mcap"] and not got["episodes"].warnings
        meta = yaml_of(writer.path / "metadata.yaml")["rosbag2_bagfile_information"]
        assert meta["relative_file_paths"] == ["episode_0000.mcap"] and len(meta["topics_with_message_count"]) == len(
            TOPICS
        )
    finally:
        writer.close()


def test_messages_reach_the_file_at_the_flush_not_before(tmp_path):
    clock, stream = Clock(), episode_stream()
    writer = BagWriter(tmp_path / "episode_0000", clock=clock).open()
    try:
        first, rest = stream[:20], stream[20:-1]
        for m in first:
            writer.write(*cdr(m), m.stamp_ns)
        assert (
            writer.unflushed and readers(snapshot_dir(writer.path, tmp_path / "before"))["mcap"] == 0
        )  # in memory only
        clock.now += bag.FLUSH_S * 0.99
        assert not writer.flush_due()
        clock.now += bag.FLUSH_S * 0.02
        assert writer.flush_due() and not writer.unflushed and writer.flushes == 1
        got = readers(snapshot_dir(writer.path, tmp_path / "flushed"))
        assert got["anyreader"] == got["mcap"] == 20
        [record] = got["episodes"]
        assert (
            record.unclosed
            and not record.damaged
            and not record.complete
            and record.graphs == [m for m in first if isinstance(m, GraphSnapshot)]
        )
        count = lambda: yaml_of(writer.path / "metadata.yaml")["rosbag2_bagfile_information"]["message_count"]  # noqa: E731
        assert count() == 0  # its counts are updated every METADATA_S only (or when asked)
        for m in rest[:-1]:  # written later than FLUSH_S after the first unflushed one: write flushes by itself
            writer.write(*cdr(m), m.stamp_ns)
            clock.now += bag.FLUSH_S / 4
        assert writer.flushes > 1
        clock.now += bag.METADATA_S
        writer.write(*cdr(rest[-1]), rest[-1].stamp_ns)
        writer.flush()
        assert count() == writer.count == len(stream) - 1  # METADATA_S passed: all written so far
        writer.write(*cdr(stream[-1]), stream[-2].stamp_ns)
        writer.flush(metadata=True)  # asked (the recorder does at a summary)
        assert count() == len(stream)
        [record] = readers(snapshot_dir(writer.path, tmp_path / "ended"))["episodes"]
        assert record.complete and record.unclosed and record.messages() == stream
    finally:
        writer.close()
    got = readers(writer.path)
    [record] = got["episodes"]
    assert record.complete and not record.unclosed and got["anyreader"] == got["mcap"] == len(stream)
    with open(writer.mcap_path, "rb") as file:
        assert make_reader(file).get_summary().statistics.message_count == len(stream)  # closed: a summary section
    meta = yaml_of(writer.path / "metadata.yaml")["rosbag2_bagfile_information"]
    assert meta["message_count"] == len(stream) and (writer.path / "metadata.yaml").read_text().startswith(
        "rosbag2_bagfile_information:\n  version: 9\n"
    )
    with open(writer.mcap_path, "rb") as file:  # the copy rosbag2 keeps in the MCAP file
        [record] = make_reader(file).iter_metadata()
    assert record.name == "rosbag2" and YAML(typ="safe").load(record.metadata["serialized_metadata"]) == meta


def test_a_flush_is_synced_to_disk_in_the_background(tmp_path, monkeypatch):
    synced, real, release = [], os.fdatasync, threading.Event()

    def slow_sync(fd):
        release.wait(10)  # a slow disk: the writer does not wait for it
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(bag.os, "fdatasync", slow_sync)
    writer = BagWriter(tmp_path / "b", clock=Clock()).open()
    m = episode_stream()[0]
    writer.write(*cdr(m), m.stamp_ns)
    writer.flush()
    assert (
        not writer.wait_synced(0.2) and readers(snapshot_dir(writer.path, tmp_path / "unsynced"))["mcap"] == 1
    )  # written, not yet synced
    release.set()
    assert writer.wait_synced(10) and set(synced) == {str(writer.mcap_path)}  # (the header's, at open, and the flush's)
    before = len(synced)
    writer.close()
    assert len(synced) == before + 1  # the final commit syncs before close returns


def test_a_failed_background_sync_is_raised_by_the_next_flush(tmp_path, monkeypatch):
    writer = BagWriter(tmp_path / "b", clock=Clock()).open()
    assert writer.wait_synced()
    monkeypatch.setattr(bag.os, "fdatasync", lambda fd: (_ for _ in ()).throw(OSError(errno.EIO, "Input/output error")))
    stream = episode_stream()
    writer.write(*cdr(stream[0]), 1)
    writer.flush()  # written; its sync fails in the background
    writer.wait_synced()
    writer.write(*cdr(stream[1]), 2)
    with pytest.raises(OSError, match="Input/output error"):
        writer.flush()
    monkeypatch.undo()
    writer.flush()
    writer.close()
    assert len(read_episodes(writer.path)[0].messages()) == 2


def test_a_failed_write_leaves_the_file_as_the_last_flush_did(tmp_path, monkeypatch):
    """A full disk in the middle of a flush: the writer puts the end records back, the bag
    reads as before, and the messages go out at the next flush."""
    clock, stream = Clock(), episode_stream()
    writer = BagWriter(tmp_path / "b", clock=clock).open()
    for m in stream[:10]:
        writer.write(*cdr(m), m.stamp_ns)
    writer.flush()
    real, failed = os.pwritev, []

    def half_then_full(fd, buffers, offset):
        if failed:  # the writer's repair (the end records back) goes through
            return real(fd, buffers, offset)
        failed.append(real(fd, [bytes(buffers[0])[: len(buffers[0]) // 2]], offset))
        raise OSError(errno.ENOSPC, "No space left on device")

    for m in stream[10:30]:
        writer.write(*cdr(m), m.stamp_ns)
    monkeypatch.setattr(bag.os, "pwritev", half_then_full)
    with pytest.raises(OSError, match="No space left"):
        writer.flush()
    assert writer.unflushed
    got = readers(snapshot_dir(writer.path, tmp_path / "full"))
    assert got["anyreader"] == got["mcap"] == 10 and not got["episodes"][0].damaged
    monkeypatch.setattr(bag.os, "pwritev", real)
    writer.flush()
    assert readers(snapshot_dir(writer.path, tmp_path / "again"))["mcap"] == 30
    writer.close()
    assert read_episodes(writer.path)[0].messages() == stream[:30]


def test_a_bag_that_cannot_be_created_leaves_nothing_behind(tmp_path, monkeypatch):
    monkeypatch.setattr(
        bag, "_FlushedFile", lambda *a: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space left on device"))
    )
    with pytest.raises(OSError):
        BagWriter(tmp_path / "b").open()
    assert not (tmp_path / "b").exists()


def test_old_bags_written_by_rosbags_still_read(tmp_path):
    """The bags recorded before this writer (rosbags' Writer): the schema 1 fixture, and one written now."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    [old] = read_episodes(Path(__file__).parent / "fixtures" / "schema1_greedy_60", strict=True)
    assert old.complete and not old.unclosed
    stream = episode_stream()
    with Writer(tmp_path / "rosbags", version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {t.name: writer.add_connection(t.name, t.type_name, typestore=JAZZY) for t in TOPICS.values()}
        for m in stream:
            topic, data = cdr(m)
            writer.write(connections[topic], m.stamp_ns if hasattr(m, "stamp_ns") else 0, data)
    [record] = read_episodes(tmp_path / "rosbags", strict=True)
    assert record.complete and not record.unclosed and record.messages() == stream


# ----- cut bags -----------------------------------------------------------------------------
def records_of(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of the top-level records of an MCAP file (after the magic, up to the footer)."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        opcode, length = data[pos], int.from_bytes(data[pos + 1 : pos + 9], "little")
        out.append((pos, opcode, 9 + length))
        if opcode == 0x02:
            break
        pos += 9 + length
    return out


def test_every_prefix_of_a_bag_reads_as_whole_episodes_and_at_most_one_cut_one(tmp_path):
    """Three episodes in one file, flushed into many chunks; the file cut at every record
    boundary, one byte either side, inside the magic and at 60 random offsets."""
    clock, episodes = Clock(), [episode_stream(episode=k, seed=4 + k) for k in range(3)]
    path = tmp_path / "three"
    with BagWriter(path, clock=clock) as writer:
        for stream in episodes:
            for m in stream:
                writer.write(*cdr(m), getattr(m, "stamp_ns", 0) or stream[-2].stamp_ns)
                clock.now += 0.07  # a flush every eight messages or so
    assert writer.flushes > 10
    data = writer.mcap_path.read_bytes()
    boundaries = [at for at, _, _ in records_of(data)]
    rng = np.random.default_rng(0)
    offsets = sorted(
        {0, 1, 7, len(data)}
        | {b + d for b in boundaries for d in (-1, 0, 1)}
        | set(rng.integers(8, len(data), 60).tolist())
    )
    cut, previous = tmp_path / "cut.mcap", -1
    for offset in offsets:
        cut.write_bytes(data[:offset])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", BagWarning)
            records = read_episodes(cut)  # never an exception
            raw = read_messages(cut)  # (aus-replay's reader) neither
        assert len(raw.messages) == sum(len(r.messages()) for r in records), offset
        total = sum(len(r.messages()) for r in records)
        assert total >= previous, f"fewer messages at byte {offset}"
        previous = total
        whole, last = records[:-1], records[-1:]
        for record in whole:
            assert record.complete and record.messages() == episodes[record.episode], offset
        for record in last:
            original = episodes[record.episode]
            assert (
                record.messages() == original[: len(record.messages())]
                if record.summary is None
                else record.messages() == original
            ), offset
            assert record.damaged == (not record.complete_data) or not records.warnings, offset
        assert [r.episode for r in records] == list(range(len(records))), offset
    assert previous == sum(len(e) for e in episodes)


def test_a_cut_chunk_is_read_up_to_its_last_whole_message(tmp_path):
    stream = episode_stream()
    path = write_episode(tmp_path / "one", stream)  # one chunk
    data = (path / "one.mcap").read_bytes()
    [(chunk, length)] = [(at, n) for at, opcode, n in records_of(data) if opcode == 0x06]
    (tmp_path / "cut.mcap").write_bytes(data[: chunk + length // 2])
    with pytest.warns(
        BagWarning,
        match=r"MCAP file truncated after (\d+) messages \(the record at byte \d+ runs past the end\); recovered \1 messages of 1 episode\(s\) \(last one incomplete\)",
    ):
        [record] = read_episodes(tmp_path / "cut.mcap")
    assert (
        record.damaged
        and 10 < len(record.messages()) < len(stream)
        and record.messages() == stream[: len(record.messages())]
    )
    (tmp_path / "garbage.mcap").write_bytes(os.urandom(1000))
    with pytest.raises(bag.BagError, match="not an MCAP file"):
        read_episodes(tmp_path / "garbage.mcap")  # garbage is still refused
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.warns(BagWarning, match="truncated after 0 messages"):
        assert (
            list(read_episodes(tmp_path / "empty.mcap")) == [] and read_messages(tmp_path / "empty.mcap").messages == []
        )


# ----- the recorder (in process) ------------------------------------------------------------
@pytest.fixture
def recorder(tmp_path):
    with ros_node(private_domain()) as (node, _):
        rec = RecorderNode(
            tmp_path / "rec", auth=Authenticator(None), context=node.context
        )  # routing here; authentication: test_auth.py
        try:
            yield rec
        finally:
            rec.close()
            rec.destroy_node()


def deliver(rec, messages):
    for m in messages:
        rec._on_message(*cdr(m))


def test_the_recorder_flushes_a_bag_when_its_summary_arrives(recorder, tmp_path, monkeypatch):
    clock = Clock()
    monkeypatch.setattr(bag, "time", SimpleNamespace(monotonic=clock))  # the bags' clock
    stream = episode_stream()
    deliver(recorder, stream[:-1])
    assert (
        readers(snapshot_dir(tmp_path / "rec" / "episode_0000", tmp_path / "open"))["mcap"] == 0
    )  # nothing due yet (a frozen clock)
    clock.now += bag.FLUSH_S
    recorder._tick()
    [record] = readers(snapshot_dir(tmp_path / "rec" / "episode_0000", tmp_path / "ticked"))["episodes"]
    assert record.unclosed and not record.complete and len(record.messages()) == len(stream) - 1
    deliver(recorder, stream[-1:])  # the summary: flushed at once, no tick needed
    [record] = readers(snapshot_dir(tmp_path / "rec" / "episode_0000", tmp_path / "ended"))["episodes"]
    assert record.complete and record.unclosed and record.messages() == stream


def test_300_digit_episode_ids_are_counted_and_kept_in_stragglers(recorder, tmp_path):
    stream = episode_stream()
    absurd = [
        FailureBatch(10**300, 3, 5, (Failure(1, "S1", "attack MA"),)),
        ActionList(10**300, 3, 5, (1,), (2,), "rogue", 0),
    ]
    deliver(
        recorder, stream[:5] + absurd + stream[5:]
    )  # today: OSError [Errno 36] File name too long, out of the callback
    recorder.close()
    assert recorder.malformed == 2 and recorder.dropped == 0 and "2 malformed (in stragglers)" in recorder.stats()
    assert sorted(p.name for p in (tmp_path / "rec").iterdir()) == ["episode_0000", "stragglers"]
    [record] = read_episodes(tmp_path / "rec")
    assert record.complete and record.messages() == stream
    kept = read_messages(tmp_path / "rec" / "stragglers").messages
    assert [m.topic for m in kept] == [FAILURES, ACTION]


def test_no_file_is_named_after_an_id_the_codecs_would_not_pass(recorder, tmp_path, monkeypatch):
    """Even if an absurd id got past the codecs, it names no bag: its messages go to stragglers."""
    real = recorder._decoded
    monkeypatch.setattr(
        recorder,
        "_decoded",
        lambda topic, data: FailureBatch(10**300, 1, 2) if topic == FAILURES else real(topic, data),
    )
    assert [bag_name(x) for x in (0, 3, codecs.MAX_EPISODE, codecs.MAX_EPISODE + 1, -1, 10**300, True, "3")] == \
        ["episode_0000", "episode_0003", "episode_2147483647", None, None, None, None, None]  # fmt: skip
    deliver(recorder, [FailureBatch(0, 1, 2, (Failure(1, "S1", "x"),))])
    assert [p.name for p in (tmp_path / "rec").iterdir()] == ["stragglers"] and recorder.dropped == 0


def test_log_times_never_decrease_in_a_bag(recorder, tmp_path, monkeypatch):
    """A clock stepped back would leave an unclosed bag (no index) that AnyReader refuses."""
    times = iter([5_000, 4_000, 6_000, 1_000, 7_000] + [8_000] * 100)
    monkeypatch.setattr(
        recorder, "get_clock", lambda: SimpleNamespace(now=lambda: SimpleNamespace(nanoseconds=next(times)))
    )
    stream = episode_stream()
    deliver(recorder, stream[:5])
    recorder._flush(recorder._open[0].writer, now=True)
    with AnyReader([tmp_path / "rec" / "episode_0000"], default_typestore=JAZZY) as reader:
        assert [t for _, t, _ in reader.messages()] == [5_000, 5_000, 6_000, 6_000, 7_000]


def test_a_bag_that_cannot_be_created_costs_that_bag_only(recorder, tmp_path, monkeypatch):
    real = bag.BagWriter.open

    def refuse_episodes(self):
        if self.path.name.startswith("episode"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self)

    monkeypatch.setattr(bag.BagWriter, "open", refuse_episodes)
    stream = episode_stream()
    deliver(recorder, stream)  # no exception: every message goes to stragglers
    assert recorder.write_errors > 0 and recorder.dropped == 0
    recorder.close()
    assert len(read_messages(tmp_path / "rec" / "stragglers").messages) == len(stream)


# ----- live: aus-record killed, and absurd messages to every node ------------------------------
def publishers(node):
    """A publisher per topic with the topic's QoS and a history that keeps every message until acknowledged."""
    return {
        t: node.create_publisher(TOPICS[t].msg_type, t, record_qos(TOPICS[t]))
        for t in (GRAPH, ACTION, METRICS, FAILURES, EPISODE)
    }


def publish(pubs, messages):
    for m in messages:
        topic = TOPIC_OF[type(m)]
        pubs[topic].publish(SIGNER.seal(topic, TOPICS[topic].encode(m)))


def all_acked(pubs):
    assert all(p.wait_for_all_acked(Duration(seconds=20)) for p in pubs.values())


def publish_episode(pubs, stream, bag_dir: Path, executor, until: int | None = None):
    """Graph 0 first, and the rest once the recorder has opened the episode's bag: DDS does not
    order topics, and a summary that overtook graph 0 would be a straggler (no bag open for it)."""
    publish(pubs, stream[:1])
    wait_until(bag_dir.exists, 20, f"the recorder to open {bag_dir.name}", executor)
    publish(pubs, stream[1:until])


def test_a_killed_recorder_keeps_the_ended_episode_whole_and_the_open_one_readable(tmp_path):
    domain, out = private_domain(), tmp_path / "rec"
    ended, open_ = episode_stream(episode=0), episode_stream(episode=1, seed=5)
    half = len(open_) // 2
    recorder = Proc("aus-record", ["aus-record", "--out", str(out)], ros_env(domain, tmp_path), tmp_path)
    try:
        with ros_node(domain) as (node, executor):
            pubs = publishers(node)
            wait_until(
                lambda: all(p.get_subscription_count() for p in pubs.values()),
                30,
                "the recorder's subscriptions",
                executor,
            )
            publish_episode(pubs, ended, out / "episode_0000", executor)
            publish_episode(pubs, open_, out / "episode_0001", executor, until=half)
            all_acked(pubs)
            acked_at = time.monotonic()
            time.sleep(
                max(0.0, acked_at + 1.0 - time.monotonic())
            )  # the property: what arrived 1 s before the kill is kept
            publish(pubs, open_[half:-1])  # the recorder may or may not get these
            recorder.popen.send_signal(signal.SIGKILL)
            assert recorder.wait(10) == -signal.SIGKILL
    finally:
        recorder.stop(signal.SIGKILL)
    assert sorted(p.name for p in out.iterdir()) == ["episode_0000", "episode_0001"]
    [first] = readers(out / "episode_0000")["episodes"]
    assert first.complete and not first.damaged and first.messages() == ended
    got = readers(out / "episode_0001")  # AnyReader, the mcap reader and read_episodes(strict=True) all read it
    [second] = got["episodes"]
    assert second.unclosed and not second.damaged and not second.complete and second.gaps == "no summary"
    assert second.messages()[:half] == open_[:half], "lost messages acknowledged a second before the kill"
    assert got["anyreader"] == got["mcap"] == len(second.messages())


def absurd_messages():
    return [codecs.encode_failures(FailureBatch(10**300, 3, 5, (Failure(1, "S1", "attack MA"),))),
            codecs.encode_action(ActionList(10**300, 3, 5, (1,), (2,), "rogue", 0))]  # fmt: skip


def test_aus_record_counts_300_digit_episode_ids(tmp_path):
    domain, out = private_domain(), tmp_path / "rec"
    stream = episode_stream()
    recorder = Proc("aus-record", ["aus-record", "--out", str(out)], ros_env(domain, tmp_path), tmp_path)
    try:
        with ros_node(domain) as (node, executor):
            pubs = publishers(node)
            wait_until(
                lambda: all(p.get_subscription_count() for p in pubs.values()),
                30,
                "the recorder's subscriptions",
                executor,
            )
            failures, action = absurd_messages()
            pubs[FAILURES].publish(SIGNER.seal(FAILURES, failures))
            pubs[ACTION].publish(SIGNER.seal(ACTION, action))
            publish_episode(pubs, stream, out / "episode_0000", executor)
            all_acked(pubs)
            wait_until(
                lambda: "out of range" in recorder.stderr() or not recorder.running(),
                20,
                "the recorder's warning",
                executor,
            )
    finally:
        rc = recorder.stop(signal.SIGINT, 20)
    assert rc == 0, recorder.output()
    assert "2 malformed (in stragglers)" in recorder.stdout() and "out of range" in recorder.stderr(), recorder.output()
    [record] = [
        r for r in read_episodes(out) if r.episode == 0
    ]  # (another test run drawing the same domain may add its own)
    assert record.complete and record.messages() == stream


def test_aus_run_with_record_counts_300_digit_ids(tmp_path):
    """The message that took aus-run --record down (and the simulator and policy with it):
    every node of it counts the message; the episode completes and its bag is whole."""
    domain, out = private_domain(), tmp_path / "rec"
    with ros_node(domain) as (node, executor):
        pubs = publishers(node)  # (before aus-run starts: matched while it starts up)
        run = Proc("aus-run", ["aus-run", "--policy", "greedy", "--episodes", "2", "--nodes", "40", "--horizon", "50", "--mode", "realtime",
                               "--rate", "20", "--record", "--out", str(out), "--quiet"], ros_env(domain, tmp_path), tmp_path)  # fmt: skip
        try:
            while run.running():  # the absurd pair, over and over, through the whole episode
                for topic, msg in zip((FAILURES, ACTION), absurd_messages()):
                    pubs[topic].publish(SIGNER.seal(topic, msg))
                executor.spin_once(timeout_sec=0.02)
            assert run.wait(60) == 0, run.output()
        finally:
            run.stop(signal.SIGKILL)
    assert "Traceback" not in run.stderr(), run.stderr()
    summaries = (
        run.summaries()
    )  # (5 s of episodes: the test node is matched about a second after aus-run's nodes start)
    assert [s["steps"] for s in summaries] == [50, 50] and sum(s["messages_malformed"] for s in summaries) >= 1, (
        summaries
    )  # the simulator counted
    assert "malformed failure batch dropped" in run.stderr() and "malformed action dropped" in run.stderr(), (
        run.stderr()
    )  # policy, simulator
    records = read_episodes(out)
    assert [r.complete for r in records] == [True, True] and [r.summary.messages_malformed for r in records] == [
        s["messages_malformed"] for s in summaries
    ]
    assert len(read_messages(out / "stragglers").messages) >= 2  # the recorder kept them, apart


def graph_with_header(snapshot, **fields):
    msg = codecs.encode_graph(snapshot)
    names = ("schema", "episode", "step", "stamp_ns", "n_nodes", "n_edges", "horizon", "budget")
    header = np.frombuffer(bytes(msg.data)[:64], "<i8").copy()
    for key, value in fields.items():
        header[names.index(key)] = value
    msg.data = header.tobytes() + bytes(msg.data)[64:]
    return msg


def test_aus_policy_counts_absurd_graphs_and_failure_batches(tmp_path):
    domain = private_domain()
    graph0 = episode_stream()[0]
    policy = Proc("aus-policy", ["aus-policy", "--policy", "greedy"], ros_env(domain, tmp_path), tmp_path)
    try:
        with ros_node(domain) as (node, executor):
            pubs = publishers(node)
            answers = []
            node.create_subscription(
                TOPICS[ACTION].msg_type, ACTION, lambda m: answers.append(codecs.decode_action(m)), TOPICS[ACTION].qos
            )
            wait_until(
                lambda: pubs[GRAPH].get_subscription_count() and pubs[FAILURES].get_subscription_count(),
                30,
                "the policy's subscriptions",
                executor,
            )
            pubs[FAILURES].publish(SIGNER.seal(FAILURES, absurd_messages()[0]))
            wait_until(
                lambda: "malformed failure batch dropped" in policy.stderr(),
                30,
                "the policy to drop the absurd failure batch",
                executor,
            )
            time.sleep(1.1)  # the policy logs drops at most once a second: the next one would not show
            pubs[GRAPH].publish(SIGNER.seal(GRAPH, graph_with_header(graph0, episode=codecs.MAX_EPISODE + 1)))
            # (the policy keeps one graph, KEEP_LAST 1: the next one only once this one is taken)
            wait_until(
                lambda: "malformed graph snapshot dropped" in policy.stderr(),
                30,
                "the policy to drop the absurd graph",
                executor,
            )
            pubs[GRAPH].publish(SIGNER.seal(GRAPH, TOPICS[GRAPH].encode(graph0)))
            all_acked(pubs)
            wait_until(lambda: answers, 30, "the answer to the valid graph", executor)
    finally:
        rc = policy.stop(signal.SIGINT, 20)
    assert rc == 0 and "Traceback" not in policy.stderr(), policy.output()
    assert [(a.episode, a.step) for a in answers] == [(0, 1)]
    assert f"episode={codecs.MAX_EPISODE + 1} is out of range" in policy.stderr(), policy.stderr()
    assert "2 malformed message(s) dropped" in policy.output(), policy.output()  # the graph and the failure batch


# ----- the benchmarks of part 1 ------------------------------------------------------------
BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def test_the_throughput_benchmark_compares_with_the_code_before(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import bench_recorder

    bench_recorder.main(["--sizes", "30", "--repeats", "1", "--out", str(tmp_path)])
    rows = json.loads((tmp_path / "bench_recorder.json").read_text())
    assert [r["variant"] for r in rows] == list(bench_recorder.MODES) and rows[0]["x_baseline"] == 1.0
    assert (
        all(r["messages"] == rows[0]["messages"] > 50 for r in rows) and not (tmp_path / "bench_recorder_bags").exists()
    )


@pytest.mark.slow
def test_the_kill_script_finds_no_unreadable_bag_and_no_old_loss(tmp_path, monkeypatch):
    """Two SIGKILLs of aus-record at 185 nodes against a witness: every bag reads, nothing older than a second is lost.
    (At 40 nodes, 6 episodes a second, a recorder sharing 2 busy cores falls behind and DDS drops graphs from its
    KEEP_LAST history, a loss of issue 17's part 3, not of the kill.)"""
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import fault_recorder_kills

    fault_recorder_kills.main(
        ["--sizes", "185", "--kills", "2", "--delay", "2,3", "--throughput-repeats", "0", "--out", str(tmp_path)]
    )
    report = json.loads((tmp_path / "faults.json").read_text())
    [row] = report["totals"]
    assert row["kills"] == 2 and row["bags"] >= 2 and row["expected_open"] > 0, row
    assert row["unreadable_anyreader"] == row["unreadable_mcap"] == row["unreadable_read_episodes"] == 0, row
    assert (
        row["lost_closed"] == 0
        and row["lost_open_older_than_1s"] == 0
        and row["closed_complete"] == row["closed_seen_whole"]
    ), row
    assert (
        "| 185 | crash-safe (this build) | 2 |" in (tmp_path / "faults.md").read_text()
        and not (tmp_path / "faults_work").exists()
    )
