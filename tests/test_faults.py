"""Issue 17, part 5: the live system under faults and attack, each node (aus-sim, aus-policy, aus-record)
its own process on a private ROS domain; the attacker is `benchmarks/attacker.py` (shared with `make faults`).

- SIGKILL, SIGINT and SIGTERM of each node at seeded random moments: a signal ends a node cleanly
  (status 130 for the simulator, 0 for the others, no traceback), a kill ends only that node,
  the others keep running, and the node restarted rejoins (the same R as the core); every bag reads.
- A policy killed and restarted mid-episode: the episode completes, the restarted policy answers.
- A flood of >= 10,000 unsigned, forged, expired, malformed, absurd and replayed messages on every
  topic while episodes run: no node dies, each counts every message it reads by reason, and R and
  the applied actions are the core's.
- A rogue racing the policy on /aus/action: every answer refused and counted, R and the applied
  actions are the core's.
- A full disk (a 4 MiB tmpfs) for the recorder: the error is logged and counted, no traceback, the
  bags closed before it read complete.
"""

from __future__ import annotations

import json
import random
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")

from conftest import TEST_KEY  # noqa: E402
from ros_helpers import Proc, private_domain, ros_env, ros_node, wait_until  # noqa: E402
from test_ros_nodes import HORIZON, NODES, SEED, SMALL, processes  # noqa: E402

from aus_msgs_py import codecs, topics  # noqa: E402
from aus_msgs_py.bag import read_episodes  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import attacker as attack  # noqa: E402

SIM = [
    "aus-sim",
    "--episodes",
    "0",
    "--step-timeout",
    "30",
    *SMALL,
]  # a step waits for a restarted policy: none is missed
POLICY = ["aus-policy", "--policy", "greedy"]
CLEAN_EXIT = {"sim": 130, "policy": 0, "record": 0}  # after SIGINT or SIGTERM
CLEAN_LINE = {"sim": "aus-sim: interrupted", "policy": "aus-policy: answered", "record": "aus-record: "}


def assert_as_in_the_core(summaries: list[dict], applied: dict | None = None) -> None:
    """Every episode's R (and, if given, its applied actions per step, from /aus/applied) is the core's; no step missed."""
    assert summaries
    for row in summaries:
        R, actions = attack.core_episode(NODES, HORIZON, SEED + row["episode"])  # episode k of SIM
        assert row["R"] == R and row["steps"] == HORIZON and row["policy"] == "greedy" and row["actions_missed"] == 0, (
            row
        )
        if applied is not None:
            live = {step: list(zip(a.v, a.u)) for (e, step), a in applied.items() if e == row["episode"]}
            assert live == actions, (row["episode"], live, actions)


def closing_line(proc: Proc, prefix: str) -> str:
    """The last line of its output that starts with `prefix`: the node's closing line."""
    return [text for text in proc.output().splitlines() if text.startswith(prefix)][-1]


def readable(folder: Path, clean: bool) -> None:
    """Every bag under `folder` reads (a signal closes them: none damaged; a kill may leave the open one unclosed)."""
    records = read_episodes(folder)
    assert records, folder
    if clean:
        assert not any(r.damaged for r in records), folder


# ----- signals ------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("victim", ["sim", "policy", "record"])
def test_a_signal_or_a_kill_ends_one_node_only_and_it_rejoins(victim, tmp_path):
    rng = random.Random(f"faults-{victim}")  # the moments are seeded
    env = ros_env(private_domain(), tmp_path)
    bags = [tmp_path / "bags_0"]
    with processes() as procs:

        def start(name, argv):
            procs.append(proc := Proc(name, argv, env, tmp_path))
            return proc

        nodes = {
            "policy": start("policy_0", POLICY),
            "record": start("record_0", ["aus-record", "--out", str(bags[0])]),
            "sim": start("sim_0", SIM),
        }
        wait_until(lambda: nodes["sim"].summaries() or not nodes["sim"].running(), 60, "the first episode")
        wait_until(
            lambda: any(bags[0].glob("episode_*/*.mcap")), 60, "the recorder's first bag"
        )  # it may discover the others late
        for k, sig in enumerate((signal.SIGKILL, signal.SIGINT, signal.SIGTERM), start=1):
            time.sleep(rng.uniform(0.1, 1.5))  # the random moment of the signal is what is tested
            old = nodes[victim]
            rc = old.stop(sig, 30)
            before = len(
                nodes["sim"].summaries()
            )  # from here on, an episode needs the restarted node (lockstep waits for a policy)
            if sig == signal.SIGKILL:
                assert rc == -signal.SIGKILL, old.stderr()
            else:
                assert rc == CLEAN_EXIT[victim] and CLEAN_LINE[victim] in old.output(), old.output()
            assert "Traceback" not in old.stderr(), old.stderr()
            assert all(p.running() for name, p in nodes.items() if name != victim), [
                (p.name, p.stderr()[-2000:]) for p in nodes.values()
            ]
            if victim == "record":
                bags.append(tmp_path / f"bags_{k}")
                nodes["record"] = start(f"record_{k}", ["aus-record", "--out", str(bags[-1])])
            else:
                nodes[victim] = start(f"{victim}_{k}", SIM if victim == "sim" else POLICY)
                before = 0 if victim == "sim" else before
            sim = nodes["sim"]
            wait_until(
                lambda: len(sim.summaries()) >= before + 2 or not sim.running(),
                90,
                f"two episodes after the {sig.name}",
            )
            if victim == "record":
                wait_until(lambda: any(bags[-1].glob("episode_*")), 30, "the restarted recorder's first bag")
    for proc in procs:
        assert "Traceback" not in proc.stderr(), (proc.name, proc.stderr())
        if proc.name.startswith("sim"):
            assert_as_in_the_core(proc.summaries())  # the episodes of every simulator, the one killed too
    for k, folder in enumerate(bags):
        readable(folder, clean=victim != "record" or k != 1)  # bags_0 of the recorder victim was killed


@pytest.mark.slow
def test_a_policy_killed_mid_episode_and_restarted_completes_the_episode(tmp_path):
    domain = private_domain()
    env = ros_env(domain, tmp_path)
    with processes() as procs, ros_node(domain, "watcher") as (node, executor):
        graphs = []
        graph = topics.TOPICS[topics.GRAPH]
        node.create_subscription(
            graph.msg_type, graph.name, lambda m: graphs.append(codecs.decode_graph(m)), graph.live_qos
        )
        procs.append(policy := Proc("policy_0", POLICY, env, tmp_path))
        procs.append(sim := Proc("sim", SIM, env, tmp_path))
        wait_until(
            lambda: any(g.episode >= 1 and g.step == HORIZON // 2 for g in graphs) or not sim.running(),
            60,
            "an episode half-way",
            executor,
        )
        assert policy.stop(signal.SIGKILL) == -signal.SIGKILL
        ended = len(
            sim.summaries()
        )  # the watcher lags behind: the episodes ended by the kill, not the one it saw half-way
        procs.append(restarted := Proc("policy_1", POLICY, env, tmp_path))
        wait_until(
            lambda: len(sim.summaries()) >= ended + 2 or not sim.running(),
            90,
            "that episode and the next to end",
            executor,
        )
        assert sim.running() and restarted.stop(signal.SIGTERM) == 0, restarted.stderr()
    assert [row["episode"] for row in sim.summaries()] == list(range(len(sim.summaries())))
    assert_as_in_the_core(sim.summaries())  # the step the policy was killed at waited for the restarted one
    answered = int(re.search(r"answered (\d+) snapshot", restarted.stderr()).group(1))
    assert answered >= HORIZON, restarted.stderr()


# ----- flood and race ---------------------------------------------------------------------
def start_system(procs: list, env: dict, tmp_path: Path, attacker: attack.Attacker) -> tuple[Proc, Proc, Proc]:
    """The recorder and the simulator, then (once the attacker is matched to both: it sees every episode from
    its start) the policy."""
    procs.append(recorder := Proc("record", ["aus-record", "--out", str(tmp_path / "bags")], env, tmp_path))
    procs.append(sim := Proc("sim", SIM, env, tmp_path))
    readers = {
        topics.ACTION: 2
    }  # the simulator and the recorder; the recorder alone reads the others (the policy is not up yet)
    wait_until(lambda: all(attacker.matched(t) >= readers.get(t, 1) for t in topics.TOPICS) and attacker.publishers(topics.GRAPH) >= 1,
               60, "the simulator and the recorder")  # fmt: skip
    procs.append(policy := Proc("policy", POLICY, env, tmp_path))
    return policy, recorder, sim


def settle_and_stop(sim: Proc, policy: Proc, recorder: Proc) -> list[dict]:
    """Two more episodes (what the attack sent is counted by then), then every node stopped: the simulator's summaries."""
    before = len(sim.summaries())
    wait_until(lambda: len(sim.summaries()) >= before + 2 or not sim.running(), 90, "two episodes after the attack")
    for proc in (sim, policy, recorder):
        assert proc.running(), (proc.name, proc.stderr()[-3000:])
    assert (
        sim.stop(signal.SIGTERM, 30) == 130
        and policy.stop(signal.SIGTERM, 30) == 0
        and recorder.stop(signal.SIGTERM, 30) == 0
    )
    for proc in (sim, policy, recorder):
        assert "Traceback" not in proc.stderr(), (proc.name, proc.stderr()[-3000:])
    return sim.summaries()


@pytest.mark.slow
def test_a_flood_of_10000_bad_messages_on_every_topic_is_counted_and_changes_nothing(tmp_path):
    domain = private_domain()
    env, rounds = (
        ros_env(domain, tmp_path),
        240,
    )  # 240 rounds x 7 topics x 6 kinds (no replay in round 0): 10,073 messages
    attacker = attack.Attacker(domain, TEST_KEY)
    try:
        with processes() as procs:
            policy, recorder, sim = start_system(procs, env, tmp_path, attacker)
            wait_until(
                lambda: (
                    attacker.matched(topics.GRAPH) >= 2 and attacker.matched(topics.FAILURES) >= 2 and sim.summaries()
                ),
                60,
                "the policy and an episode",
            )
            sent = attacker.flood(
                rounds, rate=100
            )  # with margin on busy cores: at 400/s the policy's graph history overflowed, at 200/s the recorder's next to a second test suite
            assert sent >= 10_000
            summaries = settle_and_stop(sim, policy, recorder)
    finally:
        attacker.close()
    assert attack.sim_rejections(summaries) == attack.expected((topics.ACTION,), rounds)
    assert attack.reported(closing_line(policy, "aus-policy: answered")) == attack.expected(
        (topics.GRAPH, topics.FAILURES), rounds
    )
    assert attack.reported(closing_line(recorder, "aus-record: ")) == attack.expected(tuple(topics.TOPICS), rounds)
    assert_as_in_the_core(summaries, attacker.applied)


@pytest.mark.slow
def test_a_rogue_racing_the_policy_is_refused_and_changes_nothing(tmp_path):
    domain = private_domain()
    env = ros_env(domain, tmp_path)
    attacker = attack.Attacker(domain, TEST_KEY)
    try:
        with processes() as procs:
            attacker.race(True)
            policy, recorder, sim = start_system(procs, env, tmp_path, attacker)
            wait_until(
                lambda: (len(sim.summaries()) >= 10 and attacker.raced["replayed"] > HORIZON) or not sim.running(),
                90,
                "ten raced episodes, the policy's answers replayed",
            )  # (the rogue replays them once it has discovered the policy)
            attacker.race(False)
            summaries = settle_and_stop(sim, policy, recorder)
    finally:
        attacker.close()
    assert (
        attacker.raced["unsigned"] == attacker.raced["forged"] >= 10 * HORIZON and attacker.raced["replayed"] > HORIZON
    ), attacker.raced
    assert attack.sim_rejections(summaries) == attacker.raced
    assert all(row["actions_rejected"] == row["actions_duplicate"] == 0 for row in summaries), summaries
    assert_as_in_the_core(summaries, attacker.applied)


# ----- a full disk ----------------------------------------------------------------------------
@pytest.fixture
def full_disk(tmp_path):
    """A 4 MiB tmpfs, about 25 bags of 60 nodes (mounting needs root: skipped otherwise), unmounted at the end; with
    1 MiB, the disk could be full before the first bag had waited its GRACE_S to close."""
    folder = tmp_path / "tiny"
    folder.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(folder)], capture_output=True, text=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a 4 MiB tmpfs here (needs root): {done.stderr.strip() or done.returncode}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


@pytest.mark.slow
def test_a_full_disk_is_reported_by_the_recorder_and_earlier_bags_stay_readable(full_disk, tmp_path):
    env = ros_env(private_domain(), tmp_path)
    with processes() as procs:
        recorder = Proc("record", ["aus-record", "--out", str(full_disk / "bags")], env, tmp_path)
        procs.append(recorder)
        procs.append(
            sim := Proc("sim", SIM, env, tmp_path)
        )  # a bag of 60 nodes is about 150 kB: the disk is full after a few
        # The policy last, once the simulator has matched the recorder (its only /aus/graph reader): a recorder that
        # discovers the simulator after the policy gets the policy's actions first and closes their bags incomplete.
        wait_until(
            lambda: f"0 of 1 publisher(s) matched on {topics.ACTION}" in sim.stderr() or not sim.running(),
            60,
            "the recorder matched",
        )
        procs.append(Proc("policy", POLICY, env, tmp_path))
        wait_until(
            lambda: "No space left on device" in recorder.stderr() or not recorder.running(),
            120,
            "the recorder's error",
        )
        wait_until(
            lambda: len(re.findall("No space left", recorder.stderr())) >= 2 or not recorder.running(),
            60,
            "more errors",
        )
        assert recorder.running() and sim.running(), recorder.output()
        assert recorder.stop(signal.SIGTERM, 30) == 0, recorder.output()
    err = recorder.stderr()
    assert "Traceback" not in err and "No space left on device" in err, err
    assert re.search(r"\d+ write error\(s\)", closing_line(recorder, "aus-record: ")), recorder.stdout()
    closed = [Path(p) for p in re.findall(r"closed (\S+) \(\d+ messages\)", err)]
    assert closed, err
    for bag in closed:
        [record] = read_episodes(bag)
        assert record.complete, (bag, record.gaps)


# ----- the report -----------------------------------------------------------------------------
def test_a_report_section_is_replaced_in_place_and_the_rest_of_the_file_kept(tmp_path):
    from report import publish_section

    doc = tmp_path / "faults.md"
    publish_section(doc, "kills", ["# kills", "old"])
    publish_section(doc, "attacks", ["## attacks", "first"])
    publish_section(doc, "kills", ["# kills", "new"])
    assert (
        doc.read_text()
        == "<!-- kills -->\n# kills\nnew\n<!-- /kills -->\n\n<!-- attacks -->\n## attacks\nfirst\n<!-- /attacks -->\n"
    )


def test_peak_memory_is_zero_for_a_process_that_exited_but_was_not_reaped():
    """A zombie's /proc status has no VmHWM line: sampling it while the simulator ends must not fail."""
    from fault_attacks import peak_rss_mb

    running = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        assert peak_rss_mb(running) > 0
    finally:
        running.kill()
    wait_until(lambda: "State:\tZ" in Path(f"/proc/{running.pid}/status").read_text(), 10, "the zombie")
    assert peak_rss_mb(running) == 0.0
    running.wait()
    assert peak_rss_mb(running) == 0.0


@pytest.mark.slow
def test_the_attack_report_finds_every_rejection_counted_and_nothing_changed(tmp_path):
    """`make faults`' second script on a tiny budget: flood, race, both, a signal per node and a burst episode."""
    import fault_attacks

    fault_attacks.main(["--nodes", "60", "--horizon", "15", "--rounds", "10", "--race-episodes", "1", "--moments", "1",
                        "--burst-nodes", "200", "--out", str(tmp_path)])  # fmt: skip
    report = json.loads((tmp_path / "fault_attacks.json").read_text())
    for run in report["runs"]:
        assert run["deaths"] == [], run["name"]
        counted, expected = (
            {node: Counter(counts) for node, counts in run[key].items()} for key in ("counted", "expected")
        )
        assert {node: +c for node, c in counted.items()} == {node: +c for node, c in expected.items()}, run["name"]
    for name, c in report["comparisons"].items():
        assert c["episodes"] >= 2 and c["same_R"] == c["episodes"] and c["same_applied"] == c["steps"] > 0, (name, c)
    for s in report["signals"]:
        assert (
            s["rejoined"] == 1
            and s["tracebacks"]
            == s["others_died"]
            == s["R_differs"]
            == s["missed_steps"]
            == s["unreadable_bag_folders"]
            == 0
        ), s
    burst = report["burst"]
    assert (
        burst["deaths"] == [] and burst["R"] == burst["core_R"] and burst["applied_same"] and burst["bag_complete"]
    ), burst
    assert "| flood | policy |" in (tmp_path / "fault_attacks.md").read_text()
