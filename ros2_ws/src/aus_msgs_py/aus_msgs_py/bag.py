"""Episode bags: rosbag2 (metadata.yaml + MCAP storage) written with the `mcap` library, read back as dataclasses.

**The training data path.** Everything that trains reads episodes through `read_episodes`:

    live system --aus-record--> runs/x/episode_0003/        (one rosbag2 bag per episode)
    teacher rollouts --write_episode--> the same layout      (same codecs, same CDR bytes)
    read_episodes("runs/x") -> [EpisodeRecord(graphs, failures, actions, applied, teacher, metrics, summary), ...]

A bag holds the seven topics of `topics.TOPICS` with their ROS type names and offered QoS
(so `aus-replay` restores reliability and transient-local durability); /aus/teacher is
optional, and a bag without it reads with `teacher == []`. /aus/applied (what the simulator
applied in each step) is what training uses (`EpisodeRecord.applied_answers`); bags written
before it existed read with `applied == []`, their first answer of each step standing in. Payloads are the CDR
of the standard carrier types (`codecs`), so any rosbag2 tool, or rosbags' `AnyReader` with
the Jazzy typestore, reads them too. Reading needs neither rclpy nor a ROS context: CDR is
deserialised with rosbags' Jazzy typestore and decoded with the project's codecs (which accept
those objects). Writing needs rclpy: it serialises the codecs' messages and records the topics'
rclpy QoS profiles.

**Crash-safe writing.** `BagWriter` flushes an open bag at least every FLUSH_S seconds
(and whenever asked, e.g. by the recorder when an episode's summary arrives): the chunk in
progress is written with the MCAP end records after it (DataEnd and a footer without
summary), then synced to disk (fdatasync, by a thread, so the writer does not wait for the
disk); metadata.yaml exists from the start, its counts updated every few seconds and when
asked. So a bag whose writer is killed at any
moment is a valid rosbag2 bag of every message up to its last flush, which rosbags'
`AnyReader`, the `mcap` readers and `read_episodes` read; the last lists it in
`EpisodeList.unclosed` and its episodes as `unclosed`, not damaged (an episode whose
messages were all flushed is `complete`). Closing adds the summary section (indexes,
statistics), as any rosbag2 bag has.

**Damaged bags.** The reader scans the MCAP file record by record with the `mcap` library's
stream reader (it needs no footer, summary or index) up to the first broken record, and
salvages the whole messages of a cut uncompressed chunk. Anything wrong (a cut
file, garbage bytes, a missing metadata.yaml) is described by one message naming the file
and what was recovered, e.g. "runs/x/episode_0003/episode_0003.mcap: MCAP file truncated
after 412 messages; recovered 412 messages of 3 episode(s) (last one incomplete)". By
default the recovered episodes are returned with the message in `EpisodeList.warnings` and
a `BagWarning`; `strict=True` raises `BagError` instead. Episodes of a cut file (any
prefix of a bag) that lack data are flagged `damaged`, the whole ones before the cut are
not (they stay `complete`); garbage or a bad metadata.yaml flags every episode of the
file. When nothing at all can be read, `BagError` is raised either way, unless the files
were only cut short (a prefix holding no message yet reads as no episodes, with the warning).

Messages are grouped by the episode id they carry, per bag file, and each list is in step
order (ties keep the recorded order). Messages that do not decode are counted, not raised.
A directory read leaves out the recorder's `stragglers` bag (messages of no open episode:
not an episode) and lists it in `EpisodeList.left_out`; give that bag as the path to read it.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import os
import threading
import time
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from . import codecs, topics
from .messages import ActionList, AppliedActions, EpisodeSummary, FailureBatch, GraphSnapshot, StepMetrics, TeacherStep

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = 9  # what starts an MCAP record: its opcode (1 byte) and length (8)
STRAGGLERS = "stragglers"  # aus-record's bag of messages of no open episode (stragglers_1, ... if taken)


class BagError(Exception):
    """A bag that cannot be read (completely): the message names the file and what was recovered."""


class BagWarning(UserWarning):
    """A damaged bag was read partially (see `EpisodeList.warnings`)."""


def _typestore():
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


_TYPESTORE = None


def _topic_of(obj) -> str:
    kinds = {
        GraphSnapshot: topics.GRAPH, FailureBatch: topics.FAILURES, ActionList: topics.ACTION,
        AppliedActions: topics.APPLIED, TeacherStep: topics.TEACHER, StepMetrics: topics.METRICS, EpisodeSummary: topics.EPISODE,
    }  # fmt: skip
    try:
        return kinds[type(obj)]
    except KeyError:
        raise TypeError(f"not an AUS message dataclass: {type(obj).__name__}") from None


def deserialize(topic: str, data: bytes, msgtype: str | None = None):
    """One serialised message of an AUS topic as its carrier (rosbags' object, which the codecs and
    `auth` read); `codecs.DecodeError` if it is not that carrier's CDR."""
    spec = topics.TOPICS.get(topic)
    if spec is None:
        raise codecs.DecodeError(f"{topic} is not an AUS topic")
    if msgtype is not None and msgtype != spec.type_name:
        raise codecs.DecodeError(f"{topic}: recorded as {msgtype}, expected {spec.type_name}")
    try:
        return _typestore().deserialize_cdr(bytes(data), spec.type_name)
    except Exception as error:  # rosbags raises assorted errors for bad CDR
        raise codecs.DecodeError(
            f"{topic}: CDR does not deserialise as {spec.type_name} ({type(error).__name__}: {error})"
        ) from None


def decode(topic: str, data: bytes, msgtype: str | None = None):
    """The dataclass of one serialised message of an AUS topic; `codecs.DecodeError` if it does not decode."""
    return topics.TOPICS[topic].decode(deserialize(topic, data, msgtype))


# ----- QoS ------------------------------------------------------------------------------------
def bag_qos(profile):
    """An rclpy QoSProfile as the rosbags `Qos` that a bag's offered_qos_profiles records."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    def enum(kind, policy):
        return kind.__members__.get(getattr(policy, "name", str(policy)).upper(), kind.UNKNOWN)

    def duration(d):
        ns = int(d.nanoseconds)
        return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)

    return Qos(
        enum(QosHistory, profile.history), int(profile.depth), enum(QosReliability, profile.reliability),
        enum(QosDurability, profile.durability), duration(profile.deadline), duration(profile.lifespan),
        enum(QosLiveliness, profile.liveliness), duration(profile.liveliness_lease_duration),
        bool(profile.avoid_ros_namespace_conventions),
    )  # fmt: skip


# ----- writing --------------------------------------------------------------------------------
FLUSH_S = 0.4  # an open bag's messages reach its file (fsynced) at most this long after they are written
METADATA_S = 5.0  # an open bag's metadata.yaml counts are updated at a flush at most this often (and when asked)
CHUNK_SIZE = 1 << 20  # the mcap writer's chunk size (its default): a chunk is closed beyond it, and at every flush


@functools.cache
def _end_records() -> bytes:
    """DataEnd + Footer (no summary) + magic: what makes the data written so far a whole MCAP file."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import DataEnd, Footer

    builder = RecordBuilder()
    DataEnd(data_section_crc=0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return builder.end() + MCAP_MAGIC


class _FlushedFile:
    """The output stream of an open bag's mcap writer: what the writer writes is held in
    memory, and reaches the file only in `commit`, as one write of those bytes followed by
    DataEnd and a Footer (`_end_records`) where the previous commit's end records were.
    So the file on disk always ends a whole, valid MCAP file (the end of the data written so
    far, no summary section) that every reader opens; the next commit overwrites the end
    records, and the final one (`mcap.Writer.finish`: summary, footer) replaces them.

    A SIGKILL leaves the file of the last commit (or, killed inside the write itself, a cut
    in the new bytes, which `McapScan` reads up to). A write that fails (a full disk) puts
    the previous end records back and cuts the file there (neither needs new space), so the
    file stays whole, and the bytes stay pending for the next commit.

    With `fsync`, each commit is also fdatasynced, by a thread of the file's own (`_Syncer`)
    so that the writer does not wait for the disk (against a killed process the write is
    enough; the sync is for power loss); the final commit syncs before it returns, and an
    error of a background sync is raised by the next commit."""

    def __init__(self, path: Path, fsync: bool):
        self.path, self.fsync = path, fsync
        self._fd = None  # the file is created by `create`, before the first commit
        self._committed = 0  # bytes of the file that stay: the end records follow them
        self._pending: list[bytes] = []
        self._pending_size = 0
        self._syncer: _Syncer | None = None

    # the stream interface the mcap writer uses
    def write(self, data) -> int:
        self._pending.append(bytes(data))
        self._pending_size += len(data)
        return len(data)

    def tell(self) -> int:
        return self._committed + self._pending_size

    def flush(self) -> None:
        """(mcap.Writer.flush calls it; the bytes reach the file in `commit`.)"""

    @property
    def pending(self) -> int:
        return self._pending_size

    def create(self) -> None:
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)

    def commit(self, final: bool = False, then_sync=()) -> None:
        """Write the pending bytes, then the end records unless `final` (the writer wrote its own);
        sync them (and run the syncs `then_sync`) in the background, or at once if `final`."""
        if self._syncer is not None:
            self._syncer.raise_error()
        parts = self._pending + ([] if final else [_end_records()])
        size = sum(len(p) for p in parts)
        try:
            _pwrite_all(self._fd, parts, self._committed)
        except OSError:
            self._restore()
            raise
        if final:
            os.ftruncate(self._fd, self._committed + size)  # nothing of older end records after the footer
        self._committed += self._pending_size
        self._pending, self._pending_size = [], 0
        if not self.fsync:
            return
        if final:
            self._stop_syncer()
            os.fdatasync(self._fd)
            for job in then_sync:
                job()
        else:
            if self._syncer is None:
                self._syncer = _Syncer(self._fd, self.path.name)
            self._syncer.request(*then_sync)

    def wait_synced(self, timeout: float = 10.0) -> bool:
        """Whether every commit so far reached the disk within `timeout` s (for tests and benchmarks)."""
        return self._syncer is None or self._syncer.wait(timeout)

    def _stop_syncer(self) -> None:
        if self._syncer is not None:
            syncer, self._syncer = self._syncer, None
            syncer.stop()
            syncer.raise_error()

    def _restore(self) -> None:
        """The file as the last commit left it, after a failed write (best effort: it needs no new space)."""
        try:
            _pwrite_all(self._fd, [_end_records()], self._committed)
            os.ftruncate(self._fd, self._committed + len(_end_records()))
        except OSError:
            pass

    def close(self) -> None:
        if self._fd is not None:
            try:
                self._stop_syncer()
            finally:
                fd, self._fd = self._fd, None
                os.close(fd)


class _Syncer:
    """A thread that fdatasyncs one file descriptor whenever `request`ed (requests while it
    syncs are served by one more sync), and runs the one-off syncs given to `request`
    (a bag's metadata.yaml and folders); `stop` does what was requested and ends it."""

    def __init__(self, fd: int, name: str):
        self._fd, self._cv = fd, threading.Condition()
        self._requested = self._done = 0
        self._jobs: list = []
        self._stopping, self._error = False, None
        self._thread = threading.Thread(target=self._run, name=f"fsync {name}", daemon=True)
        self._thread.start()

    def request(self, *jobs) -> None:
        with self._cv:
            self._requested += 1
            self._jobs += jobs
            self._cv.notify_all()

    def _run(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._requested > self._done or self._stopping)
                if self._requested == self._done:
                    return
                target, jobs, self._jobs = self._requested, self._jobs, []
            for job in (lambda: os.fdatasync(self._fd), *jobs):
                try:
                    job()
                except OSError as error:
                    self._error = error
            with self._cv:
                self._done = target
                self._cv.notify_all()

    def wait(self, timeout: float) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: self._done >= self._requested, timeout)

    def stop(self) -> None:
        with self._cv:
            self._stopping = True
            self._cv.notify_all()
        self._thread.join()

    def raise_error(self) -> None:
        error, self._error = self._error, None
        if error is not None:
            raise error


_IOV_MAX = 512  # buffers per pwritev call (the kernel's limit is 1024)


def _pwrite_all(fd: int, parts: list[bytes], offset: int) -> None:
    """Positional writes of every part (os.pwritev), continued if the kernel wrote less."""
    view = [memoryview(p) for p in parts if p]
    while view:
        written = os.pwritev(fd, view[:_IOV_MAX], offset)
        offset += written
        while view and written >= len(view[0]):
            written -= len(view[0])
            view.pop(0)
        if view and written:
            view[0] = view[0][written:]


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _replace_file(path: Path, text: str, fsync: bool) -> None:
    """Write `text` to path atomically: a temporary file, fsynced, renamed over it."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf8") as out:
        out.write(text)
        out.flush()
        if fsync:
            os.fsync(out.fileno())
    os.replace(tmp, path)


class BagWriter:
    """A rosbag2 bag (metadata.yaml + one MCAP file) with a connection for every topic of `topics.TOPICS`.

    Crash-safe: the MCAP file is written by the `mcap` library's writer (uncompressed chunks of
    CHUNK_SIZE) into a `_FlushedFile`, and **flushed** (the chunk in progress closed, written,
    the end records after it, synced in the background; metadata.yaml's counts every
    METADATA_S) on `flush()`, by `write` once the oldest unflushed message is `flush_s` old,
    and by `flush_due()` (a recorder's timer). metadata.yaml exists from `open` on (the
    first one, like the last, synced). So at any moment the bag on disk is a valid
    rosbag2 bag holding every message up to the last flush: rosbags' `AnyReader`, the `mcap`
    readers and `read_episodes` read it (the last as `unclosed`, not damaged). `close` writes
    the summary section, footer and final metadata.yaml, as a closed rosbag2 bag has.

    Use as a context manager; the bag is closed on leaving it even after an exception, so
    what was written is kept. `flush_on_write=False` leaves the timed flushes to
    `flush_due` (a caller that handles their errors); `clock` (monotonic seconds) is for
    tests; `fsync=False` skips the fsyncs (the data still reaches the file: safe against a
    killed process, not against power loss).
    """

    def __init__(
        self,
        path: Path | str,
        *,
        flush_s: float | None = FLUSH_S,
        flush_on_write: bool = True,
        fsync: bool = True,
        clock=None,
    ):
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists already: a bag is never overwritten")
        self.count = 0
        self.flushes = 0
        self.flush_s, self.flush_on_write, self.fsync = flush_s, flush_on_write, fsync
        self._clock = clock if clock is not None else time.monotonic
        self._writer = self._file = None
        self._channels: dict[str, int] = {}  # topic -> mcap channel id
        self._connections: list[dict] = []  # metadata.yaml's topics_with_message_count entries
        self._counts: dict[str, int] = {}
        self._times = [None, None]  # first and last log time
        self._unflushed_since: float | None = None
        self._metadata_at = 0.0  # clock time of the last metadata.yaml

    @property
    def mcap_path(self) -> Path:
        return self.path / f"{self.path.name}.mcap"

    def open(self) -> BagWriter:
        if self._writer is not None:
            return self
        self.path.mkdir(parents=True)  # FileExistsError if it appeared meanwhile
        try:
            self._open_files()
        except BaseException:  # (a full disk): no half-made bag is left behind
            with contextlib.suppress(OSError):
                if self._file is not None:
                    self._file.close()
                for leftover in (self.mcap_path, self.path / "metadata.yaml", self.path / "metadata.yaml.tmp"):
                    leftover.unlink(missing_ok=True)
                self.path.rmdir()
            self._file, self._connections, self._channels, self._counts = None, [], {}, {}
            raise
        return self

    def _open_files(self) -> None:
        from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
        from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

        for topic in topics.TOPICS.values():
            self._connections.append({"topic_metadata": dict(_connection(topic.name)[0]), "message_count": 0})
            self._counts[topic.name] = 0
        writer = Writer(self._file_stream(), chunk_size=CHUNK_SIZE, compression=CompressionType.NONE)
        writer.start(profile=Profile.ROS2, library=f"aus_msgs_py; {LIBRARY_IDENTIFIER}")
        schemas = {}
        for topic in topics.TOPICS.values():
            meta, msgdef, qos = _connection(topic.name)
            if topic.type_name not in schemas:
                schemas[topic.type_name] = writer.register_schema(topic.type_name, SchemaEncoding.ROS2, msgdef)
            self._channels[topic.name] = writer.register_channel(
                topic.name, MessageEncoding.CDR, schemas[topic.type_name], {"offered_qos_profiles": qos}
            )
        # metadata.yaml, then the MCAP file with its header at once (a bag folder holds both, but for
        # the microseconds between the two), then everything synced: the two files and the folders
        self._write_metadata()
        self._file.create()
        syncs = (
            partial(_fsync_file, self.path / "metadata.yaml"),
            partial(_fsync_dir, self.path),
            partial(_fsync_dir, self.path.parent),
        )
        self._file.commit(then_sync=syncs)  # the header: from now on the file is a valid (empty) MCAP file
        self._writer = writer

    def _file_stream(self) -> _FlushedFile:
        self._file = _FlushedFile(self.mcap_path, self.fsync)
        return self._file

    def write(self, topic: str, msg, stamp_ns: int) -> None:
        """Write one message: CDR bytes (as a raw subscription delivers them) or an rclpy message."""
        if self._writer is None:
            self.open()
        if not isinstance(msg, (bytes, bytearray, memoryview)):
            from rclpy.serialization import serialize_message

            msg = serialize_message(msg)
        try:
            channel = self._channels[topic]
        except KeyError:
            raise KeyError(f"{topic} is not an AUS topic ({', '.join(self._channels)})") from None
        stamp = int(stamp_ns)
        self._writer.add_message(channel, log_time=stamp, data=bytes(msg), publish_time=stamp)
        self.count += 1
        self._counts[topic] += 1
        self._times = [stamp if self._times[0] is None else min(self._times[0], stamp), max(self._times[1] or 0, stamp)]
        now = self._clock()
        if self._unflushed_since is None:
            self._unflushed_since = now
        elif self.flush_on_write and self.flush_s is not None and now - self._unflushed_since >= self.flush_s:
            self.flush()

    def write_message(self, obj, stamp_ns: int | None = None) -> None:
        """Write one dataclass (GraphSnapshot, FailureBatch, TeacherStep, ...) on its topic, encoded by its codec."""
        topic = _topic_of(obj)
        stamp = getattr(obj, "stamp_ns", None) if stamp_ns is None else stamp_ns
        if stamp is None:
            raise ValueError(f"a {type(obj).__name__} has no stamp: give stamp_ns")
        self.write(topic, topics.TOPICS[topic].encode(obj), stamp)

    def wait_synced(self, timeout: float = 10.0) -> bool:
        """Whether every flush so far has reached the disk (fdatasync) within `timeout` s."""
        return self._file is None or self._file.wait_synced(timeout)

    @property
    def unflushed(self) -> bool:
        """Messages written since the last flush (not yet on disk)."""
        return self._unflushed_since is not None

    def flush_due(self) -> bool:
        """Flush if the oldest unflushed message is flush_s old; whether it flushed."""
        if (
            self._unflushed_since is None
            or self.flush_s is None
            or self._clock() - self._unflushed_since < self.flush_s
        ):
            return False
        self.flush()
        return True

    def flush(self, metadata: bool = False) -> None:
        """Every message written so far to disk: the chunk in progress closed and written with the
        end records after it, synced, and metadata.yaml's counts updated if `metadata` or
        METADATA_S since the last update (the renaming costs 2 ms). An OSError (a full disk)
        leaves the file as the last flush left it, and the messages pending for the next flush."""
        if self._writer is None or self._unflushed_since is None:
            return
        self._writer.flush()  # mcap: finishes the chunk in progress (into the _FlushedFile)
        self._file.commit()
        self._unflushed_since = None
        self.flushes += 1
        if metadata or self._clock() - self._metadata_at >= METADATA_S:
            self._write_metadata()

    def close(self) -> None:
        """The summary section and footer written, metadata.yaml final (idempotent)."""
        if self._writer is None:
            return
        try:
            self.flush()  # the messages first, so a kill while the summary is written cuts only the summary
        except BaseException:
            self._writer = None
            self._file.close()
            raise
        writer, self._writer = self._writer, None
        try:
            writer.add_metadata(
                "rosbag2", {"serialized_metadata": _yaml(self._metadata()["rosbag2_bagfile_information"])}
            )
            writer.finish()
            self._file.commit(final=True)
            self._unflushed_since = None
            _replace_file(self.path / "metadata.yaml", _yaml(self._metadata()) + "\n", self.fsync)
            if self.fsync:
                _fsync_dir(self.path)
        finally:
            self._file.close()

    def _metadata(self) -> dict:
        first, last = self._times
        start, duration = (first, last - first) if first is not None else (0, 0)
        for entry in self._connections:
            entry["message_count"] = self._counts[entry["topic_metadata"]["name"]]
        name = self.mcap_path.name
        return {
            "rosbag2_bagfile_information": {
                "version": 9, "storage_identifier": "mcap", "relative_file_paths": [name],
                "duration": {"nanoseconds": duration}, "starting_time": {"nanoseconds_since_epoch": start},
                "message_count": self.count, "topics_with_message_count": self._connections,
                "compression_format": "", "compression_mode": "",
                "files": [{"path": name, "starting_time": {"nanoseconds_since_epoch": start}, "duration": {"nanoseconds": duration}, "message_count": self.count}],
                "custom_data": {"aus_schema_version": str(codecs.SCHEMA_VERSION)}, "ros_distro": "jazzy",
            }
        }  # fmt: skip

    def _write_metadata(self) -> None:
        """metadata.yaml of an open bag. Only the first one is synced (by `open`): the ones after
        it only update the counts, and the rename keeps the previous one whole if they do not survive."""
        _replace_file(self.path / "metadata.yaml", _yaml(self._metadata()) + "\n", fsync=False)
        self._metadata_at = self._clock()

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()


@functools.cache
def _connection(topic: str) -> tuple[dict, bytes, str]:
    """A topic's metadata.yaml topic_metadata, message definition and offered QoS as YAML (the
    channel's metadata), as rosbag2 records them (computed once per process)."""
    from rosbags.rosbag2.metadata import dump_qos_v9

    spec, typestore = topics.TOPICS[topic], _typestore()
    qos = dump_qos_v9([bag_qos(spec.qos)])
    meta = {"name": topic, "type": spec.type_name, "serialization_format": "cdr", "offered_qos_profiles": qos,
            "type_description_hash": typestore.hash_rihs01(spec.type_name)}  # fmt: skip
    msgdef, _ = typestore.generate_msgdef(spec.type_name, ros_version=2)
    return meta, msgdef.encode(), _yaml(qos)


def _yaml(data, indent: str = "") -> str:
    """Block YAML of dicts, lists, strings, numbers and booleans, as rosbag2's metadata.yaml lays
    them out (ruamel takes 25 ms for a bag's metadata, this 0.2: a bag writes it three times). Strings are double-quoted
    (JSON's escapes are YAML's), so none is read as another type."""

    def scalar(value) -> str:
        if isinstance(value, bool):
            return "true" if value else "false"
        if isinstance(value, (int, float)):
            return json.dumps(value)
        if isinstance(value, str):
            return json.dumps(value)
        raise TypeError(f"no YAML for {type(value).__name__}")

    lines = []
    if isinstance(data, dict):
        for key, value in data.items():
            if isinstance(value, (dict, list)) and value:
                lines.append(f"{indent}{key}:")
                lines.append(_yaml(value, indent + "  " if isinstance(value, dict) else indent))
            else:
                lines.append(
                    f"{indent}{key}: {({} if isinstance(value, dict) else []) if isinstance(value, (dict, list)) else scalar(value)}"
                )
    elif isinstance(data, list):
        for item in data:
            if isinstance(item, (dict, list)) and item:
                nested = _yaml(item, indent + "  ")
                lines.append(f"{indent}- {nested[len(indent) + 2 :]}")
            else:
                lines.append(f"{indent}- {scalar(item) if not isinstance(item, (dict, list)) else item}")
    else:
        return indent + scalar(data)
    return "\n".join(lines)


def write_episode(path: Path | str, messages: EpisodeRecord | Iterable) -> Path:
    """Write one episode as a bag at `path`, in exactly the live encoding.

    `messages`: an EpisodeRecord, or dataclasses in the order of the step protocol
    (graph 0, then per step: teacher step if any, action, applied actions, failures, metrics, graph; the summary last). A
    message's log time is its stamp; the summary, which has none, gets the latest stamp.
    """
    items = messages.messages() if isinstance(messages, EpisodeRecord) else messages
    last = 0
    with BagWriter(path) as writer:
        for obj in items:
            stamp = getattr(obj, "stamp_ns", None)
            last = max(last, stamp) if stamp is not None else last
            writer.write_message(obj, last if stamp is None else stamp)
    return Path(path)


# ----- reading: the MCAP scan -----------------------------------------------------------------
@dataclass(frozen=True)
class RawMessage:
    topic: str
    msgtype: str
    log_time: int
    data: bytes
    qos: tuple = ()  # rosbags Qos profiles offered on the topic, as recorded


_BAD_RECORD = (ValueError, KeyError)  # what `McapScan` itself raises at a broken record


class _Records:
    """The records that the `mcap` library's StreamReader reads from `data` from byte `end` on
    (a file's records after its magic, or a chunk's), up to the first one it cannot read: then
    `error` is what it raised, `end` the end of the records it yielded, and `cut` whether the data
    ends inside the record it failed at: it ran out of data, or that record's length runs past the
    end. StreamReader reads a record that the end of the data cuts as far as it goes and raises
    then (EndOfFile, struct.error, ...), so what it yields is whole."""

    def __init__(self, data: bytes, end: int = 0):
        self.data, self.end, self.error, self.cut = data, end, None, False

    def __iter__(self) -> Iterator:
        from mcap.stream_reader import StreamReader

        stream = io.BytesIO(self.data)
        stream.seek(self.end)
        try:
            for record in StreamReader(stream, skip_magic=True, emit_chunks=True).records:
                yield record
                self.end = stream.tell()
        except Exception as error:  # whatever a broken record makes it raise
            length = int.from_bytes(self.data[self.end + 1 : self.end + _RECORD_HEAD], "little")
            self.error = error
            self.cut = stream.tell() == len(self.data) or self.end + _RECORD_HEAD + length > len(self.data)


class McapScan:
    """One MCAP file read front to back by the `mcap` library's StreamReader (`_Records`), up to
    its first broken record.

    `problem` says what was wrong (None for a whole file); `cut` whether that problem is
    only that the file ends early (a prefix of a valid file: its records up to the cut
    are read, the whole messages of a cut uncompressed chunk too), as opposed to garbage.
    `unclosed`: the data section is whole but the file has no summary section, as a
    `BagWriter` leaves it between flushes (its writer was killed before closing it), or it
    was cut or broken after its data section; nothing is lost then, and it is not a problem."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.count = 0
        self.problem: str | None = None
        self.cut = False
        self.unclosed = False
        self._schemas: dict[int, str] = {}
        self._channels: dict[int, tuple[str, str, tuple]] = {}

    def messages(self) -> Iterator[RawMessage]:
        from mcap.records import DataEnd, Footer

        try:
            data = self.path.read_bytes()
        except OSError as error:
            self.problem = f"cannot read the file ({error.strerror or error})"
            return
        if data[: len(MCAP_MAGIC)] != MCAP_MAGIC:
            if len(data) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(data):
                self.problem, self.cut = (
                    f"MCAP file truncated after 0 messages (cut at byte {len(data)}, inside its magic)",
                    True,
                )
            else:
                self.problem = f"not an MCAP file (no MCAP magic at the start of its {len(data)} bytes)"
            return
        records, data_end = _Records(data, len(MCAP_MAGIC)), False
        try:
            for record in records:
                if isinstance(record, Footer):
                    self.unclosed = record.summary_start == 0
                    return
                if isinstance(record, DataEnd):
                    data_end = True
                elif not data_end:
                    yield from self._record(record)
        except _BAD_RECORD as error:  # a chunk that does not read, a message on no channel
            records.error, records.cut = error, False
        if data_end:  # cut or broken in the summary section: every message is there
            self.unclosed = True
            return
        if not records.cut:
            error = records.error
            self.problem = f"corrupt MCAP record after {self.count} messages ({type(error).__name__}: {error})"
            return
        if records.end < len(data):
            yield from self._cut_chunk(data[records.end :])
        where = f" (the record at byte {records.end} runs past the end)" if records.end < len(data) else " (no footer)"
        self.problem, self.cut = f"MCAP file truncated after {self.count} messages{where}", True

    def _record(self, record) -> Iterator[RawMessage]:
        from mcap.records import Channel, Chunk, Message, Schema

        if isinstance(record, Schema):
            self._schemas[record.id] = record.name
        elif isinstance(record, Channel):
            qos = _qos_of(record.metadata.get("offered_qos_profiles", ""))
            self._channels[record.id] = (record.topic, self._schemas.get(record.schema_id, ""), qos)
        elif isinstance(record, Message):
            topic, msgtype, qos = self._channels[record.channel_id]
            self.count += 1
            yield RawMessage(topic, msgtype, record.log_time, record.data, qos)
        elif isinstance(record, Chunk):
            yield from self._chunk(record)

    def _chunk(self, chunk, cut: bool = False) -> Iterator[RawMessage]:
        """The messages of a chunk: every one of a whole chunk (ValueError at a broken record); of one
        the end of the file cuts (`cut`), the whole ones before the cut, if it is uncompressed."""
        from mcap.stream_reader import get_chunk_data_stream

        if cut and chunk.compression:
            return  # a cut compressed chunk cannot be salvaged
        try:
            stream, size = get_chunk_data_stream(chunk)
        except Exception as error:  # zstd and lz4 raise their own errors
            raise ValueError(f"cannot decompress a {chunk.compression} chunk: {error}") from None
        records = _Records(stream.read(size))
        for record in records:
            yield from self._record(record)
        if records.end < len(records.data) and not cut:
            raise ValueError(f"a chunk's records are broken ({type(records.error).__name__}: {records.error})")

    def _cut_chunk(self, record: bytes) -> Iterator[RawMessage]:
        """The whole messages of a chunk record that the end of the file cuts (`record`: from its
        opcode on), as a kill during a `BagWriter` commit leaves one. mcap's StreamReader gives
        none: it raises at a cut record without yielding it; mcap's Chunk.read reads its data as
        far as it goes."""
        from mcap.data_stream import ReadDataStream
        from mcap.opcode import Opcode
        from mcap.records import Chunk

        if record[0] == Opcode.CHUNK:
            with contextlib.suppress(Exception):  # a header cut short, a message on no channel
                yield from self._chunk(Chunk.read(ReadDataStream(io.BytesIO(record[_RECORD_HEAD:]))), cut=True)


def _qos_of(text: str) -> tuple:
    from rosbags.rosbag2.metadata import parse_qos

    try:
        return tuple(parse_qos(text)) if text else ()
    except Exception:
        return ()


def bag_files(path: Path | str) -> list[Path]:
    """The MCAP files of a bag directory, an MCAP file, or a directory of bags (recursively), sorted."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise BagError(f"{path}: no such file or directory")
    files = sorted(path.rglob("*.mcap"))
    if not files:
        raise BagError(f"{path}: no MCAP bag found (no *.mcap file under it)")
    return files


def _metadata_problem(mcap: Path, given: Path) -> str | None:
    """What is wrong with the rosbag2 metadata.yaml next to an MCAP file (not checked for a bare file)."""
    if mcap == given:
        return None
    meta = mcap.parent / "metadata.yaml"
    if not meta.is_file():
        return "missing metadata.yaml (the bag was not closed)"
    from ruamel.yaml import YAML

    try:
        info = YAML(typ="safe").load(meta.read_text())["rosbag2_bagfile_information"]
        listed = [Path(p).name for p in info.get("relative_file_paths", [])]
    except Exception as error:
        return f"unreadable metadata.yaml ({type(error).__name__})"
    if mcap.name not in listed:
        return f"metadata.yaml does not list {mcap.name}"
    return None


def _damage(file: Path, problems: list[str], count: int, episodes: list) -> str:
    incomplete = " (last one incomplete)" if episodes and not episodes[-1].complete_data else ""
    return f"{file}: {'; '.join(problems)}; recovered {count} messages of {len(episodes)} episode(s){incomplete}"


def _checked(result, texts: list[str], content=None, fatal: bool = True):
    """result, after a BagWarning per damaged file; BagError if damage left nothing readable,
    unless (`fatal` False) every damaged file was only cut short: a prefix of a bag reads as
    what it holds, possibly nothing."""
    if texts and fatal and not (result if content is None else content):
        raise BagError("; ".join(texts))
    for text in texts:
        warnings.warn(text, BagWarning, stacklevel=3)
    return result


@dataclass
class RawBag:
    """The raw messages of a bag (all its files), with the recorded types and QoS per topic."""

    messages: list[RawMessage]
    warnings: list[str] = field(default_factory=list)
    unclosed: list[Path] = field(default_factory=list)  # files their writer did not close (McapScan.unclosed)

    @property
    def topics(self) -> dict[str, RawMessage]:
        """topic -> its first message (for its msgtype and qos)."""
        first = {}
        for m in self.messages:
            first.setdefault(m.topic, m)
        return first


def read_messages(path: Path | str, *, strict: bool = False) -> RawBag:
    """Every raw message of a bag (or a directory of bags), file by file in recorded order.

    Damaged files as in read_episodes: a warning each (BagError if strict or if nothing was readable).
    """
    given, bag, fatal = Path(path), RawBag([]), False
    for file in bag_files(given):
        scan = McapScan(file)
        messages = list(scan.messages())
        meta = _metadata_problem(file, given)
        problems = [p for p in (scan.problem, meta) if p]
        if problems:
            text = f"{file}: {'; '.join(problems)}; recovered {scan.count} messages"
            if strict:
                raise BagError(text)
            bag.warnings.append(text)
            fatal |= bool(meta) or not scan.cut
        if scan.unclosed:
            bag.unclosed.append(file)
        bag.messages += messages
    return _checked(bag, bag.warnings, bag.messages, fatal)


# ----- reading: episodes ----------------------------------------------------------------------
@dataclass
class EpisodeRecord:
    """One episode as read from a bag: every message list in step order."""

    episode: int
    graphs: list[GraphSnapshot] = field(default_factory=list)
    failures: list[FailureBatch] = field(default_factory=list)
    actions: list[ActionList] = field(
        default_factory=list
    )  # every answer sent (several per step if several policies answered)
    applied: list[AppliedActions] = field(
        default_factory=list
    )  # what the simulator applied per step; empty in bags older than /aus/applied
    teacher: list[TeacherStep] = field(default_factory=list)  # empty if the bag has no /aus/teacher
    metrics: list[StepMetrics] = field(default_factory=list)
    summary: EpisodeSummary | None = None
    source: Path | None = None  # the MCAP file it was read from
    damaged: bool = False  # read from a damaged file, and lacking data the damage may have taken (read_episodes)
    unclosed: bool = False  # read from a file its writer did not close: whole up to the writer's last flush

    @property
    def gaps(self) -> str | None:
        """What the episode's data lacks (its summary, the graphs of some steps, what was applied
        in some steps), or None if it is whole."""
        if self.summary is None:
            return "no summary"
        steps = self.summary.steps
        missing = sorted(set(range(steps + 1)) - {g.step for g in self.graphs})
        lacks = [f"no graph of step {_ranges(missing)} (of 0..{steps})"] if missing else []
        if self.has_applied:
            unapplied = sorted(set(range(1, steps + 1)) - {a.step for a in self.applied})
            lacks += [f"no applied actions of step {_ranges(unapplied)} (of 1..{steps})"] if unapplied else []
        return "; ".join(lacks) or None

    @property
    def has_applied(self) -> bool:
        """Whether the episode comes from a simulator that publishes /aus/applied (its summary names
        the topic, or some were recorded): then they are its record of what happened. Bags from
        before that topic have neither."""
        return bool(self.applied) or (self.summary is not None and "applied_topic" in self.summary.extra)

    @property
    def complete_data(self) -> bool:
        """Has its summary, a graph of every step 0..summary.steps and, if it has /aus/applied
        (`has_applied`), what was applied in every step 1..summary.steps."""
        return self.gaps is None

    @property
    def applied_answers(self) -> list[ActionList]:
        """Per step, in step order, the answer that was applied, as an ActionList: the actions the
        simulator applied (/aus/applied; its rejected ones left out, a missed step a no-op); for a
        bag without /aus/applied, the first answer recorded for each step (the one the simulator
        applies), stepping in for it."""
        if self.has_applied:
            return [a.as_answer() for a in self.applied]
        first: dict[int, ActionList] = {}
        for answer in self.actions:
            first.setdefault(answer.step, answer)
        return [first[step] for step in sorted(first)]

    @property
    def complete(self) -> bool:
        return self.complete_data and not self.damaged

    def messages(self) -> list:
        """All messages in step-protocol order: graph 0, then per step teacher step, action, applied actions, failures, metrics, graph; summary."""
        ranked = [(m.step, rank, k, m) for rank, items in enumerate(self._per_step()) for k, m in enumerate(items)]
        ordered = [m for *_, m in sorted(ranked, key=lambda r: r[:3])]
        return ordered + ([self.summary] if self.summary is not None else [])

    def _add(self, obj) -> None:
        if isinstance(obj, EpisodeSummary):
            self.summary = obj
        else:
            kinds = {GraphSnapshot: self.graphs, FailureBatch: self.failures, TeacherStep: self.teacher, ActionList: self.actions,
                     AppliedActions: self.applied, StepMetrics: self.metrics}  # fmt: skip
            kinds[type(obj)].append(obj)

    def _per_step(self) -> tuple[list, ...]:
        """The per-step lists, in the order of one step of the protocol."""
        return self.teacher, self.actions, self.applied, self.failures, self.metrics, self.graphs

    def _sort(self) -> None:
        for items in self._per_step():
            items.sort(key=lambda m: m.step)  # stable: ties keep the recorded order


def _ranges(steps: list[int]) -> str:
    """[0, 1, 2, 7, 9, 10] -> "0..2, 7, 9..10"."""
    runs, start = [], 0
    for k in range(1, len(steps) + 1):
        if k == len(steps) or steps[k] != steps[k - 1] + 1:
            runs.append(f"{steps[start]}" if k - 1 == start else f"{steps[start]}..{steps[k - 1]}")
            start = k
    return ", ".join(runs)


class EpisodeList(list):
    """read_episodes' result: a list of EpisodeRecord, one warning per damaged file, and the
    count of messages that did not decode (they carry no episode id to file them under)."""

    def __init__(self, records=(), warnings_: list[str] | None = None, malformed: int = 0):
        super().__init__(records)
        self.warnings = list(warnings_ or [])
        self.malformed = malformed
        self.left_out: list[Path] = []  # stragglers bags under the directory read, not read as episodes
        self.unclosed: list[Path] = []  # files their writer did not close (e.g. aus-record killed): not damage

    @property
    def damaged(self) -> bool:
        return bool(self.warnings)


def _file_episodes(file: Path, scan: McapScan) -> tuple[list[EpisodeRecord], int]:
    episodes, malformed = {}, 0
    for raw in scan.messages():
        if raw.topic not in topics.TOPICS:
            continue  # a foreign topic recorded alongside: not ours to decode
        try:
            obj = decode(raw.topic, raw.data, raw.msgtype)
        except codecs.DecodeError:
            malformed += 1
            continue
        episodes.setdefault(obj.episode, EpisodeRecord(obj.episode, source=file))._add(obj)
    records = [episodes[e] for e in sorted(episodes)]
    for record in records:
        record._sort()
    return records, malformed


def read_episodes(path: Path | str, *, strict: bool = False) -> EpisodeList:
    """The episodes of a bag, an MCAP file or a directory of bags (see the module docstring).

    Damaged files: strict raises BagError at the first; otherwise their episodes come back with
    a warning, flagged `damaged` (of a cut file, only those that lack data), and BagError is
    raised only if nothing was readable and some file was more than cut short. Files their
    writer never closed (a killed recorder's) are no damage: listed in `unclosed`.
    """
    given, result, fatal = Path(path), EpisodeList(), False
    for file in bag_files(given):
        if file.parent != given and file.parent.name.partition("_")[0] == STRAGGLERS:  # stragglers, stragglers_1, ...
            result.left_out.append(file.parent)
            continue
        scan = McapScan(file)
        records, malformed = _file_episodes(file, scan)
        result.malformed += malformed
        meta = _metadata_problem(file, given)
        problems = [p for p in (scan.problem, meta) if p]
        if problems:
            text = _damage(file, problems, scan.count, records)
            if strict:
                raise BagError(text)
            only_cut = scan.cut and not meta
            for (
                record
            ) in records:  # a cut takes the file's tail: it damaged the episodes that lack data, not the whole ones
                record.damaged = not (only_cut and record.complete_data)
            result.warnings.append(text)
            fatal |= not only_cut
        if scan.unclosed:
            result.unclosed.append(file)
            for record in records:
                record.unclosed = True
        result.extend(records)
    return _checked(result, result.warnings, fatal=fatal)
