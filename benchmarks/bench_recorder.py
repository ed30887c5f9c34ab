"""Recording throughput: what crash safety (and the codecs' bounds) cost the recorder.

The recorder's work per message is: decode it (to route it by episode), then write it into
its episode's bag. This times exactly that, without DDS, on one MA-50 episode per size as
the live system publishes it (51 graphs of 18 KB at 185 nodes, of 990 KB at 10,000; the
failure batches, metrics, no-op actions and the summary), serialised beforehand:

- baseline: the code before issue 17 (the `aus_msgs_py` of git revision `--baseline`,
  loaded from git into a module of its own): rosbags' Writer, closed at the end, nothing
  on disk before, and the codecs without bounds;
- crash-safe, as live: today's BagWriter and codecs, the bag flushed (written, fsynced,
  metadata.yaml) when FLUSH_S of simulated time has passed since the oldest unflushed
  message, the recorder's rule, with one step taking `--step-s` seconds of that clock
  (default 0.02 s at 185 nodes, lockstep Greedy; 1 s at 10,000, the student's step; so a
  flush every 25 steps at 185 nodes and every step at 10,000), and at the summary;
- crash-safe, a flush every step: the most flushes the recorder's rule can give (a step of
  FLUSH_S or longer);
- the same without fsync (to show what the fsyncs cost on this disk).

The variants run interleaved, `--repeats` times each, into `--out`/bags (removed after each
run); the report gives the median time per episode, MB/s and messages/s, the ratio to the
baseline and the extra milliseconds per step.

    python benchmarks/bench_recorder.py --sizes 185,10000 --out runs/bench
"""

from __future__ import annotations

import argparse
import importlib
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rclpy.serialization import serialize_message
from report import add_out_argument, write_report

from aus_msgs_py import bag, topics
from aus_msgs_py.messages import ActionList, EpisodeSummary, Failure, FailureBatch, StepMetrics
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.snapshot import snapshot_of
from aus_sim.topology import generate

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "ros2_ws/src/aus_msgs_py/aus_msgs_py"
BASELINE = "3f8ccdc"  # the commit before the crash-safe writer and the bounded codecs
DEFAULT_STEP_S = {185: 0.02, 10000: 1.0}


def load_baseline(rev: str, into: Path):
    """`aus_msgs_py.bag` as it was at git revision `rev`, imported as the package aus_msgs_py_baseline."""
    package = into / "aus_msgs_py_baseline"
    package.mkdir(parents=True)
    for name in ("__init__.py", "bag.py", "codecs.py", "messages.py", "topics.py"):
        try:
            text = subprocess.run(
                ["git", "show", f"{rev}:{PACKAGE}/{name}"], cwd=REPO, capture_output=True, text=True, check=True
            ).stdout
        except (OSError, subprocess.CalledProcessError) as error:
            sys.exit(
                f"bench_recorder: cannot read {PACKAGE}/{name} at revision {rev} from git: {getattr(error, 'stderr', '') or error}"
            )
        (package / name).write_text(text)
    sys.path.insert(0, str(into))
    return importlib.import_module("aus_msgs_py_baseline.bag")


def episode_messages(n: int, seed: int = 1) -> list[tuple[str, bytes, int]]:
    """(topic, CDR bytes, step) of one MA-50 episode of n nodes with no-op actions, in the step protocol's order."""
    spec = EpisodeSpec(generate(n, seed), "MA", 0.5, seed)
    run, out, k = Episode(spec), [], 0

    def add(obj, step):
        topic = bag._topic_of(obj)
        out.append((topic, serialize_message(topics.TOPICS[topic].encode(obj)), step))

    add(snapshot_of(run.state, k, 1, spec.horizon), 0)
    while not run.done:
        t = run.t + 1
        add(ActionList.of(k, t, t, None, "noop", 1000), t)
        report = run.step(None)
        if len(report.removed):
            add(
                FailureBatch(
                    k, t, t, tuple(Failure(int(v), spec.topology.names[v], "attack MA") for v in report.removed)
                ),
                t,
            )
        add(StepMetrics(k, t, t, float(report.f), float(run.f0), float(run.resilience_so_far())), t)
        add(snapshot_of(run.state, k, t, spec.horizon), t)
    r = run.result()
    add(EpisodeSummary(k, "MA", 0.5, seed, r.R, r.R_auc, run.t, 0, 0, 0, 0), run.t)
    return out


class SimulatedClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def record(module, path: Path, messages, mode: str, step_s: float) -> float:
    """Seconds to decode and write one episode into a new bag at `path`, as the recorder does."""
    clock = SimulatedClock()
    started = time.perf_counter()
    if mode == "baseline":
        writer = module.BagWriter(path).open()
    else:
        writer = module.BagWriter(path, flush_on_write=False, fsync=mode != "every step, no fsync", clock=clock).open()
    last_step = 0
    for topic, data, step in messages:
        obj = module.decode(topic, data)  # the routing decode
        if step != last_step:  # a new step begins: the clock moves on by one step
            clock.now += step_s if mode == "crash-safe, as live" else bag.FLUSH_S
            last_step = step
            if mode != "baseline":
                writer.flush_due()
        writer.write(topic, data, step)
        if mode != "baseline" and isinstance(obj, EpisodeSummary):
            writer.flush()
    writer.close()
    return time.perf_counter() - started


MODES = ("baseline", "crash-safe, as live", "crash-safe, every step", "every step, no fsync")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="185,10000", help="comma-separated node counts (default: 185,10000)")
    parser.add_argument("--repeats", type=int, default=5, help="episodes recorded per size and variant (default: 5)")
    parser.add_argument("--step-s", default="", metavar="N:S,...", help="seconds per live step for the as-live flushes, per size "
                        f"(default: {', '.join(f'{n}:{s:g}' for n, s in DEFAULT_STEP_S.items())}; other sizes 0.1)")  # fmt: skip
    parser.add_argument(
        "--baseline",
        default=BASELINE,
        metavar="REV",
        help=f"git revision of the code to compare with (default: {BASELINE})",
    )
    add_out_argument(parser)
    args = parser.parse_args(argv)
    try:
        sizes = [int(s) for s in args.sizes.split(",")]
        step_s = {
            **DEFAULT_STEP_S,
            **{int(k): float(v) for k, v in (p.split(":") for p in args.step_s.split(",") if p)},
        }
    except ValueError:
        parser.error("--sizes must be integers and --step-s N:SECONDS pairs")
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    work = Path(tempfile.mkdtemp(prefix="bench_recorder_"))
    old = load_baseline(args.baseline, work / "code")
    bags = args.out / "bench_recorder_bags"
    shutil.rmtree(bags, ignore_errors=True)
    rows = []
    try:
        for n in sizes:
            messages = episode_messages(n)
            size_mb = sum(len(d) for _, d, _ in messages) / 1e6
            steps = messages[-1][2]
            times = {mode: [] for mode in MODES}
            for k in range(args.repeats):
                for mode in MODES:
                    path = bags / f"{n}-{k}-{MODES.index(mode)}"
                    times[mode].append(
                        record(old if mode == "baseline" else bag, path, messages, mode, step_s.get(n, 0.1))
                    )
                    shutil.rmtree(path)
            base = float(np.median(times["baseline"]))
            for mode in MODES:
                median = float(np.median(times[mode]))
                rows.append({"nodes": n, "variant": mode, "messages": len(messages), "mb": round(size_mb, 2), "repeats": args.repeats,
                             "step_s": step_s.get(n, 0.1) if mode == "crash-safe, as live" else None,
                             "median_s": median, "mb_per_s": size_mb / median, "messages_per_s": len(messages) / median,
                             "x_baseline": median / base, "extra_ms_per_step": (median - base) * 1e3 / steps})  # fmt: skip
    finally:
        shutil.rmtree(bags, ignore_errors=True)
        shutil.rmtree(work, ignore_errors=True)
    lines = ["| nodes | variant | MB per episode | episode median s | MB/s | messages/s | x baseline | extra ms per step |",
             "|---:|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for r in rows:
        variant = r["variant"] + (f" (a step = {r['step_s']:g} s)" if r["step_s"] else "")
        lines.append(f"| {r['nodes']} | {variant} | {r['mb']:.2f} | {r['median_s']:.3f} | {r['mb_per_s']:.0f} | {r['messages_per_s']:.0f} | "
                     f"{r['x_baseline']:.2f} | {r['extra_ms_per_step']:+.2f} |")  # fmt: skip
    write_report(args.out, "bench_recorder", rows, lines)


if __name__ == "__main__":
    main()
