"""End-to-end step latency over DDS: simulator and policy in two processes.

For each swarm size and policy, `aus-policy` and `aus-sim --mode lockstep` run as separate
processes on a private ROS_DOMAIN_ID; the simulator logs, per step, the time from
publishing the graph of step s to receiving the action for step s + 1
(`--latency-log`), and the policy's own decision time carried in the action. The
report gives p50 and p99 of both and of their difference (our transport and message
overhead: encode, DDS both ways, decode, state rebuild), over at least `--steps` steps.

`--auth both` measures what authentication costs (issue 17, part 2): every pair runs signed
(the default key) and with `--insecure` on both sides, in alternating halves (signed,
insecure, signed, insecure) so that a drift in the machine's load falls on both alike, and
the report adds the difference of the medians.

    python benchmarks/bench_latency.py --sizes 185,1000 --policies greedy,mdn,student:models/student.ckpt --out runs/bench
    python benchmarks/bench_latency.py --sizes 185,1000 --policies greedy --auth both --out runs/bench-auth

Each pair's stderr goes to LOG.sim.err / LOG.policy.err next to its latency log; a run
that fails stops the benchmark with the end of those. Starting and stopping the two
processes is `live.py`'s, shared with bench_realtime.py.
"""

from __future__ import annotations

import argparse
import csv
import random
import sys
from pathlib import Path

import numpy as np
from live import LiveRunError, live_env, policy_process, run_sim
from report import add_out_argument, checked_sizes_and_policies, write_report

from aus_policy.evaluate import policy_labels

STUDENT = Path(__file__).resolve().parents[1] / "models" / "student.ckpt"  # what `make run` deploys


AUTH_MODES = {"on": (), "off": ("--insecure",)}  # the extra options of both processes


def run_pair(nodes: int, policy: str, episodes: int, log: Path, domain: int, auth: str = "on") -> None:
    env = live_env(domain)
    sim_err, policy_err = log.with_suffix(".sim.err"), log.with_suffix(".policy.err")
    sim = ["--mode", "lockstep", "--nodes", str(nodes), "--scenario", "MA", "--damage", "0.5",
           "--episodes", str(episodes), "--latency-log", str(log), "--step-timeout", "30", *AUTH_MODES[auth]]  # fmt: skip
    try:
        with policy_process(policy, env, policy_err, stop_timeout=10, extra=AUTH_MODES[auth]):
            run_sim(sim, env, sim_err, timeout=3600, policy_err=policy_err)
    except LiveRunError as error:
        sys.exit(f"bench_latency: {nodes} nodes, {policy}: {error}")


def percentiles(values) -> tuple[float, float]:
    return float(np.percentile(values, 50)), float(np.percentile(values, 99))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="185,1000", help="comma-separated node counts (default: 185,1000)")
    parser.add_argument(
        "--policies",
        default=f"greedy,mdn,student:{STUDENT}",
        help="comma-separated policies (default: greedy, mdn and the shipped student)",
    )
    parser.add_argument(
        "--steps", type=int, default=1000, help="at least this many steps per (size, policy) (default: 1000)"
    )
    parser.add_argument(
        "--auth",
        choices=("on", "off", "both"),
        default="on",
        help="messages signed and checked (on), --insecure (off), or both in alternating halves (default: on)",
    )
    add_out_argument(parser)
    args = parser.parse_args(argv)
    sizes, policies = checked_sizes_and_policies(parser, args.sizes, args.policies)
    if args.steps < 1:
        parser.error("--steps must be at least 1")
    labels = policy_labels(policies)
    args.out.mkdir(parents=True, exist_ok=True)
    episodes = -(-args.steps // 50)  # the default horizon is 50 steps
    schedule = [("on", "off")[k % 2] for k in range(4)] if args.auth == "both" else [args.auth]
    rows = []
    for nodes in sizes:
        for policy in policies:
            name = f"latency-{nodes}-{labels[policy].replace(':', '-').replace('/', '_')}"
            samples = {auth: [] for auth in dict.fromkeys(schedule)}
            for k, auth in enumerate(schedule):
                log = args.out / (f"{name}-{k}-{auth}.csv" if args.auth == "both" else f"{name}.csv")
                log.unlink(missing_ok=True)
                part = episodes if len(schedule) == 1 else -(-episodes // 2)
                print(f"{nodes} nodes, {policy}, authentication {auth}: {part} episodes ...", flush=True)
                run_pair(nodes, policy, part, log, domain=random.randint(120, 220), auth=auth)
                samples[auth] += list(csv.DictReader(log.open()))
            for auth, steps in samples.items():
                total = np.array([float(r["latency_ms"]) for r in steps])
                decision = np.array([float(r["decision_ms"]) for r in steps])
                row = {"nodes": nodes, "policy": labels[policy], "auth": auth, "steps": len(steps)}
                for key, values in (("e2e", total), ("decision", decision), ("overhead", total - decision)):
                    row[f"{key}_p50_ms"], row[f"{key}_p99_ms"] = percentiles(values)
                rows.append(row)
    lines = [
        "| nodes | policy | authentication | steps | end-to-end p50 / p99 ms | decision p50 / p99 ms | overhead (e2e - decision) p50 / p99 ms |",
        "|---:|---|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        cells = [f"{r[f'{k}_p50_ms']:.2f} / {r[f'{k}_p99_ms']:.2f}" for k in ("e2e", "decision", "overhead")]
        lines.append(f"| {r['nodes']} | {r['policy']} | {r['auth']} | {r['steps']} | " + " | ".join(cells) + " |")
    if args.auth == "both":
        lines += ["", "What authentication costs: signed minus insecure, medians of the same pair (alternating halves).", "",
                  "| nodes | policy | end-to-end p50 ms | overhead p50 ms | overhead signed / insecure |", "|---:|---|---:|---:|---:|"]  # fmt: skip
        for on, off in zip(rows[0::2], rows[1::2]):
            lines.append(f"| {on['nodes']} | {on['policy']} | {on['e2e_p50_ms'] - off['e2e_p50_ms']:+.2f} | "
                         f"{on['overhead_p50_ms'] - off['overhead_p50_ms']:+.2f} | {on['overhead_p50_ms'] / off['overhead_p50_ms']:.2f} |")  # fmt: skip
    write_report(args.out, "bench_latency", rows, lines)


if __name__ == "__main__":
    main()
