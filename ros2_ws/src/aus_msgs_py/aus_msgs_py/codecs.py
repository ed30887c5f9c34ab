"""Codecs between the project's dataclasses and standard ROS 2 message types.

Carriers (standard types only, so any ROS 2 tool and rosbags' Jazzy typestore read them):

| topic | type | why |
|---|---|---|
| /aus/graph | std_msgs/UInt8MultiArray | numeric tables as raw little-endian sections: one copy each way; `layout.dim` is the section table (label "name:dtype", size = element count, stride = byte offset), so the payload is self-describing. Int32MultiArray would be the obvious choice but rclpy serialises its data element by element (50 ms for 10,000 nodes against 1 ms). |
| /aus/failures | diagnostic_msgs/DiagnosticArray | the idiomatic carrier of "which component failed, when, why": one ERROR status per failed node (name aus/node/ID, message = cause) after an OK status with the batch's episode, step and count |
| /aus/action | diagnostic_msgs/DiagnosticArray | header stamp + one status: message = policy, values episode, step, v, u, latency_ns |
| /aus/metrics | diagnostic_msgs/DiagnosticArray | header stamp + key-values f, f0, r_t |
| /aus/episode | std_msgs/String | the episode summary as JSON (the same line `aus-sim` prints) |

Every message carries SCHEMA_VERSION. Decoders accept any object with the message's
fields (rclpy messages, or rosbags' deserialised ones) and raise `DecodeError`, and only
that, for anything malformed or of another schema version; its message says what is wrong.
"""

from __future__ import annotations

import json
import math

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import MultiArrayDimension, String, UInt8MultiArray

from .messages import EpisodeSummary, Failure, FailureBatch, GraphSnapshot, RecoveryAction, StepMetrics

SCHEMA_VERSION = 1
OK, ERROR = b"\x00", b"\x02"


class DecodeError(ValueError):
    """A message that is malformed, incomplete or of another schema version."""


# ----- helpers -------------------------------------------------------------------------------
def _stamp(stamp_ns: int) -> Time:
    return Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def _stamp_ns(header) -> int:
    try:
        return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
    except (AttributeError, TypeError, ValueError) as error:
        raise DecodeError(f"bad header stamp: {error}") from None


def _key_values(values: dict) -> list:
    return [KeyValue(key=k, value=str(v)) for k, v in values.items()]


def _status_values(status, what: str, keys: tuple[str, ...]) -> dict[str, str]:
    """The key-values of a status, checking the schema version and that `keys` are present."""
    try:
        values = {str(kv.key): str(kv.value) for kv in status.values}
    except (AttributeError, TypeError) as error:
        raise DecodeError(f"{what}: status values are not key-value pairs ({error})") from None
    if "schema" not in values:
        raise DecodeError(f"{what}: no schema version (expected schema={SCHEMA_VERSION})")
    if values["schema"] != str(SCHEMA_VERSION):
        raise DecodeError(f"{what}: schema version {values['schema']!r}, this build reads {SCHEMA_VERSION}")
    missing = [k for k in keys if k not in values]
    if missing:
        raise DecodeError(f"{what}: missing {', '.join(missing)}")
    return values


def _number(values: dict, key: str, what: str, kind=int):
    try:
        value = kind(values[key])
    except ValueError:
        raise DecodeError(f"{what}: {key}={values[key]!r} is not {'an integer' if kind is int else 'a number'}") from None
    if kind is float and not math.isfinite(value):
        raise DecodeError(f"{what}: {key}={values[key]!r} is not finite")
    return value


def _statuses(msg, what: str, name: str) -> list:
    try:
        statuses = list(msg.status)
    except (AttributeError, TypeError):
        raise DecodeError(f"{what}: not a DiagnosticArray (no status list)") from None
    if not statuses or getattr(statuses[0], "name", None) != name:
        raise DecodeError(f"{what}: expected a first status named {name!r}")
    return statuses


# ----- graph ----------------------------------------------------------------------------------
_HEADER_FIELDS = ("schema", "episode", "step", "stamp_ns", "n_nodes", "n_edges", "horizon")
# (field, dtype, length as a function of (n_nodes, n_edges))
_GRAPH_SECTIONS = (
    ("node_type", "i1", lambda n, e: n),
    ("node_state", "i1", lambda n, e: n),
    ("capacity", "<i4", lambda n, e: None),  # n x slots
    ("share", "<i8", lambda n, e: n),
    ("failed_at", "<i8", lambda n, e: n),
    ("src", "<i4", lambda n, e: e),
    ("dst", "<i4", lambda n, e: e),
    ("edge_type", "i1", lambda n, e: e),
)


def encode_graph(snapshot: GraphSnapshot) -> UInt8MultiArray:
    n, e = len(snapshot.names), len(snapshot.src)
    header = np.array([SCHEMA_VERSION, snapshot.episode, snapshot.step, snapshot.stamp_ns, n, e, snapshot.horizon], "<i8")
    names = "\n".join(snapshot.names).encode()
    sections = [("header", "<i8", header.tobytes())]
    sections += [(name, dtype, np.ascontiguousarray(getattr(snapshot, name), dtype).tobytes()) for name, dtype, _ in _GRAPH_SECTIONS]
    sections.append(("names", "utf8", names))
    msg = UInt8MultiArray()
    offset = 0
    for name, dtype, payload in sections:
        size = len(payload) // np.dtype(dtype).itemsize if dtype != "utf8" else len(payload)
        msg.layout.dim.append(MultiArrayDimension(label=f"{name}:{dtype}", size=size, stride=offset))
        offset += len(payload)
    msg.data = b"".join(payload for _, _, payload in sections)
    return msg


def decode_graph(msg) -> GraphSnapshot:
    what = "graph snapshot"
    try:
        dims = [(str(d.label), int(d.size), int(d.stride)) for d in msg.layout.dim]
        data = memoryview(bytes(msg.data)) if not isinstance(msg.data, np.ndarray) else memoryview(msg.data.tobytes())
    except (AttributeError, TypeError, ValueError) as error:
        raise DecodeError(f"{what}: not a UInt8MultiArray with a section table ({error})") from None
    table = {}
    for label, size, offset in dims:
        name, _, dtype = label.partition(":")
        try:
            itemsize = 1 if dtype == "utf8" else np.dtype(dtype).itemsize
        except TypeError:
            raise DecodeError(f"{what}: section {name!r} has unknown dtype {dtype!r}") from None
        if offset < 0 or size < 0 or offset + size * itemsize > len(data):
            raise DecodeError(f"{what}: section {name!r} ({size} x {itemsize} bytes at {offset}) overruns the {len(data)}-byte payload")
        table[name] = (dtype, bytes(data[offset : offset + size * itemsize]))
    if "header" not in table:
        raise DecodeError(f"{what}: no header section (is this an AUS graph message?)")
    header = np.frombuffer(table["header"][1], "<i8")
    if len(header) != len(_HEADER_FIELDS):
        raise DecodeError(f"{what}: header has {len(header)} fields, expected {len(_HEADER_FIELDS)}")
    fields = dict(zip(_HEADER_FIELDS, header.tolist()))
    if fields["schema"] != SCHEMA_VERSION:
        raise DecodeError(f"{what}: schema version {fields['schema']}, this build reads {SCHEMA_VERSION}")
    n, e = fields["n_nodes"], fields["n_edges"]
    if n < 1 or e < 0:
        raise DecodeError(f"{what}: header says {n} nodes and {e} links")
    arrays = {}
    for name, dtype, length in _GRAPH_SECTIONS:
        if name not in table:
            raise DecodeError(f"{what}: missing section {name!r}")
        array = np.frombuffer(table[name][1], table[name][0]).astype(np.dtype(dtype).newbyteorder("="))
        expected = length(n, e)
        if name == "capacity":
            if len(array) % n:
                raise DecodeError(f"{what}: capacity has {len(array)} entries, not a multiple of {n} nodes")
            array = array.reshape(n, -1)
        elif len(array) != expected:
            raise DecodeError(f"{what}: {name} has {len(array)} entries, expected {expected}")
        arrays[name] = array
    if "names" not in table:
        raise DecodeError(f"{what}: missing section 'names'")
    try:
        names = tuple(table["names"][1].decode().split("\n")) if n else ()
    except UnicodeDecodeError:
        raise DecodeError(f"{what}: node names are not UTF-8") from None
    if len(names) != n:
        raise DecodeError(f"{what}: {len(names)} node names for {n} nodes")
    if e and (min(arrays["src"].min(), arrays["dst"].min()) < 0 or max(arrays["src"].max(), arrays["dst"].max()) >= n):
        raise DecodeError(f"{what}: a link refers to a node outside 0..{n - 1}")
    return GraphSnapshot(fields["episode"], fields["step"], fields["stamp_ns"], names, **arrays, horizon=fields["horizon"])


# ----- failures -------------------------------------------------------------------------------
def encode_failures(batch: FailureBatch) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.stamp = _stamp(batch.stamp_ns)
    msg.status.append(
        DiagnosticStatus(
            level=OK,
            name="aus/failures",
            message=f"{len(batch.failures)} node(s) failed",
            values=_key_values({"schema": SCHEMA_VERSION, "episode": batch.episode, "step": batch.step, "count": len(batch.failures)}),
        )
    )
    for f in batch.failures:
        msg.status.append(
            DiagnosticStatus(level=ERROR, name=f"aus/node/{f.name}", message=f.cause, hardware_id=f.name, values=_key_values({"schema": SCHEMA_VERSION, "node": f.node}))
        )
    return msg


def decode_failures(msg) -> FailureBatch:
    what = "failure batch"
    statuses = _statuses(msg, what, "aus/failures")
    head = _status_values(statuses[0], what, ("episode", "step", "count"))
    count = _number(head, "count", what)
    if count != len(statuses) - 1:
        raise DecodeError(f"{what}: announces {count} failure(s) but carries {len(statuses) - 1}")
    failures = []
    for k, status in enumerate(statuses[1:]):
        values = _status_values(status, f"{what}, failure {k}", ("node",))
        failures.append(Failure(_number(values, "node", what), str(status.hardware_id), str(status.message)))
    return FailureBatch(_number(head, "episode", what), _number(head, "step", what), _stamp_ns(msg.header), tuple(failures))


# ----- actions and metrics --------------------------------------------------------------------
def _single_status(name: str, stamp_ns: int, message: str, values: dict) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.stamp = _stamp(stamp_ns)
    msg.status.append(DiagnosticStatus(level=OK, name=name, message=message, values=_key_values({"schema": SCHEMA_VERSION, **values})))
    return msg


def encode_action(action: RecoveryAction) -> DiagnosticArray:
    values = {"episode": action.episode, "step": action.step, "v": action.v, "u": action.u, "latency_ns": action.latency_ns}
    return _single_status("aus/action", action.stamp_ns, action.policy, values)


def decode_action(msg) -> RecoveryAction:
    what = "recovery action"
    status = _statuses(msg, what, "aus/action")[0]
    values = _status_values(status, what, ("episode", "step", "v", "u", "latency_ns"))
    ints = {k: _number(values, k, what) for k in ("episode", "step", "v", "u", "latency_ns")}
    return RecoveryAction(stamp_ns=_stamp_ns(msg.header), policy=str(status.message), **ints)


def encode_metrics(m: StepMetrics) -> DiagnosticArray:
    values = {"episode": m.episode, "step": m.step, "f": repr(float(m.f)), "f0": repr(float(m.f0)), "r_t": repr(float(m.r_t))}
    return _single_status("aus/metrics", m.stamp_ns, f"f/f0 = {m.ratio:.3f}", values)


def decode_metrics(msg) -> StepMetrics:
    what = "step metrics"
    values = _status_values(_statuses(msg, what, "aus/metrics")[0], what, ("episode", "step", "f", "f0", "r_t"))
    return StepMetrics(
        episode=_number(values, "episode", what),
        step=_number(values, "step", what),
        stamp_ns=_stamp_ns(msg.header),
        **{k: _number(values, k, what, float) for k in ("f", "f0", "r_t")},
    )


# ----- episode summary ------------------------------------------------------------------------
_SUMMARY_FIELDS = tuple(f for f in EpisodeSummary.__dataclass_fields__ if f != "extra")


def summary_dict(summary: EpisodeSummary) -> dict:
    """The summary as one flat JSON-ready dict (what `aus-sim` prints per episode)."""
    return {**{f: getattr(summary, f) for f in _SUMMARY_FIELDS}, **summary.extra}


def encode_summary(summary: EpisodeSummary) -> String:
    return String(data=json.dumps({"schema": SCHEMA_VERSION, **summary_dict(summary)}))


def decode_summary(msg) -> EpisodeSummary:
    what = "episode summary"
    try:
        fields = json.loads(msg.data)
    except (AttributeError, TypeError, ValueError) as error:
        raise DecodeError(f"{what}: not a JSON object ({error})") from None
    if not isinstance(fields, dict):
        raise DecodeError(f"{what}: not a JSON object")
    if fields.pop("schema", None) != SCHEMA_VERSION:
        raise DecodeError(f"{what}: schema version missing or not {SCHEMA_VERSION}")
    missing = [f for f in _SUMMARY_FIELDS if f not in fields]
    if missing:
        raise DecodeError(f"{what}: missing {', '.join(missing)}")
    core = {f: fields.pop(f) for f in _SUMMARY_FIELDS}
    return EpisodeSummary(**core, extra=fields)
