"""Helpers for tests that use ROS 2: private domains, subprocess environments, in-process nodes."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

BIN = Path(sys.executable).parent  # this venv's entry points
TIMEOUT = 60.0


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


class Proc:
    """An entry point of this venv as a subprocess, its stdout and stderr in files."""

    def __init__(self, name: str, argv: list[str], env: dict, tmp_path: Path):
        self.name = name
        self.out_path, self.err_path = tmp_path / f"{name}.out", tmp_path / f"{name}.err"
        with open(self.out_path, "w") as out, open(self.err_path, "w") as err:
            self.popen = subprocess.Popen([str(BIN / argv[0]), *argv[1:]], stdout=out, stderr=err, env=env)

    def stdout(self) -> str:
        return self.out_path.read_text()

    def stderr(self) -> str:
        return self.err_path.read_text()

    def output(self) -> str:
        return f"{self.stdout()}\n{self.stderr()}"

    def running(self) -> bool:
        return self.popen.poll() is None

    def wait(self, timeout: float = TIMEOUT) -> int:
        """Its exit code; the test fails (showing stderr) if it does not end within `timeout`."""
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{self.name} did not finish within {timeout:g} s; stderr:\n{self.stderr()[-3000:]}")

    def stop(self, sig=signal.SIGINT, timeout: float = 5.0) -> int:
        """Signal it if it still runs, wait (kill after `timeout`) and return its exit code."""
        if self.running():
            self.popen.send_signal(sig)
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            return self.popen.wait(5)

    def summaries(self) -> list[dict]:
        """The JSON lines it printed (one per episode for aus-sim and aus-run)."""
        return [json.loads(line) for line in self.stdout().splitlines() if line.startswith("{")]


def replay_to_live_greedy(bag_path: Path, n_answers: int, tmp_path: Path, timeout: float = 120) -> list:
    """`aus-replay --lockstep` of a bag to a live `aus-policy --policy greedy` (two processes
    on a private domain): the policy's decoded answers, once it has given `n_answers`."""
    from aus_msgs_py import codecs
    from aus_msgs_py.topics import ACTION, TOPICS

    domain = private_domain()
    policy = Proc("aus-policy", ["aus-policy", "--policy", "greedy"], ros_env(domain, tmp_path), tmp_path)
    replay = None
    try:
        with ros_node(domain) as (node, executor):
            answers = []
            sub = node.create_subscription(
                TOPICS[ACTION].msg_type, ACTION, lambda m: answers.append(codecs.decode_action(m)), TOPICS[ACTION].qos
            )
            wait_until(lambda: sub.get_publisher_count() > 0, 30, "the policy's /aus/action publisher", executor)
            replay = Proc(
                "aus-replay", ["aus-replay", str(bag_path), "--lockstep"], ros_env(domain, tmp_path), tmp_path
            )
            wait_until(lambda: not replay.running(), timeout, "aus-replay to finish", executor)
            wait_until(lambda: len(answers) >= n_answers, 10, "the policy's last answer", executor)
        assert replay.wait() == 0, replay.output()
        assert "0 step timeout(s)" in replay.stdout(), replay.output()
    finally:
        if replay is not None:
            replay.stop(signal.SIGKILL, 5)
        policy.stop()
    return answers
