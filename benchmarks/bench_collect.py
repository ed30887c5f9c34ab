"""PPO rollout collection benchmark (issue 20, part 2): the teacher's environment steps per second.

Baseline: `ppo.collect` in this process with one torch thread, 8 episodes in lockstep with
one forward pass per step for all of them: one lane of `make train`, which collected at 122
steps/s when issue 20 was filed (two lanes sharing the 2 cores). Against it, in the same run,
`collection.Collector` with 1 and 2 worker processes, each playing --envs episodes in
lockstep with one torch thread, eager and with the compiled encoder (`--compile` of
train_teacher.py). One call = one PPO iteration's collection (workers x envs episodes,
horizon 50 at 185 nodes), timed whole: the workers' forward passes, environments and
features, and the trip of the weights out and the trajectories back. Every configuration
plays the same episodes in a repeat (the first ones of the repeat's draw); the first call of
each configuration (process start, compilation) is not timed. Reported: steps/s of the
median call over --repeats, its slowest and fastest call, and the ratio of the medians to
the baseline's.

The learner, in a second table: one PPO update (`ppo.ppo_update`, 4 epochs of 50-state
minibatches, no early stop) on the baseline's 8 episodes of the first draw, one torch thread,
eager and with the compiled encoder (train_teacher.py --compile compiles the learner too);
--repeats updates of a copy of the teacher each, after one untimed update, the seconds of the
median one and its ratio to the eager median of the same run.

    python benchmarks/bench_collect.py --workers 1,2 --envs 8,16 --repeats 5 --out runs/bench
"""

from __future__ import annotations

import argparse
import copy
import os
import time

import numpy as np
import torch
from report import MODELS, add_out_argument, write_report

from aus_policy.agent import load_agent
from aus_policy.collection import Collector, compile_encoder
from aus_policy.ppo import PPOConfig, collect, ppo_update
from aus_policy.training_data import sample_specs

BASELINE_ENVS = 8  # today's train_teacher.py --envs
FILED_STEPS_PER_S = 122  # issue 20's figure for one lane of make train


def positive_list(text: str) -> list[int]:
    values = [int(v) for v in text.split(",")]
    if min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def steps(trajectories) -> int:
    return sum(len(t.actions) for t in trajectories)


def time_calls(play, draws: list[list]) -> list[float]:
    """steps/s of `play(specs)` on each draw, after one untimed call."""
    play(draws[0])
    rates = []
    for specs in draws:
        started = time.perf_counter()
        n = steps(play(specs))
        rates.append(n / (time.perf_counter() - started))
    return rates


def row(name: str, workers: int, envs: int, compiled: bool, rates: list[float], baseline: float | None) -> dict:
    median = float(np.median(rates))
    return dict(collector=name, workers=workers, envs_per_worker=envs, compiled=compiled, calls=len(rates),
                steps_per_s=median, slowest=float(min(rates)), fastest=float(max(rates)),
                vs_baseline=None if baseline is None else median / baseline,
                vs_filed=median / FILED_STEPS_PER_S)  # fmt: skip


def time_updates(agent, trajectories, repeats: int) -> list[float]:
    """Seconds of `repeats` PPO updates of a copy of `agent` on `trajectories`, after one untimed."""
    agent, config = copy.deepcopy(agent), PPOConfig(target_kl=None)
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-4, eps=1e-5)
    seconds = []
    for _ in range(repeats + 1):
        started = time.perf_counter()
        ppo_update(agent, optimizer, trajectories, config, np.random.default_rng(0))
        seconds.append(time.perf_counter() - started)
    return seconds[1:]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--teacher", default=str(MODELS / "teacher.ckpt"), help="the agent whose rollouts are timed")
    parser.add_argument("--nodes", type=int, default=185, help="swarm size (default: 185)")
    parser.add_argument("--workers", type=positive_list, default=[1, 2], help="worker counts (default: 1,2)")
    parser.add_argument("--envs", type=positive_list, default=[8, 16], help="episodes per worker (default: 8,16)")
    parser.add_argument("--compile", default="off,on", help="off, on or off,on (default: off,on)")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per configuration (default: 5)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the episode draws and the samples (default: 0)")
    add_out_argument(parser)
    args = parser.parse_args(argv)
    modes = args.compile.split(",")
    if args.repeats < 1 or args.nodes < 1 or not set(modes) <= {"off", "on"}:
        parser.error("--repeats and --nodes must be positive, --compile off, on or off,on")
    started, load_before = time.monotonic(), os.getloadavg()[0]
    agent, _ = load_agent(args.teacher)
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    largest = max(args.workers) * max(args.envs)
    draws = [sample_specs(rng, max(largest, BASELINE_ENVS), args.nodes) for _ in range(args.repeats)]

    def generator() -> torch.Generator:
        return torch.Generator().manual_seed(args.seed)

    rates = time_calls(lambda specs: collect(agent, specs[:BASELINE_ENVS], generator()), draws)
    rows = [row("ppo.collect (baseline)", 1, BASELINE_ENVS, False, rates, None)]
    baseline = rows[0]["steps_per_s"]
    print(f"baseline: {baseline:.0f} steps/s", flush=True)
    for compiled in (mode == "on" for mode in modes):
        for workers in args.workers:
            with Collector(workers, compile=compiled) as rollouts:
                for envs in args.envs:
                    n = workers * envs
                    rates = time_calls(lambda specs: rollouts.collect(agent, specs[:n], generator()), draws)
                    rows.append(row("Collector", workers, envs, compiled, rates, baseline))
                    print(f"{workers} worker(s) x {envs} episodes, compiled {compiled}: {rows[-1]['steps_per_s']:.0f} steps/s",
                          flush=True)  # fmt: skip
    trajectories = collect(agent, draws[0][:BASELINE_ENVS], generator())
    states = steps(trajectories)
    updates = []
    for compiled in (mode == "on" for mode in modes):
        seconds = time_updates(compile_encoder(copy.deepcopy(agent)) if compiled else agent, trajectories, args.repeats)
        median = float(np.median(seconds))
        eager = next((u["median_s"] for u in updates if not u["compiled"]), None if compiled else median)
        updates.append(dict(update="ppo_update (learner)", compiled=compiled, episodes=len(trajectories), states=states,
                            calls=len(seconds), median_s=median, fastest_s=min(seconds), slowest_s=max(seconds),
                            s_per_episode=median / len(trajectories), vs_eager=None if eager is None else eager / median))  # fmt: skip
        print(f"PPO update, compiled {compiled}: {median:.2f} s", flush=True)

    lines = [
        f"# PPO rollout collection, the teacher at {args.nodes} nodes (steps/s)",
        "",
        f"`python benchmarks/bench_collect.py --workers {','.join(map(str, args.workers))} --envs "
        f"{','.join(map(str, args.envs))} --compile {args.compile} --repeats {args.repeats} --nodes {args.nodes}`; "
        f"{torch.get_num_threads()} torch thread per process. The rules are in the script's docstring.",
        "",
        "| collector | workers | episodes per worker | compiled encoder | steps/s (median call) | slowest / fastest call "
        f"| vs baseline (same run) | vs the filed {FILED_STEPS_PER_S} steps/s |",
        "|---|---:|---:|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        ratio = "1.00x" if r["vs_baseline"] is None else f"{r['vs_baseline']:.2f}x"
        lines.append(f"| {r['collector']} | {r['workers']} | {r['envs_per_worker']} | {'yes' if r['compiled'] else 'no'} "
                     f"| {r['steps_per_s']:.0f} | {r['slowest']:.0f} / {r['fastest']:.0f} | {ratio} | {r['vs_filed']:.2f}x |")  # fmt: skip
    lines += [
        "",
        f"The learner: one PPO update on the baseline's {BASELINE_ENVS} episodes ({states} states), 4 epochs of 50-state "
        "minibatches, one torch thread.",
        "",
        "| update | compiled encoder | s (median update) | fastest / slowest | s per episode | speed-up vs eager (same run) |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for u in updates:
        speedup = "-" if u["vs_eager"] is None else f"{u['vs_eager']:.2f}x"
        lines.append(f"| {u['update']} | {'yes' if u['compiled'] else 'no'} | {u['median_s']:.2f} "
                     f"| {u['fastest_s']:.2f} / {u['slowest_s']:.2f} | {u['s_per_episode']:.2f} | {speedup} |")  # fmt: skip
    lines += ["", f"Run on {time.strftime('%Y-%m-%d')}, load average {load_before:.2f} before it (the 1-minute figure; "
              f"{os.cpu_count()} CPUs), {(time.monotonic() - started) / 60:.0f} min."]  # fmt: skip
    write_report(args.out, "bench-collect", rows + updates, lines)


if __name__ == "__main__":
    main()
