"""Helpers for tests that use ROS 2: private domains, subprocess environments, in-process nodes."""

import os
import random
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions


def private_domain() -> int:
    """A ROS_DOMAIN_ID for one test, away from the default 0."""
    return random.SystemRandom().randint(100, 200)


def ros_env(domain: int, tmp_path: Path) -> dict:
    """The environment of a subprocess on `domain`, logging under tmp_path."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_LOG_DIR=str(tmp_path / "ros_log"), PYTHONUNBUFFERED="1")
    env.pop("ROS_LOCALHOST_ONLY", None)
    return env


@contextmanager
def ros_node(domain: int, name: str = "aus_test"):
    """An in-process node (and executor) on its own context and domain."""
    context = Context()
    rclpy.init(context=context, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    node = Node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        yield node, executor
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def wait_until(predicate, timeout: float, what: str, spin=None) -> None:
    """Poll `predicate` (spinning the executor `spin` if given) until it holds, or fail saying `what`."""
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            pytest.fail(f"timed out after {timeout:g} s waiting for {what}")
        if spin is not None:
            spin.spin_once(timeout_sec=0.05)
        else:
            time.sleep(0.05)
