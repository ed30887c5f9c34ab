"""Environment-step benchmark: median and p99 of one step at several swarm sizes.

One step = apply a random feasible action, that step's removals and f_t (the core step),
then rebuild the feasible-action set (the hard mask, factored form) and the meta-path
neighbour sets E_k: everything a policy needs before its next decision. Growth is
reported against the smallest size measured in the same run, per step and per link.

    python benchmarks/bench_env.py --sizes 185,1000,10000 --out runs/bench
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from report import add_out_argument, write_report

from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.topology import generate

PHASES = ("core", "mask", "metapaths", "total")


def random_feasible_action(state, rng):
    feasible = state.feasible()
    if len(feasible.nodes) == 0:
        return None
    v = int(feasible.nodes[rng.integers(len(feasible.nodes))])
    candidates = feasible.candidates(v)
    return (v, int(candidates[rng.integers(len(candidates))])) if len(candidates) else None


def measure(n_nodes: int, episodes: int, scenario: str, damage: float) -> dict:
    samples = {phase: [] for phase in PHASES}
    n_edges = 0
    for seed in range(episodes):
        topology = generate(n_nodes, seed)
        n_edges = topology.n_edges
        episode = Episode(EpisodeSpec(topology, scenario, damage, seed))
        rng = np.random.default_rng(seed)
        episode.state.feasible()
        episode.state.metapath_pairs()
        while not episode.done:
            action = random_feasible_action(episode.state, rng)
            t0 = time.perf_counter()
            episode.step(action)
            t1 = time.perf_counter()
            episode.state.feasible()
            t2 = time.perf_counter()
            episode.state.metapath_pairs()
            t3 = time.perf_counter()
            for phase, dt in zip(PHASES, (t1 - t0, t2 - t1, t3 - t2, t3 - t0)):
                samples[phase].append(dt * 1e3)
    row = {"nodes": n_nodes, "edges": n_edges, "steps": len(samples["total"])}
    for phase in PHASES:
        row[f"{phase}_median_ms"] = float(np.median(samples[phase]))
        row[f"{phase}_p99_ms"] = float(np.percentile(samples[phase], 99))
    return row


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="185,1000,10000", help="comma-separated node counts")
    parser.add_argument(
        "--steps", type=int, default=1000, help="target number of steps measured per size (>= 1 episode)"
    )
    parser.add_argument("--scenario", default="MA", help="attack mode of the episodes: SA, DA, IA or MA (default: MA)")
    parser.add_argument("--damage", type=float, default=0.5, help="attack damage ratio (default: 0.5)")
    add_out_argument(parser)
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    if any(n < 8 for n in sizes) or args.steps < 1:
        parser.error("sizes must be >= 8 nodes and --steps >= 1")

    rows = []
    for n in sizes:
        episodes = max(3, min(args.steps // 50, round(args.steps * 185 / n / 50)))
        print(f"measuring {n} nodes over {episodes} episode(s) ...", flush=True)
        rows.append(measure(n, episodes, args.scenario, args.damage))
    base = rows[0]
    lines = [
        f"# Environment step, {args.scenario} at {args.damage:.0%} damage, random feasible actions",
        "",
        "| nodes | links | steps | core median / p99 ms | mask median / p99 ms | E_k median / p99 ms | total median / p99 ms | total vs first | per link vs first |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        ratio = row["total_median_ms"] / base["total_median_ms"]
        per_link = ratio / (row["edges"] / base["edges"])
        row["total_ratio"], row["per_link_ratio"] = ratio, per_link
        cells = [f"{row[f'{p}_median_ms']:.3f} / {row[f'{p}_p99_ms']:.3f}" for p in PHASES]
        lines.append(
            f"| {row['nodes']} | {row['edges']} | {row['steps']} | "
            + " | ".join(cells)
            + f" | {ratio:.1f}x | {per_link:.2f}x |"
        )
    write_report(args.out, "bench_env", rows, lines)


if __name__ == "__main__":
    main()
