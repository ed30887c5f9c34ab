"""The ROS shell: aus-sim, aus-policy and aus-run over real topics (Fast DDS), each on a private domain.

Multi-process tests start the entry points of this venv with a private ROS_DOMAIN_ID and
wait for what they need (matched endpoints, a log line, a process exit) with timeouts;
subprocesses are killed in `finally`. In-process test nodes use their own rclpy Context.
"""

from __future__ import annotations

import signal
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from conftest import TEST_KEY  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from ros_helpers import TIMEOUT, Proc, private_domain, ros_env, ros_node, wait_until  # noqa: E402
from std_msgs.msg import UInt8MultiArray  # noqa: E402

from aus_msgs_py import codecs, topics  # noqa: E402
from aus_msgs_py.auth import Authenticator  # noqa: E402
from aus_msgs_py.bag import read_episodes  # noqa: E402
from aus_msgs_py.messages import ActionList  # noqa: E402
from aus_policy.agent import Agent, save_agent  # noqa: E402
from aus_policy.config import METHODS  # noqa: E402
from aus_policy.evaluate import Job, run_episode  # noqa: E402
from aus_policy.policy import play  # noqa: E402
from aus_policy.policy_node import PolicyNode  # noqa: E402
from aus_policy.registry import make_policy  # noqa: E402
from aus_sim.attacks import plan_attack  # noqa: E402
from aus_sim.episode import Episode, EpisodeSpec  # noqa: E402
from aus_sim.model import NodeState  # noqa: E402
from aus_sim.snapshot import snapshot_of  # noqa: E402
from aus_sim.swarm import SwarmState  # noqa: E402
from aus_sim.topology import generate  # noqa: E402

NODES, HORIZON, SEED = 60, 15, 1_000_000
SMALL = ["--nodes", str(NODES), "--horizon", str(HORIZON), "--seed", str(SEED), "--scenario", "MA", "--damage", "0.5"]


# ----- helpers ------------------------------------------------------------------------------
@contextmanager
def processes():
    started: list[Proc] = []
    try:
        yield started
    finally:
        for proc in started:
            proc.stop()


def core_R(
    policy: str = "greedy", nodes: int = NODES, horizon: int = HORIZON, seed: int = SEED, scenario="MA", damage=0.5
):
    """The pure-core episode: Episode + make_policy, no ROS."""
    spec = EpisodeSpec(generate(nodes, seed), scenario, damage, seed, horizon)
    return play(make_policy(policy, seed=seed), Episode(spec)).result().R


def action_msg(
    episode: int, step: int, actions=None, signer: Authenticator | None = None, **changes
) -> DiagnosticArray:
    """The answer `actions` (one (v, u), a list, or None for a no-op), its values then replaced by `changes`, signed by `signer`."""
    msg = codecs.encode_action(ActionList.of(episode, step, 0, actions, "test"))
    for kv in msg.status[0].values:
        if kv.key in changes:
            kv.value = str(changes[kv.key])
    return msg if signer is None else signer.seal(topics.ACTION, msg)


# ----- (a) two processes == in-process runner == pure core -----------------------------------
def test_two_processes_match_runner_and_core(tmp_path):
    expected = core_R()
    two, one = private_domain(), private_domain()
    with processes() as procs:
        procs.append(Proc("policy", ["aus-policy", "--policy", "greedy"], ros_env(two, tmp_path), tmp_path))
        latency_log = tmp_path / "latency.csv"
        procs.append(
            sim := Proc(
                "sim",
                ["aus-sim", "--episodes", "1", "--latency-log", str(latency_log), *SMALL],
                ros_env(two, tmp_path),
                tmp_path,
            )
        )
        argv = ["aus-run", "--quiet", *SMALL, "--record", "--out", str(tmp_path / "bags")]
        procs.append(run := Proc("run", argv, ros_env(one, tmp_path), tmp_path))
        assert sim.wait() == 0, sim.stderr()
        assert run.wait() == 0, run.stderr()
    [two_proc], [in_proc] = sim.summaries(), run.summaries()
    for row in (two_proc, in_proc):
        assert row["steps"] == HORIZON and row["actions_missed"] == 0 and row["messages_malformed"] == 0, row
        assert row["policy"] == "greedy" and row["actions_rejected"] == 0 and row["actions_stale"] == 0, row
        assert row["latency_p50_ms"] is not None and row["latency_p99_ms"] >= row["latency_p50_ms"], row
    assert two_proc["R"] == in_proc["R"] == expected
    assert two_proc["R_auc"] == in_proc["R_auc"]
    latencies = latency_log.read_text().splitlines()
    assert latencies[0] == "episode,policy,nodes,latency_ms,decision_ms" and len(latencies) == 1 + HORIZON
    assert (tmp_path / "bags" / "performance.png").stat().st_size > 0
    bag = tmp_path / "bags" / "episode_0000"
    assert (bag / "metadata.yaml").exists() and f"bag  {bag}" in run.stderr(), run.stderr()
    assert f"R {expected:.4f}" in run.stderr() and "plot" in run.stderr()


def test_action_lists_live_match_aus_eval(tmp_path):
    """With a budget (SPEC 2.7) the live system gives aus-eval's R: Greedy-B with --budget 3 in two
    processes, the shipped student's lists with --budget auto (ceil(200 / 185) = 2) in aus-run;
    the policy learns B from the graph."""
    student = f"student:{Path(__file__).resolve().parents[1] / 'models' / 'student.ckpt'}"
    bigger = ["--nodes", "200", "--horizon", str(HORIZON), "--seed", str(SEED), "--scenario", "MA", "--damage", "0.5"]
    two, one = private_domain(), private_domain()
    with processes() as procs:
        procs.append(Proc("policy", ["aus-policy", "--policy", "greedy"], ros_env(two, tmp_path), tmp_path))
        procs.append(
            sim := Proc(
                "sim", ["aus-sim", "--episodes", "1", "--budget", "3", *SMALL], ros_env(two, tmp_path), tmp_path
            )
        )
        argv = [
            "aus-run",
            "--quiet",
            "--policy",
            student,
            "--budget",
            "auto",
            *bigger,
            "--step-timeout",
            "20",
            "--out",
            str(tmp_path),
        ]
        procs.append(run := Proc("run", argv, ros_env(one, tmp_path), tmp_path))
        assert sim.wait() == 0, sim.stderr()
        assert run.wait() == 0, run.stderr()
    [two_proc], [in_proc] = sim.summaries(), run.summaries()
    for row, policy, nodes, budget in ((two_proc, "greedy", NODES, 3), (in_proc, student, 200, 2)):
        expected = run_episode(Job(policy, "MA", 0.5, SEED, HORIZON, nodes, budget=budget))
        assert row["budget"] == budget and row["steps"] == HORIZON and row["actions_missed"] == 0, row
        assert row["messages_malformed"] == row["actions_stale"] == 0, row
        assert (row["R"], row["R_auc"]) == (expected["R"], expected["R_auc"]), (row, expected)
        assert (row["actions_applied"], row["actions_rejected"], row["noops"]) == (
            expected["applied"],
            expected["rejected"],
            expected["noops"],
        )
        assert row["actions_applied"] > HORIZON - row["noops"], row  # some steps applied several actions
    assert two_proc["R"] > core_R()  # three actions per step restore more than one


def test_the_rollout_planner_serves_live_as_in_the_core(tmp_path):
    """The planner keeps its own trace of f from the graphs it is sent: live, it decides as in aus-eval."""
    env = ros_env(private_domain(), tmp_path)
    with processes() as procs:
        procs.append(Proc("policy", ["aus-policy", "--policy", "rollout"], env, tmp_path))
        procs.append(sim := Proc("sim", ["aus-sim", "--episodes", "1", "--step-timeout", "30", *SMALL], env, tmp_path))
        assert sim.wait() == 0, sim.stderr()
    [row] = sim.summaries()
    assert row["policy"] == "rollout" and row["actions_missed"] == 0 and row["actions_rejected"] == 0, row
    assert row["R"] == core_R("rollout") > core_R("greedy")


# ----- (b) a policy that joins late ------------------------------------------------------------
def test_simulator_waits_for_a_late_policy(tmp_path):
    env = ros_env(private_domain(), tmp_path)
    with processes() as procs:
        procs.append(sim := Proc("sim", ["aus-sim", "--episodes", "1", "--start-timeout", "40", *SMALL], env, tmp_path))
        wait_until(
            lambda: "waiting for a policy" in sim.stderr(), 20, "the simulator's 'waiting for a policy' log line"
        )
        assert sim.popen.poll() is None, "the simulator must wait for a policy, not finish"
        procs.append(Proc("policy", ["aus-policy", "--policy", "greedy"], env, tmp_path))
        assert sim.wait() == 0, sim.stderr()
    [row] = sim.summaries()
    assert row["actions_missed"] == 0 and row["R"] == core_R()


def test_no_policy_bad_settings_and_offline_policy_exit_with_an_error(tmp_path):
    env = ros_env(private_domain(), tmp_path)
    cases = {
        "nopolicy": (["aus-sim", "--start-timeout", "0.5", *SMALL], 1, "no policy within"),
        "old_option": (
            ["aus-sim", "--wait-policy", "0.5", *SMALL],
            1,
            "aus-sim: warning: --wait-policy is deprecated and will be removed in 0.3: use --start-timeout",
        ),
        "old_param": (
            ["aus-sim", *SMALL, "--ros-args", "-p", "wait_policy:=0.5"],
            1,
            "the parameter wait_policy is deprecated and will be removed in 0.3: use start_timeout",
        ),
        "damage": (["aus-sim", "--damage", "1.5"], 2, "damage ratio must be in [0, 1]"),
        "param": (["aus-sim", "--ros-args", "-p", "scenario:=XX"], 2, "unknown scenario 'XX'"),
        "ga": (["aus-policy", "--policy", "ga"], 2, "not supported live"),
        "topology": (["aus-run", "--topology", str(tmp_path / "missing.json")], 2, "cannot read"),
        "budget": (
            ["aus-sim", "--ros-args", "-p", "budget:=0"],
            2,
            "budget: the action budget must be at least 1 action per step, got 0",
        ),
        "policies": (["aus-sim", "--policies", "0"], 2, "policies must be at least 1, got 0"),
        "budget_option": (
            ["aus-run", "--budget", "many"],
            2,
            "argument --budget: the action budget is a positive integer or 'auto', got 'many'",
        ),
        "threads": (["aus-policy", "--torch-threads", "0"], 2, "--torch-threads must be at least 1, got 0"),
        "run_threads": (["aus-run", "--torch-threads", "-1"], 2, "--torch-threads must be at least 1, got -1"),
    }
    with processes() as procs:
        started = {name: Proc(name, argv, env, tmp_path) for name, (argv, _, _) in cases.items()}
        procs.extend(started.values())
        for name, (_, status, text) in cases.items():
            assert started[name].wait() == status, started[name].stderr()
            assert text in started[name].stderr(), started[name].stderr()


def test_bad_swarms_unknown_parameters_and_outputs_are_an_error_before_the_first_episode(tmp_path):
    """Issue 19: a swarm with no operation loop (f_0 = 0) used to pass as a file and crash the
    simulator's first callback ([FATAL], a traceback); an unknown -p was ignored. Now each is
    one error line and status 2 before anything runs, and a refused aus-run leaves no folder."""
    from conftest import hand_topology

    from aus_sim.topology_io import save

    no_loop = tmp_path / "no_loop.json"
    save(
        hand_topology(
            [("T0", "T", "active"), ("S0", "S", "active"), ("D0", "D", "active"), ("I0", "I", "active")],
            [("T0", "S0"), ("S0", "D0")],
        ),
        no_loop,
    )
    env, bags = ros_env(private_domain(), tmp_path), tmp_path / "bags"
    loopless = f"topology: {no_loop}: no operation loop T->S->D->I->T (f_0 = 0): resilience is undefined"
    cases = {
        "sim_no_loop": (["aus-sim", "--topology", str(no_loop)], f"aus-sim: error: {loopless}"),
        "run_no_loop": (
            ["aus-run", "--topology", str(no_loop), "--out", str(tmp_path / "plots")],
            f"aus-run: error: {loopless}",
        ),
        "sim_param": (
            ["aus-sim", "--ros-args", "-p", "bogus:=1"],
            "aus-sim: error: unknown ROS parameter 'bogus' (this command's are: budget, damage, ",
        ),
        "policy_param": (
            ["aus-policy", "--ros-args", "-p", "bogus:=1", "-p", "seed:=3"],
            "aus-policy: error: unknown ROS parameter 'bogus' (this command's are: policy, publish_distribution, seed, time_budget)",
        ),
        "run_param": (
            ["aus-run", "--record", str(bags), "--ros-args", "-p", "scenario:=SA", "-p", "policy_typo:=mdn"],
            "aus-run: error: unknown ROS parameter 'policy_typo'",
        ),
        "latency_log": (
            ["aus-sim", "--ros-args", "-p", f"latency_log:={tmp_path}"],
            f"aus-sim: error: latency_log: {tmp_path} is a folder, not a file",
        ),
    }
    with processes() as procs:
        started = {name: Proc(name, argv, env, tmp_path) for name, (argv, _) in cases.items()}
        procs.extend(started.values())
        for name, (_, line) in cases.items():
            assert started[name].wait() == 2, started[name].stderr()
            err = started[name].stderr()
            errors = [text for text in err.splitlines() if ": error: " in text]
            assert len(errors) == 1 and errors[0].startswith(line), err
            assert "Traceback" not in err and "[FATAL]" not in err, err
    assert not bags.exists() and not (tmp_path / "plots").exists()
    assert (
        "aus-run: warning: --record DIR is deprecated and will be removed in 0.3: use --record --out DIR"
        in started["run_param"].stderr()
    )


def test_a_learned_policy_gets_the_torch_threads_it_is_given():
    import torch

    from aus_policy.policy_node import limit_torch_threads

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        limit_torch_threads("greedy", 1)
        assert torch.get_num_threads() == 2  # not a learned policy: torch is left alone
        limit_torch_threads("student:models/student.ckpt", 1)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


# ----- (c) garbage on /aus/action ---------------------------------------------------------------
def test_garbage_actions_are_counted_and_the_episode_completes(tmp_path):
    """The test node is the (bad) policy, with the key: 4 malformed messages, then one action per step.

    At step 3 it sends a stale answer (another episode) and a list of two infeasible actions
    (v is active, not failed; the second is also beyond the budget B = 1); otherwise no-ops.
    Before each, a rogue answers with v = u = 0: unsigned, signed with another key, and a
    replay of the last valid answer; none counts. Counts are exact: one publisher, reliable, in order.
    """
    domain = private_domain()
    infeasible_step = 3
    with processes() as procs, ros_node(domain, "bad_policy") as (node, executor):
        graph, action = topics.TOPICS[topics.GRAPH], topics.TOPICS[topics.ACTION]
        pub = node.create_publisher(action.msg_type, action.name, action.qos)
        snapshots = []
        node.create_subscription(
            graph.msg_type, graph.name, lambda m: snapshots.append(codecs.decode_graph(m)), graph.qos
        )
        procs.append(
            sim := Proc(
                "sim",
                ["aus-sim", "--episodes", "1", "--step-timeout", "30", *SMALL],
                ros_env(domain, tmp_path),
                tmp_path,
            )
        )
        wait_until(lambda: pub.get_subscription_count() >= 1, 20, "the simulator's /aus/action subscription", executor)
        signer, other_key = Authenticator(TEST_KEY), Authenticator(b"another key of 16 bytes or more")
        answered, last = 0, None
        while sim.popen.poll() is None and answered < HORIZON:
            wait_until(lambda: snapshots or sim.popen.poll() is not None, 20, f"graph snapshot {answered}", executor)
            if not snapshots:
                break
            s = snapshots.pop(0)
            pub.publish(action_msg(s.episode, s.step + 1, (0, 0)))  # unsigned
            pub.publish(action_msg(s.episode, s.step + 1, (0, 0), other_key))  # forged: another key
            if last is not None:
                pub.publish(last)  # replayed: the last valid answer again
            pub.publish(signer.seal(topics.ACTION, DiagnosticArray()))  # default-constructed: no status at all
            pub.publish(action_msg(s.episode, s.step + 1, signer=signer, schema=99))  # another schema version
            pub.publish(action_msg(s.episode, s.step + 1, signer=signer, v="abc"))  # not an integer
            pub.publish(action_msg(s.episode, s.step + 1, (1, 2), signer, count=2))  # a list shorter than it announces
            if s.step + 1 == infeasible_step:
                active = int(np.flatnonzero(s.node_state == NodeState.ACTIVE)[0])
                pub.publish(action_msg(s.episode + 7, s.step + 1, signer=signer))  # stale: another episode
                pub.publish(
                    last := action_msg(s.episode, s.step + 1, [(active, active), (active, active)], signer)
                )  # infeasible, over budget
            else:
                pub.publish(last := action_msg(s.episode, s.step + 1, signer=signer))  # a no-op
            answered += 1
        assert sim.wait() == 0, sim.stderr()
    [row] = sim.summaries()
    assert row["steps"] == HORIZON and row["actions_missed"] == 0, row
    assert row["messages_malformed"] == 4 * HORIZON, row
    assert row["messages_unauthenticated"] == {
        "unsigned": HORIZON,
        "forged": HORIZON,
        "replayed": HORIZON - 1,
        "expired": 0,
    }, row
    assert row["messages_lost"] == 0 and row["actions_duplicate"] == 0, row
    assert row["actions_rejected"] == 2 and row["actions_applied"] == 0 and row["actions_stale"] == 1, row
    assert "not failed" in row["first_rejection"] and row["budget"] == 1, row
    assert "malformed action dropped" in sim.stderr() and "2 of 2 actions from 'test' rejected: 1. " in sim.stderr()
    assert f"2. ({active}, {active}): over budget" in sim.stderr(), sim.stderr()


# ----- (d) malformed graph messages do not stop the policy --------------------------------------
def test_policy_keeps_serving_after_a_malformed_graph(tmp_path):
    domain = private_domain()
    env = ros_env(domain, tmp_path)
    with processes() as procs:
        procs.append(policy := Proc("policy", ["aus-policy", "--policy", "greedy"], env, tmp_path))
        with ros_node(domain, "garbage_graph") as (node, executor):
            graph = topics.TOPICS[topics.GRAPH]
            pub = node.create_publisher(graph.msg_type, graph.name, graph.qos)
            pub.publish(
                Authenticator(TEST_KEY).seal(graph.name, UInt8MultiArray())
            )  # latched: the policy gets it when it matches
            wait_until(lambda: "malformed graph snapshot dropped" in policy.stderr(), 30,
                       "the policy's 'malformed graph snapshot dropped' warning", executor)  # fmt: skip
        procs.append(sim := Proc("sim", ["aus-sim", "--episodes", "1", *SMALL], env, tmp_path))
        assert sim.wait() == 0, sim.stderr()
        assert policy.popen.poll() is None, f"the policy died: {policy.stderr()[-2000:]}"
        policy.stop()
        assert "1 malformed message(s) dropped" in policy.stderr(), policy.stderr()
    [row] = sim.summaries()
    assert row["actions_missed"] == 0 and row["R"] == core_R()


# ----- (e) a burst of failures in one step --------------------------------------------------------
def test_every_failure_of_a_burst_is_received(tmp_path):
    """MA at 75 % damage on 1,600 nodes: over 100 failures in one step, every batch received."""
    domain, nodes, damage, horizon, seed = private_domain(), 1600, 0.75, 12, SEED + 7
    plan = plan_attack(generate(nodes, seed), "MA", damage, seed)
    expected = {int(s): sorted(plan.removed_at(int(s)).tolist()) for s in np.unique(plan.steps)}
    with processes() as procs, ros_node(domain, "listener") as (node, executor):
        graph, failures, action = (topics.TOPICS[t] for t in (topics.GRAPH, topics.FAILURES, topics.ACTION))
        batches, snapshots = [], []
        node.create_subscription(
            failures.msg_type, failures.name, lambda m: batches.append(codecs.decode_failures(m)), failures.qos
        )
        node.create_subscription(
            graph.msg_type, graph.name, lambda m: snapshots.append(codecs.decode_graph(m)), graph.qos
        )
        pub = node.create_publisher(action.msg_type, action.name, action.qos)
        signer = Authenticator(TEST_KEY)
        argv = ["aus-sim", "--episodes", "1", "--nodes", str(nodes), "--scenario", "MA", "--damage", str(damage),
                "--horizon", str(horizon), "--seed", str(seed), "--step-timeout", "30"]  # fmt: skip
        procs.append(sim := Proc("sim", argv, ros_env(domain, tmp_path), tmp_path))
        wait_until(lambda: pub.get_subscription_count() >= 1 and node.count_publishers(failures.name) >= 1, 20,
                   "the simulator's /aus/action subscription and /aus/failures publisher", executor)  # fmt: skip
        answered = 0
        while answered < horizon:  # a no-op policy: answer every snapshot
            wait_until(lambda: snapshots or sim.popen.poll() is not None, 20, f"graph snapshot {answered}", executor)
            if not snapshots:
                break
            s = snapshots.pop(0)
            pub.publish(action_msg(s.episode, s.step + 1, signer=signer))
            answered += 1
        assert sim.wait() == 0, sim.stderr()
        wait_until(lambda: len(batches) >= len(expected), 10, f"{len(expected)} failure batches", executor)
    received = {b.step: sorted(f.node for f in b.failures) for b in batches}
    assert received == expected
    assert max(len(v) for v in expected.values()) >= 100
    assert {f.cause for b in batches for f in b.failures} == {"attack MA"}
    [row] = sim.summaries()
    assert row["actions_missed"] == 0 and row["steps"] == horizon


# ----- in process: late join through transient local, duplicates, garbage ------------------------
def test_policy_node_answers_a_latched_graph_once_and_survives_garbage(tmp_path):
    domain = private_domain()
    topology = generate(NODES, SEED)
    state = SwarmState(topology)
    with ros_node(domain, "fake_sim") as (node, executor):
        graph, action = topics.TOPICS[topics.GRAPH], topics.TOPICS[topics.ACTION]
        answers, signer = [], Authenticator(TEST_KEY)
        node.create_subscription(
            action.msg_type, action.name, lambda m: answers.append(codecs.decode_action(m)), action.qos
        )
        pub = node.create_publisher(graph.msg_type, graph.name, graph.qos)
        pub.publish(signer.seal(graph.name, codecs.encode_graph(snapshot_of(state, 4, 1))))  # before the policy exists
        policy = PolicyNode("mdn", 0, auth=Authenticator(TEST_KEY), context=node.context)
        executor.add_node(policy)
        wait_until(lambda: len(answers) == 1, 20, "the late policy's answer to the latched graph", executor)
        assert (answers[0].episode, answers[0].step, answers[0].policy) == (4, 1, "mdn") and answers[0].is_noop
        pub.publish(
            signer.seal(graph.name, codecs.encode_graph(snapshot_of(state, 4, 2)))
        )  # the same step again: a duplicate
        wait_until(lambda: policy.duplicates == 1, 20, "the duplicate to be seen and ignored", executor)
        pub.publish(
            signer.seal(graph.name, UInt8MultiArray())
        )  # signed garbage (the graph topic keeps one sample: one at a time)
        wait_until(lambda: policy.malformed == 1, 20, "the garbage to be counted", executor)
        pub.publish(codecs.encode_graph(snapshot_of(state, 4, 5)))  # unsigned
        wait_until(lambda: policy.unauthenticated["unsigned"] == 1, 20, "the unsigned graph to be counted", executor)
        state.t = 1
        state.fail([int(np.flatnonzero(topology.node_state == NodeState.ACTIVE)[0])])
        pub.publish(signer.seal(graph.name, codecs.encode_graph(snapshot_of(state, 4, 3))))
        wait_until(lambda: len(answers) == 2, 20, "the answer to step 1", executor)
        assert len(answers) == 2 and answers[1].step == 2
        expected = make_policy("mdn").act(state)
        assert answers[1].as_action() == expected and answers[1].latency_ns > 0
        executor.remove_node(policy)
        policy.destroy_node()


def test_realtime_mode_completes(tmp_path):
    env = ros_env(private_domain(), tmp_path)
    with processes() as procs:
        argv = [
            "aus-run",
            "--quiet",
            "--mode",
            "realtime",
            "--rate",
            "20",
            "--policy",
            "mdn",
            *SMALL,
            "--out",
            str(tmp_path),
        ]
        procs.append(run := Proc("run", argv, env, tmp_path))
        assert run.wait() == 0, run.stderr()
    [row] = run.summaries()
    assert row["mode"] == "realtime" and row["steps"] == HORIZON
    assert row["actions_applied"] + row["actions_rejected"] + row["noops"] == HORIZON
    assert row["wall_s"] >= (HORIZON - 1) / 20


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_mid_episode_ends_aus_run_cleanly(sig, tmp_path):
    """Lockstep steps follow each other without a pause; a signal must still end the spin
    between two callbacks, with ROS up (no publish on a shut-down context): status 130,
    the plot and a readable bag of every finished episode."""
    env = ros_env(private_domain(), tmp_path)
    with processes() as procs:
        argv = [
            "aus-run",
            "--quiet",
            "--episodes",
            "0",
            "--policy",
            "mdn",
            *SMALL,
            "--record",
            "--out",
            str(tmp_path / "bags"),
        ]
        procs.append(run := Proc("run", argv, env, tmp_path))
        wait_until(lambda: len(run.summaries()) >= 3 or not run.running(), TIMEOUT, "three episodes")
        rc = run.stop(sig, 20)
    assert rc == 130, run.stderr()
    assert "Traceback" not in run.stderr() and "interrupted episode" in run.stderr(), run.stderr()
    assert (tmp_path / "bags" / "performance.png").is_file()
    finished = {row["episode"] for row in run.summaries()}
    records = {r.episode: r for r in read_episodes(tmp_path / "bags")}
    assert finished <= set(records) and all(records[k].complete for k in finished)


@pytest.mark.parametrize("command", ["aus-sim", "aus-policy", "aus-run", "aus-record", "aus-replay"])
def test_malformed_ros_arguments_are_an_error(command, tmp_path):
    extra = {"aus-record": ["--out", str(tmp_path)], "aus-replay": [str(tmp_path)]}.get(command, [])
    done = subprocess.run([str(Path(sys.executable).parent / command), *extra, "--ros-args", "--bogus"],
                          capture_output=True, text=True, timeout=60, env=ros_env(private_domain(), tmp_path))  # fmt: skip
    assert done.returncode == 2 and "bad ROS arguments" in done.stderr, done.stderr


def test_publish_distribution_needs_a_joint_head(tmp_path):
    save_agent(tmp_path / "student.ckpt", Agent(METHODS["student"]), "student")
    env = ros_env(private_domain(), tmp_path)
    for policy in ("mdn", f"student:{tmp_path / 'student.ckpt'}"):
        done = subprocess.run([str(Path(sys.executable).parent / "aus-policy"), "--policy", policy, "--publish-distribution"],
                              capture_output=True, text=True, timeout=60, env=env)  # fmt: skip
        assert done.returncode == 2 and "joint head" in done.stderr, done.stderr


# ----- (h) a learned teacher live: its distribution recorded, a student distilled from the bag -----
def test_live_teacher_bag_is_a_distillation_set(tmp_path):
    """aus-policy --policy teacher:CKPT --publish-distribution with aus-sim and aus-record in
    three processes: the bag carries the teacher's distribution for every step, it matches
    what the same teacher computes offline, and the student's loader accepts it."""
    import dataclasses

    import torch

    from aus_msgs_py.bag import read_episodes
    from aus_policy.agent import Agent, save_agent
    from aus_policy.config import METHODS
    from aus_policy.distill import load_episode

    torch.manual_seed(0)
    small = {"dim": 16, "hidden": 16, "gru_hidden": 16}
    checkpoint = save_agent(
        tmp_path / "teacher.ckpt", Agent(dataclasses.replace(METHODS["teacher"], **small)), "teacher"
    )
    domain = private_domain()
    env = ros_env(domain, tmp_path)
    with processes() as procs:
        procs.append(recorder := Proc("record", ["aus-record", "--out", str(tmp_path / "live")], env, tmp_path))
        procs.append(
            Proc("policy", ["aus-policy", "--policy", f"teacher:{checkpoint}", "--publish-distribution"], env, tmp_path)
        )
        # The simulator last, once the recorder and the policy's /aus/teacher are on the graph: a lockstep episode
        # of 15 steps can end before a recorder matches a publisher discovered late (a CI run: 0 teacher steps).
        with ros_node(domain, "watcher") as (node, executor):
            wait_until(lambda: all(node.count_subscribers(t) >= 1 for t in topics.TOPICS) and node.count_publishers(topics.TEACHER) >= 1,
                       30, "the recorder's subscriptions and the policy's publishers", executor)  # fmt: skip
        procs.append(sim := Proc("sim", ["aus-sim", "--episodes", "1", "--start-timeout", "60", *SMALL], env, tmp_path))
        assert sim.wait() == 0, sim.stderr()
        recorder.stop()
    [row] = sim.summaries()
    assert row["policy"] == "teacher" and row["actions_missed"] == 0 and row["actions_rejected"] == 0, row
    [record] = read_episodes(tmp_path / "live")
    assert [t.step for t in record.teacher] == list(range(1, HORIZON + 1))
    for t, action in zip(record.teacher, record.actions):
        chosen = 0 if action.is_noop else 1 + int(np.flatnonzero((t.pv == action.v[0]) & (t.pu == action.u[0]))[0])
        assert t.probs[chosen] == t.probs.max()  # the live teacher sent its most likely action
    episode = load_episode(record, Agent(dataclasses.replace(METHODS["student"], **small)))
    assert len(episode.observations) == HORIZON and episode.R == pytest.approx(row["R"])
