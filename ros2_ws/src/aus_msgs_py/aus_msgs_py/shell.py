"""What the bag command lines share: stopping cleanly on a signal, spinning until then, ROS args."""

from __future__ import annotations

import signal
import sys
import threading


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


def spin_until(executor, stop: threading.Event, period_s: float = 0.1) -> None:
    """Spin until `stop` is set or the context shuts down (a signal is noticed within period_s)."""
    while not stop.is_set() and executor.context.ok():
        executor.spin_once(timeout_sec=period_s)


def split_ros_args(argv: list[str] | None, prog: str) -> tuple[list[str], list[str]]:
    """(the full argv for rclpy.init, the arguments for argparse without --ros-args ...)."""
    from rclpy.utilities import remove_ros_args

    full = list(sys.argv) if argv is None else [prog, *argv]
    return full, remove_ros_args(full)[1:]
