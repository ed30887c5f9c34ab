"""The whole MPGPD-RC pipeline, start to finish, with stated seeds (`make train`, `make train-smoke`).

    python training/pipeline.py --budget full --out runs/train
    python training/pipeline.py --budget smoke --out runs/train-smoke

0. demonstrations: GA's episodes on training topologies as MCAP bags (record_demos.py)
1. the teacher: behaviour cloning of those bags, then PPO (train_teacher.py)
2. the student: Algorithm 1, distilled offline from the teacher's MCAP episodes (train_student.py)
3. the learned baselines and ablations with the same code: CGPPO, EGCN, w/o MGE, w/o mask
   (train_teacher.py --method ..., cloning the same bags first), KD-only and PaC-only (train_student.py --bags: the
   student's own teacher bags, so the three students see the same episodes)
4. expert iteration: the rollout planner (Greedy's top-K scored by simulating the rest of
   the episode) distilled into the student, starting from stage 2's, then DAgger on the
   student's own states (expert_iteration.py; the teacher's MGE gives the PaC codes)
5. aus-eval of every learned checkpoint and every baseline on evaluation seeds, which no
   training run ever sees (--eval-seeds per scenario x damage cell)

--budget smoke runs every stage on a tiny budget (about 15 s on 2 cores) to check
the plumbing, not the quality. --only picks stages (e.g. --only teacher,student).
With --lanes 2 (the default, for this machine's two cores) the learned baselines train in
a second process next to the teacher, student and ablations, each stage on one torch
thread; their lines are printed with a "[baselines]" prefix and kept in
OUT/baselines.log. --lanes 1 runs one stage after another with --threads each.
Everything goes under --out; the last lines say where.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import expert_iteration
import record_demos
import train_student
import train_teacher
from cli import (
    EXIT_INTERRUPTED,
    address_field,
    check_engine,
    check_no_bags,
    engine_options,
    items,
    parse_args,
    require_at_least,
    run_script,
)

from aus_policy import evaluate
from aus_sim.outputs import save_figure

STAGES = ("demos", "teacher", "student", "baselines", "ablations", "expert", "eval")
BASELINES = ("cgppo", "egcn", "wo-mge", "wo-mask")
ABLATIONS = ("kd-only", "pac-only")
HEURISTICS = ("sr", "rn", "mdn", "greedy", "kcom", "ga", "rollout")
BAGS_OF = {
    "demos": "demos",
    "student": "student/bags",
    "expert": "expert/bags",
}  # the stages whose bags a rerun refuses to overwrite
LANE_STOP_S = 600  # how long a stopping second lane may take to finish its step (a teacher iteration with validation: about 2 min)

# Per budget: record_demos.py, train_teacher.py and train_student.py arguments, and aus-eval's.
BUDGETS = {
    "full": {
        "demos": ["--policy", "ga", "--episodes", "96"],
        "teacher": [
            "--episodes",
            "240",
            "--warm-start-epochs",
            "8",
            "--learning-rate",
            "1e-4",
            "--validate-every",
            "6",
            "--validation-seeds",
            "8",
        ],
        "student": ["--buffer-episodes", "64", "--epochs", "24", "--replace-every", "3", "--validation-seeds", "8"],
        "ablation": [
            "--epochs",
            "8",
            "--validation-seeds",
            "8",
        ],  # all the student's bags (about 3x its buffer) per epoch
        "expert": [
            "--candidates",
            "8",
            "--learning-rate",
            "1e-3",
            "--dagger-rounds",
            "1",
        ],  # what `make expert` runs from the shipped models
        "eval": ["--seeds", "10"],
    },
    "smoke": {
        "demos": ["--policy", "ga", "--episodes", "2", "--nodes", "40"],
        "teacher": [
            "--nodes",
            "40",
            "--episodes",
            "4",
            "--envs",
            "2",
            "--warm-start-epochs",
            "1",
            "--update-epochs",
            "1",
            "--validation-seeds",
            "0",
            "--dim",
            "16",
        ],
        "student": [
            "--nodes",
            "40",
            "--buffer-episodes",
            "4",
            "--epochs",
            "2",
            "--replace-every",
            "1",
            "--batch-episodes",
            "2",
            "--validation-seeds",
            "0",
        ],
        "ablation": ["--epochs", "1", "--batch-episodes", "2", "--validation-seeds", "0", "--nodes", "40"],
        "expert": [
            "--nodes",
            "40",
            "--episodes",
            "2",
            "--dagger-rounds",
            "1",
            "--dagger-episodes",
            "2",
            "--epochs",
            "1",
            "--dagger-epochs",
            "1",
            "--batch-episodes",
            "2",
            "--validation-seeds",
            "0",
            "--candidates",
            "2",
        ],
        "eval": [
            "--seeds",
            "1",
            "--nodes",
            "40",
            "--scenarios",
            "SA,MA",
            "--damage",
            "0.5",
            "--ga-population",
            "2",
            "--ga-generations",
            "1",
        ],
    },
}


@dataclass
class Args:
    budget: str = field(default="full", metadata={"help": f"training budget: {', '.join(BUDGETS)}"})
    seed: int = field(default=1, metadata={"help": "seed of every stage"})
    only: str = field(default=",".join(STAGES), metadata={"help": f"comma-separated stages: {', '.join(STAGES)}"})
    baselines: str = field(
        default=",".join(BASELINES),
        metadata={"help": f"the PPO-trained methods of the baselines stage, comma-separated: {', '.join(BASELINES)}"},
    )
    lanes: int = field(
        default=2,
        metadata={
            "help": "2: the learned baselines train in a second process next to the other stages, one torch thread per stage; 1: one stage after another"
        },
    )
    threads: int = field(
        default=2, metadata={"help": "torch threads per training stage with --lanes 1, and aus-eval's workers"}
    )
    backend: str = field(
        default="local",
        metadata={"help": "ray: the demonstrations, the labelled episodes of expert iteration, the evaluation and the PPO "
                          "stages' rollouts run as Ray tasks (the same episodes as local), on a new local instance or the "
                          "cluster at --address (then --out must be a folder every machine sees)"},
    )  # fmt: skip
    address: str = address_field()
    out: str = field(default="runs/train", metadata={"help": "output directory"})

    def __post_init__(self):
        if self.budget not in BUDGETS:
            raise ValueError(f"--budget must be one of {', '.join(BUDGETS)}, got {self.budget!r}")
        require_at_least(self, 1, "threads")
        check_engine(self)
        if self.lanes not in (1, 2):
            raise ValueError(f"--lanes must be 1 or 2, got {self.lanes}")
        unknown = set(self.stages) - set(STAGES)
        if unknown:
            raise ValueError(f"--only: unknown stages {', '.join(sorted(unknown))} (valid: {', '.join(STAGES)})")
        unknown = set(self.methods) - set(BASELINES)
        if unknown:
            raise ValueError(
                f"--baselines: unknown methods {', '.join(sorted(unknown))} (valid: {', '.join(BASELINES)})"
            )

    @property
    def stages(self) -> list[str]:
        return items(self.only, "--only")

    @property
    def methods(self) -> list[str]:
        """The baselines stage's methods."""
        return items(self.baselines, "--baselines")


def as_typed(path: str) -> Path:
    """`path` as a user would type it: relative to the working directory when inside it
    (.venv/bin/python, training/pipeline.py from the repository)."""
    path = Path(path)
    return path.relative_to(Path.cwd()) if path.is_absolute() and path.is_relative_to(Path.cwd()) else path


def how_to_go_on(args: Args, stage: str) -> str:
    """The command that runs the pipeline again from `stage` (an --only name) on, after
    removing the bags of those stages that it would otherwise refuse to overwrite."""
    left = [s for s in args.stages if STAGES.index(s) >= STAGES.index(stage)]
    baselines = "" if args.methods == list(BASELINES) else f" --baselines {args.baselines}"
    command = (f"{as_typed(sys.executable)} {as_typed(__file__)} --budget {args.budget} --seed {args.seed} --lanes {args.lanes} "
               f"--threads {args.threads}{baselines}{''.join(' ' + o for o in engine_options(args))} --only {','.join(left)} --out {args.out}")  # fmt: skip
    stale = [str(Path(args.out) / BAGS_OF[s]) for s in left if s in BAGS_OF and (Path(args.out) / BAGS_OF[s]).exists()]
    return (f"rm -r {' '.join(stale)} && " if stale else "") + command


def plot_learning_curves(out: Path, path: Path, window: int = 24) -> Path:
    """R per training episode (moving average over `window`) and validation R, for the full
    method's teacher and every PPO baseline that was trained."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax_train, ax_val) = plt.subplots(1, 2, figsize=(12, 4.5))
    for method in ("teacher", *BASELINES):
        episodes, progress = out / method / "episodes.csv", out / method / "progress.csv"
        if not episodes.is_file():
            continue
        label = "MPGPD-RC teacher" if method == "teacher" else method
        R = np.array([float(r["R"]) for r in csv.DictReader(open(episodes))])
        if len(R) >= window:
            ax_train.plot(np.arange(window, len(R) + 1), np.convolve(R, np.ones(window) / window, "valid"), label=label)
        rows = [r for r in csv.DictReader(open(progress)) if r["validation_R"]]
        ax_val.plot([int(r["episodes"]) for r in rows], [float(r["validation_R"]) for r in rows], "o-", label=label)
    ax_train.set(
        title=f"training episodes (sampled actions), moving mean of {window}", xlabel="PPO episode", ylabel="R"
    )
    ax_val.set(title="validation (most likely actions, held-out topologies)", xlabel="PPO episode", ylabel="mean R")
    for ax in (ax_train, ax_val):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)
    return path


class Lane:
    """One stage in a second pipeline process (one torch thread), its output lines echoed
    with the stage's name as a prefix and kept in a log file."""

    def __init__(self, args: Args, stage: str, log: Path):
        command = [sys.executable, __file__, "--budget", args.budget, "--seed", str(args.seed), "--lanes", "1", "--threads", "1",
                   "--baselines", args.baselines, *engine_options(args), "--only", stage, "--out", args.out]  # fmt: skip
        self.name, self.log = stage, log
        log.parent.mkdir(parents=True, exist_ok=True)
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.echo = threading.Thread(target=self._echo, daemon=True)
        self.echo.start()
        print(f"=== {stage}: in a second process, log {log}", flush=True)

    def _echo(self) -> None:
        with open(self.log, "w") as log:
            for line in self.process.stdout:
                log.write(line)
                log.flush()
                print(f"[{self.name}] {line}", end="", flush=True)

    def wait(self) -> None:
        code = self.process.wait()
        self.echo.join()
        if code == EXIT_INTERRUPTED:
            print(f"=== {self.name}: interrupted; its output is in {self.log}", flush=True)
            raise SystemExit(EXIT_INTERRUPTED)
        if code != 0:
            raise SystemExit(f"error: the {self.name} lane failed (exit {code}); its output is in {self.log}")

    def stop(self) -> None:
        """Ask the lane to stop (SIGTERM: its stage finishes the step in progress and writes
        its checkpoints, see cli.GracefulStop); kill it if it has not after LANE_STOP_S."""
        if self.process.poll() is not None:
            return
        print(f"=== {self.name}: stopping the second process after its current step (log {self.log})", flush=True)
        self.process.terminate()
        try:
            self.process.wait(timeout=LANE_STOP_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


def main(argv=None) -> Path:
    args = parse_args(Args, __doc__.split("\n\n")[0], argv, epilog="Ctrl-C or SIGTERM: the stage in progress (and the second "
                      "process's) finishes its step and writes its checkpoints, and the pipeline stops there, exit status "
                      f"{EXIT_INTERRUPTED}; --only runs the stages left.")  # fmt: skip
    out, budget = Path(args.out), BUDGETS[args.budget]
    second_lane = (
        args.lanes == 2 and "baselines" in args.stages and {"teacher", "student", "ablations"} & set(args.stages)
    )
    threads = 1 if args.lanes == 2 else args.threads
    seed = ["--seed", str(args.seed), "--threads", str(threads)]  # every training stage's
    engine = engine_options(args)  # the stages that play episodes on aus-eval's engine
    started = time.monotonic()

    def stage(name: str, run, argv: list[str], only: str | None = None) -> None:
        """Run one stage's main (`only`: its --only name, default `name`); an interrupted
        stage (Ctrl-C, SIGTERM) ends the pipeline there."""
        print(f"\n=== {name}: {' '.join(argv)}", flush=True)
        begin = time.monotonic()
        try:
            status = run(argv)
        except SystemExit as exit_:
            status = exit_.code
            if status != EXIT_INTERRUPTED:
                raise
        if status == EXIT_INTERRUPTED:
            print(f"=== {name} interrupted after {time.monotonic() - begin:.0f} s: the pipeline stops here; what it wrote is under {out}. "
                  f"To go on from this stage: {how_to_go_on(args, only or name)}", flush=True)  # fmt: skip
            raise SystemExit(EXIT_INTERRUPTED)
        print(f"=== {name} done in {time.monotonic() - begin:.0f} s", flush=True)

    teacher_ckpt, student_dir, demos = out / "teacher" / "best.ckpt", out / "student", out / "demos"
    for name, bags in (("demos", demos), ("student", student_dir / "bags"), ("expert", out / "expert" / "bags")):
        if name in args.stages:
            check_no_bags(bags, "--out (or run the other stages with --only)")
    if "demos" in args.stages:
        stage(
            "demonstrations",
            record_demos.main,
            [*budget["demos"], "--seed", str(args.seed), "--workers", str(args.threads), *engine, "--out", str(demos)],
            "demos",
        )
    ppo = [
        *budget["teacher"],
        *seed,
        *engine,
        "--warm-start-bags",
        str(demos),
    ]  # one rollout worker: the local run's episodes
    lane = Lane(args, "baselines", out / "baselines.log") if second_lane else None
    try:
        if "teacher" in args.stages:
            stage("teacher", train_teacher.main, [*ppo, "--method", "teacher", "--out", str(out / "teacher")])
        if "student" in args.stages:
            stage(
                "student",
                train_student.main,
                [*budget["student"], *seed, "--teacher", str(teacher_ckpt), "--out", str(student_dir)],
            )
        if "baselines" in args.stages and lane is None:
            for method in args.methods:
                stage(method, train_teacher.main, [*ppo, "--method", method, "--out", str(out / method)], "baselines")
        if "ablations" in args.stages:
            for method in ABLATIONS:
                stage(method, train_student.main, [*budget["ablation"], *seed, "--method", method, "--bags", str(student_dir / "bags"),
                                                   "--out", str(out / method)], "ablations")  # fmt: skip
        if "expert" in args.stages:
            stage("expert iteration", expert_iteration.main, [*budget["expert"], *seed, "--workers", str(args.threads), *engine, "--encoder", str(teacher_ckpt),
                                                              "--init", str(student_dir / "best.ckpt"), "--out", str(out / "expert")], "expert")  # fmt: skip
        if lane is not None:
            lane.wait()
    finally:
        if lane is not None:
            lane.stop()
    if "eval" in args.stages:
        learned = [f"student:{out / 'expert' / 'student.ckpt'}"] + [
            f"{kind}:{out / kind / 'best.ckpt'}" for kind in ("student", "teacher", *BASELINES, *ABLATIONS)
        ]
        learned = [name for name in learned if Path(name.partition(":")[2]).is_file()]
        policies = ",".join([*learned, *HEURISTICS])
        reference = (
            ["--reference", learned[0]] if learned and learned[0].startswith("student:") else []
        )  # paired against the deployed policy
        stage("evaluation", evaluate.main, [*budget["eval"], "--workers", str(args.threads), *engine, "--policies", policies, *reference,
                                            "--overwrite", "--out", str(out / "eval")], "eval")  # a rerun (--only eval) replaces it  # fmt: skip
    if {"teacher", "eval"} & set(args.stages) and (out / "teacher" / "episodes.csv").is_file():  # not in a second lane
        print(f"learning curves: {plot_learning_curves(out, out / 'learning-curves.png')}")
    print(
        f"\npipeline ({args.budget}, {','.join(args.stages)}) done in {time.monotonic() - started:.0f} s. Outputs under {out} so far:"
    )
    for path in sorted(out.glob("*/best.ckpt")) + sorted(out.glob("eval/summary.md")):
        print(f"  {path}")
    return out


if __name__ == "__main__":
    run_script(main)
