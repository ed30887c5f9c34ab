"""Greedy-B's decision time (SPEC 2.7): incremental against the naive loop and one lookahead.

Whole MA-50 episodes of Greedy-B on generated swarms of each size, with B = --budget for
that size (default auto = ceil(N / 185): 1 at 185 nodes, 6 at 1,000, 55 at 10,000). At
every decision the same state is timed three ways, each on its own fresh copy (cold
caches, the copy not timed): one full `lookahead` (Greedy's single decision), Greedy-B
(`Greedy.act_list`, re-previewing only the pairs a choice can change) and the naive loop
(`sequential_actions`: a full lookahead after every virtual choice) on the decisions of two
or more actions (where the two differ in cost). The two lists must be equal (the run stops
otherwise). Ratios are of the same run: median over decisions of the
per-decision ratio, and p99 of it.

    python benchmarks/bench_budget.py --sizes 185,1000 --out runs/bench
    python benchmarks/bench_budget.py --sizes 10000 --episodes 1 --steps 12 --naive-decisions 2
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from report import add_out_argument, write_report

from aus_policy.baselines import Greedy, lookahead
from aus_policy.policy import sequential_actions
from aus_sim.budget import parse_budget, resolve_budget
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.seeds import eval_seeds
from aus_sim.topology import generate


def timed(function, state) -> tuple[float, object]:
    """(ms, result) of `function` on a fresh copy of `state`."""
    fresh = state.copy()
    start = time.perf_counter()
    result = function(fresh)
    return 1e3 * (time.perf_counter() - start), result


def measure(nodes: int, budget: int, episodes: int, steps: int, naive_decisions: int) -> dict:
    """Per-decision times (ms) of one lookahead, Greedy-B and the naive loop over MA-50 episodes."""
    greedy, times = Greedy(), {"lookahead": [], "greedy_b": [], "naive": [], "naive_at": []}
    actions = 0
    for seed in eval_seeds(episodes):
        episode = Episode(EpisodeSpec(generate(nodes, seed), "MA", 0.5, seed, budget=budget))
        naive_left = naive_decisions
        while not episode.done and episode.t < steps:
            state = episode.state
            times["lookahead"].append(timed(lookahead, state)[0])
            ms, chosen = timed(lambda s: greedy.act_list(s, budget), state)
            times["greedy_b"].append(ms)
            if naive_left > 0 and len(chosen) > 1:  # where the loops differ: after the first choice
                ms, naive = timed(lambda s: sequential_actions(greedy.act, s, budget), state)
                if naive != chosen:
                    raise SystemExit(
                        f"Greedy-B and the naive loop differ at {nodes} nodes, seed {seed}, step {state.t}: {chosen} / {naive}"
                    )
                times["naive"].append(ms)
                times["naive_at"].append(len(times["greedy_b"]) - 1)
                naive_left -= 1
            actions += len(chosen)
            episode.step(chosen)
    look, incr = np.array(times["lookahead"]), np.array(times["greedy_b"])
    naive, at = np.array(times["naive"]), np.array(times["naive_at"], int)
    per_lookahead = incr / look
    per_naive = naive / incr[at] if len(at) else np.array([np.nan])
    return {
        "nodes": nodes, "budget": budget, "decisions": len(incr), "actions": actions, "naive_decisions": len(naive),
        "lookahead_median_ms": float(np.median(look)), "lookahead_p99_ms": float(np.percentile(look, 99)),
        "greedy_b_median_ms": float(np.median(incr)), "greedy_b_p99_ms": float(np.percentile(incr, 99)),
        "naive_median_ms": float(np.median(naive)) if len(naive) else float("nan"),
        "naive_p99_ms": float(np.percentile(naive, 99)) if len(naive) else float("nan"),
        "x_lookahead_median": float(np.median(per_lookahead)), "x_lookahead_p99": float(np.percentile(per_lookahead, 99)),
        "naive_over_greedy_b_median": float(np.median(per_naive)),
    }  # fmt: skip


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="185,1000", help="comma-separated node counts (default: 185,1000)")
    parser.add_argument(
        "--budget", default="auto", help="B per step, a positive integer or auto = ceil(N / 185) (default: auto)"
    )
    parser.add_argument("--episodes", type=int, default=2, help="MA-50 episodes per size (default: 2)")
    parser.add_argument(
        "--steps",
        type=int,
        default=10**9,
        help="decisions timed per episode, from its start (default: the whole horizon)",
    )
    parser.add_argument(
        "--naive-decisions",
        type=int,
        default=10**9,
        help="decisions per episode on which the naive loop is also timed, the first ones of two or more actions (default: all of those)",
    )
    add_out_argument(parser)
    args = parser.parse_args(argv)
    try:
        sizes = [int(s) for s in args.sizes.split(",")]
        parse_budget(args.budget)
    except ValueError as error:
        parser.error(f"--sizes must be comma-separated integers and --budget a positive integer or auto: {error}")
    if min(sizes) < 1 or args.episodes < 1 or args.steps < 1 or args.naive_decisions < 0:
        parser.error("sizes, --episodes and --steps must be at least 1, --naive-decisions at least 0")
    rows = [measure(n, resolve_budget(args.budget, n), args.episodes, args.steps, args.naive_decisions) for n in sizes]
    lines = [
        "| nodes | B | decisions | lookahead median / p99 ms | Greedy-B median / p99 ms | naive median / p99 ms "
        "| Greedy-B / lookahead median (p99) | naive / Greedy-B median |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    lines += [
        f"| {r['nodes']} | {r['budget']} | {r['decisions']} | {r['lookahead_median_ms']:.2f} / {r['lookahead_p99_ms']:.2f} "
        f"| {r['greedy_b_median_ms']:.2f} / {r['greedy_b_p99_ms']:.2f} "
        + (
            f"| {r['naive_median_ms']:.2f} / {r['naive_p99_ms']:.2f} ({r['naive_decisions']} decisions) "
            if r["naive_decisions"]
            else "| — "
        )
        + f"| {r['x_lookahead_median']:.2f} ({r['x_lookahead_p99']:.2f}) | "
        + (f"{r['naive_over_greedy_b_median']:.2f} |" if r["naive_decisions"] else "— |")
        for r in rows
    ]
    write_report(args.out, "bench_budget", rows, lines)


if __name__ == "__main__":
    main()
