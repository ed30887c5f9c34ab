"""The message contract: lossless round trips through CDR, and one error type for bad input."""

import json

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import MultiArrayDimension, String, UInt8MultiArray

from aus_msgs_py import codecs
from aus_msgs_py.messages import EpisodeSummary, Failure, FailureBatch, RecoveryAction, StepMetrics
from aus_msgs_py.topics import TOPICS
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.snapshot import snapshot_of, state_of
from aus_sim.topology import generate


def through_cdr(msg):
    return deserialize_message(serialize_message(msg), type(msg))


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
    action = RecoveryAction(2, 3, 10**18 + 5, v=17, u=40, policy="greedy", latency_ns=12345)
    assert codecs.decode_action(through_cdr(codecs.encode_action(action))) == action
    noop = RecoveryAction(2, 4, 0, v=-1, u=-1, policy="sr", latency_ns=0)
    assert codecs.decode_action(through_cdr(codecs.encode_action(noop))).as_action() is None
    metrics = StepMetrics(2, 3, 99, f=61.0, f0=90.0, r_t=0.123456789012345)
    assert codecs.decode_metrics(through_cdr(codecs.encode_metrics(metrics))) == metrics
    summary = EpisodeSummary(2, "MA", 0.5, 1000000, 0.41, 0.55, 50, 40, 1, 2, 3, extra={"restored": True})
    assert codecs.decode_summary(through_cdr(codecs.encode_summary(summary))) == summary


def test_every_topic_has_a_codec_pair():
    samples = {
        "/aus/failures": FailureBatch(0, 1, 2),
        "/aus/action": RecoveryAction(0, 1, 2, 3, 4, "rn", 5),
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
    action = codecs.encode_action(RecoveryAction(0, 1, 2, 3, 4, "rn", 5))
    action.status[0].values[0].value = "2"
    with pytest.raises(codecs.DecodeError, match="schema version '2'"):
        codecs.decode_action(action)
    action = codecs.encode_action(RecoveryAction(0, 1, 2, 3, 4, "rn", 5))
    action.status[0].values = [kv if kv.key != "v" else KeyValue(key="v", value="abc") for kv in action.status[0].values]
    with pytest.raises(codecs.DecodeError, match="v='abc' is not an integer"):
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


labels = st.sampled_from(["header:<i8", "node_type:i1", "src:<i4", "names:utf8", "capacity:<i4", "x:bad", "share:<i8"])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    dims=st.lists(st.tuples(labels, st.integers(-5, 80), st.integers(-5, 200)), max_size=10),
    data=st.binary(max_size=400),
)
def test_fuzzed_graph_messages_raise_only_decode_error(dims, data):
    msg = UInt8MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=max(size, 0), stride=max(stride, 0)) for label, size, stride in dims]
    msg.data = data
    try:
        codecs.decode_graph(msg)
    except codecs.DecodeError:
        pass


text = st.text(max_size=12)


@settings(max_examples=300, deadline=None)
@given(
    statuses=st.lists(
        st.tuples(st.sampled_from(["aus/action", "aus/metrics", "aus/failures", "x"]), text, st.lists(st.tuples(st.sampled_from(["schema", "episode", "step", "v", "u", "latency_ns", "f", "f0", "r_t", "count", "node"]), st.one_of(text, st.integers(-3, 3).map(str), st.sampled_from(["1", "nan", "inf"]))), max_size=12)),
        max_size=4,
    )
)
def test_fuzzed_diagnostic_messages_raise_only_decode_error(statuses):
    msg = DiagnosticArray()
    msg.status = [DiagnosticStatus(name=name, message=message, values=[KeyValue(key=k, value=v) for k, v in values]) for name, message, values in statuses]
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
