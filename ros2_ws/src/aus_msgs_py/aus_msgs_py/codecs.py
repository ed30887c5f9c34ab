"""Codecs between the project's dataclasses and standard ROS 2 message types.

Carriers (standard types only, so any ROS 2 tool and rosbags' Jazzy typestore read them):

| topic | type | why |
|---|---|---|
| /aus/graph | std_msgs/UInt8MultiArray | numeric tables as raw little-endian sections: one copy each way; `layout.dim` is the section table (label "name:dtype", size = element count, stride = byte offset), so the payload is self-describing. Int32MultiArray would be the obvious choice but rclpy serialises its data element by element (50 ms for 10,000 nodes against 1 ms). Schema 2 adds the budget B to the header (a schema 1 graph reads as B = 1). |
| /aus/failures | diagnostic_msgs/DiagnosticArray | the idiomatic carrier of "which component failed, when, why": one ERROR status per failed node (name aus/node/ID, message = cause) after an OK status with the batch's episode, step and count |
| /aus/action | diagnostic_msgs/DiagnosticArray | schema 2 (`ActionList`): header stamp + one status: message = policy, values episode, step, count, v and u (the ordered list's nodes as space-separated integers; empty for a no-op), latency_ns. Schema 1 (one action: v, u, with v = u = -1 for a no-op) still decodes, as a list of at most one. The carrier type is unchanged, so bags of either schema read alike, and a node of the other schema gets a clear decode error instead of silently not matching; a list of 55 actions is a 658-byte CDR message (codec cost in the README). |
| /aus/teacher | std_msgs/UInt8MultiArray | the graph's section table: header (schema, episode, step, stamp_ns, n_pairs M, n_paths K, dim D, active_path), pv and pu (M), probs (M + 1, the no-op first), path_embeddings (K x D, row-major), value, policy. Added under schema version 1: the topic is additive and the other messages are unchanged, so older bags (without it) still read. |
| /aus/applied | diagnostic_msgs/DiagnosticArray | what the simulator did with a step's answer (`AppliedActions`): header stamp + an OK status (message = the answer's policy; values episode, step, count, v and u: the applied actions in order, as /aus/action's lists; rejected: how many follow), then one WARN status per rejected action (name aus/rejected, message = the reason, values v, u). Added under schema version 2: the topic is additive, so older bags (without it) still read. |
| /aus/metrics | diagnostic_msgs/DiagnosticArray | header stamp + key-values f, f0, r_t |
| /aus/episode | std_msgs/String | the episode summary as JSON (the same line `aus-sim` prints) |

Every message carries SCHEMA_VERSION (2: action lists and the graph's budget, SPEC 2.7).
Decoders read every version of READABLE_SCHEMAS (1 and 2: bags of schema 1 still read,
replay and train). They accept any object with the message's fields (rclpy messages, or
rosbags' deserialised ones) and raise `DecodeError`, and only that, for anything malformed
or of an unknown schema version; its message says what is wrong.

Bounds (SPEC 5: bad input gets a clear error). A message that is well-formed but absurd is
refused the same way: every id, step, count, array size and index is range-checked against
the limits below (an episode id of 300 digits, a negative step, a list announcing 10^12
actions, a node type that does not exist), so every node counts it as malformed instead of
meeting it later as an exception (a file name too long, an overflow, a huge allocation).
The limits are far beyond what the system produces (1,000x its largest tested swarm).

Signatures (`aus_msgs_py.auth`) ride where these decoders do not look (a last "auth:utf8"
section, a DiagnosticArray's header.frame_id, the summary's "auth" key, which
`decode_summary` drops), so signed and unsigned messages decode alike.
"""

from __future__ import annotations

import json
import math

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import MultiArrayDimension, String, UInt8MultiArray

from . import auth
from .messages import (
    NO_NODE,
    ActionList,
    AppliedActions,
    EpisodeSummary,
    Failure,
    FailureBatch,
    GraphSnapshot,
    Rejection,
    StepMetrics,
    TeacherStep,
)

SCHEMA_VERSION = 2  # what this build writes
READABLE_SCHEMAS = (1, 2)  # what it reads
OK, WARN, ERROR = b"\x00", b"\x01", b"\x02"

# ----- bounds: what a decoded message may hold (module docstring) ------------------------------
MAX_EPISODE = 2**31 - 1  # episode ids 0..MAX_EPISODE (aus-sim counts from 0)
MAX_STEP = 1_000_000  # steps and horizons 0..MAX_STEP (the paper's horizon is 50)
MAX_NODES = 10_000_000  # nodes of a swarm; node indices 0..MAX_NODES - 1 (the largest tested: 10,000)
MAX_EDGES = 2**31 - 1  # links of a graph (int32 indices)
MAX_ACTIONS = MAX_NODES  # actions in one answer, and the budget B (B <= N in practice)
MAX_PAIRS = 2**31 - 1  # candidate pairs of a teacher step
MAX_PATHS, MAX_DIM = 64, 65_536  # meta-paths and embedding width of a teacher step (4 and 128 today)
MAX_SLOTS = 64  # capacity slots per node (14 today: 2 per link type)
MAX_TEXT = 4096  # characters of a policy name, a node name, a failure cause, a scenario
MAX_INT64 = 2**63 - 1  # stamps, latencies, seeds and counters are non-negative int64
N_NODE_TYPES, N_NODE_STATES, N_EDGE_TYPES = 4, 3, 7  # aus_sim.model's S/D/I/T, active/failed/standby, link types


class DecodeError(ValueError):
    """A message that is malformed, incomplete or of another schema version."""


def _readable(schema, what: str) -> int:
    """The schema version as an int, if this build reads it; DecodeError otherwise."""
    if str(schema) not in {str(v) for v in READABLE_SCHEMAS}:
        readable = " and ".join(str(v) for v in READABLE_SCHEMAS)
        raise DecodeError(f"{what}: schema version {schema!r}, this build reads {readable}")
    return int(schema)


# ----- helpers -------------------------------------------------------------------------------
def _stamp(stamp_ns: int) -> Time:
    return Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def _stamp_ns(header) -> int:
    try:
        sec, nanosec = int(header.stamp.sec), int(header.stamp.nanosec)
    except (AttributeError, TypeError, ValueError) as error:
        raise DecodeError(f"bad header stamp: {error}") from None
    _bounded(sec, "stamp.sec", "header stamp", 0, MAX_INT64 // 1_000_000_000 - 1)
    return sec * 1_000_000_000 + _bounded(nanosec, "stamp.nanosec", "header stamp", 0, 999_999_999)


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
    _readable(values["schema"], what)
    missing = [k for k in keys if k not in values]
    if missing:
        raise DecodeError(f"{what}: missing {', '.join(missing)}")
    return values


def _shown(value) -> str:
    """A value for an error message, a long one cut (an id of 300 digits shows as 12 and its length)."""
    text = repr(value)
    return text if len(text) <= 40 else f"{text[:24]}... ({len(text)} characters)"


def _bounded(value, key: str, what: str, low, high):
    """value if low <= value <= high (either may be None: unbounded), else DecodeError."""
    if (low is not None and value < low) or (high is not None and value > high):
        span = (
            f"{low}..{high}"
            if low is not None and high is not None
            else f">= {low}"
            if low is not None
            else f"<= {high}"
        )
        raise DecodeError(f"{what}: {key}={_shown(value)} is out of range ({span})")
    return value


def _number(values: dict, key: str, what: str, kind=int, low=0, high=MAX_INT64):
    """values[key] as an int (or a finite float) within low..high."""
    try:
        value = kind(values[key])
    except ValueError:
        raise DecodeError(
            f"{what}: {key}={_shown(values[key])} is not {'an integer' if kind is int else 'a number'}"
        ) from None
    if kind is float and not math.isfinite(value):
        raise DecodeError(f"{what}: {key}={values[key]!r} is not finite")
    return _bounded(value, key, what, low, high)


def _text(value, key: str, what: str) -> str:
    text = str(value)
    if len(text) > MAX_TEXT:
        raise DecodeError(f"{what}: {key} has {len(text)} characters (at most {MAX_TEXT})")
    return text


def _episode_step(values: dict, what: str) -> tuple[int, int]:
    return _number(values, "episode", what, high=MAX_EPISODE), _number(values, "step", what, high=MAX_STEP)


def _statuses(msg, what: str, name: str) -> list:
    try:
        statuses = list(msg.status)
    except (AttributeError, TypeError):
        raise DecodeError(f"{what}: not a DiagnosticArray (no status list)") from None
    if not statuses or getattr(statuses[0], "name", None) != name:
        raise DecodeError(f"{what}: expected a first status named {name!r}")
    return statuses


# ----- section tables (graph and teacher) -----------------------------------------------------
def _pack(sections) -> UInt8MultiArray:
    """Sections (name, dtype, array, or text for dtype utf8) as raw bytes, `layout.dim` their table."""
    payloads = [
        (name, dtype, value.encode() if dtype == "utf8" else np.ascontiguousarray(value, dtype).tobytes())
        for name, dtype, value in sections
    ]
    msg = UInt8MultiArray()
    offset = 0
    for name, dtype, payload in payloads:
        size = len(payload) // np.dtype(dtype).itemsize if dtype != "utf8" else len(payload)
        msg.layout.dim.append(MultiArrayDimension(label=f"{name}:{dtype}", size=size, stride=offset))
        offset += len(payload)
    msg.data = b"".join(payload for _, _, payload in payloads)
    return msg


def _unpack(msg, what: str) -> dict[str, tuple[str, bytes]]:
    """name -> (dtype, bytes) of a section table, each section checked to lie inside the payload."""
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
        except (TypeError, ValueError, SyntaxError):  # what numpy raises for a string that is no dtype
            raise DecodeError(f"{what}: section {name!r} has unknown dtype {dtype!r}") from None
        if offset < 0 or size < 0 or offset + size * itemsize > len(data):
            raise DecodeError(
                f"{what}: section {name!r} ({size} x {itemsize} bytes at {offset}) overruns the {len(data)}-byte payload"
            )
        table[name] = (dtype, bytes(data[offset : offset + size * itemsize]))
    return table


def _section(table: dict, name: str, dtype: str, what: str, length: int | None = None):
    """Section `name` as a native-order array of `dtype` (any byte order recorded), or text for utf8;
    DecodeError if it is missing, of another type, or (given `length`) not of that many entries."""
    if name not in table:
        raise DecodeError(f"{what}: missing section {name!r}")
    recorded, payload = table[name]
    if dtype == "utf8" or recorded == "utf8":
        if recorded != dtype:
            raise DecodeError(f"{what}: section {name!r} is {recorded}, expected {dtype}")
        try:
            return payload.decode()
        except UnicodeDecodeError:
            raise DecodeError(f"{what}: section {name!r} is not UTF-8") from None
    native = np.dtype(dtype).newbyteorder("=")
    if np.dtype(recorded).newbyteorder("=") != native:
        raise DecodeError(f"{what}: section {name!r} is {recorded}, expected {dtype}")
    array = np.frombuffer(payload, recorded).astype(native)
    if length is not None and len(array) != length:
        raise DecodeError(f"{what}: {name} has {len(array)} entries, expected {length}")
    return array


def _header(table: dict, fields: tuple[str, ...], what: str, since: dict[str, int] | None = None) -> dict[str, int]:
    """The int64 header section as {field: value}, of a readable schema version (its first field).
    `since` names fields added in a later version (field -> version): older headers lack them."""
    if "header" not in table:
        raise DecodeError(f"{what}: no header section (is this an AUS {what}?)")
    header = _section(table, "header", "<i8", what)
    if not len(header):
        raise DecodeError(f"{what}: empty header")
    schema = _readable(int(header[0]), what)
    fields = tuple(f for f in fields if (since or {}).get(f, 1) <= schema)
    if len(header) != len(fields):
        raise DecodeError(f"{what}: header has {len(header)} fields, expected {len(fields)} for schema {schema}")
    return dict(zip(fields, header.tolist()))


# ----- graph ----------------------------------------------------------------------------------
_GRAPH_HEADER = ("schema", "episode", "step", "stamp_ns", "n_nodes", "n_edges", "horizon", "budget")
_GRAPH_SINCE = {"budget": 2}  # schema 1 graphs have no budget: B = 1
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
    header = [
        SCHEMA_VERSION,
        snapshot.episode,
        snapshot.step,
        snapshot.stamp_ns,
        n,
        e,
        snapshot.horizon,
        snapshot.budget,
    ]
    sections = [("header", "<i8", header)] + [
        (name, dtype, getattr(snapshot, name)) for name, dtype, _ in _GRAPH_SECTIONS
    ]
    return _pack(sections + [("names", "utf8", "\n".join(snapshot.names))])


def _header_bounds(fields: dict, what: str, bounds: dict) -> None:
    for key, (low, high) in bounds.items():
        if key in fields:
            _bounded(fields[key], key, what, low, high)


def _values_within(array, name: str, what: str, low: int, high: int | None = None) -> None:
    """Every entry of an integer array within low..high (high None: unbounded)."""
    if len(array) and (array.min() < low or (high is not None and array.max() > high)):
        bad = array.min() if array.min() < low else array.max()
        raise DecodeError(
            f"{what}: {name} has an entry {int(bad)} out of range ({low}..{'' if high is None else high})"
        )


_GRAPH_BOUNDS = {"episode": (0, MAX_EPISODE), "step": (0, MAX_STEP), "stamp_ns": (0, MAX_INT64), "n_nodes": (1, MAX_NODES),
                 "n_edges": (0, MAX_EDGES), "horizon": (0, MAX_STEP), "budget": (1, MAX_ACTIONS)}  # fmt: skip


def decode_graph(msg) -> GraphSnapshot:
    what = "graph snapshot"
    table = _unpack(msg, what)
    fields = _header(table, _GRAPH_HEADER, what, _GRAPH_SINCE)
    n, e, budget = fields["n_nodes"], fields["n_edges"], fields.get("budget", 1)
    if n < 1 or e < 0:
        raise DecodeError(f"{what}: header says {n} nodes and {e} links")
    if budget < 1:
        raise DecodeError(f"{what}: header says a budget of {budget} actions per step (at least 1)")
    _header_bounds(fields, what, _GRAPH_BOUNDS)
    if fields["horizon"] and fields["step"] > fields["horizon"]:
        raise DecodeError(f"{what}: step {fields['step']} is beyond the horizon {fields['horizon']}")
    arrays = {name: _section(table, name, dtype, what, length(n, e)) for name, dtype, length in _GRAPH_SECTIONS}
    if len(arrays["capacity"]) % n or not 1 <= len(arrays["capacity"]) // n <= MAX_SLOTS:
        raise DecodeError(
            f"{what}: capacity has {len(arrays['capacity'])} entries, not 1..{MAX_SLOTS} slots for each of {n} nodes"
        )
    arrays["capacity"] = arrays["capacity"].reshape(n, -1)
    names = tuple(_section(table, "names", "utf8", what).split("\n"))
    if len(names) != n:
        raise DecodeError(f"{what}: {len(names)} node names for {n} nodes")
    if e and (min(arrays["src"].min(), arrays["dst"].min()) < 0 or max(arrays["src"].max(), arrays["dst"].max()) >= n):
        raise DecodeError(f"{what}: a link refers to a node outside 0..{n - 1}")
    for name, low, high in (("node_type", 0, N_NODE_TYPES - 1), ("node_state", 0, N_NODE_STATES - 1), ("edge_type", 0, N_EDGE_TYPES - 1),
                            ("failed_at", -1, MAX_STEP), ("share", 0, None)):  # fmt: skip
        _values_within(arrays[name], name, what, low, high)
    _values_within(arrays["capacity"].ravel(), "capacity", what, 0)
    return GraphSnapshot(
        fields["episode"], fields["step"], fields["stamp_ns"], names, **arrays, horizon=fields["horizon"], budget=budget
    )


# ----- teacher --------------------------------------------------------------------------------
_TEACHER_HEADER = ("schema", "episode", "step", "stamp_ns", "n_pairs", "n_paths", "dim", "active_path")
_PROBS_TOLERANCE = 1e-3  # how far from 1 a decoded distribution may sum (float32 rounding)


def encode_teacher(step: TeacherStep) -> UInt8MultiArray:
    k, d = np.shape(step.path_embeddings)
    header = [SCHEMA_VERSION, step.episode, step.step, step.stamp_ns, len(step.pv), k, d, step.active_path]
    sections = [("header", "<i8", header), ("pv", "<i4", step.pv), ("pu", "<i4", step.pu), ("probs", "<f4", step.probs)]
    return _pack(
        sections
        + [
            ("path_embeddings", "<f4", step.path_embeddings),
            ("value", "<f4", [step.value]),
            ("policy", "utf8", step.policy),
        ]
    )


def decode_teacher(msg) -> TeacherStep:
    what = "teacher step"
    table = _unpack(msg, what)
    fields = _header(table, _TEACHER_HEADER, what)
    m, k, d, active = fields["n_pairs"], fields["n_paths"], fields["dim"], fields["active_path"]
    if m < 0 or k < 1 or d < 1:
        raise DecodeError(f"{what}: header says {m} pairs and {k} meta-paths of dimension {d}")
    if not 0 <= active < k:
        raise DecodeError(f"{what}: active meta-path {active} outside 0..{k - 1}")
    _header_bounds(fields, what, {"episode": (0, MAX_EPISODE), "step": (0, MAX_STEP), "stamp_ns": (0, MAX_INT64),
                                  "n_pairs": (0, MAX_PAIRS), "n_paths": (1, MAX_PATHS), "dim": (1, MAX_DIM)})  # fmt: skip
    pv, pu = (_section(table, name, "<i4", what, m) for name in ("pv", "pu"))
    if m and min(pv.min(), pu.min()) < 0:
        raise DecodeError(f"{what}: a candidate pair refers to a negative node index")
    _values_within(pv, "pv", what, 0, MAX_NODES - 1)
    _values_within(pu, "pu", what, 0, MAX_NODES - 1)
    probs = _section(table, "probs", "<f4", what, m + 1)
    if not np.isfinite(probs).all():
        raise DecodeError(f"{what}: probs has non-finite entries")
    if probs.min() < 0:
        raise DecodeError(f"{what}: probs has negative entries (min {probs.min():.6g})")
    total = float(probs.sum(dtype=np.float64))
    if abs(total - 1) > _PROBS_TOLERANCE:
        raise DecodeError(f"{what}: probs sum to {total:.6g}, not 1")
    embeddings = _section(table, "path_embeddings", "<f4", what, k * d)
    if not np.isfinite(embeddings).all():
        raise DecodeError(f"{what}: path_embeddings has non-finite entries")
    [value] = _section(table, "value", "<f4", what, 1).tolist()
    if not math.isfinite(value):
        raise DecodeError(f"{what}: value {value} is not finite")
    policy = _text(_section(table, "policy", "utf8", what), "policy", what)
    return TeacherStep(
        fields["episode"],
        fields["step"],
        fields["stamp_ns"],
        pv,
        pu,
        probs,
        embeddings.reshape(k, d),
        active,
        value,
        policy,
    )


# ----- failures -------------------------------------------------------------------------------
def encode_failures(batch: FailureBatch) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.stamp = _stamp(batch.stamp_ns)
    msg.status.append(
        DiagnosticStatus(
            level=OK,
            name="aus/failures",
            message=f"{len(batch.failures)} node(s) failed",
            values=_key_values(
                {"schema": SCHEMA_VERSION, "episode": batch.episode, "step": batch.step, "count": len(batch.failures)}
            ),
        )
    )
    for f in batch.failures:
        msg.status.append(
            DiagnosticStatus(
                level=ERROR,
                name=f"aus/node/{f.name}",
                message=f.cause,
                hardware_id=f.name,
                values=_key_values({"schema": SCHEMA_VERSION, "node": f.node}),
            )
        )
    return msg


def decode_failures(msg) -> FailureBatch:
    what = "failure batch"
    statuses = _statuses(msg, what, "aus/failures")
    head = _status_values(statuses[0], what, ("episode", "step", "count"))
    episode, step = _episode_step(head, what)
    count = _number(head, "count", what, high=MAX_NODES)
    if count != len(statuses) - 1:
        raise DecodeError(f"{what}: announces {count} failure(s) but carries {len(statuses) - 1}")
    failures = []
    for k, status in enumerate(statuses[1:]):
        where = f"{what}, failure {k}"
        values = _status_values(status, where, ("node",))
        node = _number(values, "node", where, high=MAX_NODES - 1)
        failures.append(Failure(node, _text(status.hardware_id, "name", where), _text(status.message, "cause", where)))
    return FailureBatch(episode, step, _stamp_ns(msg.header), tuple(failures))


# ----- actions and metrics --------------------------------------------------------------------
def _single_status(name: str, stamp_ns: int, message: str, values: dict) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.stamp = _stamp(stamp_ns)
    msg.status.append(
        DiagnosticStatus(level=OK, name=name, message=message, values=_key_values({"schema": SCHEMA_VERSION, **values}))
    )
    return msg


def _node_list(values: dict, key: str, count: int, what: str) -> tuple[int, ...]:
    """The space-separated node indices of `key`: `count` integers in 0..MAX_NODES - 1."""
    try:
        nodes = tuple(int(x) for x in values[key].split())
    except ValueError:
        raise DecodeError(f"{what}: {key}={values[key][:80]!r} is not a list of integers") from None
    if len(nodes) != count:
        raise DecodeError(f"{what}: {key} has {len(nodes)} entries, the list announces {count}")
    if nodes and min(nodes) < 0:
        raise DecodeError(f"{what}: {key} has a negative node index ({_shown(min(nodes))}); a no-op is an empty list")
    if nodes and max(nodes) >= MAX_NODES:
        raise DecodeError(f"{what}: {key} has a node index {_shown(max(nodes))} out of range (0..{MAX_NODES - 1})")
    return nodes


def encode_action(action: ActionList) -> DiagnosticArray:
    """The schema 2 answer: the ordered list (module docstring)."""
    values = {"episode": action.episode, "step": action.step, "count": len(action.v),
              "v": " ".join(map(str, action.v)), "u": " ".join(map(str, action.u)), "latency_ns": action.latency_ns}  # fmt: skip
    return _single_status("aus/action", action.stamp_ns, action.policy, values)


def decode_action(msg) -> ActionList:
    """An ActionList from a schema 2 list or a schema 1 single action (at most one entry)."""
    what = "recovery action"
    status = _statuses(msg, what, "aus/action")[0]
    values = _status_values(status, what, ("episode", "step", "v", "u", "latency_ns"))
    episode, step = _episode_step(values, what)
    latency_ns = _number(values, "latency_ns", what)
    if int(values["schema"]) == 1:
        v = _number(values, "v", what, low=NO_NODE, high=MAX_NODES - 1)
        u = _number(values, "u", what, low=NO_NODE if v == NO_NODE else 0, high=MAX_NODES - 1)
        v, u = ((), ()) if v == NO_NODE else ((v,), (u,))
    else:
        if "count" not in values:
            raise DecodeError(f"{what}: missing count")
        count = _number(values, "count", what, low=None, high=MAX_ACTIONS)
        if count < 0:
            raise DecodeError(f"{what}: count={count} is negative")
        v, u = (_node_list(values, key, count, what) for key in ("v", "u"))
    policy = _text(status.message, "policy", what)
    return ActionList(
        episode=episode, step=step, stamp_ns=_stamp_ns(msg.header), v=v, u=u, policy=policy, latency_ns=latency_ns
    )


def encode_applied(applied: AppliedActions) -> DiagnosticArray:
    """What the simulator applied in one step, then its rejections (module docstring)."""
    values = {"episode": applied.episode, "step": applied.step, "count": len(applied.v), "v": " ".join(map(str, applied.v)),
              "u": " ".join(map(str, applied.u)), "rejected": len(applied.rejected)}  # fmt: skip
    msg = _single_status("aus/applied", applied.stamp_ns, applied.policy, values)
    for r in applied.rejected:
        msg.status.append(
            DiagnosticStatus(
                level=WARN,
                name="aus/rejected",
                message=r.reason,
                values=_key_values({"schema": SCHEMA_VERSION, "v": r.v, "u": r.u}),
            )
        )
    return msg


def decode_applied(msg) -> AppliedActions:
    what = "applied actions"
    statuses = _statuses(msg, what, "aus/applied")
    values = _status_values(statuses[0], what, ("episode", "step", "count", "v", "u", "rejected"))
    episode, step = _episode_step(values, what)
    count = _number(values, "count", what, high=MAX_ACTIONS)
    v, u = (_node_list(values, key, count, what) for key in ("v", "u"))
    n_rejected = _number(values, "rejected", what, high=MAX_ACTIONS)
    if n_rejected != len(statuses) - 1:
        raise DecodeError(f"{what}: announces {n_rejected} rejected action(s) but carries {len(statuses) - 1}")
    rejected = []
    for k, status in enumerate(statuses[1:]):
        where = f"{what}, rejection {k}"
        if getattr(status, "name", None) != "aus/rejected":
            raise DecodeError(f"{where}: expected a status named 'aus/rejected'")
        pair = _status_values(status, where, ("v", "u"))
        v_r, u_r = (_number(pair, key, where, high=MAX_NODES - 1) for key in ("v", "u"))
        rejected.append(Rejection(v_r, u_r, _text(status.message, "reason", where)))
    policy = _text(statuses[0].message, "policy", what)
    return AppliedActions(episode, step, _stamp_ns(msg.header), v, u, policy, tuple(rejected))


def encode_metrics(m: StepMetrics) -> DiagnosticArray:
    values = {
        "episode": m.episode,
        "step": m.step,
        "f": repr(float(m.f)),
        "f0": repr(float(m.f0)),
        "r_t": repr(float(m.r_t)),
    }
    return _single_status("aus/metrics", m.stamp_ns, f"f/f0 = {m.ratio:.3f}", values)


def decode_metrics(msg) -> StepMetrics:
    what = "step metrics"
    values = _status_values(_statuses(msg, what, "aus/metrics")[0], what, ("episode", "step", "f", "f0", "r_t"))
    episode, step = _episode_step(values, what)
    f, f0 = (_number(values, k, what, float, high=None) for k in ("f", "f0"))  # loop counts: >= 0
    r_t = _number(values, "r_t", what, float, low=None, high=None)
    return StepMetrics(episode=episode, step=step, stamp_ns=_stamp_ns(msg.header), f=f, f0=f0, r_t=r_t)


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
    except (AttributeError, TypeError, ValueError, RecursionError) as error:
        raise DecodeError(f"{what}: not a JSON object ({error})") from None
    if not isinstance(fields, dict):
        raise DecodeError(f"{what}: not a JSON object")
    if "schema" not in fields:
        raise DecodeError(f"{what}: no schema version (expected schema={SCHEMA_VERSION})")
    _readable(fields.pop("schema"), what)
    fields.pop(auth.TEXT_KEY, None)  # the signature (aus_msgs_py.auth), not a field
    missing = [f for f in _SUMMARY_FIELDS if f not in fields]
    if missing:
        raise DecodeError(f"{what}: missing {', '.join(missing)}")
    core = {f: _summary_field(f, fields.pop(f), what) for f in _SUMMARY_FIELDS}
    return EpisodeSummary(**core, extra=fields)


# field -> (kind, low, high) of the summary's core fields; counts and seeds are non-negative int64
_SUMMARY_BOUNDS = {"episode": (int, 0, MAX_EPISODE), "scenario": (str, 0, MAX_TEXT), "damage": (float, 0.0, 1.0), "seed": (int, 0, MAX_INT64),
                   "R": (float, None, None), "R_auc": (float, None, None), "steps": (int, 0, MAX_STEP)}  # fmt: skip


def _summary_field(name: str, value, what: str):
    kind, low, high = _SUMMARY_BOUNDS.get(name, (int, 0, MAX_INT64))
    if kind is str:
        if not isinstance(value, str):
            raise DecodeError(f"{what}: {name}={_shown(value)} is not a string")
        return _text(value, name, what)
    numeric = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not numeric or (kind is int and not isinstance(value, int)):
        raise DecodeError(f"{what}: {name}={_shown(value)} is not {'an integer' if kind is int else 'a number'}")
    if kind is float and not math.isfinite(value):
        raise DecodeError(f"{what}: {name}={value!r} is not finite")
    return _bounded(value, name, what, low, high)
