"""docs/reproduction.md and its figures, from the outputs of training/reproduce.py.

    python training/reproduction_report.py --run runs/reproduce --report docs/reproduction.md

Reads OUT/table2/all, OUT/fig4 and OUT/fig5 (aus-eval runs: results.csv), OUT/fig6 (the
curves' progress.csv) and OUT/table4/timing.json; writes the report and, next to it, a folder
of the same name with fig4.png, fig5.png and fig6.png. Every number in it comes from those
files; the paper's (SPEC 4) are the constants below. A missing experiment is reported as
missing, not left out.
"""

from __future__ import annotations

import csv
import json
import os
import platform
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from cli import bags_in, command_line, parse_args, run_script

from aus_policy.evaluate import clear_cells, paired, read_run, standard_error
from aus_policy.evaluate.plots import policy_style
from aus_sim.outputs import OutputError, check_output_dir, check_output_file, save_figure, write_atomically

MODES = ("SA", "DA", "IA", "MA")
NAMES = {"student": "MPGPD-RC", "teacher": "w/o MPA (teacher)", "wo-mge": "w/o MGE", "kd-only": "KD-only",
         "pac-only": "PaC-only", "wo-mask": "w/o mask (extra)", "greedy": "Greedy (not in the paper)"}  # fmt: skip
# The paper's numbers (its own simulator: shapes to reproduce, not values to match).
PAPER_TABLE2 = {
    ("student", "MA", 0.5): 0.813,
    ("egcn", "MA", 0.5): 0.779,
    ("student", "DA", 0.5): 0.684,
    ("kcom", "DA", 0.5): 0.637,
}
PAPER_TABLE4 = {  # s/episode, episodes and seconds to convergence, R at 50 % (A100 GPU)
    "full": (1.78, 2354, 4190, 0.798),
    "cgppo": (1.61, 3250, 5234, 0.777),
    "teacher": (1.65, 2993, 4938, 0.779),
}
CURVES = {"full": "MPGPD-RC (teacher, then student)", "teacher": "w/o MPA (teacher alone)", "cgppo": "CGPPO"}
CURVE_STYLES = {"full": "student", "teacher": "teacher", "cgppo": "cgppo"}
WINDOW = 5  # validations in the convergence rule's moving average
TOLERANCE = 0.01  # ... which must stay within 1 % of its final value


@dataclass
class Args:
    run: str = field(default="runs/reproduce", metadata={"help": "training/reproduce.py's --out"})
    report: str = field(default="docs/reproduction.md", metadata={"help": "the report to write"})

    def __post_init__(self):
        if not (Path(self.run) / "stages.json").is_file():
            raise ValueError(f"--run {self.run}: no training/reproduce.py run there (its stages.json)")
        check_report(self.report)


def name(policy: str) -> str:
    return NAMES.get(policy, policy.upper() if len(policy) <= 5 else policy)


def cell_key(scenario: str, damage: float) -> str:
    return f"{scenario}-{100 * damage:g}"


def mean_se(values) -> str:
    values = np.asarray(values, float)
    return f"{values.mean():.3f} ± {standard_error(values):.3f}" if len(values) else "—"


def load_rows(path: Path) -> list[dict] | None:
    return [r for r in read_run(path) if not r["error"]] if (path / "results.csv").is_file() else None


def select(rows, policy, scenario=None, damage=None) -> list[dict]:
    return [
        r for r in rows if r["policy"] == policy and scenario in (None, r["scenario"]) and damage in (None, r["damage"])
    ]


def cell_differences(pairs: dict, cells) -> list[np.ndarray]:
    """A policy's paired ΔR per cell, from `paired(...).pairs[policy]`."""
    return [np.array([r - ref for k, (r, ref) in pairs.items() if k[:2] == cell]) for cell in cells]


def differences_to(reference: str, rows: list[dict], cells) -> dict[str, tuple[float, float, int, int]]:
    """Every other policy's paired ΔR against `reference`: (mean, s.e., cells clearly ahead, behind)."""
    against = paired(rows, reference)
    out = {}
    for p, pairs in against.pairs.items():
        d = against.differences(p)
        out[p] = (float(d.mean()), standard_error(d), *clear_cells(cell_differences(pairs, cells))[:2])
    return out


def difference_columns(diff: tuple[float, float, int, int] | None) -> str:
    """The "ΔR ± s.e. | cells clearly ahead / behind" cells of a row (None: the reference's)."""
    return "reference | —" if diff is None else "{:+.4f} ± {:.4f} | {} / {}".format(*diff)


def check_report(path: str) -> None:
    """ValueError unless the report and its figures' folder (the report's name without .md) can be written."""
    try:
        check_output_dir(str(Path(path).with_suffix("")))
        check_output_file(path)
    except OutputError as error:
        raise ValueError(f"--report: {error}") from None


# ----------------------------------------------------------------------------------- Table 2 / 3
def table2(rows: list[dict], policies: list[str]) -> tuple[list[str], dict]:
    cells = sorted({(r["scenario"], r["damage"]) for r in rows}, key=lambda c: (MODES.index(c[0]), c[1]))
    lines = ["| method | " + " | ".join(cell_key(*c) for c in cells) + " | all | R_auc | restored | ΔR vs MPGPD-RC ± s.e. | cells clearly ahead of / behind it |",
             "|---" * (len(cells) + 6) + "|"]  # fmt: skip
    facts = {
        "cells": cells,
        "best": {},
        "diff": differences_to("student", rows, cells),
    }  # diff: every policy's (mean ΔR, s.e., cells ahead, behind) vs MPGPD-RC
    for cell in cells:
        means = {p: np.mean([r["R"] for r in select(rows, p, *cell)]) for p in policies if select(rows, p, *cell)}
        facts["best"][cell] = max(means, key=means.get)
    for p in policies:
        mine = select(rows, p)
        if not mine:
            continue
        entries = []
        for cell in cells:
            text = mean_se([r["R"] for r in select(rows, p, *cell)])
            if facts["best"][cell] == p:
                text = f"**{text}**"
            if (p, *cell) in PAPER_TABLE2:
                text += f" (paper {PAPER_TABLE2[(p, *cell)]:.3f})"
            entries.append(text)
        restored = np.mean([bool(r["restored"]) for r in mine])
        lines.append(f"| {name(p)} | " + " | ".join(entries) + f" | {mean_se([r['R'] for r in mine])} | "
                     f"{np.mean([r['R_auc'] for r in mine]):.3f} | {100 * restored:.0f} % | {difference_columns(facts['diff'].get(p))} |")  # fmt: skip
    seeds = {cell: len(select(rows, "student", *cell)) for cell in cells}
    facts["seeds"] = (min(seeds.values()), max(seeds.values()))
    facts["mean"] = {p: float(np.mean([r["R"] for r in select(rows, p)])) for p in policies if select(rows, p)}
    return lines, facts


def plot_table2(rows: list[dict], policies: list[str], cells: list, path: Path) -> None:
    """Mean R ± s.e. per cell and method (Table 2 as a figure), the paper's value a hollow star
    in the method's colour where its text gives one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(14, 4.5))
    offsets = np.linspace(-0.35, 0.35, len(policies))
    for offset, p in zip(offsets, policies):
        style = policy_style(p, policies)
        values = [np.array([r["R"] for r in select(rows, p, *cell)]) for cell in cells]
        ax.errorbar(np.arange(len(cells)) + offset, [v.mean() for v in values], yerr=[standard_error(v) for v in values],
                    fmt=style["marker"], color=style["color"], markersize=4, capsize=1.5, linewidth=0.8, label=name(p))  # fmt: skip
        for k, cell in enumerate(cells):
            if (p, *cell) in PAPER_TABLE2:
                ax.plot(
                    k + offset,
                    PAPER_TABLE2[(p, *cell)],
                    "*",
                    markersize=12,
                    markerfacecolor="none",
                    color=style["color"],
                )
    ax.plot([], [], "*", markersize=12, markerfacecolor="none", color="0.3", label="the paper's value")
    ax.set_xticks(range(len(cells)), [cell_key(*c) for c in cells])
    ax.set(ylabel="resilience R (mean ± s.e. over seeds)", ylim=(0, 1.02), xlabel="attack mode and damage ratio")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False, fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def table3(rows: list[dict], facts: dict) -> list[str]:
    rows_by = {p: select(rows, p) for p in ("student", "teacher", "wo-mge", "kd-only", "pac-only", "wo-mask")}
    lines = [
        "| variant | " + " | ".join(MODES) + " | all | ΔR vs MPGPD-RC ± s.e. | cells clearly ahead of / behind it |",
        "|---" * 8 + "|",
    ]
    for p, mine in rows_by.items():
        if not mine:
            lines.append(f"| {name(p)} | missing |")
            continue
        per_mode = [mean_se([r["R"] for r in mine if r["scenario"] == m]) for m in MODES]
        lines.append(
            f"| {name(p)} | "
            + " | ".join(per_mode)
            + f" | {mean_se([r['R'] for r in mine])} | {difference_columns(facts['diff'].get(p))} |"
        )
    return lines


def mode_differences(rows: list[dict], policy: str) -> dict[str, tuple[float, float]]:
    """Per attack mode, the paired mean ΔR of `policy` against the student and its s.e."""
    against = paired(rows, "student")
    result = {}
    for m in MODES:
        d = np.array([r - ref for k, (r, ref) in against.pairs.get(policy, {}).items() if k[0] == m])
        if len(d):
            result[m] = (float(d.mean()), standard_error(d))
    return result


# -------------------------------------------------------------------------------------- Fig 4
def plot_fig4(rows: list[dict], policies: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    damages = sorted({r["damage"] for r in rows})
    modes = [m for m in MODES if any(r["scenario"] == m for r in rows)]
    fig, axes = plt.subplots(1, len(modes), figsize=(4 * len(modes) + 2, 4), sharey=True, squeeze=False)
    axes = axes[0]
    width = 0.8 / len(policies)
    for ax, mode in zip(axes, modes):
        for k, p in enumerate(policies):
            R = [[r["R"] for r in select(rows, p, mode, d)] for d in damages]
            means = [np.mean(v) if v else np.nan for v in R]
            stds = [np.std(v, ddof=1) if len(v) > 1 else 0.0 for v in R]
            x = np.arange(len(damages)) - 0.4 + (k + 0.5) * width
            ax.bar(x, means, width, yerr=stds, capsize=1.5, color=policy_style(p, policies)["color"], label=name(p),
                   error_kw={"linewidth": 0.6})  # fmt: skip
        ax.set_xticks(range(len(damages)), [f"{100 * d:g} %" for d in damages])
        ax.set(title=mode, xlabel="damage ratio", ylim=(0, 1.05))
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("resilience R (mean, ± 1 std)")
    axes[-1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False, fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


# -------------------------------------------------------------------------------------- Fig 5
def grid_points(fig5: Path) -> list[dict]:
    """Each trained point of the λ grid: its weights, best validation R (all and per mode at
    every damage) and test R per mode and over all, from its progress.csv and aus-eval's rows."""
    rows = load_rows(fig5) or []
    points = []
    for run in sorted(fig5.glob("kd*-pac*")):
        kd, pac = (float(v) for v in run.name.removeprefix("kd").split("-pac"))
        label = f"{kd:g}:{pac:g}"
        progress = (
            [r for r in csv.DictReader(open(run / "progress.csv")) if r["validation_R"]]
            if (run / "progress.csv").is_file()
            else []
        )
        if not progress:
            continue
        best = max(progress, key=lambda r: float(r["validation_R"]))
        point = {
            "kd": kd,
            "pac": pac,
            "label": label,
            "validation": float(best["validation_R"]),
            "test": {},
            "validation_mode": {},
        }
        for m in MODES:
            columns = [c for c in best if c.startswith(f"validation_R_{m}-") and best[c] != ""]
            if columns:
                point["validation_mode"][m] = float(np.mean([float(best[c]) for c in columns]))
            R = [r["R"] for r in select(rows, label, m)]
            if R:
                point["test"][m] = float(np.mean(R))
        R = [r["R"] for r in select(rows, label)]
        point["test"]["all"] = float(np.mean(R)) if R else float("nan")
        points.append(point)
    return points


def plot_fig5(points: list[dict], path: Path) -> None:
    """Per attack mode, test R (top) and validation R (bottom) over the λ_KD x λ_PaC grid; the
    λ_KD = 2 λ_PaC points framed. KD-only and PaC-only are in the table."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    inner = [p for p in points if p["kd"] > 0 and p["pac"] > 0]
    kds, pacs = sorted({p["kd"] for p in inner}), sorted({p["pac"] for p in inner})
    fig, axes = plt.subplots(2, len(MODES), figsize=(4 * len(MODES), 7), squeeze=False)
    for row, kind in enumerate(("test", "validation_mode")):
        for ax, mode in zip(axes[row], MODES):
            grid = np.full((len(kds), len(pacs)), np.nan)
            for p in inner:
                grid[kds.index(p["kd"]), pacs.index(p["pac"])] = p[kind].get(mode, np.nan)
            image = ax.imshow(grid, origin="lower", cmap="viridis", aspect="auto")
            for i, j in np.ndindex(grid.shape):
                ax.text(j, i, f"{grid[i, j]:.3f}", ha="center", va="center", fontsize=7, color="w")
                if abs(kds[i] / pacs[j] - 2) < 1e-9:
                    ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="red", linewidth=1.5))
            ax.set_xticks(range(len(pacs)), [f"{v:g}" for v in pacs])
            ax.set_yticks(range(len(kds)), [f"{v:g}" for v in kds])
            ax.set(xlabel="λ_PaC", ylabel="λ_KD", title=f"{mode}: {'test' if kind == 'test' else 'validation'} R")
            fig.colorbar(image, ax=ax, fraction=0.046)
    fig.suptitle("mean R of the student per (λ_KD, λ_PaC); red frames: λ_KD = 2 λ_PaC")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


# -------------------------------------------------------------------------------- Fig 6, Table 4
def curve(run: Path, offset: int = 0) -> list[dict]:
    """The validation points of a training run's progress.csv, episodes shifted by `offset`."""
    if not (run / "progress.csv").is_file():
        return []
    points = []
    for r in csv.DictReader(open(run / "progress.csv")):
        if r.get("validation_R"):
            point = {"episodes": int(r["episodes"]) + offset, "R": float(r["validation_R"])}
            point |= {m: float(r[f"validation_R_{m}-50"]) for m in MODES if r.get(f"validation_R_{m}-50")}
            points.append(point)
    return points


def curves(fig6: Path) -> dict[str, list[dict]]:
    """Episodes on one axis: the GA demonstrations first, then PPO's; the full method is the
    teacher's curve up to its snapshot, then the student's (its teacher's episodes played)."""
    demos = bags_in(fig6 / "demos")
    teacher, cgppo = curve(fig6 / "teacher", demos), curve(fig6 / "cgppo", demos)
    snapshot = (
        json.loads((fig6 / "teacher" / "config.json").read_text())["args"]["snapshot_at"]
        if (fig6 / "teacher" / "config.json").is_file()
        else 0
    )
    student = curve(fig6 / "student", demos + snapshot)
    full = [p for p in teacher if p["episodes"] <= demos + snapshot] + student
    return {"full": full, "teacher": teacher, "cgppo": cgppo}


def convergence(points: list[dict]) -> tuple[int, float] | None:
    """The rule: the first episode after which the moving average of WINDOW validation R stays
    within TOLERANCE (relative) of its last value; and that last value."""
    if len(points) < WINDOW:
        return None
    R = np.array([p["R"] for p in points])
    average = np.convolve(R, np.ones(WINDOW) / WINDOW, "valid")
    final = average[-1]
    outside = np.flatnonzero(np.abs(average - final) > TOLERANCE * abs(final))
    first = 0 if not len(outside) else outside[-1] + 1
    return points[first + WINDOW - 1]["episodes"], float(final)


def final_models(rows: list[dict]) -> tuple[list[str], dict[str, tuple[float, float]]]:
    """The table of Fig 6's last models on the evaluation seeds (OUT/fig6/final), and each
    other curve's paired ΔR against the full method's: {curve: (mean, s.e.)}."""
    cells = sorted({(r["scenario"], r["damage"]) for r in rows}, key=lambda c: (MODES.index(c[0]), c[1]))
    differences = differences_to("full", rows, cells)
    lines = ["| last model of | " + " | ".join(cell_key(*c) for c in cells) + " | all | ΔR vs MPGPD-RC ± s.e. | cells clearly ahead of / behind it |",
             "|---" * (len(cells) + 4) + "|"]  # fmt: skip
    for m in CURVES:
        entries = [mean_se([r["R"] for r in select(rows, m, *cell)]) for cell in cells]
        lines.append(f"| {CURVES[m]} | " + " | ".join(entries) + f" | {mean_se([r['R'] for r in select(rows, m)])} | "
                     f"{difference_columns(differences.get(m))} |")  # fmt: skip
    return lines, {m: diff[:2] for m, diff in differences.items()}


def plot_fig6(series: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [*MODES, "R"]
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.6), sharex=True)
    for ax, key in zip(axes, panels):
        for method, points in series.items():
            points = [p for p in points if key in p]
            if points:
                style = policy_style(CURVE_STYLES[method])
                ax.plot(
                    [p["episodes"] for p in points],
                    [p[key] for p in points],
                    "-",
                    markersize=3,
                    label=CURVES[method],
                    **style,
                )
        ax.set(
            title=f"{key} at 50 % damage" if key != "R" else "all 12 cells",
            xlabel="episodes of environment interaction",
        )
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("validation R (held-out topologies)")
    axes[-1].legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def seconds_per_episode(method: str, timing: dict, episodes: int | None, snapshot: int) -> float | None:
    """Table 4's s/episode: measured alone (table4/timing.json); the full method's is the
    teacher's up to the snapshot and the student's Algorithm 1 after it, weighted by the
    episodes each took until convergence."""
    if method != "full":
        return timing.get(method, {}).get("s_per_episode")
    if "teacher" not in timing or "student" not in timing or not episodes:
        return None
    teacher, student = timing["teacher"]["s_per_episode"], timing["student"]["s_per_episode"]
    return (min(episodes, snapshot) * teacher + max(0, episodes - snapshot) * student) / episodes


def number(value: float | None, spec: str) -> str:
    return "—" if value is None or not np.isfinite(value) else format(value, spec)


# ------------------------------------------------------------------------------------- report
def wall_time(stages: dict) -> str:
    """The run's wall time, each experiment's, and what a resumed one's leaves out."""
    total = sum(stage["wall_s"] for stage in stages.values())
    parts = ", ".join(f"{name} {stage['wall_s'] / 60:.1f}" + " resumed" * stage.get("resumed", False)
                      for name, stage in stages.items())  # fmt: skip
    resumed = any(stage.get("resumed") for stage in stages.values())
    return (
        f"Wall time: {total / 60:.0f} min ({parts} min)."
        + (
            " A resumed experiment kept what an interrupted run of it had finished (the λ grid's trained points, "
            "a Fig 6 curve trained to its end): its time counts only the part it ran again."
        )
        * resumed
    )


def verdict(condition: bool | None, partly: bool = False) -> str:
    return "missing" if condition is None else "reproduced" if condition else "partly" if partly else "not reproduced"


def machine() -> str:
    model = next(
        (line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
        platform.processor(),
    )
    return (
        f"{os.cpu_count()} CPUs ({model}), {platform.system()} {platform.release()}, Python {platform.python_version()}"
    )


def write(run: Path, report: Path, command: str) -> Path:
    """The report of the run in `run` (made by `command`) at `report`, its figures beside it."""
    figures = report.with_suffix("")
    figures.mkdir(parents=True, exist_ok=True)
    stages = json.loads((run / "stages.json").read_text()) if (run / "stages.json").is_file() else {}
    budget = json.loads((run / "budget.json").read_text()) if (run / "budget.json").is_file() else {}
    out = ["# The paper's experiments on our simulator", "",
           f"Generated by `{command}` from `{run}` (`training/reproduce.py --budget {budget.get('budget', '?')}`); nothing here "
           f"is typed by hand. Machine: {machine()}. {wall_time(stages)}",
           "", "The paper ran its own simulator, so its numbers are shapes to reproduce, not values to match. Differences "
           "are paired per seed (the same topology and attack), ± their standard error; a cell is clearly ahead or "
           "behind when its mean ΔR is beyond two standard errors.", ""]  # fmt: skip
    verdicts: list[tuple[str, str, str]] = []
    sections: list[str] = []

    rows = load_rows(run / "table2" / "all") if "table2" in stages else None
    if rows:
        policies = [
            p
            for p in ("student", "teacher", "cgppo", "egcn", "ga", "kcom", "mdn", "rn", "sr", "greedy")
            if select(rows, p)
        ]
        lines, facts = table2(rows, policies)
        paper8 = [p for p in ("cgppo", "egcn", "ga", "kcom", "mdn", "rn", "sr") if p in facts["diff"]]
        behind = {p: facts["diff"][p][2] for p in paper8}  # cells where the other method is clearly ahead of MPGPD-RC
        best_cells = sum(1 for c in facts["cells"] if facts["best"][c] in ("student",))
        never_behind = all(v == 0 for v in behind.values())
        headroom = facts["mean"].get("ga", np.nan) - facts["mean"].get("greedy", np.nan)
        verdicts.append(("Table 2: MPGPD-RC best in all 12 cells",
                         verdict(never_behind and best_cells == len(facts["cells"]), partly=never_behind),
                         f"best mean in {best_cells} of {len(facts['cells'])} cells; a paper baseline clearly ahead of it in "
                         + ", ".join(f"{name(p)} {v}" for p, v in behind.items()) + " cells; Greedy (not in the paper) "
                         f"{facts['diff'].get('greedy', (np.nan,) * 4)[0]:+.4f} ± {facts['diff'].get('greedy', (0, np.nan))[1]:.4f}; "
                         f"the headroom: GA, given the attack, is {headroom:+.4f} above Greedy on the mean"))  # fmt: skip
        plot_table2(rows, policies, facts["cells"], figures / "table2.png")
        sections += ["## Table 2: resilience R per attack mode and damage", "", f"![Table 2]({figures.name}/table2.png)", "",
                     f"{facts['seeds'][0]} to {facts['seeds'][1]} seeds per cell (30, more where some method's standard error "
                     "exceeded 0.02); mean ± s.e.; the best mean per cell in bold; the paper's value beside ours where its text "
                     "gives one. \"all\", R_auc, the restoration rate and ΔR are over every episode (a cell with more seeds "
                     "weighs more); cells clearly ahead of / behind MPGPD-RC count the cells where the method's paired "
                     "ΔR is beyond +2 / −2 standard errors. The teacher is the paper's w/o MPA.",
                     "", *lines, ""]  # fmt: skip
        sections += ["## Table 3: ablations", "", "Per attack mode (the three damages' episodes pooled); ΔR against MPGPD-RC on the "
                     "same episodes. w/o MPA is the paper's (the PPO teacher alone, no distillation); w/o mask, the teacher "
                     "without its meta-path mask, is an extra row. The paper: w/o MPA drops under IA (to a value its text "
                     "lost, against 0.621) and MA (against 0.791).", "", *table3(rows, facts), ""]  # fmt: skip
        ablations = [p for p in ("wo-mge", "teacher") if p in facts["diff"]]
        lose = [p for p in ablations if facts["diff"][p][0] < -2 * facts["diff"][p][1]]
        by_mode = {p: mode_differences(rows, p) for p in ablations}
        worst = {p: min(by_mode[p], key=lambda m: by_mode[p][m][0]) for p in ablations if by_mode[p]}
        verdicts.append(("Table 3: w/o MGE and w/o MPA both lose, most under IA and MA",
                         verdict(len(lose) == len(ablations) == 2 and all(worst[p] in ("IA", "MA") for p in worst), partly=bool(lose)),
                         "; ".join(f"{name(p)} {facts['diff'][p][0]:+.4f} ± {facts['diff'][p][1]:.4f}, its largest loss under {worst.get(p, '?')}"
                                   for p in ablations)))  # fmt: skip
    else:
        verdicts.append(("Table 2 and Table 3", "missing", "table2 has not finished"))

    rows = load_rows(run / "fig4") if "fig4" in stages else None
    if rows:
        policies = [
            p
            for p in ("student", "teacher", "cgppo", "egcn", "ga", "kcom", "mdn", "rn", "sr", "greedy")
            if select(rows, p)
        ]
        plot_fig4(rows, policies, figures / "fig4.png")
        panels = [(m, d) for m in MODES for d in sorted({r["damage"] for r in rows}) if select(rows, "student", m, d)]
        tops = sum(
            1
            for m, d in panels
            if max(policies, key=lambda p: np.mean([r["R"] for r in select(rows, p, m, d)] or [-1])) == "student"
        )
        topologies = len(select(rows, "student", *panels[0])) if panels else 0
        verdicts.append(("Fig 4: MPGPD-RC highest across modes, most at 50 and 60 %", verdict(tops == len(panels), partly=tops > 0),
                         f"highest mean in {tops} of {len(panels)} mode x damage groups"))  # fmt: skip
        sections += ["## Fig 4: robustness over topologies", "", f"![Fig 4]({figures.name}/fig4.png)", "",
                     f"Mean R (bars) ± 1 std (whiskers) over {topologies} topologies per group. **Deviation:** the paper "
                     "retrains every method on each topology; here the shipped models, trained once on the training "
                     f"topologies, are evaluated on {topologies} held-out ones, so the spread is over topologies, not over training "
                     "runs. Retraining, even on a subset of the topologies, does not fit the 3-hour budget: each topology "
                     "would need its own `make train` (about an hour on 2 cores).", ""]  # fmt: skip
    else:
        verdicts.append(("Fig 4", "missing", "fig4 has not finished"))

    points = grid_points(run / "fig5") if "fig5" in stages else []
    if points:
        plot_fig5(points, figures / "fig5.png")
        by_label = {p["label"]: p for p in points}
        inner = [p for p in points if p["kd"] > 0 and p["pac"] > 0]
        peak_test = max(inner, key=lambda p: p["test"]["all"])
        peak_validation = max(inner, key=lambda p: p["validation"])
        two_to_one = [p for p in inner if abs(p["kd"] / p["pac"] - 2) < 1e-9]
        ends = [by_label[k] for k in ("1:0", "0:0.5") if k in by_label]
        against = paired(load_rows(run / "fig5") or [], "1:0.5")
        ends_worse = bool(ends) and all(
            (d := against.differences(e["label"])).mean() < -2 * standard_error(d) for e in ends
        )  # clearly below the default 2:1 point
        peak_ratio = peak_test["kd"] / peak_test["pac"]
        verdicts.append(("Fig 5: peak at λ_KD = 2 λ_PaC, KD-only and PaC-only worse",
                         verdict(abs(peak_ratio - 2) < 1e-9 and ends_worse, partly=ends_worse or abs(peak_ratio - 2) < 1e-9),
                         f"test R peaks at {peak_test['label']} ({peak_test['test']['all']:.4f}), validation at "
                         f"{peak_validation['label']} ({peak_validation['validation']:.4f}); the 2:1 points "
                         + ", ".join(f"{p['label']} {p['test']['all']:.4f}" for p in two_to_one) + "; "
                         + ", ".join(f"{'KD-only' if e['pac'] == 0 else 'PaC-only'} {e['test']['all']:.4f} "
                                     f"({against.differences(e['label']).mean():+.4f} ± {standard_error(against.differences(e['label'])):.4f} against 1:0.5)" for e in ends)))  # fmt: skip
        table = [
            "| λ_KD:λ_PaC | validation R (best) | " + " | ".join(f"test {m}" for m in MODES) + " | test all |",
            "|---" * 7 + "|",
        ]
        for p in sorted(points, key=lambda p: (p["kd"], p["pac"])):
            table.append(f"| {p['label']}{' (KD-only)' if p['pac'] == 0 else ' (PaC-only)' if p['kd'] == 0 else ''} | {p['validation']:.4f} | "
                         + " | ".join(f"{p['test'].get(m, float('nan')):.4f}" for m in MODES) + f" | {p['test']['all']:.4f} |")  # fmt: skip
        sections += ["## Fig 5: R over the loss weights", "", f"![Fig 5]({figures.name}/fig5.png)", "",
                     "Students trained offline from the same bags of the shipped teacher (train_student.py --bags), one "
                     "per point, each selected on its validation R; test R on the evaluation seeds. AdamW is nearly "
                     "invariant to the loss's scale, so points of one ratio (the diagonals) should agree up to noise.",
                     "", *table, ""]  # fmt: skip
    else:
        verdicts.append(("Fig 5", "missing", "fig5 has not finished"))

    series = curves(run / "fig6") if "fig6" in stages else {}
    if any(series.values()):
        plot_fig6(series, figures / "fig6.png")
        converged = {m: convergence(points) for m, points in series.items()}
        final = {m: c[1] for m, c in converged.items() if c}
        rows6 = load_rows(run / "fig6" / "final")
        table6, behind = final_models(rows6) if rows6 else ([], {})
        clearly = [m for m, (mean, se) in behind.items() if mean < -2 * se]  # the curves the full method clearly beats
        overtakes = bool(behind) and len(clearly) == len(behind)
        verdicts.append(("Fig 6: w/o MPA rises faster early, the full method overtakes after ~500 episodes and is steady by 2,000",
                         verdict(False if behind else None, partly=bool(clearly)),  # the early rise is the teacher's in both
                         "the last models on the evaluation seeds at 50 % damage, against MPGPD-RC: "
                         + ", ".join(f"{CURVES[m]} {mean:+.4f} ± {se:.4f}" for m, (mean, se) in behind.items())
                         + "; final validation R (moving average of 5): " + ", ".join(f"{CURVES[m]} {v:.4f}" for m, v in final.items())
                         + ". The early rise cannot differ here: the full method's curve is the teacher's until its snapshot"))  # fmt: skip
        sections += ["## Fig 6: learning curves", "", f"![Fig 6]({figures.name}/fig6.png)", "",
                     "One x-axis: episodes of environment interaction, the GA demonstrations first (behaviour cloning "
                     "starts every method), then PPO's episodes; the full method is the teacher's curve up to its "
                     "snapshot, then the student distilled from it (Algorithm 1: its x is the teacher episodes played, "
                     "the teacher learning on them). Validation R per attack mode at 50 % damage and over all 12 cells.", ""]  # fmt: skip
        if table6:
            sections += ["Each curve's last model (`last.ckpt`) on the evaluation seeds at 50 % damage "
                         f"({len(select(rows6, 'full', 'SA', 0.5))} per mode), mean R ± s.e., paired against the full method's:",
                         "", *table6, ""]  # fmt: skip
        timing = (
            json.loads((run / "table4" / "timing.json").read_text())
            if (run / "table4" / "timing.json").is_file()
            else {}
        )
        snapshot = budget.get("snapshot_at", 0)
        rows4 = ["| method | s / episode | episodes to convergence | time to convergence (s) | R at 50 % | paper (s/ep, episodes, s, R) |",
                 "|---|---:|---:|---:|---:|---|"]  # fmt: skip
        for m in ("full", "cgppo", "teacher"):
            c = converged.get(m)
            s_per = seconds_per_episode(m, timing, c[0] if c else None, snapshot)
            last = series[m][-WINDOW:]
            at50 = (
                np.mean([[p[k] for k in MODES] for p in last])
                if last and all(k in p for p in last for k in MODES)
                else np.nan
            )
            paper = "{} s, {}, {} s, {}".format(*PAPER_TABLE4[m])
            rows4.append(f"| {CURVES[m]} | {number(s_per, '.2f')} | {c[0] if c else '—'} | "
                         f"{number(c[0] * s_per if c and s_per else None, '.0f')} | {number(at50, '.4f')} | {paper} |")  # fmt: skip
        sections += ["## Table 4: time to convergence at 50 % damage", "",
                     f"Convergence rule: the first episode after which the moving average of {WINDOW} validation R stays "
                     f"within {100 * TOLERANCE:g} % of its final value. Seconds per episode: each method's training alone, "
                     f"on one thread{', its encoders compiled (--compile)' if budget.get('compile') else ''}, nothing else "
                     "running (training/reproduce.py's table4: PPO collection and update; the "
                     "student's Algorithm 1 per teacher episode played, its share after the snapshot). R at 50 %: the mean "
                     f"over modes of the last {WINDOW} validations at 50 % damage. Episodes count the GA demonstrations.",
                     "", *rows4, ""]  # fmt: skip
        sooner = {m: c[0] for m, c in converged.items() if c}
        verdicts.append(("Table 4: the full method converges in fewer episodes and less time than CGPPO and w/o MPA, with a higher R",
                         verdict("full" in sooner and all(sooner["full"] <= v for v in sooner.values()) and overtakes,
                                 partly="full" in sooner and all(sooner["full"] <= v for v in sooner.values())),
                         ", ".join(f"{CURVES[m]} {v} episodes" for m, v in sooner.items())))  # fmt: skip
    else:
        verdicts.append(("Fig 6 and Table 4", "missing", "fig6 has not finished"))

    out += ["## Verdicts", "", "| result (the paper's shape) | verdict | ours |", "|---|---|---|"]
    out += [f"| {what} | **{v}** | {why} |" for what, v, why in verdicts]
    out += ["", *sections]
    write_atomically(report, "\n".join(out) + "\n")
    return report


def main(argv=None) -> Path:
    args = parse_args(Args, __doc__.split("\n\n")[0], argv)
    return write(Path(args.run), Path(args.report), command_line(__file__, argv))


if __name__ == "__main__":
    run_script(main)
