"""Policies by name: the one table that command lines and nodes build policies from.

Built-in policies are plain names ("greedy"); learned ones are "kind:PATH", a checkpoint
of that kind (`LEARNED_KINDS`; "learned:PATH" takes a checkpoint of any kind).
"""

from __future__ import annotations

import inspect

from .baselines import Greedy, KillChainOptimisation, MaxDegreeNode, RandomReconnection, SelfResistance, TwoStepGreedy
from .checkpoint import RENAMED_KINDS, check_checkpoint
from .ga import GeneticPlanner
from .policy import Policy
from .rollout import RolloutPlanner

# Built-in policies, constructed as factory(seed=..., **options).
_FACTORIES = {
    "sr": SelfResistance,
    "rn": RandomReconnection,
    "mdn": MaxDegreeNode,
    "greedy": Greedy,
    "greedy2": TwoStepGreedy,
    "kcom": KillChainOptimisation,
    "ga": GeneticPlanner,
    "rollout": RolloutPlanner,
}
POLICY_NAMES = tuple(_FACTORIES)  # ("sr", "rn", "mdn", "greedy", "greedy2", "kcom", "ga", "rollout")
LEARNED_KINDS = ("student", "teacher", "cgppo", "egcn", "wo-mge", "wo-mask", "kd-only", "pac-only", "learned")


def is_learned(name: str) -> bool:
    return name.partition(":")[0].strip().lower() in LEARNED_KINDS and ":" in name


def check_policy_name(name: str) -> None:
    """What can be checked of a policy name without building it: a known name, or a learned
    kind with a checkpoint whose file and header are valid (`checkpoint.check_checkpoint`:
    no weights read, no torch imported). ValueError (CheckpointError) saying what is wrong;
    `make_policy` still refuses what only loading the weights shows."""
    text = name.strip()
    if ":" in text:
        kind, path = _learned_name(text)
        check_checkpoint(path, None if kind == "learned" else kind)
        return
    if text.lower() not in _FACTORIES:
        make_policy(text)  # raises the ValueError listing the valid names


def _learned_name(text: str) -> tuple[str, str]:
    """(kind, path) of "kind:PATH"; ValueError for an unknown kind or no path."""
    kind, _, path = text.partition(":")
    kind = kind.strip().lower()
    if kind in RENAMED_KINDS:
        raise ValueError(
            f"{text!r}: the kind {kind!r} is now {RENAMED_KINDS[kind]!r} (the teacher without its meta-path mask; the "
            f"paper's w/o MPA is the teacher alone, teacher:PATH)"
        )
    if kind not in LEARNED_KINDS:
        raise ValueError(
            f"unknown learned policy kind {kind!r} in {text!r}: valid kinds are {', '.join(LEARNED_KINDS)}"
        )
    if not path:
        raise ValueError(f"{text!r}: give a checkpoint path after '{kind}:'")
    return kind, path


def make_policy(name: str, seed: int = 0, **options) -> Policy:
    """A fresh policy by name, e.g. make_policy("ga", seed=3, population=20).

    Raises ValueError for an unknown name (listing the valid ones) or an option the policy
    does not take.
    """
    text = name.strip()
    if ":" in text:
        return _learned(text, seed, **options)
    key = text.lower()
    factory = _FACTORIES.get(key)
    if factory is None:
        hint = (
            f"; a learned policy is a checkpoint, {key}:PATH"
            if key in LEARNED_KINDS
            else ", or a checkpoint as KIND:PATH (student:PATH, teacher:PATH, ...)"
        )
        raise ValueError(f"unknown policy {name!r}: valid names are {', '.join(POLICY_NAMES)}{hint}")
    try:
        inspect.signature(factory).bind(seed=seed, **options)
    except TypeError as error:
        raise ValueError(f"policy {key!r} does not take these options {sorted(options)}: {error}") from None
    return factory(seed=seed, **options)


def _learned(text: str, seed: int, **options) -> Policy:
    """ "kind:PATH" -> the checkpoint's agent as a policy (CheckpointError, a ValueError, if unusable).
    Options: sample=True samples actions instead of taking the most likely one; shortlist=K
    decodes a shortlist head with K nodes instead of its checkpoint's; reencode=True
    re-encodes the state before each later choice of an action list (`LearnedPolicy`)."""
    unknown = sorted(set(options) - {"sample", "shortlist", "reencode"})
    if unknown:
        raise ValueError(
            f"learned policy {text!r} does not take these options {unknown}: only 'sample', 'shortlist' and 'reencode'"
        )
    kind, path = _learned_name(text)
    check_checkpoint(
        path, None if kind == "learned" else kind
    )  # the path and header first: seconds before the weights would say

    from .agent import load_agent  # torch is imported only when a learned policy is asked for
    from .learned_policy import LearnedPolicy

    agent, checkpoint = load_agent(path, None if kind == "learned" else kind)
    return LearnedPolicy(
        agent, name=checkpoint.kind, sample=bool(options.get("sample", False)), seed=seed, shortlist=options.get("shortlist"),
        reencode=bool(options.get("reencode", False)),
    )  # fmt: skip
