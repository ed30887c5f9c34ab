"""Issue 17, part 2, live: the nodes sign and check every message (`aus_msgs_py.auth`), each on a private domain.

- A rogue publisher answering every graph first (unsigned, or signed with another key) changes
  nothing: the same R as the core, every rogue answer received in the episode counted by reason.
- The simulator waits for an authenticated policy, not for any matched publisher.
- Of two authenticated policies the first answer of each step is applied, the other counted.
- A restarted simulator (a new run) is answered from its step 0.
- A key file open to others, and ROS_SECURITY_ENABLE=true on these wheels, are one error line.
"""

from __future__ import annotations

import os
import re

import pytest

rclpy = pytest.importorskip("rclpy")

from conftest import TEST_KEY  # noqa: E402
from ros_helpers import Proc, private_domain, ros_env, ros_node, wait_until  # noqa: E402
from test_ros_nodes import HORIZON, SMALL, core_R, processes  # noqa: E402

from aus_msgs_py import codecs, topics  # noqa: E402
from aus_msgs_py.auth import Authenticator  # noqa: E402
from aus_msgs_py.messages import ActionList  # noqa: E402
from aus_policy.policy_node import PolicyNode  # noqa: E402
from aus_sim.snapshot import snapshot_of  # noqa: E402
from aus_sim.swarm import SwarmState  # noqa: E402
from aus_sim.topology import generate  # noqa: E402

OTHER_KEY = b"a key the system does not have"
LATE_ROGUE_ANSWERS = 3


def key_file(tmp_path, name: str, key: bytes, mode: int = 0o600):
    path = tmp_path / name
    path.write_bytes(key)
    path.chmod(mode)
    return path


class Rogue:
    """A test node on the domain that answers every graph at once with the infeasible action (0, 0), signed by `signer` (None: unsigned)."""

    def __init__(self, node, signer: Authenticator | None):
        graph, action = topics.TOPICS[topics.GRAPH], topics.TOPICS[topics.ACTION]
        self.pub = node.create_publisher(action.msg_type, action.name, action.qos)
        self.signer, self.sent = signer, 0
        node.create_subscription(graph.msg_type, graph.name, self._answer, graph.qos)

    def _answer(self, msg) -> None:
        s = codecs.decode_graph(msg)
        answer = codecs.encode_action(ActionList.of(s.episode, s.step + 1, 0, (0, 0), "rogue"))
        self.pub.publish(answer if self.signer is None else self.signer.seal(topics.ACTION, answer))
        self.sent += 1


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "another key"])
def test_a_rogue_answering_first_changes_nothing(signed, tmp_path):
    domain = private_domain()
    env = ros_env(domain, tmp_path)
    with processes() as procs, ros_node(domain, "rogue") as (node, executor):
        rogue = Rogue(node, Authenticator(OTHER_KEY) if signed else None)
        procs.append(sim := Proc("sim", ["aus-sim", "--episodes", "1", *SMALL], env, tmp_path))
        wait_until(
            lambda: rogue.pub.get_subscription_count() >= 1, 30, "the simulator's /aus/action subscription", executor
        )
        procs.append(Proc("policy", ["aus-policy", "--policy", "greedy"], env, tmp_path))
        wait_until(lambda: not sim.running(), 90, "the episode", executor)
        assert sim.wait() == 0, sim.stderr()
    [row] = sim.summaries()
    reason = "forged" if signed else "unsigned"
    assert (
        row["R"] == core_R()
        and row["policy"] == "greedy"
        and row["actions_rejected"] == 0
        and row["actions_missed"] == 0
    ), row
    # The rogue answers from this process, and under load after the policy: its answers to the episode's last
    # graphs can reach the simulator once the episode has ended (then they count for no summary).
    assert (
        HORIZON - LATE_ROGUE_ANSWERS <= row["messages_unauthenticated"][reason] <= rogue.sent
        and sum(row["messages_unauthenticated"].values()) == row["messages_unauthenticated"][reason]
    ), row
    assert (
        rogue.sent >= HORIZON + 1
        and f"action dropped: {'message on /aus/action with a wrong signature' if signed else 'unsigned message'}"
        in sim.stderr()
    )


def test_the_simulator_waits_for_an_authenticated_policy(tmp_path):
    """A policy with another key, and one started --insecure, are matched publishers but no policy: the simulator
    publishes graph 0 and gives up after --start-timeout, saying why. The first drops the graph (forged for it),
    the second answers unsigned: dropped."""
    env = ros_env(private_domain(), tmp_path)
    other = key_file(tmp_path, "other.key", OTHER_KEY)
    with processes() as procs:
        procs.append(
            wrong_key := Proc(
                "wrong-key", ["aus-policy", "--policy", "greedy", "--key-file", str(other)], env, tmp_path
            )
        )
        procs.append(insecure := Proc("insecure", ["aus-policy", "--policy", "mdn", "--insecure"], env, tmp_path))
        procs.append(sim := Proc("sim", ["aus-sim", "--episodes", "1", "--start-timeout", "12", *SMALL], env, tmp_path))
        assert sim.wait() == 1, sim.stderr()
    err = sim.stderr()
    assert (
        "no policy within 12 s (no authenticated answer to graph 0 yet; dropped 1 unsigned (another key, or --insecure?))"
        in err
    ), err
    assert sim.summaries() == []
    assert (
        "1 unauthenticated message(s) dropped (1 forged)" in wrong_key.stderr()
        and "answered 0 snapshot(s)" in wrong_key.stderr()
    )
    assert "aus-policy: warning: --insecure: messages are neither signed nor checked" in insecure.stderr()


def test_of_two_authenticated_policies_the_first_answer_counts(tmp_path):
    """Every answer is either applied (one per step) or counted: a second answer for the step applied is a
    duplicate, one for a step already past (the first answer moved the episode on) is stale."""
    env = ros_env(private_domain(), tmp_path)
    with processes() as procs:
        procs.append(greedy := Proc("greedy", ["aus-policy", "--policy", "greedy"], env, tmp_path))
        procs.append(mdn := Proc("mdn", ["aus-policy", "--policy", "mdn"], env, tmp_path))
        # --policies 2: the simulator waits for both (a policy matched after the episode answers nothing); real time at
        # 5 Hz: both answer every graph (in lockstep the faster one can finish the episode while the other still
        # takes its first graph, and then skips to the last: 1 answer in a CI run)
        procs.append(
            sim := Proc(
                "sim",
                ["aus-sim", "--episodes", "1", "--policies", "2", "--mode", "realtime", "--rate", "5", *SMALL],
                env,
                tmp_path,
            )
        )
        assert sim.wait() == 0, sim.stderr()
    [row] = sim.summaries()
    assert row["steps"] == HORIZON and row["actions_missed"] == 0 and row["policy"] in ("greedy", "mdn"), row
    answered = [int(re.search(r"answered (\d+) snapshot", p.stderr()).group(1)) for p in (greedy, mdn)]
    extra = sum(answered) - HORIZON  # (the last step's second answer may come after the summary)
    assert row["actions_duplicate"] >= 1 and extra - 1 <= row["actions_duplicate"] + row["actions_stale"] <= extra, (
        answered,
        row,
    )
    assert row["actions_applied"] + row["actions_rejected"] + row["noops"] == HORIZON, row
    assert sum(row["messages_unauthenticated"].values()) == 0 and row["messages_lost"] == 0, row


def test_insecure_nodes_still_run_an_episode(tmp_path):
    env = ros_env(private_domain(), tmp_path)
    with processes() as procs:
        procs.append(Proc("policy", ["aus-policy", "--policy", "greedy", "--insecure"], env, tmp_path))
        procs.append(sim := Proc("sim", ["aus-sim", "--episodes", "1", "--insecure", *SMALL], env, tmp_path))
        assert sim.wait() == 0, sim.stderr()
    [row] = sim.summaries()
    assert row["R"] == core_R() and "aus-sim: warning: --insecure" in sim.stderr()


def test_a_restarted_simulator_is_answered_from_its_step_0(tmp_path):
    """The old run stopped right after its graph of step 0; the new run (another run id) sends the
    same episode and step: answered, not ignored as a duplicate (which cost a 2 s stall)."""
    topology = generate(40, 5)
    with ros_node(private_domain(), "sim_runs") as (node, executor):
        graph, action = topics.TOPICS[topics.GRAPH], topics.TOPICS[topics.ACTION]
        answers = []
        node.create_subscription(
            action.msg_type, action.name, lambda m: answers.append(codecs.decode_action(m)), action.qos
        )
        pub = node.create_publisher(graph.msg_type, graph.name, graph.qos)
        policy = PolicyNode("mdn", 0, auth=Authenticator(TEST_KEY), context=node.context)
        executor.add_node(policy)
        try:
            wait_until(
                lambda: pub.get_subscription_count() and policy.action_pub.get_subscription_count(),
                20,
                "the policy",
                executor,
            )
            first_run = Authenticator(TEST_KEY)
            pub.publish(first_run.seal(graph.name, codecs.encode_graph(snapshot_of(SwarmState(topology), 0, 1))))
            wait_until(lambda: len(answers) == 1, 20, "the answer to the first run's step 0", executor)
            pub.publish(
                Authenticator(TEST_KEY).seal(graph.name, codecs.encode_graph(snapshot_of(SwarmState(topology), 0, 1)))
            )
            wait_until(lambda: len(answers) == 2, 20, "the answer to the restarted run's step 0", executor)
            assert [(a.episode, a.step) for a in answers] == [(0, 1), (0, 1)] and policy.duplicates == 0
        finally:
            executor.remove_node(policy)
            policy.destroy_node()


@pytest.mark.parametrize("command", ["aus-sim", "aus-policy", "aus-record", "aus-run"])
def test_a_key_file_open_to_others_is_one_error_line(command, tmp_path):
    open_key = key_file(tmp_path, "key", TEST_KEY, 0o644)
    extra = ["--out", str(tmp_path / "out")] if command == "aus-record" else []
    proc = Proc(command, [command, *extra, "--key-file", str(open_key)], ros_env(private_domain(), tmp_path), tmp_path)
    assert proc.wait() == 2
    err = proc.stderr()
    assert err.splitlines() == [f"{command}: error: key file {open_key} is open to group or others (mode 0644): `chmod 600 {open_key}`, "
                                "and if others may have read it, make a new key and copy it to every host"], err  # fmt: skip


@pytest.mark.parametrize("command", ["aus-sim", "aus-policy", "aus-record", "aus-run"])
def test_ros_security_enable_on_these_wheels_is_one_error_line(command, tmp_path):
    """With a keystore (the state a user following the SROS2 tutorial is in) the first node's creation used to raise RCLError."""
    keystore = tmp_path / "keystore"
    (keystore / "enclaves").mkdir(parents=True)
    for name in (
        "identity_ca.cert.pem",
        "cert.pem",
        "key.pem",
        "permissions_ca.cert.pem",
        "governance.p7s",
        "permissions.p7s",
    ):
        (keystore / "enclaves" / name).write_text("")
    env = dict(
        ros_env(private_domain(), tmp_path),
        ROS_SECURITY_ENABLE="true",
        ROS_SECURITY_KEYSTORE=str(keystore),
        ROS_SECURITY_STRATEGY="Enforce",
    )
    extra = ["--out", str(tmp_path / "out")] if command == "aus-record" else []
    proc = Proc(command, [command, *extra], env, tmp_path)
    assert proc.wait() == 2
    err = proc.stderr()
    [line] = [text for text in err.splitlines() if text.startswith(command)]
    assert (
        line.startswith(f"{command}: error: ROS_SECURITY_ENABLE=true, but this ROS 2 has no working DDS-Security")
        and "unset ROS_SECURITY_ENABLE" in line
    ), err
    assert "Traceback" not in err and not (tmp_path / "out").exists(), err


def test_the_default_key_is_made_on_first_use(tmp_path):
    """Without --key-file and $AUS_KEY_FILE, two processes of one user need no set-up."""
    env = {k: v for k, v in ros_env(private_domain(), tmp_path).items() if k != "AUS_KEY_FILE"}
    env["XDG_CONFIG_HOME"] = str(tmp_path / "config")
    with processes() as procs:
        procs.append(Proc("policy", ["aus-policy", "--policy", "mdn"], env, tmp_path))
        procs.append(sim := Proc("sim", ["aus-sim", "--episodes", "1", *SMALL], env, tmp_path))
        assert sim.wait() == 0, sim.stderr()
    key = tmp_path / "config" / "aus" / "key"
    assert oct(key.stat().st_mode & 0o777) == oct(0o600) and len(key.read_bytes().strip()) == 64
    assert os.environ.get("AUS_KEY_FILE") != str(key)
