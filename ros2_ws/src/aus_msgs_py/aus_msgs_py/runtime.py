"""What every AUS command's `main` shares: ROS arguments, the executor, and how spinning ends.

- `run_command`: the one start and clean-up path of every node command (aus-sim, aus-policy,
  aus-run, aus-record, aus-replay): the key (`load_auth_key`), `init_ros`, the command's body
  with a `Session` (its nodes, the executor of --executor, the stop event), then, whatever
  happened, the clean-up callbacks, every node destroyed, the executor and rclpy shut down.
  A `CommandError` (a setting the nodes refuse once ROS is up) is one error line and exit
  status 2; otherwise the body's exit status.
- `split_argv`: the command's own options (argparse) apart from `--ros-args ...`, which
  go to `rclpy.init` (so `--ros-args -p scenario:=SA` works with every command);
  `init_ros` initialises rclpy with them, reporting a malformed section as an error.
- Signals: `init_ros` turns SIGINT and SIGTERM into a stop event (`stop_on_signals`)
  instead of rclpy's handler, which shuts the context down at once: a callback running
  at that moment (the simulator publishing a step, the recorder writing a bag) would
  then fail on an invalid context. With the event, the spin loop ends between
  callbacks, and the command cleans up with ROS still up.
- `make_executor`: "events" (`rclpy.experimental.EventsExecutor`, the default: measured
  fastest, see README), "single" or "multi" (the stock rclpy executors); `add_executor_argument`
  gives every command the same --executor.
- `spin_until`: spin until a future is done or the stop event is set; returns which.
- Authentication (`aus_msgs_py.auth`): `add_auth_arguments` gives a command --key-file
  and --insecure, `load_auth_key` the key they select (one error line if it cannot be
  used, a warning for --insecure). `init_ros` turns `ROS_SECURITY_ENABLE=true` on a ROS
  without DDS-Security (these wheels) into one error line that says how to run instead.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from rclpy.utilities import remove_ros_args

from . import auth

EXECUTORS = ("events", "single", "multi")
DEFAULT_EXECUTOR = "events"
EXIT_USAGE = 2  # bad options or settings, an unusable key, a ROS that cannot start


class CommandError(ValueError):
    """A setting or input a command refuses after ROS started: `run_command` prints it as one error line, exit status 2."""


def split_argv(prog: str, argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """(the command's own arguments, the full argument list for rclpy.init).

    A malformed --ros-args section ends the command with one error line and status 2.
    """
    full = [prog, *argv]
    try:
        return list(remove_ros_args(full))[1:], full
    except Exception as exc:  # rclpy raises its own types (UnknownROSArgsError, ...)
        print(f"{prog}: error: bad ROS arguments: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


class Stop(threading.Event):
    """Set by SIGINT and SIGTERM (`stop_on_signals`); setting it also completes `future`,
    on which `spin_until` returns."""

    def __init__(self):
        super().__init__()
        self.future = Future()

    def set(self) -> None:
        super().set()
        if not self.future.done():
            self.future.set_result(None)


def stop_on_signals() -> Stop:
    """A `Stop` that SIGINT and SIGTERM set (instead of KeyboardInterrupt, or death by SIGTERM).

    The handler never raises, so a signal cannot cut a callback in half: the command
    checks the event between callbacks and cleans up in `finally`. Call from the main thread.
    """
    stop = Stop()

    def handler(signum, frame):
        stop.set()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, handler)
    return stop


def _security_enabled() -> bool:
    return os.environ.get("ROS_SECURITY_ENABLE", "") == "true"  # what rcl tests


def _no_dds_security(prog: str, exc: Exception) -> None:
    print(f"{prog}: error: ROS_SECURITY_ENABLE=true, but this ROS 2 has no working DDS-Security ({str(exc).splitlines()[0]}); "
          f"the Fast DDS of the PyPI wheels is built without it: unset ROS_SECURITY_ENABLE (AUS signs every message itself, "
          f"HMAC-SHA256 with a shared key: --key-file or ${auth.KEY_ENV}; README, Security)", file=sys.stderr)  # fmt: skip


def init_ros(prog: str, args: list[str]) -> Stop | None:
    """`rclpy.init` with the command's ROS arguments, SIGINT and SIGTERM turned into the
    returned stop event; None, after one error line, if the arguments are malformed or
    ROS_SECURITY_ENABLE=true asks for a DDS-Security that this ROS lacks (a node is made
    and destroyed to find out, as creating the first node is what fails). Call from the main thread."""
    stop = stop_on_signals()
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # rclpy raises its own types for a bad --ros-args section
        _no_dds_security(prog, exc) if _security_enabled() else print(f"{prog}: error: {exc}", file=sys.stderr)
        return None
    if _security_enabled():
        try:
            rclpy.create_node(f"{prog.replace('-', '_')}_security_check").destroy_node()
        except Exception as exc:  # RCLError: "This Fast DDS version doesn't have the security libraries"
            _no_dds_security(prog, exc)
            rclpy.try_shutdown()
            return None
    return stop


def add_auth_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group(
        "authentication (every message is signed with HMAC-SHA256 and checked: aus_msgs_py.auth)"
    )
    group.add_argument("--key-file", metavar="FILE",
                       help=f"the key shared by the system's nodes (mode 0600; default: ${auth.KEY_ENV}, else "
                       f"{auth.default_key_file()}, created on first use; copy it to the other hosts)")  # fmt: skip
    group.add_argument(
        "--insecure",
        action="store_true",
        help="neither sign nor check messages: anyone on the ROS domain can then drive or forge an episode",
    )


def load_auth_key(prog: str, args: argparse.Namespace) -> tuple[bool, bytes | None]:
    """(usable, key) for the options of `add_auth_arguments`: the key of --key-file, $AUS_KEY_FILE or
    the default file; None with --insecure (after a warning). (False, None) after one error line
    if the key cannot be used. Each node makes its own `auth.Authenticator(key)`."""
    if args.insecure:
        if args.key_file is not None:
            print(
                f"{prog}: error: --insecure turns authentication off and --key-file is its key: give one of the two",
                file=sys.stderr,
            )
            return False, None
        print(f"{prog}: warning: --insecure: messages are neither signed nor checked; anyone on ROS_DOMAIN_ID "
              f"{os.environ.get('ROS_DOMAIN_ID', '0')} can forge graphs and actions", file=sys.stderr)  # fmt: skip
        return True, None
    try:
        path, default = auth.resolve_key_file(args.key_file)
        return True, auth.load_key(path, create=default)
    except auth.KeyFileError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return False, None


def add_executor_argument(parser: argparse.ArgumentParser, default: str = DEFAULT_EXECUTOR) -> None:
    """--executor of every node command (`make_executor`). The replay defaults to single; the recorder
    keeps the EventsExecutor: on single, a recorder killed mid-run lost closed episodes
    (tests/test_crash_safe_bags.py's kill script failed 5 of 6 runs here)."""
    parser.add_argument(
        "--executor",
        choices=EXECUTORS,
        default=default,
        help=f"rclpy executor: events (EventsExecutor), single or multi (default: {default})",
    )


def make_executor(kind: str = DEFAULT_EXECUTOR):
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    if kind == "single":
        return SingleThreadedExecutor()
    if kind == "multi":
        return MultiThreadedExecutor()
    raise ValueError(f"unknown executor {kind!r}: choose one of {', '.join(EXECUTORS)}")


def spin_until(executor, future: Future, stop: Stop) -> bool:
    """Spin until `future` is done (True) or a signal sets `stop` or the context shuts
    down (False). A signal ends the spin between two callbacks even while they keep coming."""
    either = Future()
    for f in (future, stop.future):
        f.add_done_callback(lambda _: either.done() or either.set_result(None))
    try:
        while not stop.is_set() and executor.context.ok() and not future.done():
            executor.spin_until_future_complete(either, timeout_sec=1.0)
    except ExternalShutdownException:
        return False
    return future.done()


def drain(executor, received: Callable[[], int], quiet_s: float = 0.1, limit_s: float = 2.0) -> None:
    """Spin until no message arrived for quiet_s (at most limit_s): a node that stays after the others
    (a recorder, a view) takes what is already delivered. `received()` counts the node's messages."""
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline and executor.context.ok():
        before, started = received(), time.monotonic()
        executor.spin_once(timeout_sec=quiet_s)
        if received() == before and time.monotonic() - started >= 0.9 * quiet_s:
            break


class Session:
    """What a command's body gets from `run_command`: an `Authenticator` per node, the nodes
    (`add`: destroyed at the end, in reverse order), clean-up callbacks (`on_close`: run
    before the nodes are destroyed, the last registered first), the executor of --executor
    (made on first use, with every node added so far and later) and the stop event."""

    def __init__(self, key: bytes | None, stop: Stop, executor_kind: str):
        self.key, self.stop, self._kind = key, stop, executor_kind
        self._nodes: list = []
        self._closers: list[Callable[[], None]] = []
        self._executor = None

    def authenticator(self) -> auth.Authenticator:
        return auth.Authenticator(self.key)

    def add(self, node):
        self._nodes.append(node)
        if self._executor is not None:
            self._executor.add_node(node)
        return node

    def on_close(self, callback: Callable[[], None]) -> None:
        self._closers.append(callback)

    @property
    def executor(self):
        if self._executor is None:
            self._executor = make_executor(self._kind)
            for node in self._nodes:
                self._executor.add_node(node)
        return self._executor

    def spin(self, until: Future | None = None) -> bool:
        """`spin_until` `until` (None: until a signal): True if it completed, False if stopped."""
        return spin_until(self.executor, Future() if until is None else until, self.stop)

    def close(self) -> None:
        """The clean-up callbacks, then every node destroyed and rclpy shut down (even if a callback raised)."""
        try:
            for callback in reversed(self._closers):
                callback()
        finally:
            for node in reversed(self._nodes):
                node.destroy_node()
            rclpy.try_shutdown()


def run_command(prog: str, args: argparse.Namespace, ros_argv: list[str], body: Callable[[Session], int]) -> int:
    """Run a node command's `body(session)` between ROS start-up and the clean-up (module docstring);
    `args` has the options of `add_auth_arguments` and `add_executor_argument`. The exit status:
    the body's, or EXIT_USAGE after one error line (an unusable key, bad ROS arguments, a
    `CommandError`). SIGINT and SIGTERM set `session.stop`; a context shut down from outside ends the body (status 0)."""
    usable, key = load_auth_key(prog, args)
    if not usable:
        return EXIT_USAGE
    stop = init_ros(prog, ros_argv)
    if stop is None:
        return EXIT_USAGE
    session = Session(key, stop, args.executor)
    try:
        return body(session)
    except CommandError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ExternalShutdownException:
        return 0
    finally:
        session.close()
