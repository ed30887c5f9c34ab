"""Policies by name: the one table that command lines and nodes build policies from."""

from __future__ import annotations

import inspect

from .baselines import Greedy, KillChainOptimisation, MaxDegreeNode, RandomReconnection, SelfResistance
from .ga import GeneticPlanner
from .policy import Policy

# Built-in policies, constructed as factory(seed=..., **options).
_FACTORIES = {
    "sr": SelfResistance,
    "rn": RandomReconnection,
    "mdn": MaxDegreeNode,
    "greedy": Greedy,
    "kcom": KillChainOptimisation,
    "ga": GeneticPlanner,
}
POLICY_NAMES = tuple(_FACTORIES)  # ("sr", "rn", "mdn", "greedy", "kcom", "ga")


def make_policy(name: str, seed: int = 0, **options) -> Policy:
    """A fresh policy by name, e.g. make_policy("ga", seed=3, population=20).

    Raises ValueError for an unknown name (listing the valid ones) or an option the policy
    does not take.
    """
    text = name.strip()
    # Learned policies will be named "kind:argument" (a checkpoint path, case kept): split them off here.
    key = text.lower()
    factory = _FACTORIES.get(key)
    if factory is None:
        raise ValueError(f"unknown policy {name!r}: valid names are {', '.join(POLICY_NAMES)}")
    try:
        inspect.signature(factory).bind(seed=seed, **options)
    except TypeError as error:
        raise ValueError(f"policy {key!r} does not take these options {sorted(options)}: {error}") from None
    return factory(seed=seed, **options)
