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

`--link veth` runs the two processes as two hosts: in two network namespaces joined by a
veth pair, over UDP only (benchmarks/netns.py; needs root). `--link both` (what `make bench`
runs) measures the same host and the link in alternating halves, as `--auth both` does, and
reports what the link adds; where namespaces cannot be made it measures the same host only
and the report says why.

    python benchmarks/bench_latency.py --sizes 185,1000 --policies greedy,mdn,student:models/student.ckpt --out runs/bench
    python benchmarks/bench_latency.py --sizes 185,1000 --policies greedy --auth both --out runs/bench-auth
    python benchmarks/bench_latency.py --sizes 185 --policies greedy --link both --out runs/bench-link

Each pair's stderr goes to LOG.sim.err / LOG.policy.err next to its latency log; a run
that fails stops the benchmark with the end of those. Starting and stopping the two
processes is `live.py`'s, shared with bench_realtime.py.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import random
import sys
from contextlib import ExitStack
from pathlib import Path

import numpy as np
from live import LiveRunError, live_env, policy_process, run_sim
from netns import VethLink, netns_unavailable, veth_link
from report import add_out_argument, checked_sizes_and_policies, write_report

from aus_policy.evaluate import policy_labels

STUDENT = Path(__file__).resolve().parents[1] / "models" / "student.ckpt"  # what `make run` deploys


AUTH_MODES = {"on": (), "off": ("--insecure",)}  # the extra options of both processes
BOTH = {"auth": ("on", "off"), "link": ("host", "veth")}  # the halves of --auth both and --link both, in order
COMPARED = {  # varied: (treated, base, the title of its difference table)
    "auth": ("on", "off", "What authentication costs: signed minus insecure"),
    "link": ("veth", "host", "What the link adds: two namespaces over a veth pair minus the same host"),
}
COLUMN = {"auth": "authentication", "link": "link"}


def run_pair(nodes: int, policy: str, episodes: int, log: Path, domain: int, auth: str = "on",
             link: VethLink | None = None) -> None:  # fmt: skip
    """One policy process and one simulator process of `episodes` lockstep episodes (`link`: one in each of its namespaces)."""
    env = live_env(domain)
    sim_err, policy_err = log.with_suffix(".sim.err"), log.with_suffix(".policy.err")
    sim = ["--mode", "lockstep", "--nodes", str(nodes), "--scenario", "MA", "--damage", "0.5",
           "--episodes", str(episodes), "--latency-log", str(log), "--step-timeout", "30", *AUTH_MODES[auth]]  # fmt: skip
    (sim_env, sim_prefix), (policy_env, policy_prefix) = (
        (link.env(side, env), link.prefix(side)) if link else (env, ()) for side in ("sim", "policy")
    )
    try:
        with policy_process(policy, policy_env, policy_err, 10, AUTH_MODES[auth], policy_prefix):
            run_sim(sim, sim_env, sim_err, timeout=3600, policy_err=policy_err, prefix=sim_prefix)
    except LiveRunError as error:
        sys.exit(f"bench_latency: {nodes} nodes, {policy}: {error}")


def percentiles(values) -> tuple[float, float]:
    return float(np.percentile(values, 50)), float(np.percentile(values, 99))


def difference_table(rows: list[dict], varied: str) -> list[str]:
    """What the treated value of `varied` (auth or link, `COMPARED`) adds over its base, per pair of rows
    that differ only in it: the medians of the same pair of processes' alternating halves."""
    treated, base, title = COMPARED[varied]
    other = "link" if varied == "auth" else "auth"
    keyed = {(r["nodes"], r["policy"], r[other], r[varied]): r for r in rows}
    lines = ["", f"{title}, medians of the same pair (alternating halves).", "",
             f"| nodes | policy | {COLUMN[other]} | end-to-end p50 ms | overhead p50 ms | overhead {treated} / {base} |",
             "|---:|---|---|---:|---:|---:|"]  # fmt: skip
    for (nodes, policy, fixed, value), t in keyed.items():
        b = keyed.get((nodes, policy, fixed, base))
        if value == treated and b is not None:
            lines.append(f"| {nodes} | {policy} | {fixed} | {t['e2e_p50_ms'] - b['e2e_p50_ms']:+.2f} | "
                         f"{t['overhead_p50_ms'] - b['overhead_p50_ms']:+.2f} | {t['overhead_p50_ms'] / b['overhead_p50_ms']:.2f} |")  # fmt: skip
    return lines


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
    parser.add_argument(
        "--link",
        choices=("host", "veth", "both"),
        default="host",
        help="both processes on this host (host), in two network namespaces over a veth pair and UDP (veth, needs "
        "root), or both in alternating halves, veth only where namespaces can be made (default: host)",
    )
    add_out_argument(parser)
    args = parser.parse_args(argv)
    sizes, policies = checked_sizes_and_policies(parser, args.sizes, args.policies)
    if args.steps < 1:
        parser.error("--steps must be at least 1")
    no_netns = netns_unavailable() if args.link != "host" else None
    if no_netns and args.link == "veth":
        parser.error(f"--link veth: {no_netns}")
    labels = policy_labels(policies)
    args.out.mkdir(parents=True, exist_ok=True)
    episodes = -(-args.steps // 50)  # the default horizon is 50 steps
    auths = BOTH["auth"] if args.auth == "both" else (args.auth,)
    links = ("host",) if no_netns else BOTH["link"] if args.link == "both" else (args.link,)
    modes = list(itertools.product(auths, links))
    schedule = modes * 2 if len(modes) > 1 else modes  # alternating halves, so that a drift in load falls on all alike
    rows = []
    with ExitStack() as stack:
        link = stack.enter_context(veth_link()) if "veth" in links else None
        for nodes in sizes:
            for policy in policies:
                name = f"latency-{nodes}-{labels[policy].replace(':', '-').replace('/', '_')}"
                samples = {mode: [] for mode in modes}
                for k, (auth, on) in enumerate(schedule):
                    varied = [v for v, values in ((auth, auths), (on, links)) if len(values) > 1]
                    log = args.out / ("-".join([name, str(k), *varied]) + ".csv" if varied else f"{name}.csv")
                    log.unlink(missing_ok=True)
                    part = episodes if len(schedule) == 1 else -(-episodes // 2)
                    print(f"{nodes} nodes, {policy}, authentication {auth}, link {on}: {part} episodes ...", flush=True)
                    run_pair(nodes, policy, part, log, domain=random.randint(120, 220), auth=auth,
                             link=link if on == "veth" else None)  # fmt: skip
                    samples[auth, on] += list(csv.DictReader(log.open()))
                for (auth, on), steps in samples.items():
                    total = np.array([float(r["latency_ms"]) for r in steps])
                    decision = np.array([float(r["decision_ms"]) for r in steps])
                    row = {"nodes": nodes, "policy": labels[policy], "auth": auth, "link": on, "steps": len(steps)}
                    for key, values in (("e2e", total), ("decision", decision), ("overhead", total - decision)):
                        row[f"{key}_p50_ms"], row[f"{key}_p99_ms"] = percentiles(values)
                    rows.append(row)
    lines = [
        "| nodes | policy | authentication | link | steps | end-to-end p50 / p99 ms | decision p50 / p99 ms | overhead (e2e - decision) p50 / p99 ms |",
        "|---:|---|---|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        cells = [f"{r[f'{k}_p50_ms']:.2f} / {r[f'{k}_p99_ms']:.2f}" for k in ("e2e", "decision", "overhead")]
        lines.append(
            f"| {r['nodes']} | {r['policy']} | {r['auth']} | {r['link']} | {r['steps']} | " + " | ".join(cells) + " |"
        )
    if len(auths) > 1:
        lines += difference_table(rows, "auth")
    if len(links) > 1:
        lines += difference_table(rows, "link")
    if no_netns:
        lines += ["", f"Not measured across a veth link: {no_netns}."]
    write_report(args.out, "bench_latency", rows, lines)


if __name__ == "__main__":
    main()
