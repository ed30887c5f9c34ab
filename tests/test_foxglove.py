"""The live view in Foxglove (issue 19, part 4): the pure conversion, and aus-view / aus-run --foxglove end to end
with a real WebSocket client speaking the Foxglove WebSocket protocol (foxglove.websocket.v1)."""

import asyncio
import base64
import json
import re
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")
pytest.importorskip("google.protobuf")
from conftest import TEST_KEY  # noqa: E402
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402
from google.protobuf.json_format import MessageToDict  # noqa: E402
from ros_helpers import Proc, private_domain, ros_env, ros_node, wait_until  # noqa: E402

from aus_msgs_py import codecs, topics  # noqa: E402
from aus_msgs_py.auth import Authenticator  # noqa: E402
from aus_msgs_py.messages import AppliedActions, GraphSnapshot, Rejection, StepMetrics  # noqa: E402
from aus_policy import foxglove_view as fv  # noqa: E402
from aus_policy.view_node import layout_json  # noqa: E402
from aus_sim.model import N_SLOTS, NodeState, NodeType  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
S, D, I, T = NodeType.S, NodeType.D, NodeType.I, NodeType.T  # noqa: E741
ACTIVE, FAILED, STANDBY = NodeState.ACTIVE, NodeState.FAILED, NodeState.STANDBY
# foxglove-sdk 0.30 serves the protocol as "foxglove.sdk.v1" and refuses a client offering only the older name
# "foxglove.websocket.v1" (HTTP 400); the Foxglove app offers both, and so does this client.
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
MESSAGE_DATA = 0x01
WAIT_S = 60.0
# A tiny swarm at 5 steps/s: a 3 s episode, time for the view in another process to discover the run
# (the simulator waits for its policy, not for viewers); what it missed before, it gets as history.
REALTIME_RUN = ["--nodes", "60", "--horizon", "15", "--mode", "realtime", "--rate", "5", "--quiet"]
POLL_S = 0.2  # a wait for the next frame, between checks of what is awaited


def message_class(schema_name: str, descriptor_set: bytes):
    """The protobuf class of a Foxglove schema, from the FileDescriptorSet a channel advertises."""
    pool = descriptor_pool.DescriptorPool()
    files = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


SCENE_UPDATE = message_class("foxglove.SceneUpdate", fv.SceneUpdate.get_schema().data)


def decoded_scene(data: bytes, scene_class=SCENE_UPDATE) -> dict:
    """A SceneUpdate as a dict, zero values included (protobuf leaves them out of the bytes)."""
    return MessageToDict(
        scene_class.FromString(data), preserving_proto_field_name=True, always_print_fields_with_no_presence=True
    )


def snapshot(episode, step, types, states, links, failed_at=None) -> GraphSnapshot:
    n, links = len(types), np.array(links, dtype=np.int32).reshape(-1, 2)
    return GraphSnapshot(episode, step, 1_000_000_000 + step, tuple(f"n{k}" for k in range(n)), np.array(types, np.int8), np.array(states, np.int8),
                         np.ones((n, N_SLOTS), np.int32), np.zeros(n, np.int64), np.array(failed_at or [-1] * n, np.int64),
                         links[:, 0].copy(), links[:, 1].copy(), np.zeros(len(links), np.int8), horizon=15)  # fmt: skip


# A small swarm: node 1 (a sensor) fails in step 3, standby sensor 5 takes over its report link to decision node 2.
TYPES = [S, S, D, I, T, S]
FIRST = snapshot(
    0, 0, TYPES, [ACTIVE, ACTIVE, ACTIVE, ACTIVE, ACTIVE, STANDBY], [(4, 0), (0, 2), (1, 2), (2, 3), (3, 4)]
)
NOW = snapshot(
    0,
    3,
    TYPES,
    [ACTIVE, FAILED, ACTIVE, ACTIVE, ACTIVE, ACTIVE],
    [(4, 0), (0, 2), (5, 2), (2, 3), (3, 4)],
    [-1, 3, -1, -1, -1, -1],
)
APPLIED = AppliedActions(0, 3, 0, (1,), (5,), "greedy", (Rejection(1, 0, "not the same type"),))


def rgba(color: dict) -> tuple:
    return tuple(round(color[c], 6) for c in "rgba")


def expected_rgba(rgba_values) -> tuple:
    return tuple(round(float(x), 6) for x in rgba_values)


def position(primitive: dict) -> tuple:
    p = primitive["pose"]["position"]
    return (p["x"], p["y"], p["z"])


def segments(line: dict) -> set:
    """The line list's segments as pairs of points."""
    points = [(p["x"], p["y"], p["z"]) for p in line["points"]]
    ends = [points[i] for i in line["indices"]]
    return set(zip(ends[::2], ends[1::2]))


def pairs_at(positions: np.ndarray, pairs) -> set:
    return {(tuple(positions[a]), tuple(positions[b])) for a, b in pairs}


def test_layout_is_deterministic_layered_by_type_and_never_stacks_two_nodes():
    types = np.array([S] * 50 + [D] * 15 + [I] * 45 + [T] * 50 + [S] * 25, np.int8)
    positions = fv.layout(types)
    assert np.array_equal(positions, fv.layout(types.copy()))
    assert len({tuple(p) for p in positions}) == len(types)
    heights = [np.unique(positions[types == kind, 2]) for kind in fv.LAYER_ORDER]
    assert all(len(h) == 1 for h in heights) and np.all(
        np.diff(np.concatenate(heights)) > 0
    )  # one layer per type, in order


def test_link_kinds_against_the_episodes_first_graph():
    kinds = fv.link_kinds(NOW, fv.link_keys(FIRST))
    assert {kind: {tuple(p) for p in pairs.tolist()} for kind, pairs in kinds.items()} == {
        "live": {(4, 0), (0, 2), (2, 3), (3, 4)}, "restored": {(5, 2)}, "lost": {(1, 2)}}  # fmt: skip


def test_scene_colours_nodes_by_type_and_state_links_by_kind_and_highlights_the_steps_actions():
    view = fv.SwarmView()
    view.scene(FIRST)  # the episode's reference
    (entity,) = decoded_scene(view.scene(NOW, APPLIED).encode())["entities"]
    assert entity["id"] == fv.ENTITY and entity["frame_id"] == fv.FRAME
    positions = fv.layout(np.array(TYPES))
    nodes = {
        position(s): rgba(s["color"])
        for s in entity["spheres"]
        if rgba(s["color"]) != expected_rgba((*fv.ACTION_COLOR[:3], 0.45))
    }
    for k, state in enumerate(NOW.node_state):
        assert nodes[tuple(positions[k])] == expected_rgba(fv.NODE_COLORS[TYPES[k], state]), f"node {k}"
    assert (
        fv.NODE_COLORS[S, ACTIVE][3] == 1
        and fv.NODE_COLORS[S, STANDBY][3] < 1
        and not np.allclose(fv.NODE_COLORS[S, FAILED], fv.NODE_COLORS[S, ACTIVE])
    )
    assert len({tuple(fv.NODE_COLORS[t, ACTIVE]) for t in NodeType}) == len(NodeType)  # each type its own colour
    assert entity["cubes"] == []  # no standby node left: 5 took over

    lines = {rgba(line["color"]): line for line in entity["lines"]}
    by_kind = {kind: lines[expected_rgba(fv.LINK_COLORS[kind])] for kind in fv.LINK_KINDS}
    assert segments(by_kind["live"]) == pairs_at(positions, [(4, 0), (0, 2), (2, 3), (3, 4)])
    assert segments(by_kind["restored"]) == pairs_at(positions, [(5, 2)])
    assert segments(by_kind["lost"]) == pairs_at(positions, [(1, 2)])
    assert segments(lines[expected_rgba(fv.ACTION_COLOR)]) == pairs_at(
        positions, [(1, 5)]
    )  # the applied action, highlighted
    assert segments(lines[expected_rgba(fv.REJECTED_COLOR)]) == pairs_at(positions, [(1, 0)])
    halos = [position(s) for s in entity["spheres"] if rgba(s["color"]) == expected_rgba((*fv.ACTION_COLOR[:3], 0.45))]
    assert sorted(halos) == sorted([tuple(positions[1]), tuple(positions[5])])
    metadata = {kv["key"]: kv["value"] for kv in entity["metadata"]}
    assert (metadata["restored"], metadata["lost"], metadata["failed"], metadata["step"]) == ("1", "1", "1", "3")
    assert "step 3/15" in entity["texts"][0]["text"]


def test_standby_nodes_are_cubes_and_a_fresh_view_gives_the_same_bytes():
    scene = fv.SwarmView().scene(FIRST)
    (entity,) = decoded_scene(scene.encode())["entities"]
    assert [position(c) for c in entity["cubes"]] == [tuple(fv.layout(np.array(TYPES))[5])]
    assert rgba(entity["cubes"][0]["color"]) == expected_rgba(fv.NODE_COLORS[S, STANDBY])
    assert fv.SwarmView().scene(FIRST).encode() == scene.encode()


def test_actions_naming_no_node_show_nothing_and_do_not_raise():
    view = fv.SwarmView()
    view.scene(FIRST)
    (entity,) = decoded_scene(view.scene(NOW, AppliedActions(0, 3, 0, (99,), (-4,), "rogue")).encode())["entities"]
    assert (
        segments(next(line for line in entity["lines"] if rgba(line["color"]) == expected_rgba(fv.ACTION_COLOR)))
        == set()
    )


def test_plot_samples():
    assert fv.metrics_sample(StepMetrics(2, 7, 5, 30.0, 60.0, 0.25)) == {
        "episode": 2,
        "step": 7,
        "f": 30.0,
        "f0": 60.0,
        "f_ratio": 0.5,
        "r_t": 0.25,
    }
    assert fv.action_counts(APPLIED) == {
        "episode": 0,
        "step": 3,
        "applied": 1,
        "rejected": 1,
        "noop": 0,
        "policy": "greedy",
    }
    assert fv.action_counts(AppliedActions(0, 4, 0, (), (), "greedy"))["noop"] == 1


def test_the_shipped_layout_is_the_views_and_shows_its_channels():
    text = (ROOT / "docs" / "foxglove-layout.json").read_text()
    assert text == layout_json(), (
        "docs/foxglove-layout.json is stale: aus-view --print-layout > docs/foxglove-layout.json"
    )
    for topic in (
        fv.SCENE_TOPIC,
        f"{fv.METRICS_TOPIC}.f_ratio",
        f"{fv.METRICS_TOPIC}.r_t",
        f"{fv.ACTIONS_TOPIC}.applied",
    ):
        assert f'"{topic}' in text


# ----- end to end: a real Foxglove WebSocket client -------------------------------------------------
def served_port(proc: Proc, prog: str) -> int:
    """The port the command printed (it was started with port 0), waiting for the line."""
    end = time.monotonic() + WAIT_S
    while time.monotonic() < end:
        found = re.search(rf"{prog}: Foxglove view on ws://127\.0\.0\.1:(\d+)", proc.stderr())
        if found:
            return int(found.group(1))
        assert proc.running(), proc.output()
        time.sleep(0.05)
    pytest.fail(f"{prog} printed no address within {WAIT_S:g} s:\n{proc.output()}")


class FoxgloveClient:
    """A minimal client of the Foxglove WebSocket protocol: advertisements in, subscriptions out, message data in."""

    def __init__(self, socket):
        self.socket, self.channels, self.subscribed = socket, {}, {}

    async def recv(self, deadline: float):
        """The next frame: ("advertise", channels) for JSON operations, ("data", topic, payload) for message data."""
        frame = await asyncio.wait_for(self.socket.recv(), max(0.01, min(POLL_S, deadline - time.monotonic())))
        if isinstance(frame, bytes):
            assert frame[0] == MESSAGE_DATA, f"unexpected binary opcode {frame[0]}"
            subscription, _log_time = struct.unpack_from("<IQ", frame, 1)
            return "data", self.subscribed[subscription]["topic"], frame[13:]
        operation = json.loads(frame)
        if operation["op"] == "advertise":
            self.channels.update({c["topic"]: c for c in operation["channels"]})
        return operation["op"], None, None

    async def subscribe(self, wanted: list[str], deadline: float) -> None:
        while not set(wanted) <= set(self.channels):
            if time.monotonic() > deadline:
                pytest.fail(f"the server advertised {sorted(self.channels)}, not {wanted}")
            try:
                await self.recv(deadline)
            except TimeoutError:
                continue
        subscriptions = [{"id": k, "channelId": self.channels[topic]["id"]} for k, topic in enumerate(wanted)]
        self.subscribed = {k: self.channels[topic] for k, topic in enumerate(wanted)}
        await self.socket.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    def schema_class(self, topic: str):
        channel = self.channels[topic]
        assert channel["encoding"] == "protobuf" and channel["schemaName"] == "foxglove.SceneUpdate"
        return message_class(channel["schemaName"], base64.b64decode(channel["schema"]))


async def watch(port: int, until, start=None, timeout: float = WAIT_S) -> dict:
    """Connect, subscribe to the view's scene and plot channels, call `start()` (e.g. start a run), and collect
    message data by topic until `until(collected)` holds; the collected payloads, the scene's decoded."""
    deadline = time.monotonic() + timeout
    async with websockets.connect(
        f"ws://127.0.0.1:{port}", subprotocols=list(SUBPROTOCOLS), max_size=None, open_timeout=timeout
    ) as socket:
        assert socket.subprotocol in SUBPROTOCOLS
        client = FoxgloveClient(socket)
        await client.subscribe([fv.SCENE_TOPIC, fv.METRICS_TOPIC, fv.ACTIONS_TOPIC], deadline)
        scene_class = client.schema_class(fv.SCENE_TOPIC)
        if start is not None:
            start()
        collected = {fv.SCENE_TOPIC: [], fv.METRICS_TOPIC: [], fv.ACTIONS_TOPIC: []}
        while not until(collected):
            if time.monotonic() > deadline:
                pytest.fail(f"timed out after {timeout:g} s; received { ({t: len(v) for t, v in collected.items()}) }")
            try:
                kind, topic, payload = await client.recv(deadline)
            except TimeoutError:
                continue
            if kind == "data":
                decoded = decoded_scene(payload, scene_class) if topic == fv.SCENE_TOPIC else json.loads(payload)
                collected[topic].append(decoded)
        return collected


def final_step_seen(horizon: int):
    return lambda got: (
        any(m["step"] == horizon for m in got[fv.METRICS_TOPIC])
        and any({"key": "step", "value": str(horizon)} in s["entities"][0]["metadata"] for s in got[fv.SCENE_TOPIC])
    )


def check_view_contents(got: dict, nodes: int) -> None:
    entity = got[fv.SCENE_TOPIC][-1]["entities"][0]
    assert entity["id"] == fv.ENTITY
    assert len(entity.get("spheres", [])) + len(entity.get("cubes", [])) >= nodes  # every node (and the action halos)
    assert {rgba(line["color"]) for line in entity["lines"]} >= {
        expected_rgba(fv.LINK_COLORS[k]) for k in fv.LINK_KINDS
    }
    sample = got[fv.METRICS_TOPIC][-1]
    assert (
        sample["f0"] > 0 and sample["f_ratio"] == pytest.approx(sample["f"] / sample["f0"]) and 0 <= sample["r_t"] <= 1
    )
    assert sum(a["applied"] for a in got[fv.ACTIONS_TOPIC]) > 0  # greedy recovered something
    restored = [
        int(kv["value"]) for s in got[fv.SCENE_TOPIC] for kv in s["entities"][0]["metadata"] if kv["key"] == "restored"
    ]
    assert max(restored) > 0, "no scene showed a restored link"


def send_bad_messages(domain: int, view: Proc) -> None:
    """An unsigned and a forged metrics message and a signed one that does not decode, to the view; waits for it to log them."""
    metrics = topics.TOPICS[topics.METRICS]
    with ros_node(domain) as (node, executor):
        pub = node.create_publisher(metrics.msg_type, metrics.name, metrics.qos)
        wait_until(lambda: pub.get_subscription_count() > 0, WAIT_S, "the view's /aus/metrics subscription", executor)
        sample = StepMetrics(0, 1, 1, 30.0, 60.0, 0.5)
        pub.publish(codecs.encode_metrics(sample))
        pub.publish(Authenticator(b"not the system's key").seal(metrics.name, codecs.encode_metrics(sample)))
        pub.publish(Authenticator(TEST_KEY).seal(metrics.name, metrics.msg_type()))
        wait_until(
            lambda: "wrong signature" in view.stderr() or "malformed message" in view.stderr(),
            WAIT_S,
            "the view to log a bad message",
            executor,
        )


def recorded_view(path: Path) -> dict:
    """topic -> the messages of an MCAP file the view wrote (scenes decoded with the file's own schema)."""
    from mcap.reader import make_reader

    messages = {}
    with open(path, "rb") as file:
        for schema, channel, message in make_reader(file).iter_messages():
            decode = (
                (lambda data: decoded_scene(data, message_class(schema.name, schema.data)))
                if schema.encoding == "protobuf"
                else json.loads
            )
            messages.setdefault(channel.topic, []).append(decode(message.data))
    return messages


def test_aus_view_drops_bad_messages_and_serves_a_run(tmp_path):
    domain = private_domain()
    env = ros_env(domain, tmp_path)
    view = Proc("aus-view", ["aus-view", "--port", "0", "--mcap", str(tmp_path / "view" / "live.mcap")], env, tmp_path)
    run = None
    try:
        port = served_port(view, "aus-view")
        send_bad_messages(domain, view)

        def start_run():
            nonlocal run
            run = Proc("aus-run", ["aus-run", *REALTIME_RUN, "--out", str(tmp_path / "out")], env, tmp_path)

        got = asyncio.run(watch(port, final_step_seen(15), start=start_run))
        assert run.wait() == 0, run.output()
        check_view_contents(got, 60)
        assert all(sample["step"] >= 0 and sample["f0"] > 0 for sample in got[fv.METRICS_TOPIC])  # none of the bad ones
    finally:
        if run is not None:
            run.stop()
        code = view.stop()
    assert code == 0, view.output()
    assert re.search(
        r"2 unauthenticated message\(s\) dropped \(1 unsigned, 1 forged\), 1 malformed, 0 error\(s\)", view.stderr()
    ), view.stderr()
    recorded = recorded_view(tmp_path / "view" / "live.mcap")  # --mcap: what the clients were sent, in a file
    assert len(recorded[fv.METRICS_TOPIC]) >= 15 and recorded[fv.SCENE_TOPIC][-1]["entities"][0]["id"] == fv.ENTITY
    assert {"key": "step", "value": "15"} in recorded[fv.SCENE_TOPIC][-1]["entities"][0]["metadata"]


def test_aus_run_foxglove_serves_the_same_view(tmp_path):
    run = Proc("aus-run", ["aus-run", *REALTIME_RUN, "--episodes", "0", "--foxglove", "0", "--out", str(tmp_path / "out")],
               ros_env(private_domain(), tmp_path), tmp_path)  # fmt: skip
    try:
        got = asyncio.run(watch(served_port(run, "aus-run"), final_step_seen(15)))
        check_view_contents(got, 60)
    finally:
        run.stop()
    assert "aus-run: view: received" in run.stderr(), run.output()


@pytest.mark.parametrize("argv, error", [
    (["aus-view", "--port", "65536"], "argument --port: a port is 0 (any free one) to 65535, got 65536"),
    (["aus-view", "--port", "http"], "argument --port: not a port number: 'http'"),
    (["aus-view", "--host", "not a host"], "argument --host: not an IP address or host name: 'not a host'"),
    (["aus-run", "--foxglove", "-1"], "argument --foxglove: a port is 0 (any free one) to 65535, got -1"),
    (["aus-view", "--mcap", str(ROOT / "README.md")], f"argument --mcap: {ROOT / 'README.md'} exists: give a new file (a recording is never overwritten)"),
])  # fmt: skip
def test_bad_view_options_are_one_error_line(tmp_path, argv, error):
    proc = Proc(argv[0], argv, ros_env(private_domain(), tmp_path), tmp_path)
    assert proc.wait() == 2
    assert f"{argv[0]}: error: {error}" in proc.stderr() and "Traceback" not in proc.stderr()


def test_a_port_in_use_is_one_error_line(tmp_path):
    env = ros_env(private_domain(), tmp_path)
    first = Proc("aus-view-first", ["aus-view", "--port", "0"], env, tmp_path)
    try:
        port = served_port(first, "aus-view")
        second = Proc("aus-view-second", ["aus-view", "--port", str(port)], env, tmp_path)
        assert second.wait() == 2, second.output()
        assert (
            f"aus-view: error: cannot serve the Foxglove view on 127.0.0.1:{port}" in second.stderr()
            and "Traceback" not in second.stderr()
        )
    finally:
        first.stop()


def test_without_foxglove_sdk_the_commands_say_how_to_install_it(tmp_path):
    """foxglove-sdk is optional: aus-view and aus-run --foxglove refuse with one line, before ROS starts."""
    script = ("import sys; sys.modules['foxglove'] = None\n"
              "from aus_policy import runner, view_node\n"
              "sys.exit(10 * view_node.main(['--port', '0']) + runner.main(['--foxglove']))")  # fmt: skip
    done = subprocess.run(
        [sys.executable, "-c", script],
        env=ros_env(private_domain(), tmp_path),
        capture_output=True,
        text=True,
        timeout=WAIT_S,
    )
    assert done.returncode == 22, done.stderr
    lines = done.stderr.splitlines()
    assert (
        len(lines) == 2
        and lines[0].startswith("aus-view: error: the live view needs foxglove-sdk")
        and lines[1].startswith("aus-run: error: --foxglove:")
    )
    assert all("make setup-foxglove" in line for line in lines)
