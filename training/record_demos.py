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

With `--backend ray` the episodes are Ray tasks, on a new local instance of --workers CPUs
or on the running cluster at --address (aus-eval's engine, `aus_policy.evaluate.completed`:
a worker lost mid-episode costs only its rerun). Every worker writes its bags into --out
itself, so on a cluster --out must be a folder every node sees (a shared file system). The
bags are the local backend's, episode by episode.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from cli import (
    EXIT_INTERRUPTED,
    WORKERS_HELP,
    address_field,
    backend_field,
    bags_in,
    check_engine,
    check_no_bags,
    parse_args,
    play_episodes,
    require_at_least,
    run_script,
    swarm_sizes,
)

from aus_policy.episode_log import RecordJob, record_episode
from aus_policy.registry import POLICY_NAMES, make_policy
from aus_policy.training_data import sample_specs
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
    workers: int = field(default=2, metadata={"help": WORKERS_HELP})
    backend: str = backend_field()
    address: str = address_field()
    out: str = field(
        default="runs/train/demos",
        metadata={"help": "output folder: one bag per episode (with a Ray cluster, a folder every node sees)"},
    )

    def __post_init__(self):
        require_at_least(self, 1, "episodes", "workers")
        check_engine(self)
        self.sizes = swarm_sizes(self.nodes, "--nodes")
        try:
            parse_budget(self.budget)
        except ValueError as error:
            raise ValueError(f"--budget: {error}") from None
        try:
            make_policy(self.policy)
        except (ValueError, KeyError, OSError) as error:
            raise ValueError(f"--policy {self.policy}: {error}") from None


def main(argv=None) -> Path:
    args = parse_args(
        Args,
        __doc__.split("\n\n")[0],
        argv,
        epilog=f"Ctrl-C: the episodes in progress in worker processes finish (with --workers 1, the one in progress is "
        f"dropped), so every bag written is whole; exit status {EXIT_INTERRUPTED}.",
    )
    out = Path(args.out)
    check_no_bags(out)
    out.mkdir(parents=True, exist_ok=True)
    specs = sample_specs(np.random.default_rng(args.seed), args.episodes, args.sizes, budget=args.budget)
    jobs = [RecordJob(args.policy, args.seed, spec, k, out) for k, spec in enumerate(specs)]
    started = time.monotonic()
    try:
        results = play_episodes(jobs, record_episode, args.workers, args.backend, args.address or None)
    except KeyboardInterrupt:  # the episodes in progress have finished, some perhaps unreported: count the bags
        print(f"interrupted: {bags_in(out)} of {len(jobs)} episodes recorded -> {out} (each bag complete)")
        raise SystemExit(EXIT_INTERRUPTED) from None
    print(
        f"recorded {len(results)} {args.policy} episodes (mean R {np.mean(results):.4f}) in {time.monotonic() - started:.0f} s -> {out}"
    )
    return out


if __name__ == "__main__":
    run_script(main)
