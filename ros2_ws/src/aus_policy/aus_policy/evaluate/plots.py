"""curves.png (mean f_t / f_0 over time in the first cell) and robustness.png (mean R against
the damage ratio, a panel per scenario).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aus_sim import metrics
from aus_sim.attacks import FIRST_ATTACK_STEP, LAST_ATTACK_STEP
from aus_sim.outputs import save_figure

from .results import _grid, _select, cell_label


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
            ax.plot((traces / traces[:, :1]).mean(axis=0), linewidth=2, label=p)
    baseline = metrics.BASELINE_RATIO
    ax.axhline(baseline, color="0.3", linestyle="--", linewidth=1.2, label=f"$f_b = {baseline:g}\\, f_0$")
    ax.axvspan(FIRST_ATTACK_STEP, LAST_ATTACK_STEP, color="0.9", zorder=0, label="attack steps")
    horizon = max(len(r["trace"]) for r in rows) - 1
    ax.set(xlim=(0, horizon), ylim=(0, 1.05), xlabel="step $t$", ylabel="mean $f_t / f_0$")
    ax.set_title(f"{cell_label(*cell)}: mean performance over {n_seeds} seeds")
    ax.grid(alpha=0.3)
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
    colours = {p: plt.get_cmap("tab10")(i % 10) for i, p in enumerate(policies)}
    fig, axes = plt.subplots(
        1, len(series), figsize=(3.2 * len(series) + 2.2, 3.6), dpi=120, sharey=True, squeeze=False
    )
    for ax, (scenario, per_policy) in zip(axes[0], series.items()):
        for p, points in per_policy.items():
            if not points:
                continue
            damage, mean, std = (np.array(column) for column in zip(*points))
            ax.plot(100 * damage, mean, "o-", color=colours[p], linewidth=1.6, markersize=3.5, label=p)
            ax.fill_between(100 * damage, mean - std, mean + std, color=colours[p], alpha=0.10, linewidth=0)
        ax.set(title=scenario, xlabel="damage (%)", ylim=(0, 1.02))
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("resilience R (mean ± std over seeds)")
    axes[0][-1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return True
