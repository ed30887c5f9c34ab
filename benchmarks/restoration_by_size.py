"""Restoration rate and mean R per cell, side by side for aus-eval runs at different sizes
or budgets (SPEC 2.7: does B = auto keep a large swarm about as hard as the 185-node one?).

    python benchmarks/restoration_by_size.py runs/budget-185 runs/budget-1000 --policy greedy

Each run is an aus-eval --out folder; its label is the folder name. Per cell the table shows
the share of episodes reaching f_b and the mean R, and for every run after the first the
difference in restoration rate from the first, in points.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from aus_policy.evaluate import UsageError, cell_label, read_run


def cell_stats(rows: list[dict], policy: str) -> dict[tuple[str, float], tuple[float, float, int, set]]:
    """(scenario, damage) -> (restoration rate, mean R, episodes, budgets) of `policy`'s successful episodes."""
    cells: dict[tuple[str, float], list[dict]] = {}
    for row in rows:
        if row["policy"] == policy and not row["error"]:
            cells.setdefault((row["scenario"], row["damage"]), []).append(row)
    return {cell: (float(np.mean([r["restored"] for r in mine])), float(np.mean([r["R"] for r in mine])), len(mine), {r["budget"] for r in mine})
            for cell, mine in cells.items()}  # fmt: skip


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="aus-eval --out folders, the first is the reference")
    parser.add_argument("--policy", default="greedy", help="the policy label to compare (default: greedy)")
    args = parser.parse_args(argv)
    try:
        stats = [cell_stats(read_run(run), args.policy) for run in args.runs]
    except UsageError as error:
        parser.error(str(error))
    if not all(stats):
        parser.error(
            f"no successful {args.policy} episodes in {', '.join(str(r) for r, s in zip(args.runs, stats) if not s)}"
        )
    cells = [cell for cell in stats[0] if all(cell in s for s in stats)]
    budgets = [", ".join(str(b) for b in sorted(set().union(*(v[3] for v in s.values())))) for s in stats]
    head = " | ".join(f"{run.name} (B {b}): restored, R" for run, b in zip(args.runs, budgets))
    lines = [f"| cell | {head} | " + " | ".join(f"Δ restored {run.name}" for run in args.runs[1:]) + " |",
             "|---|" + "---|" * (2 * len(args.runs) - 1)]  # fmt: skip
    for cell in [*cells, None]:
        values = [s[cell] if cell else _overall(s, cells) for s in stats]
        shown = " | ".join(f"{100 * rate:.0f} % ({n}), {R:.3f}" for rate, R, n, _ in values)
        deltas = " | ".join(f"{100 * (v[0] - values[0][0]):+.0f}" for v in values[1:])
        lines.append(f"| {cell_label(*cell) if cell else 'all'} | {shown} | {deltas} |")
    print(f"{args.policy}: restoration rate (episodes) and mean R per cell\n")
    print("\n".join(lines))


def _overall(stats: dict, cells: list) -> tuple[float, float, int, set]:
    n = sum(stats[c][2] for c in cells)
    return (
        sum(stats[c][0] * stats[c][2] for c in cells) / n,
        sum(stats[c][1] * stats[c][2] for c in cells) / n,
        n,
        set(),
    )


if __name__ == "__main__":
    main()
