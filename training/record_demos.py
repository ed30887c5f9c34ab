"""Record a policy's episodes as MCAP bags: demonstrations for behaviour cloning.

    python training/record_demos.py --policy ga --episodes 96 --out runs/train/demos

Plays --episodes training episodes (topologies from the training seeds, scenario and
damage uniform, drawn with --seed exactly as train_teacher.py draws its own; with several
--nodes each episode's size uniformly among them) with any aus-eval policy and --budget
actions per step, in --workers processes, and writes each as a bag in the live encoding
(graphs, actions, failures, metrics, summary; no /aus/teacher). `train_teacher.py
--warm-start-bags DIR` clones them; `train_student.py --bags DIR` clones every choice of
their action lists (Greedy-B at several sizes: `--policy greedy --nodes 185,500,1000,2000
--budget auto`). GA plans every episode given its attack, so its bags
are a planner's choices for an online policy to imitate; planning once here lets every
PPO method of the pipeline start from the same demonstrations.
"""

from __future__ import annotations

import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from cli import EXIT_INTERRUPTED, check_no_bags, parse_args, require_at_least, run_script, swarm_sizes

from aus_policy.episode_log import play_episode
from aus_policy.ppo import sample_specs
from aus_policy.registry import POLICY_NAMES, make_policy
from aus_sim.budget import HELP as BUDGET_HELP
from aus_sim.budget import parse_budget


@dataclass
class Args:
    policy: str = field(
        default="ga", metadata={"help": f"the policy recorded: {', '.join(POLICY_NAMES)} (or kind:PATH)"}
    )
    episodes: int = field(default=96, metadata={"help": "episodes to record"})
    nodes: str = field(
        default="185", metadata={"help": "swarm size, or several comma-separated (each episode's drawn uniformly)"}
    )
    budget: str = field(default="1", metadata={"help": BUDGET_HELP})
    seed: int = field(default=1, metadata={"help": "seeds the episode draw and the policy"})
    workers: int = field(default=2, metadata={"help": "parallel processes"})
    out: str = field(default="runs/train/demos", metadata={"help": "output folder: one bag per episode"})

    def __post_init__(self):
        require_at_least(self, 1, "episodes", "workers")
        self.sizes = swarm_sizes(self.nodes, "--nodes")
        try:
            parse_budget(self.budget)
        except ValueError as error:
            raise ValueError(f"--budget: {error}") from None
        try:
            make_policy(self.policy)
        except (ValueError, KeyError, OSError) as error:
            raise ValueError(f"--policy {self.policy}: {error}") from None


def record(job: tuple[str, int, object, int, Path]) -> tuple[int, float]:
    policy_name, seed, spec, k, out = job
    log = play_episode(make_policy(policy_name, seed=seed), spec, k)
    log.write_into(out)
    return k, log.run.result().R


def main(argv=None) -> Path:
    args = parse_args(
        Args,
        __doc__.split("\n\n")[0],
        argv,
        epilog=f"Ctrl-C: the episodes in progress finish, so every bag written is whole; exit status {EXIT_INTERRUPTED}.",
    )
    out = Path(args.out)
    check_no_bags(out)
    out.mkdir(parents=True, exist_ok=True)
    specs = sample_specs(np.random.default_rng(args.seed), args.episodes, args.sizes, budget=args.budget)
    jobs = [(args.policy, args.seed, spec, k, out) for k, spec in enumerate(specs)]
    started, results = time.monotonic(), []
    pool = ProcessPoolExecutor(args.workers, initializer=leave_ctrl_c_to_the_parent)
    futures = [pool.submit(record, job) for job in jobs]
    try:
        for future in as_completed(futures):
            results.append(future.result()[1])
            if len(results) % 8 == 0 or len(results) == len(jobs):
                print(
                    f"{len(results)}/{len(jobs)} episodes  mean R {np.mean(results):.4f}  {time.monotonic() - started:.0f} s",
                    flush=True,
                )
    except KeyboardInterrupt:
        print("record_demos.py: interrupted: finishing the episodes in progress", file=sys.stderr, flush=True)
        pool.shutdown(cancel_futures=True)
        recorded = sum(1 for f in futures if not f.cancelled() and f.exception() is None)
        print(f"interrupted: {recorded} of {len(jobs)} episodes recorded -> {out} (each bag complete)")
        raise SystemExit(EXIT_INTERRUPTED) from None
    pool.shutdown()
    print(
        f"recorded {len(results)} {args.policy} episodes (mean R {np.mean(results):.4f}) in {time.monotonic() - started:.0f} s -> {out}"
    )
    return out


def leave_ctrl_c_to_the_parent() -> None:
    """In a worker: ignore SIGINT, so that Ctrl-C lets the episode in progress finish its bag."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


if __name__ == "__main__":
    run_script(main)
