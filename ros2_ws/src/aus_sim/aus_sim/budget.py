"""The action budget B: recovery actions a policy may send per step (SPEC 2.7).

B = 1 is the paper's setting and the default everywhere. `auto` scales B with the swarm:
**B = ceil(N / 185)**, one action per 185 nodes (the paper's demo network), so B = 1 at
185 nodes, 6 at 1,000 and 55 at 10,000: the failures a swarm suffers grow with N, and so
does the work it may do per step.
"""

from __future__ import annotations

import math
import numbers

from .topology import DEMO_NODES

AUTO = "auto"
NODES_PER_ACTION = DEMO_NODES  # [R] the `auto` rule: one action per step per 185 nodes
HELP = (
    "recovery actions per step, B (SPEC 2.7): a positive integer, or auto = ceil(N / 185) for the swarm's N nodes "
    "(1 at the paper's 185, 6 at 1,000, 55 at 10,000)"
)  # the --budget help of every command


def check_budget(budget) -> int:
    """`budget` as an int if it is a positive integer; ValueError otherwise."""
    if not isinstance(budget, numbers.Integral) or isinstance(budget, bool):
        raise ValueError(f"the action budget must be a positive integer, got {budget!r}")
    if budget < 1:
        raise ValueError(f"the action budget must be at least 1 action per step, got {budget}")
    return int(budget)


def auto_budget(n_nodes: int) -> int:
    """ceil(N / 185): 1 at the paper's 185 nodes (module docstring)."""
    if n_nodes < 1:
        raise ValueError(f"a swarm has at least one node, got {n_nodes}")
    return math.ceil(n_nodes / NODES_PER_ACTION)


def parse_budget(text) -> int | str:
    """A budget as given (`N`, a positive integer, or `auto`), checked but not yet resolved:
    `auto` stays "auto" until the swarm size is known. ValueError for anything else."""
    if isinstance(text, str):
        word = text.strip().lower()
        if word == AUTO:
            return AUTO
        try:
            value = int(word)
        except ValueError:
            raise ValueError(f"the action budget is a positive integer or '{AUTO}', got {text!r}") from None
        return check_budget(value)
    return check_budget(text)


def resolve_budget(budget, n_nodes: int) -> int:
    """B for a swarm of `n_nodes`: `budget` (int or text) as a positive int, `auto` = ceil(N / 185)."""
    parsed = parse_budget(budget)
    return auto_budget(n_nodes) if parsed == AUTO else parsed
