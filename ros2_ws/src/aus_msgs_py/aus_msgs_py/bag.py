"""Episode bags: rosbag2 (metadata.yaml + MCAP storage) written with rosbags, read back as dataclasses.

**The training data path.** Everything that trains reads episodes through `read_episodes`:

    live system --aus-record--> runs/x/episode_0003/        (one rosbag2 bag per episode)
    teacher rollouts --write_episode--> the same layout      (same codecs, same CDR bytes)
    read_episodes("runs/x") -> [EpisodeRecord(graphs, failures, actions, teacher, metrics, summary), ...]

A bag holds the six topics of `topics.TOPICS` with their ROS type names and offered QoS
(so `aus-replay` restores reliability and transient-local durability); /aus/teacher is
optional, and a bag without it reads with `teacher == []`. Payloads are the CDR
of the standard carrier types (`codecs`), so any rosbag2 tool, or rosbags' `AnyReader` with
the Jazzy typestore, reads them too. Reading needs no ROS context: CDR is deserialised with
rosbags' Jazzy typestore and decoded with the project's codecs (which accept those objects).

**Damaged bags.** The reader scans the MCAP file record by record (it needs no footer,
summary or index) and salvages the readable part of a cut chunk. Anything wrong (a cut
file, garbage bytes, a missing metadata.yaml) is described by one message naming the file
and what was recovered, e.g. "runs/x/episode_0003/episode_0003.mcap: MCAP file truncated
after 412 messages; recovered 412 messages of 3 episode(s) (last one incomplete)". By
default the recovered episodes are returned, flagged `damaged`, with the message in
`EpisodeList.warnings` and a `BagWarning`; `strict=True` raises `BagError` instead. When
nothing at all can be read, `BagError` is raised either way.

Messages are grouped by the episode id they carry, per bag file, and each list is in step
order (ties keep the recorded order). Messages that do not decode are counted, not raised.
A directory read leaves out the recorder's `stragglers` bag (messages of no open episode:
not an episode) and lists it in `EpisodeList.left_out`; give that bag as the path to read it.
"""

from __future__ import annotations

import struct
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from . import codecs
from .messages import ActionList, EpisodeSummary, FailureBatch, GraphSnapshot, StepMetrics, TeacherStep

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
_FRAME = struct.Struct("<BQ")  # opcode, record length
_CHUNK_HEAD = struct.Struct("<QQQI")  # start time, end time, uncompressed size, crc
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


def _topics():
    from .topics import TOPICS  # imported late: the table builds rclpy QoS profiles

    return TOPICS


def _topic_of(obj) -> str:
    from . import topics

    kinds = {
        GraphSnapshot: topics.GRAPH, FailureBatch: topics.FAILURES, ActionList: topics.ACTION,
        TeacherStep: topics.TEACHER, StepMetrics: topics.METRICS, EpisodeSummary: topics.EPISODE,
    }  # fmt: skip
    try:
        return kinds[type(obj)]
    except KeyError:
        raise TypeError(f"not an AUS message dataclass: {type(obj).__name__}") from None


def decode(topic: str, data: bytes, msgtype: str | None = None):
    """The dataclass of one serialised message of an AUS topic; `codecs.DecodeError` if it does not decode."""
    spec = _topics().get(topic)
    if spec is None:
        raise codecs.DecodeError(f"{topic} is not an AUS topic")
    if msgtype is not None and msgtype != spec.type_name:
        raise codecs.DecodeError(f"{topic}: recorded as {msgtype}, expected {spec.type_name}")
    try:
        msg = _typestore().deserialize_cdr(bytes(data), spec.type_name)
    except Exception as error:  # rosbags raises assorted errors for bad CDR
        raise codecs.DecodeError(f"{topic}: CDR does not deserialise as {spec.type_name} ({type(error).__name__}: {error})") from None
    return spec.decode(msg)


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
class BagWriter:
    """A rosbag2 bag (MCAP storage) with a connection for every topic of `topics.TOPICS`.

    Use as a context manager; the bag is closed (metadata.yaml written, MCAP footer and
    index) on leaving it even after an exception, so what was written is kept.
    """

    def __init__(self, path: Path | str):
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists already: a bag is never overwritten")
        self.count = 0
        self._writer = None
        self._connections = {}

    def open(self) -> BagWriter:
        from rosbags.rosbag2 import StoragePlugin, Writer

        if self._writer is None:
            writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            writer.open()
            for topic in _topics().values():
                self._connections[topic.name] = writer.add_connection(topic.name, topic.type_name, typestore=_typestore(), offered_qos_profiles=[bag_qos(topic.qos)])
            writer.set_custom_data("aus_schema_version", str(codecs.SCHEMA_VERSION))
            self._writer = writer
        return self

    def write(self, topic: str, msg, stamp_ns: int) -> None:
        """Write one message: CDR bytes (as a raw subscription delivers them) or an rclpy message."""
        if self._writer is None:
            self.open()
        if not isinstance(msg, (bytes, bytearray, memoryview)):
            from rclpy.serialization import serialize_message

            msg = serialize_message(msg)
        try:
            connection = self._connections[topic]
        except KeyError:
            raise KeyError(f"{topic} is not an AUS topic ({', '.join(self._connections)})") from None
        self._writer.write(connection, int(stamp_ns), msg)
        self.count += 1

    def write_message(self, obj, stamp_ns: int | None = None) -> None:
        """Write one dataclass (GraphSnapshot, FailureBatch, TeacherStep, ...) on its topic, encoded by its codec."""
        topic = _topic_of(obj)
        stamp = getattr(obj, "stamp_ns", None) if stamp_ns is None else stamp_ns
        if stamp is None:
            raise ValueError(f"a {type(obj).__name__} has no stamp: give stamp_ns")
        self.write(topic, _topics()[topic].encode(obj), stamp)

    def close(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.close()

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()


def write_episode(path: Path | str, messages: EpisodeRecord | Iterable) -> Path:
    """Write one episode as a bag at `path`, in exactly the live encoding.

    `messages`: an EpisodeRecord, or dataclasses in the order of the step protocol
    (graph 0, then per step: teacher step if any, action, failures, metrics, graph; the summary last). A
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


_BAD_RECORD = (struct.error, ValueError, UnicodeDecodeError, KeyError)  # what garbage inside a record raises


class _Cut(Exception):
    def __init__(self, at: int, opcode: int | None = None, body=None):
        self.at, self.opcode, self.body = at, opcode, body


def _frames(buf, pos: int = 0) -> Iterator[tuple[int, memoryview]]:
    """(opcode, body) of the records in buf from pos; raises _Cut(opcode, partial body) at a cut record."""
    end = len(buf)
    while pos < end:
        if end - pos < _FRAME.size:
            raise _Cut(pos)
        opcode, length = _FRAME.unpack_from(buf, pos)
        pos += _FRAME.size
        if length > end - pos:
            raise _Cut(pos - _FRAME.size, opcode, buf[pos:])
        yield opcode, buf[pos : pos + length]
        pos += length


def _string(body, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", body, pos)
    if pos + 4 + n > len(body):
        raise ValueError("string overruns its record")
    return bytes(body[pos + 4 : pos + 4 + n]).decode(), pos + 4 + n


class McapScan:
    """One MCAP file read front to back; `problem` says what was wrong (None for a clean file)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.count = 0
        self.problem: str | None = None
        self._schemas: dict[int, str] = {}
        self._channels: dict[int, tuple[str, str, tuple]] = {}

    def messages(self) -> Iterator[RawMessage]:
        try:
            data = self.path.read_bytes()
        except OSError as error:
            self.problem = f"cannot read the file ({error.strerror or error})"
            return
        if data[: len(MCAP_MAGIC)] != MCAP_MAGIC:
            self.problem = f"not an MCAP file (no MCAP magic at the start of its {len(data)} bytes)"
            return
        cut = None
        try:
            for opcode, body in _frames(memoryview(data), len(MCAP_MAGIC)):
                if opcode == _OP_FOOTER:
                    return
                yield from self._record(opcode, body)
        except _Cut as error:
            cut = error
        except _BAD_RECORD as error:
            self.problem = f"corrupt MCAP record after {self.count} messages ({type(error).__name__}: {error})"
            return
        if cut is not None and cut.opcode == _OP_CHUNK:
            try:
                yield from self._chunk(cut.body, partial=True)
            except _BAD_RECORD:
                pass
        where = f" (the record at byte {cut.at} runs past the end)" if cut else " (no footer)"
        self.problem = f"MCAP file truncated after {self.count} messages{where}"

    def _record(self, opcode: int, body) -> Iterator[RawMessage]:
        if opcode == _OP_SCHEMA:
            (sid,) = struct.unpack_from("<H", body, 0)
            self._schemas[sid] = _string(body, 2)[0]
        elif opcode == _OP_CHANNEL:
            cid, sid = struct.unpack_from("<HH", body, 0)
            topic, pos = _string(body, 4)
            _, pos = _string(body, pos)  # message encoding (cdr)
            (meta_len,) = struct.unpack_from("<I", body, pos)
            meta, pos, end = {}, pos + 4, pos + 4 + meta_len
            while pos < end:
                key, pos = _string(body, pos)
                meta[key], pos = _string(body, pos)
            self._channels[cid] = (topic, self._schemas.get(sid, ""), _qos_of(meta.get("offered_qos_profiles", "")))
        elif opcode == _OP_MESSAGE:
            cid, _, log_time, _ = struct.unpack_from("<HIQQ", body, 0)
            topic, msgtype, qos = self._channels[cid]
            self.count += 1
            yield RawMessage(topic, msgtype, log_time, bytes(body[22:]), qos)
        elif opcode == _OP_CHUNK:
            yield from self._chunk(body)

    def _chunk(self, body, partial: bool = False) -> Iterator[RawMessage]:
        if len(body) < _CHUNK_HEAD.size + 4:
            return
        compression, pos = _string(body, _CHUNK_HEAD.size)
        (length,) = struct.unpack_from("<Q", body, pos)
        records = body[pos + 8 : pos + 8 + length]
        if compression:
            if partial:
                return  # a cut compressed chunk cannot be salvaged
            records = _decompress(body, compression, bytes(records))
        try:
            for opcode, inner in _frames(records):
                yield from self._record(opcode, inner)
        except _Cut:
            if not partial:
                raise ValueError("a chunk's records overrun the chunk") from None


def _decompress(body, compression: str, data: bytes) -> bytes:
    from mcap.records import Chunk
    from mcap.stream_reader import get_chunk_data_stream

    _, _, size, crc = _CHUNK_HEAD.unpack_from(body, 0)
    chunk = Chunk(compression=compression, data=data, message_end_time=0, message_start_time=0, uncompressed_crc=crc, uncompressed_size=size)
    try:
        stream, length = get_chunk_data_stream(chunk)
    except Exception as error:
        raise ValueError(f"cannot decompress a {compression} chunk: {error}") from None
    return stream.read(length)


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


def _checked(result, texts: list[str], content=None):
    """result, after a BagWarning per damaged file; BagError if damage left nothing readable."""
    if texts and not (result if content is None else content):
        raise BagError("; ".join(texts))
    for text in texts:
        warnings.warn(text, BagWarning, stacklevel=3)
    return result


@dataclass
class RawBag:
    """The raw messages of a bag (all its files), with the recorded types and QoS per topic."""

    messages: list[RawMessage]
    warnings: list[str] = field(default_factory=list)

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
    given, bag = Path(path), RawBag([])
    for file in bag_files(given):
        scan = McapScan(file)
        messages = list(scan.messages())
        problems = [p for p in (scan.problem, _metadata_problem(file, given)) if p]
        if problems:
            text = f"{file}: {'; '.join(problems)}; recovered {scan.count} messages"
            if strict:
                raise BagError(text)
            bag.warnings.append(text)
        bag.messages += messages
    return _checked(bag, bag.warnings, bag.messages)


# ----- reading: episodes ----------------------------------------------------------------------
@dataclass
class EpisodeRecord:
    """One episode as read from a bag: every message list in step order."""

    episode: int
    graphs: list[GraphSnapshot] = field(default_factory=list)
    failures: list[FailureBatch] = field(default_factory=list)
    actions: list[ActionList] = field(default_factory=list)
    teacher: list[TeacherStep] = field(default_factory=list)  # empty if the bag has no /aus/teacher
    metrics: list[StepMetrics] = field(default_factory=list)
    summary: EpisodeSummary | None = None
    source: Path | None = None  # the MCAP file it was read from
    damaged: bool = False  # read from a damaged file: its tail may be missing

    @property
    def gaps(self) -> str | None:
        """What the episode's data lacks (its summary, the graphs of some steps), or None if it is whole."""
        if self.summary is None:
            return "no summary"
        missing = sorted(set(range(self.summary.steps + 1)) - {g.step for g in self.graphs})
        return f"no graph of step {_ranges(missing)} (of 0..{self.summary.steps})" if missing else None

    @property
    def complete_data(self) -> bool:
        """Has its summary and a graph of every step 0..summary.steps."""
        return self.gaps is None

    @property
    def complete(self) -> bool:
        return self.complete_data and not self.damaged

    def messages(self) -> list:
        """All messages in step-protocol order: graph 0, then per step teacher step, action, failures, metrics, graph; summary."""
        ranked = [(m.step, rank, k, m) for rank, items in enumerate(self._per_step()) for k, m in enumerate(items)]
        ordered = [m for *_, m in sorted(ranked, key=lambda r: r[:3])]
        return ordered + ([self.summary] if self.summary is not None else [])

    def _add(self, obj) -> None:
        if isinstance(obj, EpisodeSummary):
            self.summary = obj
        else:
            {GraphSnapshot: self.graphs, FailureBatch: self.failures, TeacherStep: self.teacher, ActionList: self.actions, StepMetrics: self.metrics}[type(obj)].append(obj)

    def _per_step(self) -> tuple[list, ...]:
        """The per-step lists, in the order of one step of the protocol."""
        return self.teacher, self.actions, self.failures, self.metrics, self.graphs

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

    @property
    def damaged(self) -> bool:
        return bool(self.warnings)


def _file_episodes(file: Path, scan: McapScan) -> tuple[list[EpisodeRecord], int]:
    episodes, malformed = {}, 0
    for raw in scan.messages():
        if raw.topic not in _topics():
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

    Damaged files: strict raises BagError at the first; otherwise their episodes come back
    flagged `damaged` with a warning, and BagError is raised only if nothing was readable.
    """
    given, result = Path(path), EpisodeList()
    for file in bag_files(given):
        if file.parent != given and file.parent.name.partition("_")[0] == STRAGGLERS:  # stragglers, stragglers_1, ...
            result.left_out.append(file.parent)
            continue
        scan = McapScan(file)
        records, malformed = _file_episodes(file, scan)
        result.malformed += malformed
        problems = [p for p in (scan.problem, _metadata_problem(file, given)) if p]
        if problems:
            text = _damage(file, problems, scan.count, records)
            if strict:
                raise BagError(text)
            for record in records:
                record.damaged = True
            result.warnings.append(text)
        result.extend(records)
    return _checked(result, result.warnings)
