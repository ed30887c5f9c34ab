"""Topology seed ranges: training and evaluation never share a topology (SPEC 2.1, 5).

Training draws generator seeds from `TRAIN_SEEDS`; evaluation topology k uses seed
`EVAL_SEED_START + k`, past the end of the training range. The top of the training range,
`VALIDATION_SEEDS`, is held out for model selection during training: training episodes
are drawn from `TRAIN_DRAW_SEEDS`, the rest.
"""

from __future__ import annotations

TRAIN_SEEDS = range(0, 1_000_000)
EVAL_SEED_START = 1_000_000
VALIDATION_SEEDS = range(990_000, TRAIN_SEEDS.stop)
TRAIN_DRAW_SEEDS = range(TRAIN_SEEDS.start, VALIDATION_SEEDS.start)


def eval_seeds(n: int, start: int = EVAL_SEED_START) -> range:
    """The n evaluation topology seeds start, start + 1, ..., all outside `TRAIN_SEEDS`."""
    if n < 0:
        raise ValueError(f"n must be non-negative, got {n}")
    if start < TRAIN_SEEDS.stop:
        raise ValueError(
            f"evaluation seeds must start at {TRAIN_SEEDS.stop} or later (the training range ends there), got {start}"
        )
    return range(start, start + n)
