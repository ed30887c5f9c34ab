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
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from rclpy.utilities import remove_ros_args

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


def init_ros(prog: str, args: list[str]) -> Stop | None:
    """`rclpy.init` with the command's ROS arguments, SIGINT and SIGTERM turned into the
    returned stop event; None, after one error line, if the arguments are malformed.
    Call from the main thread."""
    stop = stop_on_signals()
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # rclpy raises its own types for a bad --ros-args section
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return None
    return stop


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
