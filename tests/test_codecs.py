"""The message contract: lossless round trips through CDR, and one error type for bad input."""

import dataclasses
import json

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import MultiArrayDimension, MultiArrayLayout, String, UInt8MultiArray

from aus_msgs_py import codecs
from aus_msgs_py.messages import ActionList, EpisodeSummary, Failure, FailureBatch, StepMetrics, TeacherStep
from aus_msgs_py.topics import TOPICS
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.snapshot import snapshot_of, state_of
from aus_sim.topology import generate


def through_cdr(msg):
    return deserialize_message(serialize_message(msg), type(msg))


def teacher_step(m=6, k=3, d=8, seed=0, **changes):
    """A teacher step over m candidate pairs and k meta-paths of dimension d (float32 exact, probs sum to 1)."""
    rng = np.random.default_rng(seed)
    probs = rng.random(m + 1).astype(np.float32)
    pv, pu = rng.integers(0, 185, (2, m)).astype(np.int32)
    embeddings = rng.normal(size=(k, d)).astype(np.float32)
    step = TeacherStep(
        3,
        12,
        1_700_000_000_000_000_007,
        pv,
        pu,
        probs / probs.sum(),
        embeddings,
        k - 1,
        float(np.float32(rng.normal())),
        "teacher",
    )
    return dataclasses.replace(step, **changes)


@pytest.fixture(scope="module")
def attacked_episode():
    episode = Episode(EpisodeSpec(generate(185, 5), "MA", 0.5, 5))
    for _ in range(6):
        episode.step(None)
    return episode


def test_graph_round_trip_rebuilds_the_same_state(attacked_episode):
    snapshot = snapshot_of(attacked_episode.state, episode=7, stamp_ns=1_700_000_000_123_456_789)
    back = codecs.decode_graph(through_cdr(codecs.encode_graph(snapshot)))
    assert back == snapshot
    state = state_of(back)
    assert state.performance() == attacked_episode.state.performance()
    for ours, theirs in zip(state.feasible_pairs(), attacked_episode.state.feasible_pairs()):
        assert np.array_equal(ours, theirs)
    v = int(state.feasible().nodes[0])
    assert np.array_equal(state.previews(v).gain, attacked_episode.state.previews(v).gain)


def test_small_messages_round_trip():
    batch = FailureBatch(1, 4, 123, tuple(Failure(k, f"S{k}", "attack MA") for k in range(100)))
    assert codecs.decode_failures(through_cdr(codecs.encode_failures(batch))) == batch
    assert codecs.decode_failures(through_cdr(codecs.encode_failures(FailureBatch(1, 5, 9)))) == FailureBatch(1, 5, 9)
    action = ActionList(2, 3, 10**18 + 5, v=(17,), u=(40,), policy="greedy", latency_ns=12345)
    assert codecs.decode_action(through_cdr(codecs.encode_action(action))) == action
    noop = ActionList.of(2, 4, 0, None, "sr")
    assert codecs.decode_action(through_cdr(codecs.encode_action(noop))).as_action() is None
    metrics = StepMetrics(2, 3, 99, f=61.0, f0=90.0, r_t=0.123456789012345)
    assert codecs.decode_metrics(through_cdr(codecs.encode_metrics(metrics))) == metrics
    summary = EpisodeSummary(2, "MA", 0.5, 1000000, 0.41, 0.55, 50, 40, 1, 2, 3, extra={"restored": True})
    assert codecs.decode_summary(through_cdr(codecs.encode_summary(summary))) == summary


def test_every_topic_has_a_codec_pair():
    samples = {
        "/aus/failures": FailureBatch(0, 1, 2),
        "/aus/action": ActionList(0, 1, 2, (3,), (4,), "rn", 5),
        "/aus/teacher": teacher_step(),
        "/aus/metrics": StepMetrics(0, 1, 2, 3.0, 4.0, 0.5),
        "/aus/episode": EpisodeSummary(0, "SA", 0.25, 1, 0.5, 0.5, 50, 1, 0, 0, 0),
    }
    for name, sample in samples.items():
        topic = TOPICS[name]
        msg = topic.encode(sample)
        assert isinstance(msg, topic.msg_type)
        assert topic.decode(msg) == sample


@pytest.mark.parametrize(
    "decode, msg, reason",
    [
        (codecs.decode_graph, UInt8MultiArray(), "no header"),
        (codecs.decode_teacher, UInt8MultiArray(), "no header"),
        (codecs.decode_failures, DiagnosticArray(), "first status"),
        (codecs.decode_action, DiagnosticArray(), "first status"),
        (codecs.decode_metrics, DiagnosticArray(), "first status"),
        (codecs.decode_summary, String(), "not a JSON object"),
        (codecs.decode_summary, String(data="[1]"), "not a JSON object"),
        (codecs.decode_summary, String(data=json.dumps({"schema": 99})), "schema"),
    ],
)
def test_default_and_empty_messages_are_refused(decode, msg, reason):
    with pytest.raises(codecs.DecodeError, match=reason):
        decode(msg)


def test_wrong_schema_and_content_are_refused_with_a_reason(attacked_episode):
    action = codecs.encode_action(ActionList(0, 1, 2, (3,), (4,), "rn", 5))
    action.status[0].values[0].value = "3"
    with pytest.raises(codecs.DecodeError, match="schema version '3', this build reads 1 and 2"):
        codecs.decode_action(action)
    action = codecs.encode_action(ActionList(0, 1, 2, (3,), (4,), "rn", 5))
    action.status[0].values = [
        kv if kv.key != "v" else KeyValue(key="v", value="abc") for kv in action.status[0].values
    ]
    with pytest.raises(codecs.DecodeError, match="v='abc' is not a list of integers"):
        codecs.decode_action(action)
    failures = codecs.encode_failures(FailureBatch(0, 1, 2, (Failure(3, "S3", "x"),)))
    failures.status.pop()
    with pytest.raises(codecs.DecodeError, match="announces 1 failure"):
        codecs.decode_failures(failures)
    graph = codecs.encode_graph(snapshot_of(attacked_episode.state, 0, 0))
    graph.data = bytes(graph.data)[:-100]
    with pytest.raises(codecs.DecodeError, match="overruns"):
        codecs.decode_graph(graph)
    graph = codecs.encode_graph(snapshot_of(attacked_episode.state, 0, 0))
    header = np.frombuffer(bytes(graph.data)[:48], "<i8").copy()
    header[0] = 7
    graph.data = header.tobytes() + bytes(graph.data)[48:]
    with pytest.raises(codecs.DecodeError, match="schema version 7"):
        codecs.decode_graph(graph)


# ----- action lists (schema 2) and single actions (schema 1) ------------------------------
@pytest.mark.parametrize("n", [0, 1, 3, 55])
def test_action_lists_round_trip_in_order(n):
    rng = np.random.default_rng(n)
    pairs = [(int(v), int(u)) for v, u in rng.integers(0, 10_000, (n, 2))]
    answer = ActionList.of(4, 9, 1_700_000_000_000_000_001, pairs, "greedy", 777)
    back = codecs.decode_action(through_cdr(codecs.encode_action(answer)))
    assert back == answer and back.actions == pairs and len(back) == n and back.is_noop == (n == 0)
    if n > 1:
        with pytest.raises(ValueError, match=f"has {n} actions, not one"):
            back.as_action()


def schema1_action(v: int, u: int) -> DiagnosticArray:
    """A /aus/action message as schema 1 wrote it (one action; v = u = -1 for a no-op)."""
    msg = DiagnosticArray()
    values = {"schema": 1, "episode": 2, "step": 3, "v": v, "u": u, "latency_ns": 12}
    msg.status.append(
        DiagnosticStatus(
            name="aus/action", message="greedy", values=[KeyValue(key=k, value=str(x)) for k, x in values.items()]
        )
    )
    return msg


def test_schema_1_actions_decode_as_lists_of_at_most_one():
    assert codecs.decode_action(through_cdr(schema1_action(17, 40))) == ActionList(2, 3, 0, (17,), (40,), "greedy", 12)
    noop = codecs.decode_action(through_cdr(schema1_action(-1, -1)))
    assert noop.is_noop and noop.actions == [] and noop.as_action() is None


def _with(msg, **values):
    msg.status[0].values = [KeyValue(key=kv.key, value=values.pop(kv.key, kv.value)) for kv in msg.status[0].values]
    msg.status[0].values += [KeyValue(key=k, value=v) for k, v in values.items()]
    return msg


@pytest.mark.parametrize(
    "change, reason",
    [
        ({"count": "3"}, "v has 2 entries, the list announces 3"),
        ({"u": "4"}, "u has 1 entries, the list announces 2"),
        ({"v": "3 -1"}, "negative node index"),
        ({"u": "4 x"}, "u='4 x' is not a list of integers"),
        ({"count": "-2"}, "count=-2 is negative"),
        ({"count": "two"}, "count='two' is not an integer"),
    ],
)
def test_malformed_action_lists_are_refused_with_a_reason(change, reason):
    msg = codecs.encode_action(ActionList(0, 1, 2, (3, 5), (4, 6), "greedy", 0))
    with pytest.raises(codecs.DecodeError, match=reason):
        codecs.decode_action(_with(msg, **change))


def test_an_action_list_without_count_is_refused():
    msg = codecs.encode_action(ActionList(0, 1, 2, (3,), (4,), "greedy", 0))
    msg.status[0].values = [kv for kv in msg.status[0].values if kv.key != "count"]
    with pytest.raises(codecs.DecodeError, match="missing count"):
        codecs.decode_action(msg)


def test_the_graph_carries_the_budget(attacked_episode):
    snapshot = snapshot_of(attacked_episode.state, 0, 0, horizon=50, budget=6)
    assert codecs.decode_graph(through_cdr(codecs.encode_graph(snapshot))).budget == 6
    graph = codecs.encode_graph(dataclasses.replace(snapshot, budget=0))
    with pytest.raises(codecs.DecodeError, match="budget of 0"):
        codecs.decode_graph(graph)


SECTION_LABELS = {  # real, mislabelled and unknown sections of each section-table message
    "graph": ["header:<i8", "node_type:i1", "src:<i4", "names:utf8", "capacity:<i4", "x:bad", "share:<i8"],
    "teacher": [
        "header:<i8",
        "pv:<i4",
        "pu:<i4",
        "probs:<f4",
        "path_embeddings:<f4",
        "value:<f4",
        "policy:utf8",
        "probs:>f4",
        "pv:O",
        "x:bad",
    ],
}
SECTION_DECODERS = {"graph": codecs.decode_graph, "teacher": codecs.decode_teacher}


@pytest.mark.parametrize("message", list(SECTION_DECODERS))
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(choices=st.data(), data=st.binary(max_size=400))
def test_fuzzed_section_tables_raise_only_decode_error(message, choices, data):
    labels = st.sampled_from(SECTION_LABELS[message])
    dims = choices.draw(st.lists(st.tuples(labels, st.integers(-5, 80), st.integers(-5, 200)), max_size=10))
    msg = UInt8MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label=label, size=max(size, 0), stride=max(stride, 0)) for label, size, stride in dims
    ]
    msg.data = data
    try:
        SECTION_DECODERS[message](msg)
    except codecs.DecodeError:
        pass


text = st.text(max_size=12)


@settings(max_examples=300, deadline=None)
@given(
    statuses=st.lists(
        st.tuples(
            st.sampled_from(["aus/action", "aus/metrics", "aus/failures", "x"]),
            text,
            st.lists(
                st.tuples(
                    st.sampled_from(
                        ["schema", "episode", "step", "v", "u", "latency_ns", "f", "f0", "r_t", "count", "node"]
                    ),
                    st.one_of(text, st.integers(-3, 3).map(str), st.sampled_from(["1", "nan", "inf"])),
                ),
                max_size=12,
            ),
        ),
        max_size=4,
    )
)
def test_fuzzed_diagnostic_messages_raise_only_decode_error(statuses):
    msg = DiagnosticArray()
    msg.status = [
        DiagnosticStatus(name=name, message=message, values=[KeyValue(key=k, value=v) for k, v in values])
        for name, message, values in statuses
    ]
    for decode in (codecs.decode_action, codecs.decode_metrics, codecs.decode_failures):
        try:
            decode(msg)
        except codecs.DecodeError:
            pass


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.text(max_size=40), st.dictionaries(st.text(max_size=8), st.integers(), max_size=6).map(json.dumps)))
def test_fuzzed_summaries_raise_only_decode_error(data):
    try:
        codecs.decode_summary(String(data=data))
    except codecs.DecodeError:
        pass


def test_graph_header_with_impossible_sizes_is_refused(attacked_episode):
    graph = codecs.encode_graph(snapshot_of(attacked_episode.state, 0, 0))
    for n_nodes in (-3, 0):
        header = np.frombuffer(bytes(graph.data)[:48], "<i8").copy()
        header[4] = n_nodes
        bad = UInt8MultiArray(layout=graph.layout, data=header.tobytes() + bytes(graph.data)[48:])
        with pytest.raises(codecs.DecodeError, match="header says"):
            codecs.decode_graph(bad)


@pytest.mark.parametrize(
    "old, new",
    [
        ("src:<i4", "src:U1"),
        ("src:<i4", "src:<f4"),
        ("share:<i8", "share:O"),
        ("dst:<i4", "dst:S2,i2"),
        ("names:utf8", "names:i1"),
    ],
)
def test_graph_section_of_another_type_is_refused(attacked_episode, old, new):
    graph = codecs.encode_graph(snapshot_of(attacked_episode.state, 0, 0))
    graph.layout.dim = [
        MultiArrayDimension(label=new if d.label == old else d.label, size=d.size, stride=d.stride)
        for d in graph.layout.dim
    ]
    with pytest.raises(codecs.DecodeError, match=f"section '{old.split(':')[0]}' is {new.split(':')[1]}, expected"):
        codecs.decode_graph(graph)


# ----- teacher steps --------------------------------------------------------------------------
TEACHER_HEADER = ("schema", "episode", "step", "stamp_ns", "n_pairs", "n_paths", "dim", "active_path")


def test_teacher_round_trip():
    rounded = teacher_step(probs=np.array([0.5, 0.5005, 0, 0, 0, 0, 0], np.float32))  # within the decoder's 1e-3
    for step in (
        teacher_step(),
        teacher_step(m=0, k=1, d=1, active_path=0),
        teacher_step(m=500, k=4, d=64, seed=1),
        rounded,
    ):
        back = codecs.decode_teacher(through_cdr(codecs.encode_teacher(step)))
        assert back == step
        assert (
            back.path_embeddings.shape == step.path_embeddings.shape
            and back.probs.dtype == np.float32
            and back.pv.dtype == np.int32
        )
    assert teacher_step() != teacher_step(probs=np.array([1, 0, 0, 0, 0, 0, 0], np.float32))


@settings(max_examples=100, deadline=None)
@given(
    m=st.integers(0, 40),
    k=st.integers(1, 6),
    d=st.integers(1, 32),
    seed=st.integers(0, 2**32 - 1),
    policy=st.text(max_size=20),
)
def test_fuzzed_teacher_steps_round_trip(m, k, d, seed, policy):
    step = teacher_step(m, k, d, seed, active_path=seed % k, policy=policy)
    assert codecs.decode_teacher(through_cdr(codecs.encode_teacher(step))) == step


def with_header(msg, **values):
    header = np.frombuffer(bytes(msg.data)[:64], "<i8").copy()
    for name, value in values.items():
        header[TEACHER_HEADER.index(name)] = value
    return UInt8MultiArray(layout=msg.layout, data=header.tobytes() + bytes(msg.data)[64:])


def relabelled(msg, old, new):
    dims = [
        MultiArrayDimension(label=new if d.label == old else d.label, size=d.size, stride=d.stride)
        for d in msg.layout.dim
        if new or d.label != old
    ]
    return UInt8MultiArray(layout=MultiArrayLayout(dim=dims), data=msg.data)


def encoded(**changes):
    return codecs.encode_teacher(teacher_step(**changes))


@pytest.mark.parametrize(
    "make, reason",
    [
        (lambda: with_header(encoded(), schema=3), "schema version 3, this build reads 1 and 2"),
        (lambda: UInt8MultiArray(layout=encoded().layout, data=bytes(encoded().data)[:-3]), "section 'policy' .* overruns"),
        (lambda: UInt8MultiArray(layout=encoded().layout, data=bytes(encoded().data)[:100]), "overruns the 100-byte payload"),
        (lambda: encoded(probs=np.full(7, 0.1, np.float32)), "probs sum to 0.7, not 1"),
        (lambda: encoded(probs=np.array([0.5, 0.502, 0, 0, 0, 0, 0], np.float32)), "probs sum to 1.002, not 1"),
        (lambda: encoded(probs=np.array([np.nan, 1, 0, 0, 0, 0, 0], np.float32)), "probs has non-finite entries"),
        (lambda: encoded(probs=np.array([1.5, -0.5, 0, 0, 0, 0, 0], np.float32)), "probs has negative entries"),
        (lambda: encoded(active_path=3), r"active meta-path 3 outside 0\.\.2"),
        (lambda: encoded(active_path=-1), r"active meta-path -1 outside 0\.\.2"),
        (lambda: encoded(pu=np.arange(5, dtype=np.int32)), "pu has 5 entries, expected 6"),
        (lambda: encoded(probs=np.full(6, 1 / 6, np.float32)), "probs has 6 entries, expected 7"),
        (lambda: with_header(encoded(), n_pairs=7), "pv has 6 entries, expected 7"),
        (lambda: with_header(encoded(), dim=9), "path_embeddings has 24 entries, expected 27"),
        (lambda: with_header(encoded(), n_paths=0), "header says 6 pairs and 0 meta-paths of dimension 8"),
        (lambda: with_header(encoded(), n_pairs=-1), "header says -1 pairs"),
        (lambda: encoded(pv=np.array([0, 1, -2, 3, 4, 5], np.int32)), "negative node index"),
        (lambda: encoded(path_embeddings=np.full((3, 8), np.inf, np.float32)), "path_embeddings has non-finite entries"),
        (lambda: encoded(value=float("nan")), "value nan is not finite"),
        (lambda: relabelled(encoded(), "probs:<f4", "probs:<i4"), "section 'probs' is <i4, expected <f4"),
        (lambda: relabelled(encoded(), "policy:utf8", None), "missing section 'policy'"),
        (lambda: UInt8MultiArray(layout=encoded(policy="ab").layout, data=bytes(encoded(policy="ab").data)[:-2] + b"\xff\xfe"), "'policy' is not UTF-8"),
        (lambda: codecs.encode_graph(snapshot_of(Episode(EpisodeSpec(generate(20, 1), "MA", 0.5, 1)).state, 0, 0)), "teacher step: header says"),
    ],
    ids=[
        "schema", "truncated-policy", "truncated-mid", "probs-sum", "probs-sum-just-off", "probs-nan", "probs-negative", "active-high",
        "active-negative", "pu-length", "probs-length", "header-pairs", "header-dim", "no-paths", "negative-pairs", "pv-negative",
        "embeddings-inf", "value-nan", "probs-dtype", "missing-policy", "policy-not-utf8", "graph-message",
    ],
)  # fmt: skip
def test_bad_teacher_steps_are_refused_with_a_reason(make, reason):
    with pytest.raises(codecs.DecodeError, match=reason):
        codecs.decode_teacher(make())


@settings(max_examples=300, deadline=None)
@given(
    shape=st.tuples(st.integers(0, 8), st.integers(1, 3), st.integers(1, 4)),
    patches=st.lists(st.tuples(st.integers(0, 400), st.binary(min_size=1, max_size=8)), max_size=4),
    resize=st.one_of(st.none(), st.tuples(st.integers(0, 6), st.integers(0, 40), st.integers(0, 300))),
)
def test_corrupted_teacher_messages_decode_valid_or_raise_decode_error(shape, patches, resize):
    """Bytes overwritten (header included) and a section moved: a DecodeError, or a step that keeps every invariant."""
    m, k, d = shape
    msg = encoded(m=m, k=k, d=d, active_path=0)
    data = bytearray(msg.data)
    for at, patch in patches:
        at = at % len(data) if at > 63 else at  # the header too, but mostly the sections
        data[at : at + len(patch)] = patch[: len(data) - at]
    dims = list(msg.layout.dim)
    if resize is not None:
        index, size, stride = resize
        dims[index] = MultiArrayDimension(label=dims[index].label, size=size, stride=stride)
    try:
        step = codecs.decode_teacher(UInt8MultiArray(layout=MultiArrayLayout(dim=dims), data=bytes(data)))
    except codecs.DecodeError:
        return
    assert len(step.pv) == len(step.pu) == len(step.probs) - 1 and step.pv.dtype == np.int32
    assert np.isfinite(step.probs).all() and step.probs.min() >= 0 and abs(float(step.probs.sum()) - 1) <= 1e-3
    assert (
        0 <= step.active_path < len(step.path_embeddings)
        and np.isfinite(step.path_embeddings).all()
        and np.isfinite(step.value)
    )
