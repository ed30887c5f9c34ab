"""summary.md: mean +- std tables per policy and cell, timing, and the paired per-seed
differences against a reference; `write_run` writes every output of a run.
"""

from __future__ import annotations

from itertools import product
from pathlib import Path
from typing import NamedTuple

import numpy as np

from aus_sim import metrics
from aus_sim.budget import AUTO
from aus_sim.outputs import write_atomically

from .plots import plot_curves, plot_robustness
from .results import _grid, _ok, _select, cell_label, write_results, write_traces

_TIE = 1e-12  # R differences below this count as ties in the paired comparison


def _table(rows: list[dict], column: str, show, bold_best: bool = True) -> str:
    """Markdown table of `column` per policy (rows) and cell (columns) plus "all".

    `show(mean, std)` formats a cell (std is NaN for a single seed); with `bold_best` the
    best mean of each column is in bold (ties too, unless every policy ties).
    """
    policies, cells = _grid(rows)
    columns = [*cells, None]
    stats = {}  # (policy, column index) -> (mean, std) over seeds
    for p, (c, cell) in product(policies, enumerate(columns)):
        values = [float(r[column]) for r in _select(rows, p, cell)]
        if values:
            stats[p, c] = (float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else float("nan"))
    bold = {}  # column index -> the best mean, or None when every policy ties
    for c in range(len(columns)):
        means = {stats[q, c][0] for q in policies if (q, c) in stats}
        bold[c] = max(means) if len(means) > 1 and bold_best else None
    lines = [
        "| policy | " + " | ".join([cell_label(*cell) for cell in cells] + ["all"]) + " |",
        "|---" * (len(columns) + 1) + "|",
    ]
    for p in policies:
        entries = []
        for c in range(len(columns)):
            if (p, c) not in stats:
                entries.append("—")
            elif stats[p, c][0] == bold[c]:
                entries.append(f"**{show(*stats[p, c])}**")
            else:
                entries.append(show(*stats[p, c]))
        lines.append(f"| {p} | " + " | ".join(entries) + " |")
    return "\n".join(lines)


def _mean_std(mean: float, std: float) -> str:
    return f"{mean:.3f}" if np.isnan(std) else f"{mean:.3f} ± {std:.3f}"  # one seed: no spread to show


def _percent(mean: float, std: float) -> str:
    return f"{100 * mean:.0f}%"


def _one_decimal(mean: float, std: float) -> str:
    return f"{mean:.1f}"


def _timing_table(rows: list[dict]) -> str:
    policies, _ = _grid(rows)
    lines = ["| policy | median act_ms | median plan_s | episodes | failed |", "|---|---|---|---|---|"]
    for p in policies:
        mine = [r for r in rows if r["policy"] == p]
        act = [r["act_ms"] for r in mine if r.get("act_ms", "") != ""]
        plan = [r["plan_s"] for r in mine if "plan_s" in r]
        act_text = f"{np.median(act):.3f}" if act else "—"
        plan_text = f"{np.median(plan):.3f}" if plan else "—"
        failed = sum(1 for r in mine if r["error"])
        lines.append(f"| {p} | {act_text} | {plan_text} | {len(mine)} | {failed} |")
    return "\n".join(lines)


class Paired(NamedTuple):
    """Every policy's episodes next to the reference's: {policy: {(scenario, damage, seed): (R, R(reference))}}."""

    reference: str
    why: str  # why it is the reference
    pairs: dict[str, dict[tuple, tuple[float, float]]]
    cells: list[tuple[str, float]]

    def differences(self, policy: str) -> np.ndarray:
        """R(policy) − R(reference) per paired episode."""
        return np.array([r - ref for r, ref in self.pairs[policy].values()])


def standard_error(values: np.ndarray) -> float:
    """Of the mean: std / sqrt(n) (0 for fewer than two values)."""
    return float(np.std(values, ddof=1) / np.sqrt(len(values))) if len(values) > 1 else 0.0


def paired(rows: list[dict], reference: str | None) -> Paired | None:
    """The episodes every policy and `reference` (default: the best mean R) both played; None: no episodes."""
    policies, cells = _grid(rows)
    r_of = {(r["policy"], r["scenario"], r["damage"], r["seed"]): float(r["R"]) for r in _ok(rows)}
    means = {p: np.mean([v for k, v in r_of.items() if k[0] == p]) for p in policies if any(k[0] == p for k in r_of)}
    if not means:
        return None
    best = reference if reference in means else max(means, key=means.get)
    pairs = {
        p: {k[1:]: (v, r_of[(best, *k[1:])]) for k, v in r_of.items() if k[0] == p and (best, *k[1:]) in r_of}
        for p in policies
        if p != best
    }
    return Paired(best, "--reference" if best == reference else "best mean R", pairs, cells)


def clear_cells(cell_diffs: list[np.ndarray]) -> tuple[int, int, int]:
    """(ahead, behind, tested) over the cells with at least two paired episodes (`tested`):
    how many have a mean ΔR above +2 or below -2 standard errors."""
    tested = [d for d in cell_diffs if len(d) > 1]
    ahead = sum(1 for d in tested if d.mean() > max(2 * standard_error(d), _TIE))
    behind = sum(1 for d in tested if d.mean() < -max(2 * standard_error(d), _TIE))
    return ahead, behind, len(tested)


def _clear_cells(cell_diffs: list[np.ndarray]) -> str:
    """ "ahead / behind of tested" ("—" if no cell has two episodes)."""
    ahead, behind, tested = clear_cells(cell_diffs)
    return f"{ahead} / {behind} of {tested}" if tested else "—"


def _paired_table(paired: Paired) -> str:
    """Per-seed R differences of every policy against the reference, with the standard error of their mean."""
    best = paired.reference
    lines = [
        f"Reference: **{best}** ({paired.why}). ΔR = R(policy) − R({best}) on the same topology, attack and seed; "
        "± the standard error of the mean ΔR (std / sqrt(episodes)). Cells won: the mean ΔR of the cell is above 0; "
        "clearly ahead / behind: above 2 standard errors of the cell's mean ΔR, or below −2 (about a 95 % interval).",
        "",
        "| policy | mean ΔR ± s.e. | std ΔR | episodes better / tied / worse | cells won | cells clearly ahead / behind |",
        "|---|---|---|---|---|---|",
    ]
    for p, mine in paired.pairs.items():
        if not mine:
            lines.append(f"| {p} | — | — | — | — | — |")
            continue
        diffs = paired.differences(p)
        spread = float(np.std(diffs, ddof=1)) if len(diffs) > 1 else 0.0
        better, worse = int(np.sum(diffs > _TIE)), int(np.sum(diffs < -_TIE))
        cell_diffs = [np.array([r - ref for k, (r, ref) in mine.items() if k[:2] == cell]) for cell in paired.cells]
        cell_diffs = [d for d in cell_diffs if len(d)]
        won = sum(1 for d in cell_diffs if d.mean() > _TIE)
        lines.append(
            f"| {p} | {np.mean(diffs):+.4f} ± {standard_error(diffs):.4f} | {spread:.4f} "
            f"| {better} / {len(diffs) - better - worse} / {worse} | {won} / {len(cell_diffs)} | {_clear_cells(cell_diffs)} |"
        )
    return "\n".join(lines)


def _relative_table(paired: Paired) -> str:
    """Per cell, the reference's mean R relative to each policy's, R(reference) / R(policy) − 1,
    over the episodes both played (the form of "within 3 % of Greedy")."""
    cells = paired.cells
    lines = [
        f"| {paired.reference} relative to | " + " | ".join([cell_label(*cell) for cell in cells] + ["all"]) + " |",
        "|---" * (len(cells) + 2) + "|",
    ]
    for p, mine in paired.pairs.items():
        entries = []
        for cell in [*cells, None]:
            values = np.array([v for k, v in mine.items() if cell in (None, k[:2])]).reshape(-1, 2)
            policy_mean, reference_mean = values.mean(axis=0) if len(values) else (0.0, 0.0)
            percent = round(100 * (reference_mean / policy_mean - 1), 1) + 0.0 if policy_mean > 0 else None  # no "-0.0"
            entries.append("—" if percent is None else f"{percent:+.1f} %")
        lines.append(f"| {p} | " + " | ".join(entries) + " |")
    return "\n".join(lines)


def write_summary(path: Path, rows: list[dict], context: list[str], reference: str | None = None) -> str:
    """Write summary.md (with `context` lines on top; paired differences against `reference`,
    default the best policy); return its R table, for the terminal."""
    r_table = _table(rows, "R", _mean_std)
    pairing = paired(rows, reference)
    sections = [
        "# aus-eval summary",
        "\n".join(f"- {line}" for line in context),
        "## Resilience R (mean ± std over seeds; best mean per column in bold)",
        r_table,
        "## Area resilience R_auc (mean ± std)",
        _table(rows, "R_auc", _mean_std),
        "## Restoration rate (share of episodes reaching f_b)",
        _table(rows, "restored", _percent),
        "## Recovery actions applied per episode (mean; acting more is not better: a policy that acts where another waits spends spares)",
        _table(rows, "applied", _one_decimal, bold_best=False),
        "## Paired per-seed differences in R",
        _paired_table(pairing) if pairing else "No successful episodes.",
        "R is bimodal (its factors switch at f_b), so compare the paired counts, not only the means.",
        "## The reference's mean R relative to each policy, per cell (R(reference) / R(policy) − 1, paired episodes)",
        _relative_table(pairing) if pairing else "No successful episodes.",
        "## Decision time (median wall time of one step's decision, all its actions, ms) and planning time (s)",
        _timing_table(rows),
    ]
    write_atomically(path, "\n\n".join(sections) + "\n")
    return r_table


def write_run(out: Path, rows: list[dict], context: list[str], reference: str | None = None) -> tuple[str, list[str]]:
    """Write every output of a run to `out` (results.csv, traces.csv, summary.md, curves.png
    and, with two or more damage ratios, robustness.png; each atomically), so any run, also
    a training script's, can be merged; return summary.md's R table and the names written."""
    write_results(out / "results.csv", rows)
    write_traces(out / "traces.csv", rows)
    r_table = write_summary(out / "summary.md", rows, context, reference)
    plot_curves(out / "curves.png", rows)
    written = ["results.csv", "traces.csv", "summary.md", "curves.png"]
    if plot_robustness(out / "robustness.png", rows):
        written.append("robustness.png")
    else:
        (out / "robustness.png").unlink(missing_ok=True)  # an earlier run's, which these rows do not give
    return r_table, written


def swarm_line(
    nodes: int, horizon: int, topology: str | None = None, budget: int = 1, budget_given: int | str = 1
) -> str:
    """The "swarm:" context line of summary.md, which --merge compares between runs (the
    budget is named only when it is not the paper's one action per step, so B = 1 runs
    merge with runs of earlier versions)."""
    swarm = (
        f"topology file {topology} (seeds vary the attack only)"
        if topology
        else f"generated, {nodes} nodes, one realization per seed"
    )
    line = f"swarm: {swarm}; horizon {horizon} steps; f_b = {metrics.BASELINE_RATIO:g} f_0"
    if budget != 1:
        line += f"; budget {budget} actions per step" + (f" ({AUTO}: ceil(N / 185))" if budget_given == AUTO else "")
    return line
