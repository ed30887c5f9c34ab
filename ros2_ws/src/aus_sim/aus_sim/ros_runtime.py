"""What every AUS node's `main` shares: ROS arguments, the executor, and how spinning ends.

- `split_argv`: the command's own options (argparse) apart from `--ros-args ...`, which
  go to `rclpy.init` (so `--ros-args -p scenario:=SA` works with every command).
- `make_executor`: "events" (`rclpy.experimental.EventsExecutor`, the default: measured
  fastest, see README), "single" or "multi" (the stock rclpy executors).
- `spin_until`: spin until a future is done; returns whether it ended by itself or by
  Ctrl-C/SIGTERM (KeyboardInterrupt or ExternalShutdownException), never raises those.
- `drain`: run pending callbacks for a short while (after the work is done, so that
  in-process subscribers such as a recorder receive the last messages).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.task import Future
from rclpy.utilities import remove_ros_args

EXECUTORS = ("events", "single", "multi")
DEFAULT_EXECUTOR = "events"


def split_argv(prog: str, argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """(the command's own arguments, the full argument list for rclpy.init)."""
    full = [prog, *argv]
    return list(remove_ros_args(full))[1:], full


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
