"""What every AUS command's `main` shares: ROS arguments, the executor, and how spinning ends.

- `split_argv`: the command's own options (argparse) apart from `--ros-args ...`, which
  go to `rclpy.init` (so `--ros-args -p scenario:=SA` works with every command);
  `init_ros` initialises rclpy with them, reporting a malformed section as an error.
- Signals: `init_ros` turns SIGINT and SIGTERM into a stop event (`stop_on_signals`)
  instead of rclpy's handler, which shuts the context down at once: a callback running
  at that moment (the simulator publishing a step, the recorder writing a bag) would
  then fail on an invalid context. With the event, the spin loop ends between
  callbacks, and the command cleans up with ROS still up.
- `make_executor`: "events" (`rclpy.experimental.EventsExecutor`, the default: measured
  fastest, see README), "single" or "multi" (the stock rclpy executors).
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
from collections.abc import Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from rclpy.utilities import remove_ros_args

from . import auth

EXECUTORS = ("events", "single", "multi")
DEFAULT_EXECUTOR = "events"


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
    group = parser.add_argument_group("authentication (every message is signed with HMAC-SHA256 and checked: aus_msgs_py.auth)")
    group.add_argument("--key-file", metavar="FILE",
                       help=f"the key shared by the system's nodes (mode 0600; default: ${auth.KEY_ENV}, else "
                       f"{auth.default_key_file()}, created on first use; copy it to the other hosts)")  # fmt: skip
    group.add_argument("--insecure", action="store_true",
                       help="neither sign nor check messages: anyone on the ROS domain can then drive or forge an episode")


def load_auth_key(prog: str, args: argparse.Namespace) -> tuple[bool, bytes | None]:
    """(usable, key) for the options of `add_auth_arguments`: the key of --key-file, $AUS_KEY_FILE or
    the default file; None with --insecure (after a warning). (False, None) after one error line
    if the key cannot be used. Each node makes its own `auth.Authenticator(key)`."""
    if args.insecure:
        if args.key_file is not None:
            print(f"{prog}: error: --insecure turns authentication off and --key-file is its key: give one of the two", file=sys.stderr)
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


def add_executor_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--executor",
        choices=EXECUTORS,
        default=DEFAULT_EXECUTOR,
        help=f"rclpy executor: events (EventsExecutor), single or multi (default: {DEFAULT_EXECUTOR})",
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
