"""curves.png (mean f_t / f_0 over time in the first cell) and robustness.png (mean R against
the damage ratio, a panel per scenario); `policy_style`, one colour and marker per policy in
every figure, and `performance_axes`, the f_t / f_0 axes aus-run's plot shares.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aus_sim import metrics
from aus_sim.attacks import FIRST_ATTACK_STEP, LAST_ATTACK_STEP
from aus_sim.outputs import save_figure

from .results import _grid, _select, cell_label

# Every policy's colour and marker, the same in every figure: the MPGPD-RC family in reds and
# oranges, the other learned methods in blues and purples, the planners in greens, the heuristics
# in browns and greys. Other labels (a checkpoint named by hand) get the FALLBACK ones in turn.
POLICY_STYLES = {
    "student": ("#d62728", "o"),
    "teacher": ("#ff7f0e", "s"),
    "kd-only": ("#e377c2", "p"),
    "pac-only": ("#f7b6d2", "X"),
    "wo-mge": ("#8c2d04", "h"),
    "wo-mask": ("#fdae6b", "d"),
    "cgppo": ("#1f77b4", "^"),
    "egcn": ("#9467bd", "v"),
    "ga": ("#2ca02c", "D"),
    "rollout": ("#98df8a", "8"),
    "greedy": ("#000000", "x"),
    "greedy2": ("#525252", "+"),
    "kcom": ("#8c564b", "P"),
    "mdn": ("#17becf", "*"),
    "rn": ("#969696", "<"),
    "sr": ("#bcbd22", ">"),
}
FALLBACK_STYLES = [("#393b79", "o"), ("#637939", "s"), ("#8c6d31", "^"), ("#843c39", "v"), ("#7b4173", "D")]


def policy_style(label: str, others: list[str] | None = None) -> dict:
    """matplotlib keywords (color, marker) of a policy label; an unknown label takes the k-th
    fallback style, k its position among the unknown labels of `others` (the figure's policies)."""
    if label in POLICY_STYLES:
        colour, marker = POLICY_STYLES[label]
    else:
        unknown = [p for p in (others or [label]) if p not in POLICY_STYLES]
        k = unknown.index(label) if label in unknown else len(unknown)
        colour, marker = FALLBACK_STYLES[k % len(FALLBACK_STYLES)]
    return {"color": colour, "marker": marker}


def performance_axes(ax, horizon: int, title: str) -> None:
    """The axes of an f_t / f_0 plot: the baseline f_b, the attack steps shaded, the limits."""
    ax.axhline(
        metrics.BASELINE_RATIO,
        color="0.3",
        linestyle="--",
        linewidth=1.2,
        label=f"$f_b = {metrics.BASELINE_RATIO:g}\\, f_0$",
    )
    ax.axvspan(FIRST_ATTACK_STEP, LAST_ATTACK_STEP, color="0.9", zorder=0, label="attack steps")
    ax.set(xlim=(0, horizon), ylim=(0, 1.05), xlabel="step $t$", title=title)
    ax.grid(alpha=0.3)


def plot_curves(path: Path, rows: list[dict]) -> None:
    """Mean f_t / f_0 over time per policy, for the first scenario-damage cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    policies, cells = _grid(rows)
    cell = cells[0]
    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=120)
    n_seeds = 0
    for p in policies:
        traces = np.array([r["trace"] for r in _select(rows, p, cell)], dtype=float)
        if len(traces):
            n_seeds = len(traces)
            ax.plot((traces / traces[:, :1]).mean(axis=0), linewidth=2, markevery=5, markersize=4, label=p,
                    **policy_style(p, policies))  # fmt: skip
    horizon = max(len(r["trace"]) for r in rows) - 1
    performance_axes(ax, horizon, f"{cell_label(*cell)}: mean performance over {n_seeds} seeds")
    ax.set_ylabel("mean $f_t / f_0$")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def robustness_series(rows: list[dict]) -> dict[str, dict[str, list[tuple[float, float, float]]]]:
    """{scenario: {policy: [(damage, mean R, std R), ...] in damage order}} over the successful episodes."""
    policies, cells = _grid(rows)
    series: dict[str, dict[str, list[tuple[float, float, float]]]] = {}
    for scenario in dict.fromkeys(c[0] for c in cells):
        damages = sorted(d for c, d in cells if c == scenario)
        for p in policies:
            points = []
            for damage in damages:
                values = [float(r["R"]) for r in _select(rows, p, (scenario, damage))]
                if values:
                    points.append(
                        (damage, float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else 0.0)
                    )
            series.setdefault(scenario, {})[p] = points
    return series


def plot_robustness(path: Path, rows: list[dict]) -> bool:
    """Mean R ± std against the damage ratio, one panel per scenario (the paper's Fig. 4
    layout); written only when some scenario has two or more damage ratios."""
    series = robustness_series(rows)
    if not any(len(points) > 1 for per_policy in series.values() for points in per_policy.values()):
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    policies, _ = _grid(rows)
    fig, axes = plt.subplots(
        1, len(series), figsize=(3.2 * len(series) + 2.2, 3.6), dpi=120, sharey=True, squeeze=False
    )
    for ax, (scenario, per_policy) in zip(axes[0], series.items()):
        for p, points in per_policy.items():
            if not points:
                continue
            damage, mean, std = (np.array(column) for column in zip(*points))
            style = policy_style(p, policies)
            ax.plot(100 * damage, mean, "-", linewidth=1.6, markersize=4, label=p, **style)
            ax.fill_between(100 * damage, mean - std, mean + std, color=style["color"], alpha=0.10, linewidth=0)
        ax.set(title=scenario, xlabel="damage (%)", ylim=(0, 1.02))
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("resilience R (mean ± std over seeds)")
    axes[0][-1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return True
