"""Decision-time benchmark of the policies (no ROS): median and p99 of one step's decision.

With `--budget` (SPEC 2.7; default 1, one `act`) a decision is the whole ordered list of up
to B actions (`choose_actions`), B resolved per size (`auto`: ceil(N / 185)). Each policy
plays whole MA-50 episodes on generated swarms of each size (topology seeds
from the evaluation range); every decision is timed with perf_counter. The policies take
turns episode by episode, so a slow spell of the machine hits them alike, and every row
gives its median as a ratio to the --baselines measured in the same run (e.g. the issue's
student / Greedy and student / teacher). By default the shipped learned policies
(models/*.ckpt) are measured next to the heuristics, with torch on one thread (as in
aus-eval's worker processes).

    python benchmarks/bench_policies.py --sizes 185,1000 --policies greedy,kcom,mdn --out runs/bench
    python benchmarks/bench_policies.py --sizes 1000,10000 --budget auto --episodes 1 --policies student:models/student.ckpt,greedy
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch
from report import decision_time_arguments, provenance, shipped_models, write_report

from aus_policy.evaluate import policy_labels
from aus_policy.policy import play
from aus_policy.registry import make_policy
from aus_sim.budget import resolve_budget
from aus_sim.cli import budget_arg
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.seeds import eval_seeds
from aus_sim.topology import generate


def timed_episode(policy_name: str, spec: EpisodeSpec) -> tuple[list[float], float]:
    """(decision times in ms, R) of one episode: `act` with B = 1, else the list of B actions."""
    times = []
    episode = play(
        make_policy(policy_name, seed=spec.seed), Episode(spec), lambda a, r, seconds: times.append(seconds * 1e3)
    )
    return times, episode.result().R


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--baselines",
        default="greedy,teacher",
        help="policy labels the medians are divided by (those measured in this run)",
    )
    parser.add_argument("--budget", type=budget_arg, default=1, metavar="N|auto",
                        help="actions per step, B (auto: ceil(N / 185) per size; default: 1, one act per decision)")  # fmt: skip
    args, sizes, names = decision_time_arguments(
        parser, ",".join(["greedy", "kcom", "mdn", *shipped_models()]), 4, argv
    )
    torch.set_num_threads(args.threads)
    labels = policy_labels(names)
    baselines = [b for b in args.baselines.split(",") if b in labels.values()]
    rows = []
    for nodes in sizes:
        times, total_R = {name: [] for name in names}, dict.fromkeys(names, 0.0)
        for k, seed in enumerate(eval_seeds(args.episodes), start=1):
            spec = EpisodeSpec(generate(nodes, seed), "MA", 0.5, seed, budget=resolve_budget(args.budget, nodes))
            for name in names:  # in turns: one episode each
                started = time.perf_counter()
                episode_times, R = timed_episode(name, spec)
                times[name] += episode_times
                total_R[name] += R / args.episodes
                print(f"bench_policies: {nodes} nodes, B = {spec.budget}, episode {k}/{args.episodes} (seed {seed}): "
                      f"{labels[name]} median {np.median(episode_times):.2f} ms over {len(episode_times)} decisions, "
                      f"R {R:.3f} ({time.perf_counter() - started:.0f} s)", file=sys.stderr, flush=True)  # fmt: skip
        medians = {labels[name]: float(np.median(times[name])) for name in names}
        for name in names:
            rows.append({"nodes": nodes, "budget": resolve_budget(args.budget, nodes), "policy": labels[name], "decisions": len(times[name]), "median_ms": medians[labels[name]],
                         "p99_ms": float(np.percentile(times[name], 99)), "mean_R": total_R[name],
                         **{f"x_{b}": medians[labels[name]] / medians[b] for b in baselines}})  # fmt: skip
    lines = ["| nodes | B | policy | decisions | median ms | p99 ms | " + "".join(f"x {b} | " for b in baselines) + "mean R (MA-50) |",
             "|---:|---:|---|---:|---:|---:|" + "---:|" * len(baselines) + "---:|"]  # fmt: skip
    lines += [f"| {r['nodes']} | {r['budget']} | {r['policy']} | {r['decisions']} | {r['median_ms']:.2f} | {r['p99_ms']:.2f} | "
              + "".join(f"{r[f'x_{b}']:.2f} | " for b in baselines) + f"{r['mean_R']:.3f} |" for r in rows]  # fmt: skip
    lines += ["", provenance("bench_policies.py", argv)]
    write_report(args.out, "bench_policies", rows, lines)


if __name__ == "__main__":
    main()
