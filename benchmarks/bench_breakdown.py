"""Where a learned policy's decision time goes: wall time per decision of its parts.

Each policy plays MA-50 episodes (topology seeds from the evaluation range) with timers
around the functions below; only time spent inside `act` counts. Times are inclusive and
nest: the observation contains the node features and E_k, and for joint heads (teacher,
CGPPO, ...) also the previews of every feasible pair; the student previews its
shortlisted nodes' candidates after encoding. Timer overhead is a few microseconds per
call, so compare parts, not these totals with bench_policies.py.

    python benchmarks/bench_breakdown.py --sizes 185,1000 --policies student:models/student.ckpt,teacher:models/teacher.ckpt
"""

from __future__ import annotations

import argparse
import time
from contextlib import contextmanager

import torch
from report import decision_time_arguments, provenance, shipped_models, write_report

from aus_policy import learned_policy
from aus_policy.agent import Agent
from aus_policy.evaluate import policy_labels
from aus_policy.policy_head import PairPolicyHead
from aus_policy.registry import make_policy
from aus_sim import observation
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.seeds import eval_seeds
from aus_sim.swarm import SwarmState
from aus_sim.topology import generate

PARTS = {  # label: (owner, attribute) of the function timed
    "observation": (learned_policy, "observe"),
    "node features": (observation, "node_features"),
    "meta-path pairs E_k": (SwarmState, "metapath_pairs"),
    "feasible set": (SwarmState, "feasible"),
    "pair previews": (SwarmState, "previews_of"),
    "encoder (MGE + orphan attention)": (Agent, "encode"),
    "pair head": (PairPolicyHead, "pair_logits"),
}


@contextmanager
def timers():
    """Seconds spent in each of PARTS while `inside[0]` is true (the caller sets it around `act`)."""
    totals, inside, originals = dict.fromkeys(PARTS, 0.0), [False], {}
    for label, (owner, name) in PARTS.items():
        originals[label] = original = getattr(owner, name)

        def timed(*args, _original=original, _label=label, **kwargs):
            if not inside[0]:
                return _original(*args, **kwargs)
            start = time.perf_counter()
            try:
                return _original(*args, **kwargs)
            finally:
                totals[_label] += time.perf_counter() - start

        setattr(owner, name, timed)
    try:
        yield totals, inside
    finally:
        for label, (owner, name) in PARTS.items():
            setattr(owner, name, originals[label])


def breakdown(policy_name: str, nodes: int, episodes: int) -> tuple[float, dict[str, float]]:
    """(mean ms per decision, mean ms per decision of each part)."""
    decisions, total = 0, 0.0
    with timers() as (totals, inside):
        for seed in eval_seeds(episodes):
            spec = EpisodeSpec(generate(nodes, seed), "MA", 0.5, seed)
            policy, episode = make_policy(policy_name, seed=seed), Episode(spec)
            policy.reset(spec)
            while not episode.done:
                inside[0] = True
                start = time.perf_counter()
                action = policy.act(episode.state)
                total += time.perf_counter() - start
                inside[0] = False
                decisions += 1
                episode.step(action)
    return total / decisions * 1e3, {label: seconds / decisions * 1e3 for label, seconds in totals.items()}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    args, sizes, names = decision_time_arguments(parser, ",".join(shipped_models()), 2, argv)
    torch.set_num_threads(args.threads)
    labels = policy_labels(names)
    rows = []
    for nodes in sizes:
        for name in names:
            mean_ms, parts = breakdown(name, nodes, args.episodes)
            rows.append({"nodes": nodes, "policy": labels[name], "decision_ms": mean_ms, **parts})
    lines = ["| nodes | policy | decision ms | " + " | ".join(PARTS) + " |", "|---:|---|---:|" + "---:|" * len(PARTS)]
    lines += [
        f"| {r['nodes']} | {r['policy']} | {r['decision_ms']:.2f} | " + " | ".join(f"{r[p]:.2f}" for p in PARTS) + " |"
        for r in rows
    ]
    lines += ["", provenance("bench_breakdown.py", argv)]
    write_report(args.out, "bench_breakdown", rows, lines)


if __name__ == "__main__":
    main()
