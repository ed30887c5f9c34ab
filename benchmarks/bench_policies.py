"""Decision-time benchmark of the policies (no ROS): median and p99 of one `act`.

Each policy plays whole MA-50 episodes on generated swarms of each size (topology seeds
from the evaluation range); every decision is timed with perf_counter. By default the
shipped learned policies (models/*.ckpt) are measured next to the heuristics, with
torch on one thread (as in aus-eval's worker processes).

    python benchmarks/bench_policies.py --sizes 185,1000 --policies greedy,kcom,mdn --out runs/bench
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from report import write_report

from aus_policy.evaluate import policy_labels
from aus_policy.registry import make_policy
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.seeds import eval_seeds
from aus_sim.topology import generate


MODELS = Path(__file__).resolve().parents[1] / "models"


def decision_times_ms(policy_name: str, nodes: int, episodes: int) -> tuple[list[float], float]:
    times, total_R = [], 0.0
    for seed in eval_seeds(episodes):
        spec = EpisodeSpec(generate(nodes, seed), "MA", 0.5, seed)
        policy, episode = make_policy(policy_name, seed=seed), Episode(spec)
        policy.reset(spec)
        while not episode.done:
            t0 = time.perf_counter()
            action = policy.act(episode.state)
            times.append((time.perf_counter() - t0) * 1e3)
            episode.step(action)
        total_R += episode.result().R
    return times, total_R / episodes


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="185,1000")
    shipped = [f"{p.stem}:{p}" for p in sorted(MODELS.glob("*.ckpt"))]
    parser.add_argument("--policies", default=",".join(["greedy", "kcom", "mdn", *shipped]))
    parser.add_argument("--threads", type=int, default=1, help="torch threads for learned policies")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per (size, policy)")
    parser.add_argument("--out", type=Path, default=Path("runs/bench"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    labels = policy_labels(args.policies.split(","))
    rows = []
    for nodes in (int(s) for s in args.sizes.split(",")):
        for name in args.policies.split(","):
            times, mean_R = decision_times_ms(name, nodes, args.episodes)
            rows.append({"nodes": nodes, "policy": labels[name], "decisions": len(times), "median_ms": float(np.median(times)),
                         "p99_ms": float(np.percentile(times, 99)), "mean_R": mean_R})  # fmt: skip
    lines = ["| nodes | policy | decisions | median ms | p99 ms | mean R (MA-50) |", "|---:|---|---:|---:|---:|---:|"]
    lines += [f"| {r['nodes']} | {r['policy']} | {r['decisions']} | {r['median_ms']:.2f} | {r['p99_ms']:.2f} | {r['mean_R']:.3f} |" for r in rows]
    write_report(args.out, "bench_policies", rows, lines)


if __name__ == "__main__":
    main()
