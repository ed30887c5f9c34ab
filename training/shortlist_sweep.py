"""Choose the student's shortlist size on held-out validation topologies.

    python training/shortlist_sweep.py --student models/student.ckpt --sizes 8,16,24,32,48,0

Decodes one shortlist student with each of --sizes (0: every failed node with a candidate,
the joint decision with the same weights) on every scenario x damage cell of
--validation-seeds held-out topologies per cell (seeds 990,000 and up: never drawn for
training, disjoint from aus-eval's), and writes aus-eval's outputs to --out (summary.md:
R per cell, paired differences against decoding with every node, decision time). The
recommendation is the smallest size whose mean R is within --tolerance of every-node
decoding; `AgentConfig.shortlist` (24) was chosen this way (`docs/results/shortlist-sweep.md`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from cli import MIN_NODES, command_line, items, parse_args, require_at_least, require_checkpoint, run_script

from aus_policy.evaluate import Job, run_jobs, swarm_line, write_run
from aus_policy.registry import make_policy
from aus_policy.training_data import validation_specs
from aus_sim.seeds import VALIDATION_SEEDS

EVERY_NODE = 0


@dataclass
class Args:
    student: str = field(default="models/student.ckpt", metadata={"help": "a shortlist student's checkpoint"})
    sizes: str = field(
        default="8,16,24,32,48,0", metadata={"help": "comma-separated shortlist sizes; 0 decodes with every node"}
    )
    validation_seeds: int = field(default=8, metadata={"help": "held-out topologies per scenario x damage cell"})
    nodes: int = field(default=185, metadata={"help": "swarm size"})
    tolerance: float = field(
        default=0.001,
        metadata={"help": "largest loss of mean R against every-node decoding the recommendation accepts"},
    )
    workers: int = field(default=2, metadata={"help": "parallel processes"})
    out: str = field(default="runs/shortlist-sweep", metadata={"help": "output folder"})

    def __post_init__(self):
        sizes = items(self.sizes, "--sizes")
        try:
            self.size_list = sorted({int(s) for s in sizes} | {EVERY_NODE})
        except ValueError:
            raise ValueError(f"--sizes must be comma-separated integers, got {self.sizes!r}") from None
        if min(self.size_list) < 0:
            raise ValueError(f"--sizes must be 0 (every node) or positive, got {self.sizes!r}")
        require_at_least(self, 1, "validation_seeds", "workers")
        require_at_least(self, MIN_NODES, "nodes", why=" (the generator needs every type)")
        if self.validation_seeds > len(VALIDATION_SEEDS):
            raise ValueError(f"--validation-seeds must be at most {len(VALIDATION_SEEDS)}, got {self.validation_seeds}")
        if self.tolerance < 0:
            raise ValueError(f"--tolerance must be non-negative, got {self.tolerance}")
        require_checkpoint(self.student, "--student", "student")  # the header first: no weights read
        try:
            make_policy(f"student:{self.student}", shortlist=1)
        except (ValueError, OSError) as error:
            raise ValueError(f"--student {self.student}: {error}") from None


def label(size: int) -> str:
    return "every node" if size == EVERY_NODE else f"shortlist {size}"


def main(argv=None) -> dict[int, float]:
    args = parse_args(Args, __doc__.split("\n\n")[0], argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    policy, specs = (
        f"student:{args.student}",
        validation_specs(args.nodes, args.validation_seeds),
    )  # training's validation episodes
    jobs = [
        Job(policy, spec.scenario, spec.damage, spec.seed, spec.horizon, args.nodes, options={"shortlist": size or 10**9}, label=label(size))
        for size in args.size_list for spec in specs
    ]  # fmt: skip
    rows = run_jobs(jobs, args.workers)
    failed = [row for row in rows if row["error"]]
    if failed:
        raise SystemExit(f"error: {len(failed)} episodes failed, e.g. {failed[0]['error']}")
    seeds = VALIDATION_SEEDS[: args.validation_seeds]
    context = [f"command: `{command_line(__file__, argv)}`",
               f"`{policy}` decoded with each shortlist size", f"validation topologies {seeds.start}..{seeds.stop - 1}",
               swarm_line(args.nodes, specs[0].horizon), f"episodes: {len(rows)}"]  # fmt: skip
    print(write_run(out, rows, context, reference=label(EVERY_NODE))[0])
    mean_R = {
        size: float(np.mean([row["R"] for row in rows if row["policy"] == label(size)])) for size in args.size_list
    }
    for size, R in mean_R.items():
        print(f"{label(size):>13}: mean R {R:.4f} ({R - mean_R[EVERY_NODE]:+.4f} against every node)")
    close_enough = [
        size for size in args.size_list if size != EVERY_NODE and mean_R[size] >= mean_R[EVERY_NODE] - args.tolerance
    ]
    chosen = min(close_enough, default=EVERY_NODE)
    print(
        f"recommended: {label(chosen)} (the smallest within {args.tolerance} of every node). Tables: {out / 'summary.md'}"
    )
    return mean_R


if __name__ == "__main__":
    run_script(main)
