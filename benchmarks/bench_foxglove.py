"""The live view's conversion (`aus_policy.foxglove_view`): one graph snapshot to a Foxglove SceneUpdate, encoded.

Measured on a state six steps into an MA-50 attack, its first graph as the reference (so
the failed nodes' links show as lost), with B = auto actions applied in the step: the
conversion alone (`SwarmView.scene`) and with the protobuf encoding the server does on
logging, median and p99. The first conversion of a swarm also builds its layout (timed apart).

    python benchmarks/bench_foxglove.py --sizes 185,10000
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from aus_msgs_py.messages import AppliedActions
from aus_policy.foxglove_view import SwarmView
from aus_sim.budget import auto_budget
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.snapshot import snapshot_of
from aus_sim.topology import generate


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="185,10000", help="comma-separated node counts (default: 185,10000)")
    parser.add_argument("--repeats", type=int, default=20, help="conversions timed per size (default: 20)")
    args = parser.parse_args(argv)
    for n in (int(s) for s in args.sizes.split(",")):
        episode = Episode(EpisodeSpec(generate(n, 1), "MA", 0.5, 1))
        first = snapshot_of(episode.state, 0, time.time_ns(), episode.spec.horizon)
        for _ in range(6):
            episode.step(None)
        snapshot = snapshot_of(episode.state, 0, time.time_ns(), episode.spec.horizon)
        failed = np.flatnonzero(episode.state.failed_at >= 0)[: auto_budget(n)]
        applied = AppliedActions(0, 6, 0, failed.tolist(), (n - 1 - failed).tolist(), "bench")
        view = SwarmView()
        t0 = time.perf_counter()
        view.scene(first)
        layout_ms = (time.perf_counter() - t0) * 1e3
        convert, encode = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            scene = view.scene(snapshot, applied)
            t1 = time.perf_counter()
            size = len(scene.encode())
            convert.append((t1 - t0) * 1e3)
            encode.append((time.perf_counter() - t0) * 1e3)
        print(f"{n:>6} nodes, {len(snapshot.src):>6} links, {len(failed)} actions: first scene (with layout) {layout_ms:.1f} ms; "
              f"scene {np.median(convert):.1f} ms (p99 {np.percentile(convert, 99):.1f}), with encoding {np.median(encode):.1f} ms "
              f"(p99 {np.percentile(encode, 99):.1f}), {size / 1e6:.2f} MB")  # fmt: skip


if __name__ == "__main__":
    main()
