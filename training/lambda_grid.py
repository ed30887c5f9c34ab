"""The paper's Fig. 5 on our simulator: the student's R against its loss weights.

    python training/lambda_grid.py --bags runs/train/student/bags --out runs/lambda-grid
    python training/lambda_grid.py --teacher models/teacher.ckpt --out runs/lambda-grid

Trains one student per (lambda_KD, lambda_PaC) of --grid offline from the same teacher
bags (`train_student.py --bags`: no fresh rollouts, the recipe of `make train`'s KD-only and
PaC-only ablations): a `make train` run's student bags, or with --teacher fresh rollouts of
that checkpoint recorded into OUT/bags first (sampled as train_student.py fills its buffer;
a rerun with the same teacher, count, seed and size reuses them). Each student is selected
on the validation episodes; then every `best.ckpt` is evaluated on the evaluation seeds.
Writes aus-eval's outputs (tables paired against the default weights, lambda_KD = 2
lambda_PaC; results and traces that `aus-eval --merge` reads), a table of validation and
test R per point and a plot of both against lambda_KD / lambda_PaC. AdamW is nearly
invariant to the scale of the loss, so the ratio is what the grid varies: lambda_KD stays
1 (it also weighs the shortlist's node cross-entropy) and lambda_PaC moves, with PaC-only
(lambda_KD = 0) at the other end.
"""

from __future__ import annotations

import csv
import hashlib
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from cli import (
    MIN_NODES,
    command_line,
    finished_training,
    items,
    parse_args,
    require_at_least,
    require_bags,
    require_checkpoint,
    run_script,
)

from aus_policy.agent import load_agent
from aus_policy.checkpoint import CheckpointError
from aus_policy.evaluate import Job, paired, run_jobs, standard_error, swarm_line, write_run
from aus_policy.ppo import ROLLOUT_BATCH, collect
from aus_policy.training_data import sample_specs
from aus_sim.episode import DEFAULT_HORIZON
from aus_sim.outputs import save_figure, write_atomically
from aus_sim.seeds import eval_seeds

TRAIN_STUDENT = Path(__file__).with_name("train_student.py")
CELLS = [(scenario, damage) for scenario in ("SA", "DA", "IA", "MA") for damage in (0.25, 0.5, 0.75)]
DEFAULT_POINT = (1.0, 0.5)  # train_student.py's --method student
RECORDING = "recording.json"  # in OUT/bags after --teacher's rollouts: what was recorded


@dataclass
class Args:
    bags: str = field(
        default="",
        metadata={"help": "the teacher's episodes (a student run's bags folder, e.g. runs/train/student/bags)"},
    )
    teacher: str = field(
        default="",
        metadata={
            "help": "instead of --bags: record --teacher-episodes rollouts of this checkpoint into OUT/bags first"
        },
    )
    teacher_episodes: int = field(
        default=176, metadata={"help": "rollouts to record with --teacher (176: as many as make train's student bags)"}
    )
    grid: str = field(
        default="1:0,1:0.25,1:0.5,1:1,1:2,0:0.5", metadata={"help": "comma-separated lambda_KD:lambda_PaC points"}
    )
    epochs: int = field(default=8, metadata={"help": "passes over the bags per point (as make train's ablations)"})
    validation_seeds: int = field(
        default=8, metadata={"help": "held-out topologies per cell for each point's model selection"}
    )
    eval_seeds: int = field(default=10, metadata={"help": "evaluation topologies per cell for the test R"})
    nodes: int = field(
        default=185, metadata={"help": "swarm size of the bags' episodes, the validation and the evaluation"}
    )
    seed: int = field(default=1, metadata={"help": "training seed of every point"})
    workers: int = field(
        default=2, metadata={"help": "points trained (and episodes evaluated) in parallel, one torch thread each"}
    )
    compile: bool = field(
        default=False, metadata={"help": "compile each student's encoder (train_student.py --compile): faster points"}
    )
    out: str = field(default="runs/lambda-grid", metadata={"help": "output folder"})

    def __post_init__(self):
        points = items(self.grid, "--grid")
        try:
            self.points = [tuple(float(v) for v in item.split(":")) for item in points]
        except ValueError:
            raise ValueError(f"--grid must be lambda_KD:lambda_PaC pairs such as 1:0.5, got {self.grid!r}") from None
        if not self.points or any(len(p) != 2 or min(p) < 0 or max(p) == 0 for p in self.points):
            raise ValueError(f"--grid: each point needs two non-negative weights, not both 0, got {self.grid!r}")
        if DEFAULT_POINT not in self.points:
            raise ValueError(
                f"--grid must contain the default weights {DEFAULT_POINT[0]:g}:{DEFAULT_POINT[1]:g} (the paired reference)"
            )
        require_at_least(self, 1, "epochs", "validation_seeds", "eval_seeds", "workers")
        require_at_least(self, 2, "teacher_episodes", why=" (InfoNCE needs negatives)")
        require_at_least(self, MIN_NODES, "nodes", why=" (the generator needs every type)")
        if bool(self.bags) == bool(self.teacher):
            raise ValueError(
                "give the teacher's episodes either as --bags DIR or as --teacher CKPT (recorded first), not both"
            )
        if self.bags:
            require_bags(self.bags, "--bags", " (make train writes them to runs/train/student/bags; or give --teacher)")
        if self.teacher:
            require_checkpoint(self.teacher, "--teacher")  # the header first: no weights read
            try:
                load_agent(self.teacher)
            except CheckpointError as error:
                raise ValueError(f"--teacher {self.teacher}: {error.reason}") from None
            self.bags = str(Path(self.out) / "bags")
            recorded = Path(self.bags) / RECORDING
            if (
                Path(self.bags).is_dir()
                and any(Path(self.bags).iterdir())
                and (not recorded.exists() or json.loads(recorded.read_text()) != self.recording())
            ):
                raise ValueError(
                    f"{self.bags} already holds other bags: remove it, choose another --out, or give them as --bags"
                )

    def recording(self) -> dict:
        """What identifies the rollouts --teacher records (a rerun with the same reuses them)."""
        digest = hashlib.sha256(Path(self.teacher).read_bytes()).hexdigest()
        return {"teacher_sha256": digest, "episodes": self.teacher_episodes, "seed": self.seed, "nodes": self.nodes}


def record_bags(args: Args) -> None:
    """--teacher-episodes rollouts of --teacher (sampled as train_student.py fills its buffer),
    one MCAP bag each in args.bags, unless an identical recording is already there."""
    bags, recorded = Path(args.bags), Path(args.bags) / RECORDING
    if recorded.exists():
        print(f"reusing the {args.teacher_episodes} teacher episodes in {bags}", flush=True)
        return
    teacher, checkpoint = load_agent(args.teacher)
    rng, generator = np.random.default_rng(args.seed), torch.Generator().manual_seed(args.seed)
    torch.set_num_threads(args.workers)
    started, R = time.monotonic(), []
    for start in range(0, args.teacher_episodes, ROLLOUT_BATCH):
        specs = sample_specs(rng, min(ROLLOUT_BATCH, args.teacher_episodes - start), args.nodes)
        for trajectory in collect(
            teacher, specs, generator, record=True, first_episode_id=start, policy_name=checkpoint.kind
        ):
            trajectory.log.write_into(bags)
            R.append(trajectory.R)
        print(f"recorded {len(R)}/{args.teacher_episodes} episodes of {args.teacher} (mean R {np.mean(R):.4f}), "
              f"{time.monotonic() - started:.0f} s", flush=True)  # fmt: skip
    write_atomically(recorded, json.dumps(args.recording(), indent=2))


def label(point: tuple[float, float]) -> str:
    return f"{point[0]:g}:{point[1]:g}"


def ratio(point: tuple[float, float]) -> float:
    """lambda_KD / lambda_PaC (inf for KD-only, 0 for PaC-only)."""
    return np.inf if point[1] == 0 else point[0] / point[1]


def train(point: tuple[float, float], args: Args, out: Path) -> Path:
    """One offline student (a train_student.py process, its output in train.log); its best.ckpt."""
    run = out / f"kd{point[0]:g}-pac{point[1]:g}"
    argv = [sys.executable, str(TRAIN_STUDENT), "--bags", args.bags, "--lambda-kd", f"{point[0]:g}", "--lambda-pac", f"{point[1]:g}",
            "--epochs", str(args.epochs), "--validation-seeds", str(args.validation_seeds), "--seed", str(args.seed), "--nodes", str(args.nodes),
            "--threads", "1", "--compile", str(args.compile).lower(), "--out", str(run)]  # fmt: skip
    if finished_training(run, argv[2:]):
        print(f"trained {label(point)} earlier: {run / 'best.ckpt'}", flush=True)
        return run
    run.mkdir(parents=True, exist_ok=True)
    print(f"training {label(point)}: progress in {run / 'train.log'}", flush=True)
    with open(run / "train.log", "w") as log:
        done = subprocess.run(argv, stdout=log, stderr=subprocess.STDOUT)
    if done.returncode != 0:
        raise SystemExit(f"error: the {label(point)} student failed (exit {done.returncode}); see {run / 'train.log'}")
    print(f"trained {label(point)}: {run / 'best.ckpt'}", flush=True)
    return run


def best_validation_R(run: Path) -> float:
    values = [float(row["validation_R"]) for row in csv.DictReader(open(run / "progress.csv")) if row["validation_R"]]
    return max(values)


def plot(path: Path, table: list[dict]) -> None:
    """Validation and test R against lambda_KD / lambda_PaC (log axis, the two ends drawn
    apart); the right panel leaves PaC-only out, to show the differences among the rest."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    finite = [row["ratio"] for row in table if 0 < row["ratio"] < np.inf]
    low, high = min(finite, default=1.0) / 4, max(finite, default=1.0) * 4
    x = np.array([low if row["ratio"] == 0 else high if row["ratio"] == np.inf else row["ratio"] for row in table])
    validation, test, error = (np.array([row[key] for row in table]) for key in ("validation_R", "test_R", "paired_se"))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), dpi=120)
    for ax, keep in zip(axes, (x > 0, x > low)):
        order = np.flatnonzero(keep)[np.argsort(x[keep])]
        ax.plot(x[order], validation[order], "o-", label="validation (model selection)")
        ax.errorbar(
            x[order],
            test[order],
            yerr=error[order],
            fmt="o-",
            capsize=3,
            label="evaluation seeds (± s.e. of the paired difference)",
        )
        ax.set_xscale("log")
        ticks = sorted(set(x[order]))
        ax.set_xticks(ticks, ["PaC-only" if t == low else "KD-only" if t == high else f"{t:g}" for t in ticks])
        ax.minorticks_off()
        ax.set(xlabel="lambda_KD / lambda_PaC", ylabel="mean R")
        ax.grid(alpha=0.3)
    axes[0].set_title("every point")
    axes[1].set_title("without PaC-only")
    axes[0].legend(loc="lower right")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def main(argv=None) -> list[dict]:
    args = parse_args(Args, __doc__.split("\n\n")[0], argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.teacher:
        record_bags(args)
    seeds = eval_seeds(args.eval_seeds)
    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        runs = dict(zip(args.points, pool.map(lambda point: train(point, args, out), args.points)))
    jobs = [
        Job(f"student:{run / 'best.ckpt'}", scenario, damage, seed, DEFAULT_HORIZON, args.nodes, label=label(point))
        for point, run in runs.items() for scenario, damage in CELLS for seed in seeds
    ]  # fmt: skip
    rows = run_jobs(jobs, args.workers)
    failed = [row for row in rows if row["error"]]
    if failed:
        raise SystemExit(f"error: {len(failed)} evaluation episodes failed, e.g. {failed[0]['error']}")
    context = [f"command: `{command_line(__file__, argv)}`",
               f"students trained offline from {args.bags}" + (f" ({args.teacher_episodes} episodes of {args.teacher})" if args.teacher else "")
               + f", {args.epochs} epochs, seed {args.seed}, each selected on "
               f"{args.validation_seeds} validation topologies per cell; policies are their lambda_KD:lambda_PaC",
               f"seeds: {seeds.start}..{seeds.stop - 1} ({args.eval_seeds} per cell)",
               swarm_line(args.nodes, DEFAULT_HORIZON), f"episodes: {len(rows)}"]  # fmt: skip
    write_run(out, rows, context, reference=label(DEFAULT_POINT))
    against_default = paired(rows, label(DEFAULT_POINT))
    table = []
    for point, run in runs.items():
        diffs = against_default.differences(label(point)) if point != DEFAULT_POINT else np.zeros(1)
        table.append({"point": label(point), "ratio": ratio(point), "validation_R": best_validation_R(run),
                      "test_R": float(np.mean([r["R"] for r in rows if r["policy"] == label(point)])),
                      "paired": float(diffs.mean()), "paired_se": standard_error(diffs)})  # fmt: skip
    table.sort(key=lambda row: row["ratio"])
    lines = [
        "| lambda_KD:lambda_PaC | lambda_KD / lambda_PaC | validation R (best) | test R | test R − default ± s.e. |",
        "|---|---:|---:|---:|---:|",
    ]
    for row in table:
        lines.append(
            f"| {row['point']} | {row['ratio']:g} | {row['validation_R']:.4f} | {row['test_R']:.4f} | {row['paired']:+.4f} ± {row['paired_se']:.4f} |"
        )
    write_atomically(out / "grid.md", "\n".join(lines) + "\n")
    plot(out / "lambda-grid.png", table)
    print("\n".join(lines))
    print(
        f"wrote {out / 'grid.md'}, {out / 'lambda-grid.png'} and aus-eval's outputs ({out / 'summary.md'}, results.csv, traces.csv, curves.png)"
    )
    return table


if __name__ == "__main__":
    run_script(main)
