"""Policy-head benchmark: time and peak memory of one decision after an MA attack.

One size per process (so the peak RSS is that size's): the attacked state (MA, 50 %, all
removals applied), its feasible pairs, their meta-path mask (timed on at most
`--mask-sample` pairs and extrapolated linearly when there are more), the MGE encoding,
the head's forward without gradients (acting) and forward + backward of -log p(a) - H
(a PPO update on one state), with the relaxed mask.

    python benchmarks/bench_policy_head.py --size 10000
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np
import torch

from aus_policy.mge import MGE, encode_state
from aus_policy.policy_head import PairPolicyHead, RelaxedMask
from aus_sim.attacks import LAST_ATTACK_STEP, plan_attack
from aus_sim.swarm import SwarmState
from aus_sim.topology import demo, generate


def timed(fn):
    start = time.perf_counter()
    result = fn()
    return result, time.perf_counter() - start


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=185, help="swarm size (default: 185)")
    parser.add_argument("--dim", type=int, default=128, help="embedding dimension (default: 128)")
    parser.add_argument("--chunk", type=int, default=65_536, help="pairs scored per chunk (default: 65536)")
    parser.add_argument(
        "--mask-sample", type=int, default=200_000, help="pairs whose meta-path mask is timed (default: 200000)"
    )
    args = parser.parse_args()

    torch.manual_seed(0)
    topology = demo() if args.size == 185 else generate(args.size, seed=0)
    state = SwarmState(topology)
    attack = plan_attack(topology, "MA", 0.5, seed=0)
    for step in range(1, LAST_ATTACK_STEP + 1):
        state.fail(attack.removed_at(step))
    report = {"size": args.size}
    (pv, pu), report["feasible_pairs_s"] = timed(state.feasible_pairs)
    report["pairs"] = len(pv)
    report["failed_with_candidates"] = len(state.feasible().nodes)
    sample = min(len(pv), args.mask_sample)
    mask, seconds = timed(lambda: state.metapath_mask(pv[:sample], pu[:sample]))
    report["metapath_mask_s"] = seconds * len(pv) / max(sample, 1)
    report["metapath_mask_extrapolated"] = sample < len(pv)
    if sample < len(pv):  # stand-in for the rest, at the sampled rate
        rest = np.random.default_rng(0).random(len(pv) - sample) < mask.mean()
        mask = np.concatenate([mask, rest])
    pv, pu, mask = torch.from_numpy(pv), torch.from_numpy(pu), torch.from_numpy(mask)

    mge, head = MGE(dim=args.dim), PairPolicyHead(dim=args.dim, hidden=args.dim, chunk_size=args.chunk)
    relaxed = RelaxedMask()
    with torch.no_grad():
        out, report["mge_s"] = timed(lambda: encode_state(mge, state, 50))
        dist, report["head_forward_s"] = timed(lambda: head.distribution(out.fused, out.state, pv, pu, mask, relaxed))
        _, report["sample_s"] = timed(dist.sample)
    report["rss_after_forward_gb"] = peak_rss_gb()

    def update():
        out = encode_state(mge, state, 50)
        dist = head.distribution(out.fused, out.state, pv, pu, mask, relaxed)
        (-dist.log_prob(dist.sample()) - 0.01 * dist.entropy()).backward()

    _, report["mge_plus_head_forward_backward_s"] = timed(update)
    report["peak_rss_gb"] = peak_rss_gb()
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in report.items()}))


if __name__ == "__main__":
    main()
