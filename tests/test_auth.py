"""Issue 17, part 2, the functional core: the HMAC envelope (`aus_msgs_py.auth`), the key file, the CLI glue,
and the recorder's checks (in process). The live nodes: test_auth_nodes.py."""

from __future__ import annotations

import argparse
import dataclasses
import os
import stat

import numpy as np
import pytest
from conftest import TEST_KEY
from rclpy.serialization import deserialize_message, serialize_message
from ros_helpers import private_domain, ros_node

from aus_msgs_py import auth, bag, runtime
from aus_msgs_py.auth import Authenticator, AuthError, KeyFileError
from aus_msgs_py.bag import read_episodes, read_messages
from aus_msgs_py.messages import ActionList, EpisodeSummary, Failure, FailureBatch, StepMetrics, TeacherStep
from aus_msgs_py.recorder import RecorderNode
from aus_msgs_py.topics import ACTION, EPISODE, FAILURES, GRAPH, METRICS, TEACHER, TOPICS
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.snapshot import snapshot_of
from aus_sim.topology import generate

OTHER_KEY = b"another key, also long enough"


def samples() -> dict:
    """One message of every topic (a graph six steps into an MA-50 attack)."""
    episode = Episode(EpisodeSpec(generate(60, 3), "MA", 0.5, 3, 20))
    for _ in range(6):
        episode.step(None)
    teacher = TeacherStep(0, 7, 5, np.array([1, 2], np.int32), np.array([3, 4], np.int32), np.array([0.5, 0.25, 0.25], np.float32),
                          np.ones((4, 3), np.float32), 1, 0.5, "teacher")  # fmt: skip
    return {
        GRAPH: snapshot_of(episode.state, 0, 11, 20),
        FAILURES: FailureBatch(0, 6, 12, (Failure(3, "S3", "attack MA"), Failure(9, "D9", "attack MA"))),
        ACTION: ActionList.of(0, 7, 13, [(3, 5)], "greedy", 99),
        TEACHER: teacher,
        METRICS: StepMetrics(0, 6, 14, 40.0, 90.0, 0.5),
        EPISODE: EpisodeSummary(0, "MA", 0.5, 3, 0.4, 0.6, 20, 5, 1, 0, 0, {"policy": "greedy"}),
    }


def wire(topic: str, msg, rosbags: bool = False):
    """`msg` through CDR, as a subscriber gets it: an rclpy message, or rosbags' (what the recorder and bags read)."""
    data = serialize_message(msg)
    return bag.deserialize(topic, data) if rosbags else deserialize_message(data, TOPICS[topic].msg_type)


def signed(topic: str, obj, signer: Authenticator):
    return signer.seal(topic, TOPICS[topic].encode(obj))


def refused(receiver: Authenticator, topic: str, msg, reason: str) -> str:
    with pytest.raises(AuthError) as caught:
        receiver.verify(topic, msg)
    assert caught.value.reason == reason, caught.value
    return str(caught.value)


@pytest.mark.parametrize("rosbags", [False, True], ids=["rclpy", "rosbags"])
def test_every_topic_round_trips_signed_and_decodes_as_before(rosbags):
    signer, receiver = Authenticator(TEST_KEY), Authenticator(TEST_KEY)
    for topic, obj in samples().items():
        for seq in range(2):
            msg = wire(topic, signed(topic, obj, signer), rosbags)
            envelope = receiver.verify(topic, msg)
            assert (envelope.run, envelope.seq, envelope.lost) == (signer.run_id, seq, 0), topic
            assert TOPICS[topic].decode(msg) == obj, topic  # the decoders read past the signature


def test_an_altered_message_or_another_key_is_forged():
    signer, objs = Authenticator(TEST_KEY), samples()
    graph = wire(GRAPH, signed(GRAPH, objs[GRAPH], signer))
    graph.data[100] ^= 1
    assert "wrong signature" in refused(Authenticator(TEST_KEY), GRAPH, graph, "forged")
    swapped = wire(
        GRAPH, signed(GRAPH, objs[GRAPH], signer)
    )  # the same bytes, two sections' labels swapped: src read as dst
    labels = [d.label for d in swapped.layout.dim]
    i, j = labels.index("src:<i4"), labels.index("dst:<i4")
    swapped.layout.dim[i].stride, swapped.layout.dim[j].stride = (
        swapped.layout.dim[j].stride,
        swapped.layout.dim[i].stride,
    )
    refused(Authenticator(TEST_KEY), GRAPH, swapped, "forged")
    action = wire(ACTION, signed(ACTION, objs[ACTION], signer))
    [kv] = [kv for kv in action.status[0].values if kv.key == "u"]
    kv.value = "6"
    refused(Authenticator(TEST_KEY), ACTION, action, "forged")
    summary = wire(EPISODE, signed(EPISODE, objs[EPISODE], signer))
    summary.data = summary.data.replace('"R": 0.4', '"R": 0.9')
    refused(Authenticator(TEST_KEY), EPISODE, summary, "forged")
    failures = wire(FAILURES, signed(FAILURES, objs[FAILURES], signer))
    failures.header.stamp.sec += 1
    refused(Authenticator(TEST_KEY), FAILURES, failures, "forged")
    metrics_as_action = wire(
        METRICS, signed(METRICS, objs[METRICS], signer)
    )  # a DiagnosticArray too: the topic is signed
    refused(Authenticator(TEST_KEY), ACTION, metrics_as_action, "forged")
    for topic, obj in objs.items():
        refused(Authenticator(OTHER_KEY), topic, wire(topic, signed(topic, obj, signer)), "forged")


def test_unsigned_insecure_and_malformed_signatures():
    objs, receiver = samples(), Authenticator(TEST_KEY)
    for topic, obj in objs.items():
        assert "unsigned message" in refused(receiver, topic, wire(topic, TOPICS[topic].encode(obj)), "unsigned")
        assert "--insecure" in refused(
            receiver, topic, wire(topic, signed(topic, obj, Authenticator(None))), "unsigned"
        )
    action = TOPICS[ACTION].encode(objs[ACTION])
    for token in (
        "aus1:zz:0:1:",
        "aus2:ab:0:1:" + "0" * 64,
        "aus1:ab:-1:1:" + "0" * 64,
        "aus1:ab:0:1:" + "0" * 63,
        "aus1:ab:0:1",
    ):
        action.header.frame_id = token
        assert "malformed signature" in refused(receiver, ACTION, action, "forged")
    graph = signed(GRAPH, objs[GRAPH], Authenticator(TEST_KEY))
    graph.data.frombytes(b"x")  # bytes after the signature: not covered, so not accepted
    assert "malformed signature" in refused(receiver, GRAPH, graph, "forged")


def test_a_replay_is_refused_and_a_gap_is_counted_as_lost():
    signer, receiver, obj = Authenticator(TEST_KEY), Authenticator(TEST_KEY), samples()[ACTION]
    sent = [wire(ACTION, signed(ACTION, obj, signer)) for _ in range(5)]
    assert receiver.verify(ACTION, sent[0]).lost == 0
    assert receiver.verify(ACTION, sent[3]).lost == 2  # 1 and 2 not arrived (yet)
    assert "sequence number 3" in refused(receiver, ACTION, sent[3], "replayed")
    assert receiver.verify(ACTION, sent[1]).lost == -1  # late, not a replay: it fills the gap
    refused(receiver, ACTION, sent[1], "replayed")  # now it is one
    refused(receiver, ACTION, sent[0], "replayed")
    assert receiver.verify(ACTION, sent[4]).lost == 0
    assert (
        receiver.verify(METRICS, wire(METRICS, signed(METRICS, samples()[METRICS], signer))).seq == 0
    )  # numbered per topic
    restarted = Authenticator(TEST_KEY)  # a new run starts at 0 again: another publisher
    assert receiver.verify(ACTION, wire(ACTION, signed(ACTION, obj, restarted))).run == restarted.run_id


def test_a_publishers_history_matched_late_is_accepted_after_a_replayed_copy_of_a_later_message():
    """The fault suite's race (issue 17): a rogue replays the policy's answer 14 to a recorder that has not yet
    matched the policy; then the policy's transient-local history 0..14 arrives. 0..13 are genuine, 14 the copy."""
    signer, receiver, obj = Authenticator(TEST_KEY), Authenticator(TEST_KEY), samples()[ACTION]
    sent = [wire(ACTION, signed(ACTION, obj, signer)) for _ in range(15)]
    assert receiver.verify(ACTION, sent[14]).lost == 0  # the rogue's copy comes first: from there on gaps count
    assert [receiver.verify(ACTION, m).lost for m in sent[:14]] == [
        0
    ] * 14  # older than the first seen: no gap was counted
    refused(receiver, ACTION, sent[14], "replayed")


def test_the_replay_window_refuses_what_is_too_old_to_tell(monkeypatch):
    monkeypatch.setattr(auth, "REPLAY_WINDOW", 8)
    signer, receiver, obj = Authenticator(TEST_KEY), Authenticator(TEST_KEY), samples()[ACTION]
    sent = [wire(ACTION, signed(ACTION, obj, signer)) for _ in range(20)]
    assert receiver.verify(ACTION, sent[0]).lost == 0
    assert receiver.verify(ACTION, sent[10]).lost == 9
    assert receiver.verify(ACTION, sent[3]).lost == -1  # 7 below the highest: inside the window
    assert "older than the replay window" in refused(receiver, ACTION, sent[2], "replayed")  # 8 below: outside
    assert receiver.verify(ACTION, sent[19]).lost == 8  # a jump beyond the window forgets it whole
    refused(receiver, ACTION, sent[10], "replayed")


def test_a_signature_far_from_the_receivers_clock_is_expired():
    now = [10**18]
    signer, receiver = Authenticator(TEST_KEY, clock=lambda: now[0]), Authenticator(TEST_KEY, clock=lambda: now[0])
    obj = samples()[ACTION]
    old = wire(ACTION, signed(ACTION, obj, signer))
    now[0] += int((auth.MAX_AGE_S + 1) * 1e9)
    assert "earlier run" in refused(
        receiver, ACTION, old, "expired"
    )  # e.g. recorded an hour ago, replayed to a node that never saw that run
    future = wire(
        ACTION, signed(ACTION, obj, Authenticator(TEST_KEY, clock=lambda: now[0] + int(2 * auth.MAX_AGE_S * 1e9)))
    )
    refused(receiver, ACTION, future, "expired")
    assert receiver.verify(ACTION, wire(ACTION, signed(ACTION, obj, signer))).seq == 1


def test_sealing_again_replaces_the_signature():
    """aus-replay signs recorded messages anew: the old envelope goes, the new one verifies, the content is unchanged."""
    objs = samples()
    for topic, obj in objs.items():
        msg = wire(topic, signed(topic, obj, Authenticator(TEST_KEY)))
        resigned = Authenticator(TEST_KEY, run_id="abc").seal(topic, msg)
        assert Authenticator(TEST_KEY).verify(topic, wire(topic, resigned)).run == "abc"
        assert TOPICS[topic].decode(wire(topic, resigned)) == obj
    graph = Authenticator(TEST_KEY).seal(GRAPH, wire(GRAPH, signed(GRAPH, objs[GRAPH], Authenticator(TEST_KEY))))
    assert [d.label for d in graph.layout.dim].count(auth.ARRAY_SECTION) == 1


def test_insecure_receivers_accept_everything_and_still_see_runs_and_gaps():
    receiver, insecure_sender, obj = Authenticator(None), Authenticator(None), samples()[ACTION]
    assert receiver.verify(ACTION, wire(ACTION, TOPICS[ACTION].encode(obj))) is None
    assert receiver.verify(ACTION, wire(ACTION, signed(ACTION, obj, Authenticator(OTHER_KEY)))).seq == 0
    first, _, third = (wire(ACTION, signed(ACTION, obj, insecure_sender)) for _ in range(3))
    assert receiver.verify(ACTION, first).run == insecure_sender.run_id
    assert receiver.verify(ACTION, third).lost == 1
    assert receiver.verify(ACTION, first).lost == 0  # no replay check without a key


def test_the_receivers_memory_of_publishers_is_bounded(monkeypatch):
    monkeypatch.setattr(auth, "MAX_TRACKED", 3)
    receiver, obj = Authenticator(TEST_KEY), samples()[METRICS]
    signers = [Authenticator(TEST_KEY) for _ in range(5)]
    for signer in signers:
        receiver.verify(METRICS, wire(METRICS, signed(METRICS, obj, signer)))
    assert len(receiver._windows) == 3 and (signers[0].run_id, METRICS) not in receiver._windows


# ----- the key file ------------------------------------------------------------------------------
def test_the_default_key_is_made_once_with_mode_0600(tmp_path):
    env = {"XDG_CONFIG_HOME": str(tmp_path / "config")}
    path, default = auth.resolve_key_file(None, env)
    assert (path, default) == (tmp_path / "config" / "aus" / "key", True)
    key = auth.load_key(path, create=True)
    assert (
        len(key) == 64
        and stat.S_IMODE(path.stat().st_mode) == 0o600
        and stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    )
    assert auth.load_key(path, create=True) == key  # the second process uses the first one's
    assert sorted(os.listdir(path.parent)) == ["key"]
    assert auth.default_key_file({"XDG_CONFIG_HOME": "relative/ignored"}) == auth.default_key_file(
        {}
    )  # XDG: absolute paths only


def test_the_key_file_option_wins_over_the_environment(tmp_path):
    env = {auth.KEY_ENV: str(tmp_path / "from-env")}
    assert auth.resolve_key_file(None, env) == (tmp_path / "from-env", False)
    assert auth.resolve_key_file(str(tmp_path / "given"), env) == (tmp_path / "given", False)
    with pytest.raises(KeyFileError, match="empty key file path in \\$AUS_KEY_FILE"):
        auth.resolve_key_file(None, {auth.KEY_ENV: " "})


def test_unusable_key_files_are_refused_with_what_to_do(tmp_path):
    key = tmp_path / "key"
    with pytest.raises(KeyFileError, match="does not exist: copy the key of the other hosts there"):
        auth.load_key(key)  # a named key file is never made up: a typo would sign with a key nobody else has
    key.write_bytes(TEST_KEY)
    for mode in (0o640, 0o604, 0o620):
        key.chmod(mode)
        with pytest.raises(KeyFileError, match=f"open to group or others \\(mode {mode:04o}\\): `chmod 600 {key}`"):
            auth.load_key(key)
    key.chmod(0o600)
    assert auth.load_key(key) == TEST_KEY
    key.write_bytes(b"short\n")
    with pytest.raises(KeyFileError, match="holds 5 bytes, at least 16"):
        auth.load_key(key)
    with pytest.raises(KeyFileError, match="is not a file"):
        auth.load_key(tmp_path)


def key_args(*argv) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    runtime.add_auth_arguments(parser)
    return parser.parse_args(list(argv))


def test_the_commands_key_options(tmp_path, capsys):
    key = tmp_path / "key"
    key.write_bytes(OTHER_KEY)
    key.chmod(0o600)
    assert runtime.load_auth_key("aus-x", key_args("--key-file", str(key))) == (True, OTHER_KEY)
    assert runtime.load_auth_key("aus-x", key_args()) == (True, TEST_KEY)  # $AUS_KEY_FILE (conftest)
    assert runtime.load_auth_key("aus-x", key_args("--insecure")) == (True, None)
    assert "aus-x: warning: --insecure: messages are neither signed nor checked" in capsys.readouterr().err
    assert runtime.load_auth_key("aus-x", key_args("--insecure", "--key-file", str(key))) == (False, None)
    key.chmod(0o644)
    assert runtime.load_auth_key("aus-x", key_args("--key-file", str(key))) == (False, None)
    [line] = capsys.readouterr().err.splitlines()[-1:]
    assert line.startswith(f"aus-x: error: key file {key} is open to group or others (mode 0644)")


# ----- the recorder records only what is authentic ------------------------------------------------
def test_the_recorder_records_only_authentic_messages(tmp_path):
    episode = Episode(EpisodeSpec(generate(30, 4), "MA", 0.5, 4, 8))
    stream = [snapshot_of(episode.state, 0, 1, 8)]
    while not episode.done:
        report = episode.step(None)
        stream += [ActionList.of(0, report.t, 2, None, "sr"), StepMetrics(0, report.t, 3, float(report.f), float(episode.f0), 0.0),
                   snapshot_of(episode.state, 0, 4, 8)]  # fmt: skip
    stream.append(EpisodeSummary(0, "MA", 0.5, 4, 0.1, 0.2, 8, 0, 0, 0, 0))
    signer = Authenticator(TEST_KEY)
    forged = [dataclasses.replace(stream[1], episode=7), StepMetrics(9, 1, 2, 1.0, 1.0, 0.0)]
    with ros_node(private_domain()) as (node, _):
        recorder = RecorderNode(tmp_path / "rec", auth=Authenticator(TEST_KEY), context=node.context)
        try:
            sent = []
            for k, m in enumerate(stream):
                topic = bag._topic_of(m)
                sent.append(serialize_message(signed(topic, m, signer)))
                if k == 3:
                    sent.pop()  # lost on the way
                    continue
                recorder._on_message(topic, sent[-1])
                if k == 5:
                    recorder._on_message(topic, sent[-1])  # a replay
                    for f in forged:  # unsigned, and signed with another key: no bag is opened for episodes 7 and 9
                        recorder._on_message(bag._topic_of(f), serialize_message(TOPICS[bag._topic_of(f)].encode(f)))
                        recorder._on_message(
                            bag._topic_of(f), serialize_message(signed(bag._topic_of(f), f, Authenticator(OTHER_KEY)))
                        )
        finally:
            recorder.close()
            recorder.destroy_node()
    assert (
        dict(recorder.unauthenticated) == {"unsigned": 2, "forged": 2, "replayed": 1, "expired": 0}
        and recorder.lost == 1
    )
    assert (
        "5 unauthenticated, not recorded (2 unsigned, 2 forged, 1 replayed)" in recorder.stats()
        and "1 lost" in recorder.stats()
    )
    assert sorted(p.name for p in (tmp_path / "rec").iterdir()) == ["episode_0000"]
    [record] = read_episodes(tmp_path / "rec")
    assert record.messages() == stream[:3] + stream[4:]
    assert len(read_messages(tmp_path / "rec").messages) == len(stream) - 1
