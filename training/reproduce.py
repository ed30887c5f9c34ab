"""`make reproduce`: the paper's experiments (SPEC 4) on our simulator, as one report.

    python training/reproduce.py --budget full --out runs/reproduce              # make reproduce
    python training/reproduce.py --budget quick --out runs/reproduce-quick       # make reproduce-quick

Every experiment runs from the shipped checkpoints (models/) on evaluation seeds, except the
learning curves, which train what they plot. Each writes a folder of --out and, once it has
finished, its wall time to OUT/stages.json: a rerun skips the finished ones, so an
interrupted run goes on where it stopped (--redo reruns some); within fig5 and fig6 it keeps
the trainings that finished with the same options.

  table2  aus-eval: the paper's 8 methods, Greedy, the teacher (w/o MPA) and the ablations of
          Table 3, 12 scenario x damage cells x --seeds; then, in every cell where some
          policy's standard error exceeds 0.02, more seeds (up to the budget's cap)
  fig4    aus-eval: 40/50/60 % damage x 4 attack modes x 50 topologies, the shipped models
          (the paper retrains every method per topology: the report says so beside the figure)
  fig5    lambda_grid.py: a 4 x 4 lambda_KD x lambda_PaC grid plus KD-only and PaC-only,
          students trained offline from one set of the shipped teacher's bags
  fig6    learning curves on one x-axis of episodes: GA demonstrations, then the teacher by
          behaviour cloning and PPO (w/o MPA), and CGPPO the same way, side by side on one
          thread each; the full method is the teacher's run up to its snapshot, then the
          student distilled from it (Algorithm 1, the teacher still learning on the student's
          fresh rollouts) up to the same number of episodes, started once the snapshot exists;
          then each curve's last model on the evaluation seeds at 50 % damage, paired
  table4  seconds per episode of the three, each measured alone on one thread

Then training/reproduction_report.py writes --report (docs/reproduction.md) and its figures
from OUT; `python training/reproduction_report.py --run OUT` renders it again without running.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import reproduction_report
from cli import command_line, finished_training, items, parse_args, require_at_least, run_script

from aus_policy import evaluate
from aus_policy.evaluate import read_run, standard_error
from aus_sim.outputs import write_atomically

TRAINING = Path(__file__).parent
STAGES = ("table2", "fig4", "fig5", "fig6", "table4")
CELLS = [(scenario, damage) for scenario in ("SA", "DA", "IA", "MA") for damage in (0.25, 0.5, 0.75)]
NOISY_SE = 0.02  # a cell gets more seeds while some policy's standard error of R exceeds this


@dataclass(frozen=True)
class Budget:
    """What each experiment spends; `quick` runs the same code on a tiny one."""

    nodes: int = 185
    seeds: int = 30  # Table 2 / 3 seeds per cell
    max_seeds: int = 100  # ... up to this many in a noisy cell
    robustness_seeds: int = 50  # Fig 4 topologies per cell
    robustness_damage: str = "0.4,0.5,0.6"
    scenarios: str = "SA,DA,IA,MA"
    damage: str = "0.25,0.5,0.75"
    ga: tuple[str, ...] = ()  # aus-eval's GA options
    grid_kd: str = "0.5,1,2,4"
    grid_pac: str = "0.25,0.5,1,2"
    grid_epochs: int = 8
    grid_teacher_episodes: int = 176
    grid_validation_seeds: int = 8
    grid_eval_seeds: int = 30
    demos: int = 96  # GA demonstrations before the curves' PPO
    warm_start_epochs: int = 8
    curve_episodes: int = 2000
    snapshot_at: int = 1000  # the full method's teacher part: its student starts here
    envs: int = 8
    validate_every: int = 5  # PPO iterations (the student: every epoch)
    curve_validation_seeds: int = 4
    student_buffer: int = 64
    timing_episodes: int = 40  # PPO episodes timed (the first iteration's left out)
    extra: tuple[str, ...] = ()  # options of every training script (a smaller network for quick)
    compile: bool = True  # the training scripts' --compile: about 1.5 x faster updates after ~40 s of compiling


BUDGETS = {
    "full": Budget(),
    "quick": Budget(
        nodes=40,
        seeds=1,
        max_seeds=2,
        robustness_seeds=2,
        robustness_damage="0.4,0.6",
        scenarios="SA,MA",
        damage="0.5",
        ga=("--ga-population", "2", "--ga-generations", "1"),
        grid_kd="1",
        grid_pac="0.5",
        grid_epochs=1,
        grid_teacher_episodes=4,
        grid_validation_seeds=1,
        grid_eval_seeds=1,
        demos=2,
        warm_start_epochs=1,
        curve_episodes=8,
        snapshot_at=4,
        envs=2,
        validate_every=1,
        curve_validation_seeds=1,
        student_buffer=2,
        timing_episodes=4,
        extra=("--dim", "16"),
        compile=False,
    ),
}

# The policies of Table 2 (the paper's 8 methods, then Greedy and the teacher) and Table 3's
# ablations, as aus-eval names them; the learned ones from models/.
PAPER_METHODS = ("sr", "rn", "mdn", "kcom", "ga", "cgppo", "egcn", "student")
ABLATIONS = ("wo-mge", "kd-only", "pac-only", "wo-mask")
LEARNED = ("student", "teacher", "cgppo", "egcn", *ABLATIONS)
TABLE2 = (*PAPER_METHODS, "greedy", "teacher", *ABLATIONS)
FIG4 = (*PAPER_METHODS, "greedy", "teacher")


@dataclass
class Args:
    budget: str = field(default="full", metadata={"help": f"experiment sizes: {', '.join(BUDGETS)}"})
    only: str = field(default=",".join(STAGES), metadata={"help": f"comma-separated experiments: {', '.join(STAGES)}"})
    redo: str = field(default="", metadata={"help": "comma-separated experiments to rerun even if finished"})
    models: str = field(default="models", metadata={"help": "folder of the shipped checkpoints"})
    workers: int = field(default=2, metadata={"help": "parallel processes (this machine: 2 cores)"})
    seed: int = field(default=1, metadata={"help": "training seed of the curves and the grid"})
    out: str = field(default="runs/reproduce", metadata={"help": "output folder of the runs"})
    report: str = field(default="docs/reproduction.md", metadata={"help": "the report written at the end ('': none)"})

    def __post_init__(self):
        if self.budget not in BUDGETS:
            raise ValueError(f"--budget must be one of {', '.join(BUDGETS)}, got {self.budget!r}")
        require_at_least(self, 1, "workers")
        if self.report:
            reproduction_report.check_report(self.report)
        for option in ("only", "redo"):
            unknown = set(items(getattr(self, option), f"--{option}") if getattr(self, option) else []) - set(STAGES)
            if unknown:
                raise ValueError(
                    f"--{option}: unknown experiments {', '.join(sorted(unknown))} (valid: {', '.join(STAGES)})"
                )
        needs = {"table2": LEARNED, "fig4": [p for p in FIG4 if p in LEARNED], "fig5": ["teacher"]}
        needed = dict.fromkeys(name for stage in items(self.only, "--only") for name in needs.get(stage, ()))
        missing = [name for name in needed if not (Path(self.models) / f"{name}.ckpt").is_file()]
        if missing:
            raise ValueError(
                f"--models {self.models}: no {', '.join(f'{m}.ckpt' for m in missing)} (make ablations trains the ablations)"
            )


def learned(names, models: Path) -> list[str]:
    """aus-eval policy names: a learned method as KIND:models/KIND.ckpt (aus-eval labels it KIND)."""
    return [f"{name}:{models / name}.ckpt" if name in LEARNED else name for name in names]


def run_script_logged(script: str, argv: list[str], log: Path) -> subprocess.Popen:
    """A training script in its own process, its output into `log`."""
    log.parent.mkdir(parents=True, exist_ok=True)
    print(f"  {script} {' '.join(argv)}  (log {log})", flush=True)
    return subprocess.Popen(
        [sys.executable, str(TRAINING / script), *argv], stdout=open(log, "w"), stderr=subprocess.STDOUT
    )


def train_unless_finished(script: str, argv: list[str], log: Path) -> subprocess.Popen | None:
    """run_script_logged, unless its --out holds a finished training of these options (a rerun
    after an interruption keeps it): then None. Any other run there (interrupted, or of other
    options) is moved aside to NAME.unfinished (replacing an older one), since the scripts
    never write over bags."""
    run = Path(argv[argv.index("--out") + 1])
    if finished_training(run, argv):
        print(f"  {script}: finished earlier with these options, kept ({run})", flush=True)
        return None
    if run.exists():
        aside = run.with_name(f"{run.name}.unfinished")
        shutil.rmtree(aside, ignore_errors=True)
        run.rename(aside)
        print(f"  {run}: unfinished or of other options, moved to {aside}", flush=True)
    return run_script_logged(script, argv, log)


def wait(processes: list[subprocess.Popen | None]) -> None:
    """Wait for each process (None: one not started), exit if one failed."""
    for process in filter(None, processes):
        if process.wait() != 0:
            raise SystemExit(f"error: {' '.join(process.args[1:3])} failed (exit {process.returncode}); see its log")


def aus_eval(argv: list[str]) -> None:
    print(f"  aus-eval {' '.join(argv)}", flush=True)
    if evaluate.main(argv) != 0:
        raise SystemExit("error: aus-eval failed")


def noisy_cells(rows: list[dict], threshold: float = NOISY_SE) -> dict[tuple[str, float], float]:
    """{cell: the largest standard error of R among its policies} where it exceeds `threshold`."""
    R: dict[tuple, list[float]] = {}  # (cell, policy) -> R of its episodes
    for r in rows:
        if not r["error"]:
            R.setdefault(((r["scenario"], r["damage"]), r["policy"]), []).append(r["R"])
    worst: dict[tuple[str, float], float] = {}
    for (cell, _), values in R.items():
        if len(values) > 1:
            worst[cell] = max(worst.get(cell, 0.0), standard_error(np.array(values)))
    return {cell: se for cell, se in sorted(worst.items()) if se > threshold}


def table2(args: Args, budget: Budget, out: Path) -> None:
    """The 30-seed grid, then each noisy cell again on the next seeds: enough for s.e. <= 0.02
    at the spread the first seeds showed, up to max_seeds in all."""
    common = ["--nodes", str(budget.nodes), *budget.ga, "--workers", str(args.workers), "--reference", "student"]
    policies = ",".join(learned(TABLE2, Path(args.models)))
    aus_eval(["--policies", policies, "--scenarios", budget.scenarios, "--damage", budget.damage, "--seeds",
              str(budget.seeds), *common, "--overwrite", "--out", str(out / "base")])  # fmt: skip
    for (scenario, damage), se in noisy_cells(read_run(out / "base")).items():
        wanted = min(budget.max_seeds, math.ceil(budget.seeds * (se / NOISY_SE) ** 2))
        if wanted > budget.seeds:
            print(f"  {scenario}-{100 * damage:g}: s.e. {se:.3f} at {budget.seeds} seeds -> {wanted} seeds", flush=True)
            aus_eval(["--policies", policies, "--scenarios", scenario, "--damage", f"{damage:g}", "--seed", str(1_000_000 + budget.seeds),
                      "--seeds", str(wanted - budget.seeds), *common, "--overwrite", "--out", str(out / f"more-{scenario}-{100 * damage:g}")])  # fmt: skip
    runs = sorted(str(path) for path in out.glob("*") if (path / "results.csv").is_file())
    aus_eval(["--merge", ",".join(runs), "--reference", "student", "--overwrite", "--out", str(out / "all")])


def fig4(args: Args, budget: Budget, out: Path) -> None:
    aus_eval(["--policies", ",".join(learned(FIG4, Path(args.models))), "--scenarios", budget.scenarios, "--damage", budget.robustness_damage,
              "--seeds", str(budget.robustness_seeds), "--nodes", str(budget.nodes), *budget.ga, "--workers", str(args.workers),
              "--reference", "student", "--overwrite", "--out", str(out)])  # fmt: skip


def fig5(args: Args, budget: Budget, out: Path) -> None:
    import lambda_grid

    points = [f"{kd}:{pac}" for kd in items(budget.grid_kd, "kd") for pac in items(budget.grid_pac, "pac")]
    points += ["1:0", "0:0.5"]  # KD-only, PaC-only
    lambda_grid.main(["--teacher", str(Path(args.models) / "teacher.ckpt"), "--teacher-episodes", str(budget.grid_teacher_episodes),
                      "--grid", ",".join(points), "--epochs", str(budget.grid_epochs), "--validation-seeds", str(budget.grid_validation_seeds),
                      "--eval-seeds", str(budget.grid_eval_seeds), "--nodes", str(budget.nodes), "--seed", str(args.seed),
                      "--workers", str(args.workers), *compiled(budget), "--out", str(out)])  # fmt: skip


def compiled(budget: Budget) -> list[str]:
    return ["--compile", str(budget.compile).lower()]


def ppo_curve(args: Args, budget: Budget, out: Path, method: str) -> list[str]:
    """train_teacher.py's arguments for one PPO curve from the GA demonstrations in OUT/../demos."""
    return ["--method", method, "--nodes", str(budget.nodes), "--episodes", str(budget.curve_episodes), "--envs", str(budget.envs),
            "--warm-start-bags", str(out / "demos"), "--warm-start-epochs", str(budget.warm_start_epochs), "--learning-rate", "1e-4",
            "--validate-every", str(budget.validate_every), "--validation-seeds", str(budget.curve_validation_seeds),
            "--threads", "1", *compiled(budget), "--seed", str(args.seed), *budget.extra, "--out", str(out / method)]  # fmt: skip


def student_epochs(budget: Budget) -> int:
    """Epochs of Algorithm 1 (16 fresh teacher episodes, a quarter of the buffer, after each)
    that bring the episodes played from the snapshot's up to curve_episodes."""
    fresh = max(1, budget.student_buffer // 4)
    return 1 + max(0, math.ceil((budget.curve_episodes - budget.snapshot_at - budget.student_buffer) / fresh))


def student_curve(args: Args, budget: Budget, out: Path) -> list[str]:
    """train_student.py's arguments, validating about as many episodes apart as the PPO curves."""
    every = max(1, round(budget.validate_every * budget.envs / max(1, budget.student_buffer // 4)))
    return ["--teacher", str(out / "teacher" / "snapshot.ckpt"), "--nodes", str(budget.nodes), "--buffer-episodes", str(budget.student_buffer),
            "--epochs", str(student_epochs(budget)), "--replace-every", "1", "--validate-every", str(every),
            "--validation-seeds", str(budget.curve_validation_seeds), "--threads", "1", *compiled(budget), "--seed", str(args.seed),
            "--out", str(out / "student")]  # fmt: skip


FIG6_FINAL = (
    ("full", "student", "student"),
    ("teacher", "teacher", "teacher"),
    ("cgppo", "cgppo", "cgppo"),
)  # label, kind, run


def fig6(args: Args, budget: Budget, out: Path) -> None:
    """Three runs of one thread each: the teacher (w/o MPA, with the snapshot the student starts
    from) and CGPPO at once, and the student as soon as the teacher's snapshot exists; then the
    three curves' last models on the evaluation seeds at 50 % damage (OUT/final), paired."""
    import record_demos

    if not (out / "demos").is_dir():
        record_demos.main(["--policy", "ga", "--episodes", str(budget.demos), "--nodes", str(budget.nodes), "--seed", str(args.seed),
                           "--workers", str(args.workers), "--out", str(out / "demos")])  # fmt: skip
    teacher = train_unless_finished("train_teacher.py", [*ppo_curve(args, budget, out, "teacher"), "--snapshot-at", str(budget.snapshot_at)],
                                    out / "teacher.log")  # fmt: skip
    cgppo = train_unless_finished("train_teacher.py", ppo_curve(args, budget, out, "cgppo"), out / "cgppo.log")
    while teacher and teacher.poll() is None and not (out / "teacher" / "snapshot.ckpt").is_file():
        time.sleep(5)
    if teacher and teacher.poll():  # failed before its snapshot
        wait([teacher])
    student = train_unless_finished("train_student.py", student_curve(args, budget, out), out / "student.log")
    wait([student, cgppo, teacher])
    final = ",".join(f"{label}={kind}:{out / run / 'last.ckpt'}" for label, kind, run in FIG6_FINAL)
    aus_eval(["--policies", final, "--scenarios", budget.scenarios, "--damage", "0.5", "--seeds", str(budget.seeds), "--nodes", str(budget.nodes),
              "--workers", str(args.workers), "--reference", "full", "--overwrite", "--out", str(out / "final")])  # fmt: skip


def table4(args: Args, budget: Budget, out: Path) -> None:
    """Each method's training alone on one thread, nothing else running, from its Fig 6 model:
    seconds per episode between the first and the last row of its progress.csv (the start-up
    left out): PPO's collection and update for the teacher and CGPPO; for the student, Algorithm
    1's steady state (an epoch, then a quarter of the buffer replaced by fresh teacher rollouts,
    each with a teacher PPO update) per teacher episode played."""
    curves = out.parent / "fig6"
    ppo = ["--nodes", str(budget.nodes), "--episodes", str(budget.timing_episodes), "--envs", str(budget.envs),
           "--validation-seeds", "0", "--threads", "1", *compiled(budget), "--seed", str(args.seed)]  # fmt: skip
    runs = {
        "teacher": ("train_teacher.py", ["--init", str(curves / "teacher" / "last.ckpt"), "--method", "teacher", *ppo]),
        "cgppo": ("train_teacher.py", ["--init", str(curves / "cgppo" / "last.ckpt"), "--method", "cgppo", *ppo]),
        "student": ("train_student.py", ["--teacher", str(curves / "teacher" / "snapshot.ckpt"), "--nodes", str(budget.nodes),
                                         "--buffer-episodes", str(budget.student_buffer), "--epochs", "4", "--replace-every", "1",
                                         "--validation-seeds", "0", "--threads", "1", *compiled(budget),
                                         "--seed", str(args.seed)]),
    }  # fmt: skip
    timing = {}
    for name, (script, argv) in runs.items():
        wait([run_script_logged(script, [*argv, "--out", str(out / name)], out / f"{name}.log")])
        rows = list(csv.DictReader(open(out / name / "progress.csv")))
        first, last = rows[0], rows[-1]
        episodes, wall = int(last["episodes"]) - int(first["episodes"]), float(last["wall_s"]) - float(first["wall_s"])
        timing[name] = {"episodes": episodes, "wall_s": wall, "s_per_episode": wall / episodes}
        print(f"  {name}: {wall / episodes:.2f} s per episode ({episodes} episodes, {wall:.0f} s)", flush=True)
    write_atomically(out / "timing.json", json.dumps(timing, indent=2))


EXPERIMENTS = {"table2": table2, "fig4": fig4, "fig5": fig5, "fig6": fig6, "table4": table4}


def main(argv=None) -> Path:
    args = parse_args(Args, __doc__.split("\n\n")[0], argv, epilog="Experiments: table2 (with Table 3's ablations), fig4, fig5, fig6, table4 "
                      "(times fig6's models); what each runs is at the top of training/reproduce.py. A rerun skips the finished ones.")  # fmt: skip
    budget, out = BUDGETS[args.budget], Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stages_file = out / "stages.json"

    def finished() -> dict:  # read again before each write: another --only run may share OUT
        return json.loads(stages_file.read_text()) if stages_file.is_file() else {}

    stages = finished()
    redo = set(items(args.redo, "--redo")) if args.redo else set()
    for name in items(args.only, "--only"):
        if name in stages and name not in redo:
            print(f"=== {name}: done earlier ({stages[name]['wall_s']:.0f} s), skipped", flush=True)
            continue
        if name == "table4" and not (out / "fig6" / "teacher" / "snapshot.ckpt").is_file():
            raise SystemExit("error: table4 times the fig6 models: run fig6 first")
        print(f"=== {name}", flush=True)
        started, resumed = time.monotonic(), (out / name).is_dir() and any((out / name).iterdir())
        EXPERIMENTS[name](args, budget, out / name)
        stages = finished() | {
            name: {
                "wall_s": time.monotonic() - started,
                "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
                "resumed": resumed,
            }
        }
        write_atomically(stages_file, json.dumps(stages, indent=2))
        print(f"=== {name} done in {stages[name]['wall_s']:.0f} s", flush=True)
    write_atomically(
        out / "budget.json", json.dumps({"budget": args.budget, **asdict(budget), "seed": args.seed}, indent=2)
    )
    if args.report:
        print(f"report: {reproduction_report.write(out, Path(args.report), command_line(__file__, argv))}")
    return out


if __name__ == "__main__":
    run_script(main)
