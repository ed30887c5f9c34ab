"""`aus-view`: the live system in Foxglove, served over the Foxglove WebSocket protocol (foxglove-sdk).

The node subscribes to /aus/graph, /aus/applied, /aus/metrics and /aus/episode, checks every
message's signature as the other nodes do (an unsigned, forged, replayed or expired one, or
one that does not decode, is counted, logged and dropped: nothing a message holds ends the
node), and logs what `aus_policy.foxglove_view` makes of them on the Foxglove channels
(SCENE_TOPIC, METRICS_TOPIC, ACTIONS_TOPIC, EPISODE_TOPIC); the SDK's server sends them to
every connected client. Every topic is read transient local, as the publishers offer it (the
view only shows, so unlike a policy it may be handed what was published before it joined):
a view that joins late plots the publishers' history of metrics and actions at once. The
graph with a history of GRAPH_DEPTH: it shows the current graph, and a view that falls behind a
large fast swarm skips to the newest graphs rather than queueing every old one.

`aus-run --foxglove [PORT]` adds the same node and server to its one process (`start_view`).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import re
import sys
from collections import Counter
from pathlib import Path

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from aus_msgs_py import codecs, topics
from aus_msgs_py.auth import REASONS, Authenticator, AuthError
from aus_msgs_py.messages import AppliedActions
from aus_msgs_py.runtime import (
    CommandError,
    Session,
    add_auth_arguments,
    add_executor_argument,
    run_command,
    split_argv,
)
from aus_sim.outputs import output_file_arg
from aus_sim.sim_node import refuse_unknown_parameters

try:
    import foxglove
    from foxglove.channels import SceneUpdateChannel

    from .foxglove_view import (
        ACTIONS_SCHEMA,
        ACTIONS_TOPIC,
        EPISODE_TOPIC,
        METRICS_SCHEMA,
        METRICS_TOPIC,
        SCENE_TOPIC,
        SwarmView,
        action_counts,
        foxglove_layout,
        metrics_sample,
    )

    FOXGLOVE_MISSING = None
except ImportError as missing:  # an optional dependency: every command says how to install it
    FOXGLOVE_MISSING = f"the live view needs foxglove-sdk ({missing}): pip install -e 'ros2_ws/src/aus_policy[foxglove]' (or make setup-foxglove)"

PROG = "aus-view"
DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 8765
LAYOUT_FILE = Path("docs/foxglove-layout.json")
CONNECT = "Foxglove app -> Open connection -> Foxglove WebSocket -> ws://localhost:{port}"
HOST_NAME = re.compile(r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*")
GRAPH_DEPTH = 4  # graphs the view may queue: an episode's last and the next one's first arrive together
LATEST_GRAPH_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=GRAPH_DEPTH,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)


def port_arg(text: str) -> int:
    """argparse type: a TCP port, 0 (any free port) to 65535."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0 (any free one) to 65535, got {port}")
    return port


def host_arg(text: str) -> str:
    """argparse type: an IP address or a host name (the server binds to it)."""
    try:
        return str(ipaddress.ip_address(text))
    except ValueError:
        if HOST_NAME.fullmatch(text):
            return text
        raise argparse.ArgumentTypeError(f"not an IP address or host name: {text!r}") from None


def new_file_arg(text: str) -> Path:
    """argparse type: an output file that does not exist yet (a recording is never overwritten)."""
    path = output_file_arg(text)
    if path.exists():
        raise argparse.ArgumentTypeError(f"{path} exists: give a new file (a recording is never overwritten)")
    return path


class ViewNode(Node):
    """Turns the /aus topics into Foxglove messages on the channels of `context` (module docstring)."""

    TOPICS = (topics.GRAPH, topics.APPLIED, topics.METRICS, topics.EPISODE)
    KEPT_STEPS = 8  # applied actions kept for the graph of their step (DDS does not order across topics)

    def __init__(self, context: foxglove.Context, *, auth: Authenticator, node_name: str = "aus_view", **node_options):
        super().__init__(node_name, **node_options)
        self.auth = auth
        self.foxglove_context = context  # its channels close when it is collected
        self.view = SwarmView()
        self.scene_channel = SceneUpdateChannel(SCENE_TOPIC, context=context)
        self.metrics_channel = foxglove.Channel(METRICS_TOPIC, schema=METRICS_SCHEMA, context=context)
        self.actions_channel = foxglove.Channel(ACTIONS_TOPIC, schema=ACTIONS_SCHEMA, context=context)
        self.episode_channel = foxglove.Channel(EPISODE_TOPIC, context=context)
        self.received = Counter(dict.fromkeys(self.TOPICS, 0))
        self.unauthenticated = Counter(dict.fromkeys(REASONS, 0))
        self.malformed = self.errors = 0
        self._applied: dict[tuple[int, int], AppliedActions] = {}
        handlers = {
            topics.GRAPH: self._on_graph,
            topics.APPLIED: self._on_applied,
            topics.METRICS: self._on_metrics,
            topics.EPISODE: self._on_episode,
        }
        for name, handler in handlers.items():
            topic = topics.TOPICS[name]
            qos = LATEST_GRAPH_QOS if name == topics.GRAPH else topic.qos
            self.create_subscription(topic.msg_type, name, self._guarded(name, handler), qos)

    def _guarded(self, name: str, handler):
        """The callback of topic `name`: verify, decode, count, hand over to `handler`; never raises."""
        decode = topics.TOPICS[name].decode

        def callback(msg) -> None:
            self.received[name] += 1
            try:
                self.auth.verify(name, msg)
                handler(decode(msg))
            except AuthError as exc:
                self.unauthenticated[exc.reason] += 1
                self.get_logger().warning(f"dropped: {exc}", throttle_duration_sec=1.0)
            except codecs.DecodeError as exc:
                self.malformed += 1
                self.get_logger().warning(f"malformed message on {name} dropped: {exc}", throttle_duration_sec=1.0)
            except Exception as exc:  # a bug in the view must not end it: count, log, go on
                self.errors += 1
                self.get_logger().error(
                    f"cannot show a message of {name}: {type(exc).__name__}: {exc}", throttle_duration_sec=1.0
                )

        return callback

    def _on_graph(self, snapshot) -> None:
        applied = self._applied.get((snapshot.episode, snapshot.step))
        self.scene_channel.log(self.view.scene(snapshot, applied), log_time=snapshot.stamp_ns or None)

    def _on_applied(self, applied: AppliedActions) -> None:
        self._applied[applied.episode, applied.step] = applied
        while len(self._applied) > self.KEPT_STEPS:
            del self._applied[next(iter(self._applied))]
        self.actions_channel.log(action_counts(applied), log_time=applied.stamp_ns or None)

    def _on_metrics(self, metrics) -> None:
        self.metrics_channel.log(metrics_sample(metrics), log_time=metrics.stamp_ns or None)

    def _on_episode(self, summary) -> None:
        self.episode_channel.log(codecs.summary_dict(summary))

    def messages(self) -> int:
        """Every message received, whatever became of it."""
        return sum(self.received.values())

    def stats(self) -> str:
        refused = ", ".join(f"{n} {reason}" for reason, n in self.unauthenticated.items() if n) or "none"
        shown = ", ".join(f"{n} on {name}" for name, n in self.received.items())
        return (f"received {shown}; {sum(self.unauthenticated.values())} unauthenticated message(s) dropped ({refused}), "
                f"{self.malformed} malformed, {self.errors} error(s)")  # fmt: skip


def start_view(
    ros: Session, prog: str, host: str, port: int, node_name: str = "aus_view", mcap: Path | None = None
) -> ViewNode:
    """Start the Foxglove server on host:port (0: any free port) and the view node in `ros`, and with `mcap`
    also write every view message into that MCAP file; all of them stop with `ros`. Prints (on stderr) the
    address clients connect to (with the port the server got). CommandError if it cannot listen or write there."""
    context = foxglove.Context()
    try:
        server = foxglove.start_server(name=prog, host=host, port=port, context=context)
    except Exception as exc:  # the SDK raises its own error types (address in use, unknown host)
        raise CommandError(f"cannot serve the Foxglove view on {host}:{port}: {exc}") from None
    ros.on_close(server.stop)
    if mcap is not None:
        try:
            mcap.parent.mkdir(parents=True, exist_ok=True)
            ros.on_close(foxglove.open_mcap(mcap, context=context).close)
        except Exception as exc:  # OSError, or the SDK's own error for a file it cannot create
            raise CommandError(f"cannot write {mcap}: {exc}") from None
    view = ros.add(ViewNode(context, auth=ros.authenticator(), node_name=node_name))
    ros.on_close(lambda: print(f"{prog}: view: {view.stats()}", file=sys.stderr, flush=True))
    print(
        f"{prog}: Foxglove view on ws://{host}:{server.port} ({CONNECT.format(port=server.port)}; layout: {LAYOUT_FILE})",
        file=sys.stderr,
        flush=True,
    )
    return view


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="A live view of the AUS system in Foxglove: the swarm as a 3D scene (nodes by type and state, links live, "
        "restored and lost, the step's actions highlighted) and plots of f_t / f_0, r_t and the actions per step, "
        "served over the Foxglove WebSocket protocol.",
        epilog=f"Connect: {CONNECT.format(port=DEFAULT_PORT)} (another --port: that one); then Layout -> Import from file -> "
        f"{LAYOUT_FILE} (or aus-view --print-layout > layout.json) opens the scene and the plots in one click. "
        f"Channels: {', '.join((SCENE_TOPIC, METRICS_TOPIC, ACTIONS_TOPIC, EPISODE_TOPIC)) if FOXGLOVE_MISSING is None else '/aus/view/*'}. "
        "Runs until Ctrl-C/SIGTERM. Exit status: 0 stopped, 2 bad options, no foxglove-sdk, or a port it cannot listen on.",
    )
    parser.add_argument(
        "--host",
        type=host_arg,
        default=DEFAULT_HOST,
        help=f"address to listen on (default: {DEFAULT_HOST}, this machine only; 0.0.0.0: every interface, unauthenticated clients)",
    )
    parser.add_argument(
        "--port",
        type=port_arg,
        default=DEFAULT_PORT,
        help=f"TCP port; 0 picks a free one, printed at start (default: {DEFAULT_PORT})",
    )
    parser.add_argument(
        "--mcap",
        type=new_file_arg,
        metavar="FILE",
        help="also write the view's messages (the scene, the plots) into this new MCAP file, to open in Foxglove later with the same layout",
    )
    parser.add_argument("--print-layout", action="store_true", help="print the Foxglove layout (docs/foxglove-layout.json) and exit")  # fmt: skip
    add_auth_arguments(parser)
    add_executor_argument(parser)
    return parser


def layout_json() -> str:
    """The layout as docs/foxglove-layout.json holds it (indented, newline-terminated)."""
    return json.dumps(json.loads(foxglove_layout().to_json()), indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    own, full = split_argv(PROG, sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(own)
    if FOXGLOVE_MISSING is not None:
        print(f"{PROG}: error: {FOXGLOVE_MISSING}", file=sys.stderr)
        return 2
    if args.print_layout:
        sys.stdout.write(layout_json())
        return 0

    def body(ros: Session) -> int:
        view = start_view(ros, PROG, args.host, args.port, mcap=args.mcap)
        refuse_unknown_parameters(view)
        ros.spin()  # until Ctrl-C or SIGTERM
        return 0

    return run_command(PROG, args, full, body)


if __name__ == "__main__":
    sys.exit(main())
