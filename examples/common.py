"""What the examples share: their command-line budget options, the fixed evaluation episodes
and the comparison with RN and Greedy.

A learned policy is evaluated in the env on exactly aus-eval's episodes: reset options
topology_seed = episode_seed = the evaluation seed (`aus_sim.seeds.eval_seeds`, disjoint
from the training seeds), so its R is paired seed by seed with RN's and Greedy's from the
registry (`aus_policy.evaluate.run_episode`, what `aus-eval` runs). Deterministic: the
greedy (argmax) choice of the policy.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from itertools import product

import numpy as np

from aus_policy.evaluate import Job, cell_label, run_episode
from aus_sim.attacks import SCENARIOS
from aus_sim.env import EPISODE_INFO_KEY, SwarmRecoveryEnv
from aus_sim.seeds import eval_seeds

BASELINES = ("rn", "greedy")
DAMAGES = (0.25, 0.5, 0.75)


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """--seed, the evaluation episodes and the candidate list size, for every example."""
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the training run (torch, the env's draws) (default: 0)"
    )
    parser.add_argument(
        "--eval-seeds", type=int, default=3, help="evaluation topologies per cell, seeds 1,000,000 on (default: 3)"
    )
    parser.add_argument(
        "--eval-scenarios", default=",".join(SCENARIOS), help="evaluation attack modes (default: SA,DA,IA,MA)"
    )
    parser.add_argument(
        "--eval-damages", default=",".join(map(str, DAMAGES)), help="evaluation damage ratios (default: 0.25,0.5,0.75)"
    )
    parser.add_argument("--candidates", type=int, default=64, help="K, the env's candidate actions (default: 64)")


def eval_episodes(args: argparse.Namespace) -> list[tuple[str, float, int]]:
    """(scenario, damage, seed) of every evaluation episode."""
    scenarios = [s.strip().upper() for s in args.eval_scenarios.split(",") if s.strip()]
    damages = [float(d) for d in args.eval_damages.split(",") if d.strip()]
    return list(product(scenarios, damages, eval_seeds(args.eval_seeds)))


def play(env: SwarmRecoveryEnv, choose: Callable, episodes) -> list[dict]:
    """R of `choose(env, obs) -> action` on each evaluation episode, in the env."""
    rows = []
    for scenario, damage, seed in episodes:
        obs, _ = env.reset(
            options={"scenario": scenario, "damage": damage, "topology_seed": seed, "episode_seed": seed}
        )
        done = False
        while not done:
            obs, _, done, _, info = env.step(choose(env, obs))
        summary = info[EPISODE_INFO_KEY]
        rows.append(
            {"scenario": scenario, "damage": damage, "seed": seed, "R": summary["R"], "restored": summary["restored"]}
        )
    return rows


def baselines(env: SwarmRecoveryEnv, episodes) -> dict[str, list[dict]]:
    """RN's and Greedy's rows on the evaluation episodes (as aus-eval runs them, on the env's swarm size and horizon)."""
    out = {}
    for name in BASELINES:
        rows = [
            run_episode(Job(name, scenario, damage, seed, env.horizon, env.n_nodes))
            for scenario, damage, seed in episodes
        ]
        failed = [row["error"] for row in rows if row["error"]]
        if failed:
            raise RuntimeError(f"{name}: {failed[0]}")
        out[name] = rows
    return out


def report(results: dict[str, list[dict]]) -> str:
    """A table of mean R per cell and overall, with the restoration rate, for every policy."""
    cells = list(dict.fromkeys((r["scenario"], r["damage"]) for r in next(iter(results.values()))))
    head = ["policy", *(cell_label(*c) for c in cells), "mean R", "restored"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, rows in results.items():
        per_cell = [np.mean([r["R"] for r in rows if (r["scenario"], r["damage"]) == c]) for c in cells]
        restored = np.mean([bool(r["restored"]) for r in rows])
        values = [f"{v:.3f}" for v in per_cell] + [f"{np.mean([r['R'] for r in rows]):.3f}", f"{restored:.0%}"]
        lines.append("| " + " | ".join([name, *values]) + " |")
    return "\n".join(lines)


def evaluate_and_report(
    name: str, env: SwarmRecoveryEnv, choose: Callable, args: argparse.Namespace, started: float
) -> dict[str, list[dict]]:
    """Evaluate the learned policy and the baselines on the same episodes; print the table."""
    episodes = eval_episodes(args)
    print(f"evaluating on {len(episodes)} episodes (seeds from {episodes[0][2]}) ...", flush=True)
    results = {name: play(env, choose, episodes), **baselines(env, episodes)}
    print(report(results))
    print(f"total time {time.perf_counter() - started:.0f} s", flush=True)
    return results
