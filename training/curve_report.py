"""Report a train_teacher.py run's validation curve: does more PPO improve validation R, and how fast?

    python training/curve_report.py --run runs/train/teacher-long --out docs/results/teacher-long
    python training/curve_report.py --run runs/teacher-long --continued-by runs/teacher-long-2 --out docs/results/teacher-long

Reads the run's config.json, progress.csv and episodes.csv. Scores, on the run's own
validation episodes (the same fixed held-out topologies every validation used), the
checkpoint it started from (--init; none: an untrained agent is not scored) and each
--reference policy. Writes NAME.md with the validation points, the start, best and last
validation R, the least-squares slope of validation R per 1,000 PPO episodes with its
standard error, and the per-1,000-episode means; and NAME.png with the curve, the training
episodes' moving mean R and the references as lines.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from cli import command_line, die, parse_args, run_script

from aus_policy.registry import make_policy
from aus_policy.training_data import mean_resilience, validation_specs
from aus_sim.outputs import save_figure, write_atomically

WINDOW = 48  # training episodes per moving mean


@dataclass
class Args:
    run: str = field(default="runs/train/teacher", metadata={"help": "a train_teacher.py output folder"})
    reference: str = field(
        default="greedy", metadata={"help": "comma-separated aus-eval policies scored on the same validation episodes"}
    )
    continued_by: str = field(
        default="",
        metadata={"help": "a later run that went on from this one's last.ckpt (train_teacher.py --init RUN/last.ckpt): "
                          "its points and episodes follow this run's on one curve"},
    )  # fmt: skip
    out: str = field(default="runs/curve/teacher", metadata={"help": "report path without suffix: OUT.md and OUT.png"})


def slope_per_1000(episodes: np.ndarray, values: np.ndarray) -> tuple[float, float]:
    """Least-squares slope of `values` on `episodes`, per 1,000 episodes, and its standard error."""
    x = episodes / 1000.0
    design = np.column_stack([np.ones_like(x), x])
    coef, *_ = np.linalg.lstsq(design, values, rcond=None)
    residual = values - design @ coef
    dof = max(len(x) - 2, 1)
    covariance = residual @ residual / dof * np.linalg.inv(design.T @ design)
    return float(coef[1]), float(np.sqrt(covariance[1, 1]))


def starting_point(config: dict) -> str:
    """What a train_teacher.py run (its config.json's args) started from, in words."""
    if config.get("init"):
        return f"`{config['init']}`"
    if config.get("warm_start_bags"):
        return f"the behaviour clone of the demonstrations in `{config['warm_start_bags']}`"
    if config.get("warm_start_episodes"):
        return f"the behaviour clone of {config['warm_start_episodes']} {config['warm_start_policy']} episodes"
    return "an untrained agent"


def read_run(run: Path, option: str) -> tuple[dict, list[tuple[int, float]], np.ndarray]:
    """A train_teacher.py run's config args, its validation points (episodes, R) and its
    training episodes' R."""
    if not (run / "progress.csv").is_file() or not (run / "config.json").is_file():
        die(f"{option} {run}: no train_teacher.py run there (progress.csv and config.json)")
    config = json.loads((run / "config.json").read_text())["args"]
    points = [
        (int(r["episodes"]), float(r["validation_R"]))
        for r in csv.DictReader(open(run / "progress.csv"))
        if r["validation_R"]
    ]
    return config, points, np.array([float(r["R"]) for r in csv.DictReader(open(run / "episodes.csv"))])


def continuation(run: Path, config: dict, training_R: np.ndarray, later: Path):
    """The points and training R of `later`, a run from `run`'s last.ckpt, on `run`'s episode axis, and its
    description."""
    more, points, more_R = read_run(later, "--continued-by")
    if Path(more.get("init", "")) != run / "last.ckpt":
        die(
            f"--continued-by {later}: it did not start from {run / 'last.ckpt'} (its --init: {more.get('init') or 'none'})"
        )
    if (more["validation_seeds"], more["nodes"]) != (config["validation_seeds"], config["nodes"]):
        die(f"--continued-by {later}: validated on other episodes than {run} (--validation-seeds, --nodes)")
    offset = len(training_R)
    said = (f"; continued by `{later}` from its last.ckpt at episode {offset:,}: {len(more_R)} more PPO episodes, "
            f"seed {more['seed']}, learning rate {more['learning_rate']:g} annealed to 0")  # fmt: skip
    return [(offset + e, v) for e, v in points], more_R, said


def main(argv=None) -> None:
    args = parse_args(Args, __doc__.split("\n\n")[0], argv)
    run = Path(args.run)
    config, points, training_R = read_run(run, "--run")
    continued, run_episodes = "", len(training_R)
    if args.continued_by:
        later_points, later_R, continued = continuation(run, config, training_R, Path(args.continued_by))
        points, training_R = points + later_points, np.r_[training_R, later_R]
    if len(points) < 2:
        die(f"--run {run}: fewer than two validation points")
    episodes, values = map(np.array, zip(*points))
    specs = validation_specs(config["nodes"], config["validation_seeds"])
    references = {name: mean_resilience(make_policy(name), specs) for name in args.reference.split(",") if name}
    start = None
    if episodes[0] == 0:  # the run logged its starting point
        start = float(values[0])
    elif config.get("init"):  # a run of before then: the starting point scored here is the curve's episode 0
        start = mean_resilience(make_policy(f"{config['method']}:{config['init']}"), specs)
        episodes, values = np.r_[0, episodes], np.r_[start, values]
        points = [(0, start), *points]
    slope, se = slope_per_1000(episodes, values)

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    best = int(np.argmax(values))
    lines = [
        f"# Validation curve of {run}",
        "",
        f"`{command_line(__file__, argv)}`. The run: `{config['method']}`, {run_episodes} PPO episodes at {config['nodes']} nodes, "
        f"{config['envs']} per iteration, seed {config['seed']}, from {starting_point(config)}{continued}. "
        f"Validation: the most likely actions on {len(specs)} fixed held-out episodes (12 scenario x damage cells x "
        f"{config['validation_seeds']} topologies), every {config['validate_every']} iterations"
        + (", and of the starting checkpoint (episode 0)." if start is not None else "."),
        "",
        *([f"- start ({starting_point(config)}): validation R {start:.4f}"] if start is not None else []),
        *[f"- {name} on the same episodes: {value:.4f}" for name, value in references.items()],
        f"- best: {values[best]:.4f} at episode {episodes[best]}; last: {values[-1]:.4f} at episode {episodes[-1]}",
        f"- least-squares slope of validation R: **{slope:+.4f} +- {se:.4f} per 1,000 episodes** ({len(values)} points"
        + (", the start included)" if start is not None else ")"),
        "",
        "| PPO episodes | validation points | mean validation R | mean training R (sampled actions) |",
        "|---|---:|---:|---:|",
    ]
    for low in range(0, int(episodes[-1]), 1000):
        high = low + 1000
        inside = (episodes > low) & (episodes <= high)
        train = training_R[low:high]
        if inside.any():
            lines.append(
                f"| {low + 1:,}..{min(high, len(training_R)):,} | {int(inside.sum())} | {values[inside].mean():.4f} | {train.mean():.4f} |"
            )
    lines += ["", "| episodes | validation R |", "|---:|---:|", *[f"| {e} | {v:.4f} |" for e, v in points]]
    write_atomically(out.with_suffix(".md"), "\n".join(lines) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    if len(training_R) >= WINDOW:
        ax.plot(np.arange(WINDOW, len(training_R) + 1), np.convolve(training_R, np.ones(WINDOW) / WINDOW, "valid"),
                color="0.7", label=f"training episodes, moving mean of {WINDOW} (sampled actions)")  # fmt: skip
    ax.plot(episodes, values, "o-", color="tab:blue", label="validation (most likely actions)")
    if start is not None:
        ax.axhline(start, color="tab:blue", ls=":", label=f"start {start:.3f}")
    for (name, value), colour in zip(references.items(), ("tab:red", "tab:green", "tab:purple")):
        ax.axhline(value, color=colour, ls="--", label=f"{name} {value:.3f}")
    ax.set(
        xlabel="PPO episodes",
        ylabel="mean R",
        title=f"{config['method']}: validation R, slope {slope:+.4f} +- {se:.4f} / 1,000 episodes",
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, out.with_suffix(".png"), dpi=120)
    plt.close(fig)
    print("\n".join(lines[:12]))
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    run_script(main)
