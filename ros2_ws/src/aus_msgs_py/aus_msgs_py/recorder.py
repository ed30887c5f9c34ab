"""`aus-record --out DIR`: record every AUS topic, raw, into one rosbag2 (MCAP) bag per episode.

Layout: DIR/episode_0003/{episode_0003.mcap, metadata.yaml}, one bag per episode (a name
already taken gets a suffix: episode_0003_1). Why one bag per episode rather than one bag
with boundaries: the episode is the unit of training (the student samples episodes and
Algorithm 1 replaces a quarter of the episode buffer), so a bag is a training sample to
copy, delete or replace as a file; each bag is closed, and so readable by any rosbag2 tool,
about a second after its episode's last message, so a trainer can consume finished
episodes while recording goes on; and a crash costs at most the last moments of the episodes in
flight (crash safety, below).

Routing. The episode id is read from each message (the diagnostic and string messages are
tiny; the graph decodes in about 1 ms at 10,000 nodes). DDS does not order messages across
topics: under load the large graphs lag behind the small messages, so the last graphs of an
episode can arrive after its summary and after the first messages of the next episodes. So:
- a message goes to the open bag of its episode;
- a graph of step 0 for an episode whose bag already holds a graph starts a new bag (a
  restarted simulator reuses episode ids);
- a bag is closed once it has its summary and GRACE_S has passed since its last message,
  and no publisher on the graph is still unmatched by the recorder (a policy discovered
  late: its transient-local history of this episode arrives once matched), waiting at most
  MATCH_WAIT_S after the summary for that;
  at most MAX_OPEN bags stay open (a new episode beyond that closes the oldest, finished
  ones first);
- a message of no open episode (a summary of an unseen episode, as the latched
  /aus/episode delivers at start; a straggler of a closed one; a message that does not
  decode) goes to DIR/stragglers, so nothing received is lost.
The log time of a message is its receive time, never earlier than the previous one in its
bag (a clock stepped back repeats the last one): rosbags' AnyReader reads a bag that is not
closed yet (no index) only if its log times do not decrease. Subscriptions take each topic's
reliability and durability (transient local, as every publisher offers: `topics`), so what
the publishers still hold arrives at start, or when a publisher is discovered late: a
recorder started mid-episode records it from its first step (the graphs of up to
`topics.GRAPH_DEPTH` steps back; earlier ones are gone, and the bag reads as not complete,
`bag.EpisodeRecord.gaps`); with a history of at least MIN_DEPTH on every topic but /aus/graph,
so a busy recorder does not lose messages to keep-last (with 100, it missed about 3 % of a 400
messages/s flood on two busy cores: tests/test_faults.py). The graphs are kept all until taken
(keep-all): a recorder whose writes lag keeps acknowledging none beyond what it holds, and in
lockstep the simulator waits for every graph reader's acknowledgements every
`aus_sim.sim_node.GRAPH_ACK_EVERY` graphs (its graph_ack_timeout), so a recorder that falls
behind, even stopped for seconds, slows the simulator down instead of missing a graph.

Crash safety. Every open bag is flushed (written to its file, which is a valid MCAP file
with its metadata.yaml at every moment, then synced to disk in the background:
`bag.BagWriter`) at most `bag.FLUSH_S` after a message is written, checked at each message
and by a timer every TICK_S, and at once when its episode's summary arrives (with its
metadata.yaml counts). So a SIGKILL costs only the messages of the last second or less,
every episode that ended earlier reads back complete even if its bag was still open, and
the open ones read (in every reader) as unclosed bags, not damaged ones.

Authentication (`aus_msgs_py.auth`). Every message is checked before it is routed: an
unsigned, forged, replayed or expired one is logged (rate-limited), counted by reason
(`unauthenticated`) and not recorded at all, so a forged episode id opens no bag and a
flood of forgeries costs no disk; gaps in a publisher's sequence numbers (messages DDS
dropped before they reached the recorder) are counted as `lost`. A bag holds the messages
as received, signatures included (readers ignore them).

Bad input. A message that does not decode, or is out of the codecs' bounds (an episode id
of 300 digits, a negative step), is counted (`malformed`), logged and kept in stragglers;
bag names come only from in-range episode ids, so no message can name a file. An error
writing a bag (a full disk) is logged and counted (`write_errors`); the message goes to
stragglers, or is dropped (`dropped`) if that fails too. Nothing a message holds ends the node.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile

from . import bag
from .auth import REASONS, Authenticator, AuthError
from .codecs import MAX_EPISODE, DecodeError
from .messages import EpisodeSummary, GraphSnapshot
from .runtime import CommandError, Session, add_auth_arguments, add_executor_argument, drain, run_command, split_argv
from .topics import GRAPH, TOPICS, Topic

PROG = "aus-record"
MIN_DEPTH = 1000


def record_qos(topic: Topic) -> QoSProfile:
    """The topic's QoS with a history deep enough for a recorder (module docstring); every
    graph received is kept until taken (keep-all), so only the publisher's history bounds
    how far the recorder may fall behind, and the simulator paces that in lockstep."""
    qos = topic.qos
    if topic.name == GRAPH:
        return QoSProfile(
            history=HistoryPolicy.KEEP_ALL, depth=qos.depth, reliability=qos.reliability, durability=qos.durability
        )
    depth = max(qos.depth, MIN_DEPTH)
    return QoSProfile(history=qos.history, depth=depth, reliability=qos.reliability, durability=qos.durability)


@dataclass
class _OpenBag:
    writer: bag.BagWriter
    has_graph: bool = False
    has_summary: bool = False
    last_at: float = 0.0  # monotonic time of its last message
    summary_at: float = 0.0  # ... and of its summary


def bag_name(episode) -> str | None:
    """The bag name of an episode id (episode_0003), or None for an id no bag may be named after
    (the codecs refuse those; this keeps file names safe whatever reaches it)."""
    if isinstance(episode, int) and not isinstance(episode, bool) and 0 <= episode <= MAX_EPISODE:
        return f"episode_{episode:04d}"
    return None


class RecorderNode(Node):
    """Subscribes (raw) to every topic of `topics.TOPICS` and writes one bag per episode under out_dir.

    Embedded in another process (aus-run): call `drain(executor)` once the work is done
    to take messages already delivered, and `close()` in `finally`. The commands' signal
    handling (`runtime.init_ros`) never interrupts a write; an embedding process whose
    KeyboardInterrupt lands inside one can cut that one record (the reader then recovers
    the bag up to it).
    """

    GRACE_S = 1.0
    MATCH_WAIT_S = 5.0  # how long a finished bag waits for a publisher discovered but not yet matched
    MAX_OPEN = 8
    TICK_S = 0.1  # the timer that flushes and closes bags

    def __init__(self, out_dir: Path, *, auth: Authenticator, node_name: str = "aus_recorder", **node_options):
        super().__init__(node_name, **node_options)
        self.auth = auth
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.received = 0
        self.malformed = 0  # messages that did not decode or were out of bounds (kept in stragglers)
        self.write_errors = 0  # bags that could not be created, written or flushed (OSError)
        self.dropped = 0  # messages not recorded at all (even stragglers failed)
        self.unauthenticated = Counter(dict.fromkeys(REASONS, 0))  # messages refused by `auth`, not recorded
        self.lost = 0  # gaps in the publishers' sequence numbers: messages sent that never arrived
        self.bags: list[Path] = []  # every bag started, in order
        self._open: dict[int, _OpenBag] = {}
        self._done: set[int] = set()
        self._stragglers: bag.BagWriter | None = None
        self._last_log: dict[Path, int] = {}  # bag -> its latest log time
        self._closed = False
        self._readers = {
            topic.name: self.create_subscription(
                topic.msg_type, topic.name, partial(self._on_message, topic.name), record_qos(topic), raw=True
            )
            for topic in TOPICS.values()
        }
        self._timer = self.create_timer(self.TICK_S, self._tick)

    def _on_message(self, topic: str, data: bytes) -> None:
        if self._closed:
            return
        self.received += 1
        try:
            try:
                obj = self._decoded(topic, data)
            except AuthError as error:
                self.unauthenticated[error.reason] += 1
                self.get_logger().warning(f"not recorded: {error}", throttle_duration_sec=1.0)
                return
            except DecodeError as error:
                self.malformed += 1
                self.get_logger().warning(
                    f"recording a message that does not decode in stragglers: {error}", throttle_duration_sec=1.0
                )
                obj = None
            writer, summary = self._writer_for(obj)
            if writer is None:  # not even stragglers could be created (logged there)
                self.dropped += 1
                return
            writer.write(topic, data, self._log_time(writer))
        except Exception as error:  # never a node exit: a message is dropped, counted and logged
            self.dropped += 1
            self.get_logger().error(
                f"a message on {topic} was not recorded: {type(error).__name__}: {error}", throttle_duration_sec=1.0
            )
            return
        self._flush(writer, now=summary)  # the episode ended: on disk now, not at the next flush

    def _log_time(self, writer: bag.BagWriter) -> int:
        """The receive time, never before the bag's previous one (module docstring)."""
        stamp = max(self.get_clock().now().nanoseconds, self._last_log.get(writer.path, 0))
        self._last_log[writer.path] = stamp
        return stamp

    def _flush(self, writer: bag.BagWriter, now: bool = False) -> None:
        """Flush `writer` if due (or `now`); a failure is counted and logged, the messages kept for the next try."""
        try:
            writer.flush(metadata=True) if now else writer.flush_due()
        except OSError as error:
            self.write_errors += 1
            self.get_logger().error(f"cannot flush {writer.path}: {error}", throttle_duration_sec=1.0)

    def _decoded(self, topic: str, data: bytes):
        """The message as its dataclass, once `auth` accepted it (counting a gap before it as lost);
        AuthError if it did not, DecodeError if it does not decode (CDR not checked: stragglers)."""
        msg = bag.deserialize(topic, data)
        envelope = self.auth.verify(topic, msg)
        self.lost += envelope.lost if envelope is not None else 0
        return TOPICS[topic].decode(msg)

    def _writer_for(self, obj) -> tuple[bag.BagWriter | None, bool]:
        """The bag a decoded message goes to (None: one that did not decode, to stragglers), and whether it is its episode's summary."""
        if obj is None:
            return self._straggler_bag(), False
        episode, entry = obj.episode, self._open.get(obj.episode)
        graph, summary = isinstance(obj, GraphSnapshot), isinstance(obj, EpisodeSummary)
        first_graph = graph and obj.step == 0
        if entry is not None and not (first_graph and entry.has_graph):
            pass  # the open bag of its episode
        elif bag_name(episode) is not None and (first_graph or not (summary or episode in self._done)):
            entry = self._start(episode)  # a new episode, or a restarted one
        else:
            return self._straggler_bag(), False
        if entry is None:  # its bag could not be created
            return self._straggler_bag(), False
        entry.has_graph |= graph
        entry.has_summary |= summary
        entry.last_at = time.monotonic()
        if summary:
            entry.summary_at = entry.last_at
        return entry.writer, summary

    def _new_bag(self, name: str) -> bag.BagWriter | None:
        """A new bag DIR/name (name_1, ... if taken), or None after logging why it could not be created."""
        path, k = self.out_dir / name, 0
        while path.exists():
            k += 1
            path = self.out_dir / f"{name}_{k}"
        try:
            writer = bag.BagWriter(path, flush_on_write=False).open()  # flushed by _flush, which survives a full disk
        except OSError as error:
            self.write_errors += 1
            self.get_logger().error(f"cannot create the bag {path}: {error}", throttle_duration_sec=1.0)
            return None
        self.bags.append(path)
        self.get_logger().info(f"recording into {path}")
        return writer

    def _start(self, episode: int) -> _OpenBag:
        if episode in self._open:
            self._close(episode)
        while len(self._open) >= self.MAX_OPEN:
            oldest = next(iter(self._open))
            self._close(
                next((e for e, entry in self._open.items() if entry.has_summary), oldest)
            )  # finished ones first
        writer = self._new_bag(bag_name(episode))
        if writer is None:
            return None
        entry = self._open[episode] = _OpenBag(writer)
        return entry

    def _straggler_bag(self) -> bag.BagWriter | None:
        if self._stragglers is None:
            self._stragglers = self._new_bag(bag.STRAGGLERS)
        return self._stragglers

    def _close(self, episode: int) -> None:
        entry = self._open.pop(episode)
        self._done.add(episode)
        self._last_log.pop(entry.writer.path, None)
        try:
            entry.writer.close()
        except OSError as error:  # its file stays as its last flush left it: readable, unclosed
            self.write_errors += 1
            self.get_logger().error(f"cannot close {entry.writer.path}: {error}")
            return
        self.get_logger().info(f"closed {entry.writer.path} ({entry.writer.count} messages)")

    def _writers(self) -> list[bag.BagWriter]:
        return [entry.writer for entry in self._open.values()] + (
            [self._stragglers] if self._stragglers is not None else []
        )

    def _tick(self) -> None:
        """Flush what is due (bag.FLUSH_S), then close the finished bags."""
        for writer in self._writers():
            self._flush(writer)
        self._close_finished()

    def _close_finished(self) -> None:
        now, unmatched = time.monotonic(), None
        for episode, entry in list(self._open.items()):
            if not entry.has_summary or now - entry.last_at < self.GRACE_S:
                continue
            if now - entry.summary_at < self.MATCH_WAIT_S:
                unmatched = self.unmatched() if unmatched is None else unmatched
                if unmatched:
                    continue
            self._close(episode)

    def unmatched(self) -> list[str]:
        """The topics with a publisher on the graph that this recorder has not matched yet."""
        return [name for name, sub in self._readers.items() if self.count_publishers(name) > sub.get_publisher_count()]

    def drain(self, executor) -> None:
        """Take the messages already delivered (`runtime.drain`), and the history of a publisher
        discovered but not matched yet (waiting at most MATCH_WAIT_S for it to match), with no
        more timed flushes meanwhile."""
        self._timer.cancel()
        deadline = time.monotonic() + self.MATCH_WAIT_S
        while self.unmatched() and time.monotonic() < deadline and executor.context.ok():
            executor.spin_once(timeout_sec=self.TICK_S)
        drain(executor, lambda: self.received)

    def close(self) -> None:
        """Close every bag (idempotent); messages arriving afterwards are ignored."""
        self._closed = True
        self._timer.cancel()
        for episode in list(self._open):
            self._close(episode)
        if self._stragglers is not None:
            try:
                self._stragglers.close()
            except OSError as error:
                self.write_errors += 1
                self.get_logger().error(f"cannot close {self._stragglers.path}: {error}")

    def stats(self) -> str:
        refused = ", ".join(f"{n} {reason}" for reason, n in self.unauthenticated.items() if n)
        extra = [f"{n} {what}" for n, what in ((self.malformed, "malformed (in stragglers)"), (self.write_errors, "write error(s)"), (self.dropped, "dropped"),
                                               (sum(self.unauthenticated.values()), f"unauthenticated, not recorded ({refused})"), (self.lost, "lost before they arrived")) if n]  # fmt: skip
        return f"{self.received} messages in {len(self.bags)} bag(s)" + (f" ({', '.join(extra)})" if extra else "")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description="Record every AUS topic into one rosbag2 (MCAP) bag per episode: DIR/episode_NNNN.",
                                     epilog="Runs until Ctrl-C/SIGTERM. Exit status: 0 stopped, 2 bad options or an unusable --out.")  # fmt: skip
    parser.add_argument(
        "--out", type=Path, required=True, metavar="DIR", help="directory for the bags (created if missing)"
    )
    add_auth_arguments(parser)
    add_executor_argument(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args, ros_argv = split_argv(PROG, sys.argv[1:] if argv is None else argv)
    options = build_parser().parse_args(args)

    def body(ros: Session) -> int:
        try:
            recorder = ros.add(RecorderNode(options.out, auth=ros.authenticator()))
        except OSError as error:
            raise CommandError(str(error)) from None

        def close() -> None:
            recorder.close()
            print(f"{PROG}: {recorder.stats()} under {options.out}", flush=True)

        ros.on_close(close)
        print(
            f"{PROG}: recording {', '.join(TOPICS)} into {options.out.resolve()}/episode_NNNN (Ctrl-C to stop)",
            flush=True,
        )
        ros.spin()
        recorder.drain(ros.executor)
        return 0

    return run_command(PROG, options, ros_argv, body)


if __name__ == "__main__":
    sys.exit(main())
