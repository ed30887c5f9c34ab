"""End-to-end step latency over DDS: simulator and policy in two processes.

For each swarm size and policy, `aus-policy` and `aus-sim --mode lockstep` run as separate
processes on a private ROS_DOMAIN_ID; the simulator logs, per step, the time from
publishing the graph of step s to receiving the action for step s + 1
(`--latency-log`), and the policy's own decision time carried in the action. The
report gives p50 and p99 of both and of their difference (our transport and message
overhead: encode, DDS both ways, decode, state rebuild), over at least `--steps` steps.

    python benchmarks/bench_latency.py --sizes 185,1000 --policies greedy,mdn,student:models/student.ckpt --out runs/bench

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


def run_pair(nodes: int, policy: str, episodes: int, log: Path, domain: int) -> None:
    env = live_env(domain)
    sim_err, policy_err = log.with_suffix(".sim.err"), log.with_suffix(".policy.err")
    sim = ["--mode", "lockstep", "--nodes", str(nodes), "--scenario", "MA", "--damage", "0.5",
           "--episodes", str(episodes), "--latency-log", str(log), "--step-timeout", "30"]  # fmt: skip
    try:
        with policy_process(policy, env, policy_err, stop_timeout=10):
            run_sim(sim, env, sim_err, timeout=3600, policy_err=policy_err)
    except LiveRunError as error:
        sys.exit(f"bench_latency: {nodes} nodes, {policy}: {error}")


def percentiles(values) -> tuple[float, float]:
    return float(np.percentile(values, 50)), float(np.percentile(values, 99))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="185,1000", help="comma-separated node counts (default: 185,1000)")
    parser.add_argument("--policies", default=f"greedy,mdn,student:{STUDENT}", help="comma-separated policies (default: greedy, mdn and the shipped student)")
    parser.add_argument("--steps", type=int, default=1000, help="at least this many steps per (size, policy)")
    add_out_argument(parser)
    args = parser.parse_args(argv)
    sizes, policies = checked_sizes_and_policies(parser, args.sizes, args.policies)
    if args.steps < 1:
        parser.error("--steps must be at least 1")
    labels = policy_labels(policies)
    args.out.mkdir(parents=True, exist_ok=True)
    episodes = -(-args.steps // 50)  # the default horizon is 50 steps
    rows = []
    for nodes in sizes:
        for policy in policies:
            log = args.out / f"latency-{nodes}-{labels[policy].replace(':', '-').replace('/', '_')}.csv"
            log.unlink(missing_ok=True)
            print(f"{nodes} nodes, {policy}: {episodes} episodes ...", flush=True)
            run_pair(nodes, policy, episodes, log, domain=random.randint(120, 220))
            samples = list(csv.DictReader(log.open()))
            total = np.array([float(r["latency_ms"]) for r in samples])
            decision = np.array([float(r["decision_ms"]) for r in samples])
            row = {"nodes": nodes, "policy": labels[policy], "steps": len(samples)}
            for name, values in (("e2e", total), ("decision", decision), ("overhead", total - decision)):
                row[f"{name}_p50_ms"], row[f"{name}_p99_ms"] = percentiles(values)
            rows.append(row)
    lines = [
        "| nodes | policy | steps | end-to-end p50 / p99 ms | decision p50 / p99 ms | overhead (e2e - decision) p50 / p99 ms |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        cells = [f"{r[f'{k}_p50_ms']:.2f} / {r[f'{k}_p99_ms']:.2f}" for k in ("e2e", "decision", "overhead")]
        lines.append(f"| {r['nodes']} | {r['policy']} | {r['steps']} | " + " | ".join(cells) + " |")
    write_report(args.out, "bench_latency", rows, lines)


if __name__ == "__main__":
    main()
