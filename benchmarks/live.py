"""What the two-process benchmarks share (bench_latency, bench_realtime): the live system as
two OS processes of this venv, `aus-policy` and `aus-sim`, on a private ROS_DOMAIN_ID.

The policy starts first and runs until it is stopped; `aus-sim` waits for it itself
(`--start-timeout`: a subscriber matched on /aus/graph and a publisher matched on
/aus/action, i.e. DDS discovery done, never sleep-and-hope), runs its episodes, prints one
JSON line per episode (`codecs.summary_dict`, collected here) and exits; then the policy is
stopped (SIGTERM, which it handles between two callbacks; killed if it does not end).
Each process's stderr goes to a file; a run that fails raises `LiveRunError` with the end
of both.

`ActionListener` is a third participant for benchmarks that want every answer the policy
sends, including those the simulator drops as stale (late in real time).
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

BIN = Path(sys.executable).parent  # this venv's entry points


class LiveRunError(RuntimeError):
    """A live run that did not complete (the message ends with the processes' stderr)."""


def private_domain() -> int:
    """A ROS_DOMAIN_ID for one run, drawn afresh (never from a --seed: two runs at once must not share one)."""
    return random.SystemRandom().randint(100, 200)


def live_env(domain: int, log_dir: Path | None = None) -> dict:
    """The environment of both processes: this one's, on ROS domain `domain` (and ROS logs
    under `log_dir` if given)."""
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain), "PYTHONUNBUFFERED": "1"}
    if log_dir is not None:
        env["ROS_LOG_DIR"] = str(log_dir)
    return env


def tails(*paths: Path, lines: int = 10) -> str:
    """The last `lines` lines of each file, under its name."""
    parts = []
    for path in paths:
        text = path.read_text(errors="replace").splitlines() if path.exists() else ["(no file)"]
        parts.append(f"--- {path}:\n" + "\n".join(text[-lines:]))
    return "\n".join(parts)


def stop_process(proc: subprocess.Popen, timeout: float = 60.0) -> int:
    """SIGTERM (the AUS commands stop between two callbacks), SIGKILL after `timeout` s; its exit code."""
    if proc.poll() is None:
        proc.terminate()
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.wait()


@contextmanager
def policy_process(
    policy: str,
    env: dict,
    err_path: Path,
    stop_timeout: float = 60.0,
    extra: Sequence[str] = (),
    prefix: Sequence[str] = (),
):
    """`aus-policy --policy POLICY [EXTRA]` running for the duration of the block (stderr to `err_path`);
    `prefix`: a command that runs it, such as `netns.VethLink.prefix`."""
    with open(err_path, "w") as err:
        proc = subprocess.Popen(
            [*prefix, str(BIN / "aus-policy"), "--policy", policy, *extra],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
    try:
        yield proc
    finally:
        stop_process(proc, stop_timeout)


def run_sim(args: list[str], env: dict, err_path: Path, timeout: float,
            on_summary: Callable[[dict], None] | None = None, policy_err: Path | None = None,
            prefix: Sequence[str] = ()) -> list[dict]:  # fmt: skip
    """`aus-sim ARGS` to its end: the episode summaries it printed, in order (`on_summary` is
    called with each as it arrives; `prefix` as `policy_process`'s). LiveRunError if it exits
    non-zero or runs past `timeout` s."""
    summaries: list[dict] = []
    with open(err_path, "w") as err:
        command = [*prefix, str(BIN / "aus-sim"), *args]
        proc = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=err, text=True)
    watchdog = threading.Timer(timeout, proc.kill)
    watchdog.start()
    try:
        for line in proc.stdout:
            if line.startswith("{"):
                summary = json.loads(line)
                summaries.append(summary)
                if on_summary is not None:
                    on_summary(summary)
        code = proc.wait()
    finally:
        timed_out = not watchdog.is_alive() and proc.returncode != 0
        watchdog.cancel()
        if proc.poll() is None:
            stop_process(proc, 10)
    if code != 0:
        why = f"ran past its {timeout:g} s timeout (killed)" if timed_out else f"exited with status {code}"
        logs = (err_path,) if policy_err is None else (err_path, policy_err)
        raise LiveRunError(f"aus-sim {' '.join(args)} {why}\n{tails(*logs)}")
    return summaries


def wait_until(
    predicate: Callable[[], bool],
    timeout: float,
    what: str,
    proc: subprocess.Popen | None = None,
    err_path: Path | None = None,
) -> None:
    """Poll `predicate` every 50 ms until it holds; LiveRunError after `timeout` s, or as soon
    as `proc` (the process it waits for) has exited."""
    end = time.monotonic() + timeout
    while not predicate():
        if proc is not None and proc.poll() is not None:
            raise LiveRunError(
                f"{what}: the process exited with status {proc.returncode}"
                + (f"\n{tails(err_path)}" if err_path else "")
            )
        if time.monotonic() > end:
            raise LiveRunError(
                f"timed out after {timeout:g} s waiting for {what}" + (f"\n{tails(err_path)}" if err_path else "")
            )
        time.sleep(0.05)


@dataclass(frozen=True)
class Answer:
    """One /aus/action message as the listener received it."""

    episode: int
    step: int
    actions: int  # the length of the list (0: a no-op)
    decision_ms: float  # the policy's own decision time for the whole list (its latency_ns)
    policy: str
    received: float  # time.monotonic() at reception


class ActionListener:
    """Every answer on /aus/action of ROS domain `domain`, also those the simulator drops as
    stale (late in real time, or a second answer for a step), from an in-process node on its
    own context; spun by a background thread until `close`. Start it (and wait for
    `publishers() >= 1`) before the simulator, or it misses the first answers (the topic is volatile)."""

    def __init__(self, domain: int):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        from aus_msgs_py import codecs
        from aus_msgs_py.topics import ACTION, TOPICS

        self._decode, self._lock, self._answers, self.malformed = codecs.decode_action, threading.Lock(), [], 0
        self._rclpy, self._context = rclpy, Context()
        rclpy.init(context=self._context, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
        self._node = Node("aus_bench_listener", context=self._context)
        topic = TOPICS[ACTION]
        self._sub = self._node.create_subscription(topic.msg_type, topic.name, self._on_action, topic.live_qos)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name="action-listener", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self._executor.spin_once(timeout_sec=0.05)

    def _on_action(self, msg) -> None:
        try:
            a = self._decode(msg)
        except Exception:
            self.malformed += 1
            return
        with self._lock:
            self._answers.append(Answer(a.episode, a.step, len(a), a.latency_ns / 1e6, a.policy, time.monotonic()))

    def publishers(self) -> int:
        """Publishers matched on /aus/action (1 once the policy's is discovered)."""
        return self._sub.get_publisher_count()

    def take(self) -> list[Answer]:
        """The answers received since the last take, in order of arrival."""
        with self._lock:
            answers, self._answers = self._answers, []
        return answers

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._executor.shutdown()
        self._node.destroy_node()
        self._rclpy.try_shutdown(context=self._context)
