"""Issue 17, part 4: every id, step, count, array size and index a decoder reads is range-checked.

Each bound is tested on both sides: the last value inside decodes (or, where a whole message
at the bound would be huge, passes the bound and is refused by the next check: a list that
announces 10^7 entries but carries 2), the first value outside is a `DecodeError` saying
"out of range" (never another exception, and never a message a node acts on)."""

import dataclasses
import json

import numpy as np
import pytest
from diagnostic_msgs.msg import KeyValue
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import String

from aus_msgs_py import codecs
from aus_msgs_py.codecs import (
    MAX_ACTIONS,
    MAX_DIM,
    MAX_EDGES,
    MAX_EPISODE,
    MAX_INT64,
    MAX_NODES,
    MAX_PAIRS,
    MAX_PATHS,
    MAX_SLOTS,
    MAX_STEP,
    MAX_TEXT,
)
from aus_msgs_py.messages import ActionList, EpisodeSummary, Failure, FailureBatch, StepMetrics, TeacherStep
from aus_sim import model
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.snapshot import snapshot_of
from aus_sim.topology import generate

OUT = "out of range"


def through_cdr(msg):
    return deserialize_message(serialize_message(msg), type(msg))


def refused(decode, msg, match=OUT):
    with pytest.raises(codecs.DecodeError, match=match):
        decode(through_cdr(msg))


def with_values(msg, status: int = 0, **values):
    """A DiagnosticArray with key-values of one status replaced (or added)."""
    kept = msg.status[status].values
    msg.status[status].values = [KeyValue(key=kv.key, value=str(values.pop(kv.key, kv.value))) for kv in kept]
    msg.status[status].values += [KeyValue(key=k, value=str(v)) for k, v in values.items()]
    return msg


def test_the_codec_enumerations_are_the_models():
    assert (codecs.N_NODE_TYPES, codecs.N_NODE_STATES, codecs.N_EDGE_TYPES) == (
        len(model.NodeType),
        len(model.NodeState),
        model.N_EDGE_TYPES,
    )
    assert 1 <= model.N_SLOTS <= MAX_SLOTS


# ----- the 300-digit episode id of the issue --------------------------------------------------
@pytest.mark.parametrize("kind", ["action", "failures", "metrics"])
def test_an_episode_id_of_300_digits_is_refused_with_a_short_reason(kind):
    encode, decode = {"action": (codecs.encode_action, codecs.decode_action), "failures": (codecs.encode_failures, codecs.decode_failures),
                      "metrics": (codecs.encode_metrics, codecs.decode_metrics)}[kind]  # fmt: skip
    sample = {"action": ActionList(0, 1, 2, (3,), (4,), "rn", 5), "failures": FailureBatch(0, 1, 2, (Failure(3, "S3", "x"),)),
              "metrics": StepMetrics(0, 1, 2, 3.0, 4.0, 0.5)}[kind]  # fmt: skip
    msg = encode(dataclasses.replace(sample, episode=10**300))
    with pytest.raises(
        codecs.DecodeError, match=r"episode=10+\.\.\. \(301 characters\) is out of range \(0\.\.2147483647\)"
    ) as info:
        decode(through_cdr(msg))
    assert len(str(info.value)) < 120


# ----- diagnostic messages: failures, actions, metrics ----------------------------------------
def failure_batch(**values):
    return with_values(codecs.encode_failures(FailureBatch(1, 2, 3, (Failure(4, "S4", "attack MA"),))), **values)


def action(pairs=((3, 4), (5, 6)), **values):
    return with_values(codecs.encode_action(ActionList.of(1, 2, 3, list(pairs), "greedy", 7)), **values)


def metrics(**values):
    return with_values(codecs.encode_metrics(StepMetrics(1, 2, 3, 40.0, 90.0, 0.5)), **values)


COMMON = [("episode", 0, MAX_EPISODE), ("step", 0, MAX_STEP)]


@pytest.mark.parametrize("key, low, high", COMMON)
@pytest.mark.parametrize("make, decode", [(failure_batch, codecs.decode_failures), (action, codecs.decode_action), (metrics, codecs.decode_metrics)],
                         ids=["failures", "action", "metrics"])  # fmt: skip
def test_ids_and_steps_of_diagnostic_messages(make, decode, key, low, high):
    for inside in (low, high):
        assert getattr(decode(through_cdr(make(**{key: inside}))), key) == inside
    for outside in (low - 1, high + 1):
        refused(decode, make(**{key: outside}), rf"{key}={outside} is {OUT}")


def test_failure_counts_node_indices_and_texts():
    assert codecs.decode_failures(through_cdr(failure_batch(count=1))).failures[0].node == 4
    refused(codecs.decode_failures, failure_batch(count=MAX_NODES), "announces 10000000 failure")  # inside: next check
    refused(codecs.decode_failures, failure_batch(count=MAX_NODES + 1), f"count={MAX_NODES + 1} is {OUT}")
    refused(codecs.decode_failures, failure_batch(count=-1), f"count=-1 is {OUT}")
    for node, ok in ((0, True), (MAX_NODES - 1, True), (-1, False), (MAX_NODES, False)):
        msg = with_values(failure_batch(), status=1, node=node)
        if ok:
            assert codecs.decode_failures(through_cdr(msg)).failures[0].node == node
        else:
            refused(codecs.decode_failures, msg, f"node={node} is {OUT}")
    for field in ("hardware_id", "message"):
        msg = failure_batch()
        setattr(msg.status[1], field, "x" * MAX_TEXT)
        codecs.decode_failures(through_cdr(msg))
        setattr(msg.status[1], field, "x" * (MAX_TEXT + 1))
        refused(codecs.decode_failures, msg, f"has {MAX_TEXT + 1} characters")


def test_action_counts_indices_latency_and_policy():
    refused(
        codecs.decode_action, action(count=MAX_ACTIONS), f"v has 2 entries, the list announces {MAX_ACTIONS}"
    )  # inside: next check
    refused(codecs.decode_action, action(count=MAX_ACTIONS + 1), f"count={MAX_ACTIONS + 1} is {OUT}")
    refused(codecs.decode_action, action(count=-1), "count=-1 is negative")
    assert codecs.decode_action(through_cdr(action([(0, MAX_NODES - 1), (MAX_NODES - 1, 0)]))).v == (0, MAX_NODES - 1)
    for key in ("v", "u"):
        refused(codecs.decode_action, action(**{key: f"3 {MAX_NODES}"}), f"{key} has a node index {MAX_NODES} {OUT}")
        refused(codecs.decode_action, action(**{key: "3 -1"}), "negative node index")
    for inside in (0, MAX_INT64):
        assert codecs.decode_action(through_cdr(action(latency_ns=inside))).latency_ns == inside
    for outside in (-1, MAX_INT64 + 1):
        refused(codecs.decode_action, action(latency_ns=outside), f"latency_ns={outside} is {OUT}")
    msg = action()
    msg.status[0].message = "p" * MAX_TEXT
    assert codecs.decode_action(through_cdr(msg)).policy == "p" * MAX_TEXT
    msg.status[0].message = "p" * (MAX_TEXT + 1)
    refused(codecs.decode_action, msg, "policy has 4097 characters")


def schema1(v, u):
    msg = codecs.encode_action(ActionList(1, 2, 3, (), (), "greedy", 7))
    msg.status[0].values = [
        KeyValue(key=k, value=str(x))
        for k, x in {"schema": 1, "episode": 1, "step": 2, "v": v, "u": u, "latency_ns": 7}.items()
    ]
    return msg


def test_schema_1_actions_are_bounded_too():
    assert codecs.decode_action(through_cdr(schema1(-1, -1))).is_noop
    assert codecs.decode_action(through_cdr(schema1(MAX_NODES - 1, 0))).actions == [(MAX_NODES - 1, 0)]
    refused(codecs.decode_action, schema1(-2, 0), f"v=-2 is {OUT}")
    refused(codecs.decode_action, schema1(MAX_NODES, 0), f"v={MAX_NODES} is {OUT}")
    refused(codecs.decode_action, schema1(5, -1), f"u=-1 is {OUT}")  # a real action needs a real u
    refused(codecs.decode_action, schema1(5, MAX_NODES), f"u={MAX_NODES} is {OUT}")


def test_metrics_are_non_negative_counts():
    assert codecs.decode_metrics(through_cdr(metrics(f=0.0, f0=0.0, r_t=-0.5))).r_t == -0.5
    for key in ("f", "f0"):
        refused(codecs.decode_metrics, metrics(**{key: -1.0}), f"{key}=-1.0 is {OUT}")


@pytest.mark.parametrize(
    "sec, nanosec, ok", [(0, 0, True), (2**31 - 1, 999_999_999, True), (-1, 0, False), (0, 1_000_000_000, False)]
)
def test_header_stamps(sec, nanosec, ok):
    msg = metrics()
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    if ok:
        assert codecs.decode_metrics(through_cdr(msg)).stamp_ns == sec * 1_000_000_000 + nanosec
    else:
        refused(codecs.decode_metrics, msg, OUT)


# ----- the graph --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def snapshot():
    run = Episode(EpisodeSpec(generate(40, 2), "MA", 0.5, 2))
    for _ in range(4):
        run.step(None)
    return snapshot_of(run.state, 3, 1_700_000_000_000_000_000, horizon=50)


GRAPH_HEADER = ("schema", "episode", "step", "stamp_ns", "n_nodes", "n_edges", "horizon", "budget")
TEACHER_HEADER = ("schema", "episode", "step", "stamp_ns", "n_pairs", "n_paths", "dim", "active_path")


def rewritten(msg, names, **fields):
    """The message with fields of its int64 header (laid out as `names`) replaced, as a forger
    would: the sections unchanged."""
    header = np.frombuffer(bytes(msg.data)[: 8 * len(names)], "<i8").copy()
    for key, value in fields.items():
        header[names.index(key)] = value
    msg.data = header.tobytes() + bytes(msg.data)[8 * len(names) :]
    return msg


def with_header(msg, **fields):
    return rewritten(msg, GRAPH_HEADER, **fields)


@pytest.mark.parametrize(
    "key, low, high", [("episode", 0, MAX_EPISODE), ("stamp_ns", 0, MAX_INT64), ("budget", 1, MAX_ACTIONS)]
)
def test_graph_header_fields(snapshot, key, low, high):
    for inside in (low, high):
        assert (
            getattr(
                codecs.decode_graph(through_cdr(codecs.encode_graph(dataclasses.replace(snapshot, **{key: inside})))),
                key,
            )
            == inside
        )
    if high < MAX_INT64:  # (an int64 header cannot hold more)
        refused(
            codecs.decode_graph,
            with_header(codecs.encode_graph(snapshot), **{key: high + 1}),
            rf"{key}={high + 1} is {OUT}",
        )
    below = rf"{key}=-1 is {OUT}" if key != "budget" else "a budget of 0 actions per step"
    refused(codecs.decode_graph, with_header(codecs.encode_graph(snapshot), **{key: low - 1}), below)


def test_graph_steps_and_horizons(snapshot):
    at_end = dataclasses.replace(snapshot, step=MAX_STEP, horizon=MAX_STEP)
    assert codecs.decode_graph(through_cdr(codecs.encode_graph(at_end))).step == MAX_STEP
    assert (
        codecs.decode_graph(through_cdr(codecs.encode_graph(dataclasses.replace(snapshot, step=0, horizon=0)))).horizon
        == 0
    )
    refused(
        codecs.decode_graph,
        codecs.encode_graph(dataclasses.replace(snapshot, step=MAX_STEP + 1, horizon=0)),
        f"step={MAX_STEP + 1} is {OUT}",
    )
    refused(codecs.decode_graph, codecs.encode_graph(dataclasses.replace(snapshot, step=-1)), f"step=-1 is {OUT}")
    refused(
        codecs.decode_graph,
        codecs.encode_graph(dataclasses.replace(snapshot, horizon=MAX_STEP + 1)),
        f"horizon={MAX_STEP + 1} is {OUT}",
    )
    refused(codecs.decode_graph, codecs.encode_graph(dataclasses.replace(snapshot, horizon=-1)), f"horizon=-1 is {OUT}")
    refused(
        codecs.decode_graph,
        codecs.encode_graph(dataclasses.replace(snapshot, step=51)),
        "step 51 is beyond the horizon 50",
    )


def test_graph_sizes(snapshot):
    msg = codecs.encode_graph(snapshot)
    refused(
        codecs.decode_graph,
        with_header(codecs.encode_graph(snapshot), n_nodes=MAX_NODES),
        "node_type has 40 entries, expected 10000000",
    )  # inside
    refused(
        codecs.decode_graph,
        with_header(codecs.encode_graph(snapshot), n_nodes=MAX_NODES + 1),
        f"n_nodes={MAX_NODES + 1} is {OUT}",
    )
    e = len(snapshot.src)
    refused(
        codecs.decode_graph,
        with_header(codecs.encode_graph(snapshot), n_edges=MAX_EDGES),
        f"src has {e} entries, expected {MAX_EDGES}",
    )  # inside
    refused(
        codecs.decode_graph,
        with_header(codecs.encode_graph(snapshot), n_edges=MAX_EDGES + 1),
        f"n_edges={MAX_EDGES + 1} is {OUT}",
    )
    assert codecs.decode_graph(through_cdr(msg)) == snapshot
    for slots, ok in ((1, True), (MAX_SLOTS, True), (MAX_SLOTS + 1, False)):
        capacity = np.zeros((len(snapshot.names), slots), np.int32)
        msg = codecs.encode_graph(dataclasses.replace(snapshot, capacity=capacity))
        if ok:
            assert codecs.decode_graph(through_cdr(msg)).capacity.shape == capacity.shape
        else:
            refused(codecs.decode_graph, msg, f"not 1..{MAX_SLOTS} slots")


@pytest.mark.parametrize(
    "name, low, high",
    [("node_type", 0, codecs.N_NODE_TYPES - 1), ("node_state", 0, codecs.N_NODE_STATES - 1), ("edge_type", 0, codecs.N_EDGE_TYPES - 1),
     ("failed_at", -1, MAX_STEP), ("share", 0, None), ("capacity", 0, None)],
)  # fmt: skip
def test_graph_array_contents(snapshot, name, low, high):
    def with_entry(value):
        array = getattr(snapshot, name).copy()
        array.flat[0] = value
        return codecs.encode_graph(dataclasses.replace(snapshot, **{name: array}))

    for inside in (low, high) if high is not None else (low, 10**6):
        assert getattr(codecs.decode_graph(through_cdr(with_entry(inside))), name).flat[0] == inside
    for outside in (low - 1,) + ((high + 1,) if high is not None else ()):
        refused(codecs.decode_graph, with_entry(outside), f"{name} has an entry {outside} {OUT}")


# ----- the teacher step -------------------------------------------------------------------
def teacher(m=3, k=2, d=4, **changes):
    probs = np.full(m + 1, 1 / (m + 1), np.float32)
    step = TeacherStep(
        1,
        2,
        3,
        np.arange(m, dtype=np.int32),
        np.arange(m, dtype=np.int32)[::-1].copy(),
        probs,
        np.zeros((k, d), np.float32),
        0,
        0.5,
        "teacher",
    )
    return dataclasses.replace(step, **changes)


def teacher_header(msg, **fields):
    return rewritten(msg, TEACHER_HEADER, **fields)


def test_teacher_bounds():
    decode = codecs.decode_teacher
    for key, low, high in (("episode", 0, MAX_EPISODE), ("step", 0, MAX_STEP), ("stamp_ns", 0, MAX_INT64)):
        for inside in (low, high):
            assert getattr(decode(through_cdr(codecs.encode_teacher(teacher(**{key: inside})))), key) == inside
        refused(decode, teacher_header(codecs.encode_teacher(teacher()), **{key: low - 1}), f"{key}=-1 is {OUT}")
        if high < MAX_INT64:
            refused(
                decode,
                teacher_header(codecs.encode_teacher(teacher()), **{key: high + 1}),
                f"{key}={high + 1} is {OUT}",
            )
    refused(
        decode,
        teacher_header(codecs.encode_teacher(teacher()), n_pairs=MAX_PAIRS),
        f"pv has 3 entries, expected {MAX_PAIRS}",
    )  # inside
    refused(
        decode,
        teacher_header(codecs.encode_teacher(teacher()), n_pairs=MAX_PAIRS + 1),
        f"n_pairs={MAX_PAIRS + 1} is {OUT}",
    )
    assert decode(through_cdr(codecs.encode_teacher(teacher(k=MAX_PATHS, d=1)))).path_embeddings.shape == (MAX_PATHS, 1)
    assert decode(through_cdr(codecs.encode_teacher(teacher(k=1, d=MAX_DIM)))).path_embeddings.shape == (1, MAX_DIM)
    refused(decode, codecs.encode_teacher(teacher(k=MAX_PATHS + 1, d=1)), f"n_paths={MAX_PATHS + 1} is {OUT}")
    refused(decode, codecs.encode_teacher(teacher(k=1, d=MAX_DIM + 1)), f"dim={MAX_DIM + 1} is {OUT}")
    for key in ("pv", "pu"):
        assert (
            getattr(
                decode(through_cdr(codecs.encode_teacher(teacher(**{key: np.array([0, 1, MAX_NODES - 1], np.int32)})))),
                key,
            ).max()
            == MAX_NODES - 1
        )
        refused(
            decode,
            codecs.encode_teacher(teacher(**{key: np.array([0, 1, MAX_NODES], np.int32)})),
            f"{key} has an entry {MAX_NODES} {OUT}",
        )
    assert decode(through_cdr(codecs.encode_teacher(teacher(policy="t" * MAX_TEXT)))).policy == "t" * MAX_TEXT
    refused(decode, codecs.encode_teacher(teacher(policy="t" * (MAX_TEXT + 1))), "policy has 4097 characters")


# ----- the summary ------------------------------------------------------------------------
def summary(**fields):
    base = codecs.summary_dict(
        EpisodeSummary(2, "MA", 0.5, 1_000_000, 0.41, 0.55, 50, 40, 1, 2, 3, extra={"restored": True})
    )
    return String(data=json.dumps({"schema": 2, **base, **fields}))


@pytest.mark.parametrize(
    "key, low, high",
    [("episode", 0, MAX_EPISODE), ("steps", 0, MAX_STEP), ("seed", 0, MAX_INT64), ("damage", 0.0, 1.0),
     ("actions_applied", 0, MAX_INT64), ("actions_rejected", 0, MAX_INT64), ("actions_missed", 0, MAX_INT64), ("messages_malformed", 0, MAX_INT64)],
)  # fmt: skip
def test_summary_fields(key, low, high):
    for inside in (low, high):
        assert getattr(codecs.decode_summary(summary(**{key: inside})), key) == inside
    step = 0.5 if isinstance(low, float) else 1
    for outside in (low - step, high + step):
        refused(codecs.decode_summary, summary(**{key: outside}), rf"{key}={outside!r} is {OUT}")


@pytest.mark.parametrize(
    "fields, reason",
    [({"episode": "3"}, "episode='3' is not an integer"), ({"episode": 3.0}, "episode=3.0 is not an integer"), ({"steps": True}, "is not an integer"),
     ({"R": "high"}, "R='high' is not a number"), ({"R_auc": float("nan")}, "R_auc=nan is not finite"), ({"R": float("inf")}, "is not finite"),
     ({"scenario": 7}, "scenario=7 is not a string"), ({"scenario": "S" * (MAX_TEXT + 1)}, "scenario has 4097 characters"),
     ({"episode": 10**300}, r"episode=10+\.\.\. \(301 characters\) is out of range")],
)  # fmt: skip
def test_summary_types(fields, reason):
    refused(codecs.decode_summary, summary(**fields), reason)


def test_a_deeply_nested_summary_is_refused_not_a_recursion_error():
    refused(codecs.decode_summary, String(data="[" * 100_000 + "]" * 100_000), "not a JSON object")
