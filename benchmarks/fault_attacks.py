"""Issue 17's figures for the live system under attack and signals (`make faults`, after the recorder kills).

Every run is the live system as separate processes on a private ROS_DOMAIN_ID: `aus-policy --policy
greedy`, `aus-record` and `aus-sim --mode lockstep --episodes 0` (MA at 50 %, episode k on seed S + k),
with authentication on (one key file), and the attacker of `attacker.py` as a fourth participant:

- **clean**: no attack, the reference;
- **flood**: `--rounds` rounds of every kind of bad message (unsigned, forged, expired, malformed,
  absurd, replayed) on every /aus topic at `--rate` messages/s while episodes run (>= 10,000 messages);
- **race**: a rogue answering every graph first (unsigned, forged and replayed answers) for `--race-episodes` episodes;
- **all**: the flood and the race at once.
After the attack, two more episodes (what was sent is counted by then), then every node is stopped
with SIGTERM. A node **died** if it exited before that, exited otherwise than cleanly (the simulator
130, the others 0) or printed a traceback. **R and the applied actions** (/aus/applied, step by step)
of every attacked episode are compared with the clean run's episode of the same seed. **Rejections**:
what each node reports (the simulator's JSON lines, the policy's and the recorder's closing lines),
by reason, against what the attacker sent on the topics that node reads (`attacker.expected`).

**Signals** (`--moments`): for each node, `--moments` times at a seeded random moment (uniform in
`--delay` s after the system last made progress), SIGKILL, SIGINT or SIGTERM in turn, then the node is
restarted; counted: clean exits (SIGINT, SIGTERM), tracebacks, other nodes that died, restarts that
did not rejoin (two more episodes within 90 s, the restarted node in the loop) and episodes whose R
differs from the core's or that missed a step.

**The largest burst** (`--burst-nodes`): one recorded live episode of 10,000 nodes under MA at 75 %
(685 failures in one step at seed 1,000,000): it must complete with the core's R and applied actions
and a complete bag; each process's peak memory is reported.

    python benchmarks/fault_attacks.py --out runs/faults [--publish]
"""

from __future__ import annotations

import argparse
import json
import random
import re
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import attacker as attack
from live import BIN, LiveRunError, live_env, private_domain, wait_until
from report import add_out_argument, publish_section, write_report

from aus_msgs_py import topics
from aus_msgs_py.auth import REASONS

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs" / "results" / "faults.md"
SECTION = "attacks"
CLEAN_EXIT = {"sim": 130, "policy": 0, "record": 0}
READS = {
    "sim": (topics.ACTION,),
    "policy": (topics.GRAPH, topics.FAILURES),
    "record": tuple(topics.TOPICS),
}  # what each node reads
REASONS_COUNTED = (*REASONS, "malformed")


class System:
    """The three node processes of one run, each with its stdout and stderr in files under `logs`."""

    def __init__(self, domain: int, key_file: Path, logs: Path, sim_args: list[str]):
        self.env = {**live_env(domain, logs / "ros_log"), "AUS_KEY_FILE": str(key_file)}
        self.logs, self.sim_args, self.procs = logs, sim_args, {}
        logs.mkdir(parents=True, exist_ok=True)
        self.started: list[tuple[str, subprocess.Popen]] = []

    def start(self, node: str, tag: str = "") -> subprocess.Popen:
        argv = {"policy": ["aus-policy", "--policy", "greedy"], "record": ["aus-record", "--out", str(self.logs / f"bags{tag}")],
                "sim": ["aus-sim", "--episodes", "0", *self.sim_args]}[node]  # fmt: skip
        with open(self.logs / f"{node}{tag}.out", "w") as out, open(self.logs / f"{node}{tag}.err", "w") as err:
            proc = subprocess.Popen([str(BIN / argv[0]), *argv[1:]], env=self.env, stdout=out, stderr=err)
        self.procs[node] = proc
        self.started.append((f"{node}{tag}", proc))
        return proc

    def text(self, name: str, stream: str = "err") -> str:
        path = self.logs / f"{name}.{stream}"
        return path.read_text(errors="replace") if path.exists() else ""

    def summaries(self, name: str = "sim") -> list[dict]:
        return [json.loads(line) for line in self.text(name, "out").splitlines() if line.startswith("{")]

    def stop_all(self) -> None:
        for _, proc in reversed(self.started):
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def closing_line(text: str, prefix: str) -> str:
    """The last line of `text` that starts with `prefix` (a node's closing line), or ""."""
    return next((line for line in reversed(text.splitlines()) if line.startswith(prefix)), "")


def attacked_run(name: str, domain: int, key: bytes, key_file: Path, work: Path, sim_args: list[str], rounds: int, rate: float,
                 race: bool, episodes: int, settle_episodes: int) -> dict:  # fmt: skip
    """One run of the system (module docstring): the flood of `rounds` rounds (if any), the race (if `race`) until
    `episodes` episodes have ended, then `settle_episodes` more; its episodes, deaths and rejections."""
    system = System(domain, key_file, work / name, sim_args)
    rogue = attack.Attacker(domain, key)
    sent, deaths, flood_s = 0, [], 0.0
    try:
        rogue.race(race)
        for node in (
            "record",
            "sim",
        ):  # the policy once the attacker is matched to these two: it sees every episode from its start
            system.start(node)
        sim = system.procs["sim"]
        wait_until(lambda: all(rogue.matched(t) >= (2 if t == topics.ACTION else 1) for t in topics.TOPICS) and rogue.publishers(topics.GRAPH) >= 1,
                   180, f"{name}: the simulator and the recorder", sim, work / name / "sim.err")  # fmt: skip
        system.start("policy")
        wait_until(lambda: rogue.matched(topics.GRAPH) >= 2 and rogue.matched(topics.FAILURES) >= 2 and system.summaries(), 180,
                   f"{name}: the policy and a first episode", sim, work / name / "sim.err")  # fmt: skip
        if rounds:
            started = time.monotonic()
            sent = rogue.flood(rounds, rate)
            flood_s = time.monotonic() - started
        wait_until(
            lambda: len(system.summaries()) >= episodes,
            600,
            f"{name}: {episodes} episodes",
            sim,
            work / name / "sim.err",
        )
        rogue.race(False)
        before = len(system.summaries())
        wait_until(
            lambda: len(system.summaries()) >= before + settle_episodes,
            300,
            f"{name}: the episodes after the attack",
            sim,
            work / name / "sim.err",
        )
        for node in ("sim", "policy", "record"):
            proc = system.procs[node]
            if proc.poll() is not None:
                deaths.append(f"{node} exited with status {proc.returncode} during the attack")
                continue
            proc.terminate()
            try:
                code = proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                code = proc.wait()
            if code != CLEAN_EXIT[node]:
                deaths.append(f"{node} exited with status {code} after SIGTERM")
        for node in ("sim", "policy", "record"):
            if "Traceback" in system.text(node):
                deaths.append(f"{node} printed a traceback")
    finally:
        rogue.close()
        system.stop_all()
    summaries = system.summaries()
    counted = {"sim": attack.sim_rejections(summaries), "policy": attack.reported(closing_line(system.text("policy"), "aus-policy: answered")),
               "record": attack.reported(closing_line(system.text("record", "out"), "aus-record: "))}  # fmt: skip
    expected = {node: attack.expected(reads, rounds) if rounds else Counter() for node, reads in READS.items()}
    for node in ("sim", "record"):  # the readers of /aus/action
        expected[node] = expected[node] + Counter(rogue.raced)
    applied = {f"{e}:{s}": [list(a.v), list(a.u)] for (e, s), a in sorted(rogue.applied.items())}
    return {"name": name, "sent": sent, "raced": dict(rogue.raced), "flood_s": round(flood_s, 1), "deaths": deaths, "summaries": summaries,
            "applied": applied, "expected": {n: dict(c) for n, c in expected.items()}, "counted": {n: dict(c) for n, c in counted.items()}}  # fmt: skip


def compare(run: dict, clean: dict) -> dict:
    """The attacked run's episodes against the clean run's of the same seed: R and applied actions identical?"""
    reference = {row["episode"]: row for row in clean["summaries"]}
    episodes = [row for row in run["summaries"] if row["episode"] in reference]
    same_r = sum(row["R"] == reference[row["episode"]]["R"] for row in episodes)
    steps = [key for key in run["applied"] if int(key.split(":")[0]) in {row["episode"] for row in episodes}]
    same_applied = sum(run["applied"][key] == clean["applied"].get(key) for key in steps)
    return {"episodes": len(episodes), "same_R": same_r, "steps": len(steps), "same_applied": same_applied,
            "uncompared": len(run["summaries"]) - len(episodes)}  # fmt: skip


# ----- signals ---------------------------------------------------------------------------------
def signal_runs(victim: str, moments: int, delay: tuple[float, float], rng: random.Random, domain: int, key_file: Path, work: Path,
                nodes: int, horizon: int, seed: int) -> dict:  # fmt: skip
    """`moments` signals to `victim` (SIGKILL, SIGINT, SIGTERM in turn), each followed by its restart."""
    sim_args = [
        "--nodes",
        str(nodes),
        "--horizon",
        str(horizon),
        "--seed",
        str(seed),
        "--scenario",
        "MA",
        "--damage",
        "0.5",
        "--step-timeout",
        "30",
    ]
    system = System(domain, key_file, work / f"signals-{victim}", sim_args)
    out = Counter()
    sigs = (signal.SIGKILL, signal.SIGINT, signal.SIGTERM)
    try:
        for node in ("policy", "record", "sim"):
            system.start(node, "_0")
        wait_until(
            lambda: system.summaries("sim_0"),
            180,
            f"signals {victim}: a first episode",
            system.procs["sim"],
            work / f"signals-{victim}" / "sim_0.err",
        )
        sim_tag = "sim_0"
        for k in range(1, moments + 1):
            sig = sigs[(k - 1) % 3]
            time.sleep(rng.uniform(*delay))  # the random moment is what is measured
            proc = system.procs[victim]
            proc.send_signal(sig)
            try:
                code = proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                code = proc.wait()
            before = len(
                system.summaries(sim_tag)
            )  # from here on, an episode needs the restarted node (lockstep waits for a policy)
            out[f"{sig.name}"] += 1
            if sig != signal.SIGKILL:
                out["clean_exits"] += code == CLEAN_EXIT[victim]
            out["others_died"] += sum(p.poll() is not None for node, p in system.procs.items() if node != victim)
            system.start(victim, f"_{k}")
            if victim == "sim":
                sim_tag, before = f"sim_{k}", 0
            try:
                wait_until(
                    lambda: len(system.summaries(sim_tag)) >= before + 2,
                    90,
                    "two episodes after the restart",
                    system.procs["sim"],
                )
                if victim == "record":
                    wait_until(
                        lambda: any((system.logs / f"bags_{k}").glob("episode_*")),
                        30,
                        "the restarted recorder's first bag",
                    )
                out["rejoined"] += 1
            except LiveRunError:
                out["not_rejoined"] += 1
    finally:
        for _, proc in reversed(system.started):
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(60)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    out["tracebacks"] = sum("Traceback" in system.text(name) for name, _ in system.started)
    out["unreadable_bag_folders"] = sum(not _reads(folder) for folder in system.logs.glob("bags_*"))
    rows = [row for name, _ in system.started if name.startswith("sim") for row in system.summaries(name)]
    out["episodes"] = len(rows)
    reference = {}
    for row in rows:
        reference.setdefault(row["episode"], attack.core_episode(nodes, horizon, seed + row["episode"])[0])
    out["R_differs"] = sum(row["R"] != reference[row["episode"]] for row in rows)
    out["missed_steps"] = sum(row["actions_missed"] for row in rows)
    return {"victim": victim, "moments": moments, **out}


def peak_rss_mb(proc: subprocess.Popen) -> float:
    """The process's peak resident memory so far (VmHWM), in MB; 0 once it has exited (a zombie's status has
    no memory lines)."""
    try:
        status = Path(f"/proc/{proc.pid}/status").read_text()
    except OSError:
        return 0.0
    peak = re.search(r"VmHWM:\s+(\d+) kB", status)
    return int(peak.group(1)) / 1024 if peak else 0.0


def burst_run(
    domain: int, key: bytes, key_file: Path, work: Path, nodes: int, scenario: str, damage: float, seed: int
) -> dict:
    """One live episode of `nodes` nodes under the attack with the largest failure burst, recorded: does it
    complete, with the core's R and applied actions, its bag complete; each process's peak memory."""
    from aus_msgs_py.bag import read_episodes
    from aus_sim.attacks import plan_attack
    from aus_sim.topology import generate

    horizon = 50
    plan = plan_attack(generate(nodes, seed), scenario, damage, seed)
    burst = max(len(plan.removed_at(t)) for t in range(horizon + 1))
    sim_args = ["--episodes", "1", "--nodes", str(nodes), "--horizon", str(horizon), "--seed", str(seed), "--scenario", scenario,
                "--damage", str(damage), "--step-timeout", "120", "--start-timeout", "300"]  # fmt: skip
    system, deaths, started = System(domain, key_file, work / "burst", sim_args), [], time.monotonic()
    rogue = attack.Attacker(domain, key)  # only a witness of /aus/applied here: it sends nothing
    try:
        for node in (
            "record",
            "sim",
        ):  # the policy once the recorder is matched to the simulator: the bag is the whole episode
            system.start(node)
        sim = system.procs["sim"]
        wait_until(lambda: all(rogue.matched(t) >= (2 if t == topics.ACTION else 1) for t in topics.TOPICS) and rogue.publishers(topics.GRAPH) >= 1,
                   300, "burst: the simulator and the recorder", sim, work / "burst" / "sim.err")  # fmt: skip
        system.start("policy")
        rss = Counter()
        deadline = time.monotonic() + 1800
        while sim.poll() is None and time.monotonic() < deadline:
            for node, proc in system.procs.items():
                rss[node] = max(rss[node], peak_rss_mb(proc))
            time.sleep(1.0)  # sampling the memory while the episode runs
        if sim.poll() is None:
            raise LiveRunError(f"burst: the {nodes}-node episode did not end within 1,800 s")
        if sim.returncode != 0:
            deaths.append(f"sim exited with status {sim.returncode}")
        wait_until(lambda: any((system.logs / "bags").glob("episode_0000*/*.mcap")), 60, "burst: the bag")
        time.sleep(2.0)  # the recorder closes a bag GRACE_S after its summary
        for node in ("policy", "record"):
            rss[node] = max(rss[node], peak_rss_mb(system.procs[node]))
            system.procs[node].terminate()
            if system.procs[node].wait(120) != CLEAN_EXIT[node]:
                deaths.append(f"{node} exited with status {system.procs[node].returncode} after SIGTERM")
        deaths += [
            f"{node} printed a traceback" for node in ("sim", "policy", "record") if "Traceback" in system.text(node)
        ]
    finally:
        rogue.close()
        system.stop_all()
    seconds = time.monotonic() - started
    [row] = system.summaries() or [{}]
    R, applied = attack.core_episode(nodes, horizon, seed, scenario, damage)
    live = {step: list(zip(a.v, a.u)) for (e, step), a in rogue.applied.items() if e == 0}
    records = read_episodes(system.logs / "bags")
    return {"nodes": nodes, "scenario": scenario, "damage": damage, "burst": burst, "seconds": round(seconds), "deaths": deaths,
            "R": row.get("R"), "core_R": R, "applied_same": live == applied, "missed": row.get("actions_missed"),
            "bag_complete": any(r.complete for r in records if r.episode == 0), "peak_rss_mb": {k: round(v) for k, v in rss.items()}}  # fmt: skip


def _reads(folder: Path) -> bool:
    """Whether `read_episodes` reads every bag under `folder` without an error (a recorder killed before its first bag: nothing to read)."""
    from aus_msgs_py.bag import BagError, read_episodes

    if not any(folder.rglob("*.mcap")):
        return True
    try:
        read_episodes(folder)
    except BagError:
        return False
    return True


# ----- report -------------------------------------------------------------------------------
def report_lines(
    runs: list[dict], comparisons: dict, signals: list[dict], burst: dict | None, settings: dict
) -> list[str]:
    lines = [
        "## The live system under attack and signals (issue 17, part 5)",
        "",
        f"`{settings['command']}` (`make faults`; {settings['seconds'] / 60:.0f} min on 2 cores shared with other jobs). The live system",
        f"(`aus-policy --policy greedy`, `aus-record`, `aus-sim --mode lockstep`, {settings['nodes']} nodes, horizon {settings['horizon']},",
        "MA at 50 %, episode k on seed 1,000,000 + k) in separate processes on a private domain, authentication on, and an attacker",
        "(`benchmarks/attacker.py`) as a fourth participant. *flood*: on every /aus topic, unsigned, forged (another key), expired,",
        "malformed (signed, not decodable), absurd (signed, well-formed, out of range) and replayed messages; *race*: a rogue answering",
        "every graph before the policy with an unsigned, a forged and a replayed answer; *all*: both at once. After the attack two more",
        "episodes, then SIGTERM to every node. A node died if it exited before, not cleanly after SIGTERM (the simulator: 130, the",
        "others: 0) or printed a traceback. R and the applied actions (/aus/applied, step by step) of every attacked episode are",
        "compared with the clean run's episode of the same seed (target: identical).",
        "",
        "| run | messages sent | node deaths | episodes: R identical | steps: applied actions identical |",
        "|---|---:|---:|---:|---:|",
    ]
    for run in runs:
        sent = run["sent"] + sum(run["raced"].values())
        if run["name"] == "clean":
            lines.append(
                f"| clean (the reference) | 0 | {len(run['deaths'])} | {len(run['summaries'])} episodes | {len(run['applied'])} steps |"
            )
            continue
        c = comparisons[run["name"]]
        lines.append(
            f"| {run['name']} | {sent:,} | {len(run['deaths'])} | {c['same_R']} of {c['episodes']} | {c['same_applied']} of {c['steps']} |"
        )
    deaths = [f"- {run['name']}: {d}" for run in runs for d in run["deaths"]]
    lines += ["", "Deaths:", "", *deaths] if deaths else []
    lines += [
        "",
        "Every rejected message counted by reason: what each node reports (the simulator's episode lines, summed; the policy's and the",
        "recorder's closing lines) against what the attacker sent on the topics it reads (the simulator: /aus/action; the policy:",
        "/aus/graph and /aus/failures; the recorder: all seven). Malformed and absurd messages are both counted as malformed.",
        "",
        "| run | node | " + " | ".join(f"{r}: counted / sent" for r in REASONS_COUNTED) + " | counted |",
        "|---|---|" + "---:|" * (len(REASONS_COUNTED) + 1),
    ]
    for run in runs:
        if run["name"] == "clean":
            continue
        for node in READS:
            exp, got = Counter(run["expected"][node]), Counter(run["counted"][node])
            cells = " | ".join(f"{got[r]:,} / {exp[r]:,}" for r in REASONS_COUNTED)
            total = sum(exp.values())
            share = f"{100 * sum(min(got[r], exp[r]) for r in REASONS_COUNTED) / total:.1f} %" if total else "-"
            extra = sum(max(got[r] - exp[r], 0) for r in REASONS_COUNTED)
            share += f", {extra:,} more than sent" if extra else ""
            lines.append(f"| {run['name']} | {node} | {cells} | {share} |")
    if signals:
        lines += [
            "",
            f"Signals: for each node, {signals[0]['moments']} seeded random moments ({settings['delay']} s after the last progress) with",
            "SIGKILL, SIGINT and SIGTERM in turn, each followed by a restart of the node; the system at "
            f"{settings['signal_nodes']} nodes, horizon {settings['signal_horizon']}, lockstep with a 30 s step timeout",
            "(a step waits for a restarted policy). Rejoined: two more episodes within 90 s. Episodes: every episode any simulator",
            "reported; R against the core's for its seed. Bag folders: every recorder's, read by `read_episodes`.",
            "",
            "| node | SIGKILL / SIGINT / SIGTERM | clean exits (SIGINT, SIGTERM) | tracebacks | other nodes died | rejoined | episodes | R differs | missed steps | bag folders unreadable |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for s in signals:
            lines.append(f"| {s['victim']} | {s.get('SIGKILL', 0)} / {s.get('SIGINT', 0)} / {s.get('SIGTERM', 0)} | "
                         f"{s.get('clean_exits', 0)} of {s.get('SIGINT', 0) + s.get('SIGTERM', 0)} | {s['tracebacks']} | {s.get('others_died', 0)} | "
                         f"{s.get('rejoined', 0)} of {s['moments']} | {s['episodes']} | {s['R_differs']} | {s['missed_steps']} | {s['unreadable_bag_folders']} |")  # fmt: skip
    if burst:
        b, rss = burst, burst["peak_rss_mb"]
        lines += [
            "",
            f"The largest failure burst: one live episode of {b['nodes']:,} nodes, {b['scenario']} at {b['damage']:.0%} damage (the attack with",
            f"the most failures in one step: {b['burst']:,}), recorded, {b['seconds']} s. Node deaths: {len(b['deaths'])}"
            + (f" ({'; '.join(b['deaths'])})" if b["deaths"] else "")
            + f"; R {b['R']:.4f} ({'equal to' if b['R'] == b['core_R'] else 'NOT'} the core's {b['core_R']:.4f}); applied actions"
            f" {'identical to' if b['applied_same'] else 'different from'} the core's; missed steps {b['missed']}; bag"
            f" {'complete' if b['bag_complete'] else 'NOT complete'}. Peak memory (VmHWM): simulator {rss.get('sim', 0)} MB, policy"
            f" {rss.get('policy', 0)} MB, recorder {rss.get('record', 0)} MB.",
        ]
    return lines


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nodes", type=int, default=185, help="swarm size of the attacked runs (default: 185)")
    parser.add_argument("--horizon", type=int, default=50, help="episode length of the attacked runs (default: 50)")
    parser.add_argument(
        "--rounds",
        type=int,
        default=240,
        help="flood rounds: 7 topics x 6 kinds each, 240 = 10,073 messages (default: 240)",
    )
    parser.add_argument("--rate", type=float, default=200.0, help="flood messages per second (default: 200)")
    parser.add_argument("--race-episodes", type=int, default=5, help="episodes the rogue races (default: 5)")
    parser.add_argument("--moments", type=int, default=20, help="signals per node (default: 20; 0: no signal runs)")
    parser.add_argument(
        "--delay",
        default="0.2,3",
        metavar="LOW,HIGH",
        help="seconds from the last progress to a signal, uniform (default: 0.2,3)",
    )
    parser.add_argument(
        "--burst-nodes",
        type=int,
        default=10_000,
        help="swarm size of the largest-burst episode (MA at 75 %%; default: 10000; 0: none)",
    )
    parser.add_argument("--seed", type=int, default=17, help="seed of the signals' moments (default: 17)")
    parser.add_argument("--publish", nargs="?", type=Path, const=DOCS, default=None, metavar="PATH",
                        help=f"also write the report as the section '{SECTION}' of PATH (default {DOCS.relative_to(REPO)})")  # fmt: skip
    parser.add_argument(
        "--from-json",
        type=Path,
        metavar="FILE",
        help="run nothing: write the report again from an earlier run's fault_attacks.json",
    )
    add_out_argument(parser)
    args = parser.parse_args(argv)
    if args.from_json is not None:
        earlier = json.loads(args.from_json.read_text())
        runs = earlier["runs"]
        lines = report_lines(runs, earlier["comparisons"], earlier["signals"], earlier["burst"], earlier["settings"])
        write_report(args.out, "fault_attacks", earlier, lines)
        if args.publish is not None:
            publish_section(args.publish, SECTION, lines)
            print(f"wrote the section '{SECTION}' of {args.publish}")
        return
    try:
        low, high = (float(x) for x in args.delay.split(","))
    except ValueError:
        parser.error("--delay must be two numbers LOW,HIGH")
    if (
        args.rounds < 2
        or args.rate <= 0
        or args.race_episodes < 1
        or args.moments < 0
        or not 0 < low <= high
        or not (args.burst_nodes == 0 or args.burst_nodes >= 8)
    ):
        parser.error("--rounds must be at least 2, --rate positive, --race-episodes at least 1, --moments at least 0, --delay 0 < LOW <= HIGH, "
                     "--burst-nodes 0 or at least 8")  # fmt: skip
    rng, work = random.Random(args.seed), args.out / "fault_attacks_work"
    shutil.rmtree(work, ignore_errors=True)  # an earlier run's bags and logs would mix with this one's
    work.mkdir(parents=True)
    # This run's key: another system on a colliding domain cannot talk to this one. Text, as a key file
    # holds it: `auth.load_key` strips surrounding whitespace, so random bytes that begin or end with a
    # whitespace byte (1 run in 22) gave the nodes another key than the attacker's (a CI flake: all forged).
    key = secrets.token_hex(32).encode()
    key_file = work / "key"
    key_file.write_bytes(key)
    key_file.chmod(0o600)
    sim_args = ["--nodes", str(args.nodes), "--horizon", str(args.horizon), "--seed", "1000000", "--scenario", "MA", "--damage", "0.5",
                "--step-timeout", "30", "--start-timeout", "120"]  # fmt: skip
    started = time.time()
    runs = []
    for name, rounds, race in (("flood", args.rounds, False), ("race", 0, True), ("all", args.rounds, True)):
        try:
            runs.append(
                attacked_run(
                    name,
                    private_domain(),
                    key,
                    key_file,
                    work,
                    sim_args,
                    rounds,
                    args.rate,
                    race,
                    args.race_episodes if race else 0,
                    2,
                )
            )
        except LiveRunError as error:
            sys.exit(f"fault_attacks: {name}: {error}")
        print(json.dumps({k: runs[-1][k] for k in ("name", "sent", "raced", "deaths", "counted")}), flush=True)
    longest = max(len(run["summaries"]) for run in runs)
    try:  # the reference: as many episodes as the longest attacked run, no attack
        clean = attacked_run("clean", private_domain(), key, key_file, work, sim_args, 0, args.rate, False, longest, 0)
    except LiveRunError as error:
        sys.exit(f"fault_attacks: clean: {error}")
    comparisons = {run["name"]: compare(run, clean) for run in runs}
    print(json.dumps(comparisons), flush=True)
    signals = []
    for victim in ("sim", "policy", "record") if args.moments else ():
        signals.append(
            signal_runs(victim, args.moments, (low, high), rng, private_domain(), key_file, work, 60, 15, 1_000_000)
        )
        print(json.dumps(signals[-1]), flush=True)
    burst = None
    if args.burst_nodes:
        try:
            burst = burst_run(private_domain(), key, key_file, work, args.burst_nodes, "MA", 0.75, 1_000_000)
        except LiveRunError as error:
            sys.exit(f"fault_attacks: burst: {error}")
        print(json.dumps(burst), flush=True)
    command = (f"python benchmarks/fault_attacks.py --nodes {args.nodes} --horizon {args.horizon} --rounds {args.rounds} --rate {args.rate:g} "
               f"--race-episodes {args.race_episodes} --moments {args.moments} --delay {args.delay} --burst-nodes {args.burst_nodes} --seed {args.seed}")  # fmt: skip
    settings = {"command": command, "seconds": round(time.time() - started), "nodes": args.nodes, "horizon": args.horizon,
                "delay": args.delay.replace(",", " to "), "signal_nodes": 60, "signal_horizon": 15}  # fmt: skip
    runs = [clean, *runs]
    lines = report_lines(runs, comparisons, signals, burst, settings)
    write_report(
        args.out,
        "fault_attacks",
        {"settings": settings, "runs": runs, "comparisons": comparisons, "signals": signals, "burst": burst},
        lines,
    )
    if args.publish is not None:
        publish_section(args.publish, SECTION, lines)
        print(f"wrote the section '{SECTION}' of {args.publish}")


if __name__ == "__main__":
    main()
