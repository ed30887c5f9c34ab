"""What every AUS command's `main` shares: ROS arguments, the executor, and how spinning ends.

- `split_argv`: the command's own options (argparse) apart from `--ros-args ...`, which
  go to `rclpy.init` (so `--ros-args -p scenario:=SA` works with every command);
  `init_ros` initialises rclpy with them, reporting a malformed section as an error.
- `make_executor`: "events" (`rclpy.experimental.EventsExecutor`, the default: measured
  fastest, see README), "single" or "multi" (the stock rclpy executors).
- `spin_until`: spin until a future is done; returns whether it ended by itself or by
  Ctrl-C/SIGTERM (KeyboardInterrupt or ExternalShutdownException), never raises those.
- `drain`: run pending callbacks for a short while (after the work is done, so that
  in-process subscribers such as a recorder receive the last messages).
- `stop_on_signals` / `spin_until_stopped`: for the bag commands, which must never be
  cut mid-write: SIGINT and SIGTERM only set a flag that the spin loop checks.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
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


def init_ros(prog: str, args: list[str], **options) -> bool:
    """`rclpy.init` with the command's ROS arguments; False, after one error line, if they are malformed."""
    try:
        rclpy.init(args=args, **options)
    except Exception as exc:  # rclpy raises its own types for a bad --ros-args section
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return False
    return True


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


def spin_until(executor, future: Future) -> bool:
    """Spin until `future` is done. True if it is; False after Ctrl-C, SIGTERM or a shutdown."""
    try:
        while rclpy.ok() and not future.done():
            executor.spin_until_future_complete(future, timeout_sec=1.0)
    except (KeyboardInterrupt, ExternalShutdownException):
        return False
    return future.done()


def drain(executor, seconds: float = 0.3) -> None:
    """Run whatever callbacks are ready for up to `seconds` (ignored once ROS is shut down)."""
    end = time.monotonic() + seconds
    try:
        while rclpy.ok() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


def stop_on_signals() -> threading.Event:
    """An event that SIGINT and SIGTERM set (instead of KeyboardInterrupt, or death by SIGTERM).

    The handler never raises, so a signal cannot cut a write in half: the command checks
    the event between callbacks and closes its files in `finally`. Call from the main
    thread, and pass `signal_handler_options=SignalHandlerOptions.NO` to `rclpy.init` so
    rclpy does not shut the context down before the command has drained and closed.
    """
    stop = threading.Event()

    def handler(signum, frame):
        stop.set()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, handler)
    return stop


def spin_until_stopped(executor, stop: threading.Event, period_s: float = 0.1) -> None:
    """Spin until `stop` is set or the context shuts down (a signal is noticed within period_s)."""
    while not stop.is_set() and executor.context.ok():
        executor.spin_once(timeout_sec=period_s)
