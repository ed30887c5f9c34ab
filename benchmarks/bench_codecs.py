"""Message-contract benchmark: encode + CDR serialise + deserialise + decode per topic.

Measured at several swarm sizes on a state six steps into an MA-50 attack (the graph
message grows with the swarm; the others do not). The action list is timed with one
action (the paper's B = 1) and, where it is larger, with B = auto = ceil(N / 185) actions
(55 at 10,000 nodes; SPEC 2.7): B failed nodes, each with a distinct acting node.
Median and p99 over many repetitions. Also the cost of authentication (`aus_msgs_py.auth`,
issue 17): signing an encoded message and verifying a received one (HMAC-SHA256), each
timed on its own next to the encoding alone, in the same run, and as a ratio to it.

    python benchmarks/bench_codecs.py --sizes 185,10000 --out runs/bench
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from rclpy.serialization import deserialize_message, serialize_message
from report import add_out_argument, write_report

from aus_msgs_py import topics
from aus_msgs_py.auth import Authenticator
from aus_msgs_py.messages import ActionList, AppliedActions, Failure, FailureBatch, StepMetrics
from aus_sim.budget import auto_budget
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.snapshot import snapshot_of
from aus_sim.topology import generate

KEY = b"bench_codecs key, not a secret"


def round_trip_ms(topic: topics.Topic, sample, repeats: int) -> tuple[dict[str, list[float]], int]:
    """Per repetition (ms): encode + CDR + decode (unsigned, as before authentication), and on their own
    encode, sign (seal) and verify (a fresh receiver each time: a repeated message would be a replay)."""
    times, size, signer = {"round_trip": [], "encode": [], "sign": [], "verify": []}, 0, Authenticator(KEY)
    for _ in range(repeats):
        t0 = time.perf_counter()
        payload = serialize_message(topic.encode(sample))
        topic.decode(deserialize_message(payload, topic.msg_type))
        times["round_trip"].append((time.perf_counter() - t0) * 1e3)
        size = len(payload)
        t0 = time.perf_counter()
        msg = topic.encode(sample)
        t1 = time.perf_counter()
        signer.seal(topic.name, msg)
        t2 = time.perf_counter()
        received, receiver = deserialize_message(serialize_message(msg), topic.msg_type), Authenticator(KEY)
        t3 = time.perf_counter()
        receiver.verify(topic.name, received)
        t4 = time.perf_counter()
        for key, dt in (("encode", t1 - t0), ("sign", t2 - t1), ("verify", t4 - t3)):
            times[key].append(dt * 1e3)
    return times, size


def applied(actions: list[tuple[int, int]]) -> AppliedActions:
    """What the simulator reports for step 7 when it applied `actions` (/aus/applied)."""
    return AppliedActions(0, 7, 0, tuple(v for v, _ in actions), tuple(u for _, u in actions), "greedy")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="185,10000", help="comma-separated node counts (default: 185,10000)")
    parser.add_argument(
        "--repeats", type=int, default=300, help="encodings and decodings timed per message and size (default: 300)"
    )
    add_out_argument(parser)
    args = parser.parse_args(argv)
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        episode = Episode(EpisodeSpec(generate(n, 1), "MA", 0.5, 1))
        for _ in range(6):
            episode.step(None)
        failed = np.flatnonzero(episode.state.failed_at >= 0)[:100]
        budget = auto_budget(n)
        actions = [(int(v), int(n - 1 - v)) for v in np.flatnonzero(episode.state.failed_at >= 0)[:budget]]
        samples = [
            (topics.GRAPH, None, snapshot_of(episode.state, 0, time.time_ns(), episode.spec.horizon, budget)),
            (
                topics.FAILURES,
                None,
                FailureBatch(
                    0, 6, 0, tuple(Failure(int(k), episode.state.topology.names[k], "attack MA") for k in failed)
                ),
            ),
            (topics.ACTION, 1, ActionList.of(0, 7, 0, actions[:1], "greedy", 12345)),
            *([(topics.ACTION, len(actions), ActionList.of(0, 7, 0, actions, "greedy", 12345))] if budget > 1 else []),
            (topics.APPLIED, 1, applied(actions[:1])),
            *([(topics.APPLIED, len(actions), applied(actions))] if budget > 1 else []),
            (topics.METRICS, None, StepMetrics(0, 6, 0, 40.0, 90.0, 0.5)),
        ]
        repeats = max(20, args.repeats * 185 // n) if n > 185 else args.repeats
        for name, count, sample in samples:
            reps = (
                args.repeats if name in (topics.ACTION, topics.APPLIED) else repeats
            )  # a list does not grow with the swarm beyond its B
            times, size = round_trip_ms(topics.TOPICS[name], sample, reps)
            medians = {key: float(np.median(values)) for key, values in times.items()}
            rows.append({"nodes": n, "topic": name, "actions": count, "bytes": size, "repeats": reps,
                         "median_ms": medians["round_trip"], "p99_ms": float(np.percentile(times["round_trip"], 99)),
                         "encode_ms": medians["encode"], "sign_ms": medians["sign"], "verify_ms": medians["verify"],
                         "sign_x_encode": medians["sign"] / medians["encode"], "verify_x_encode": medians["verify"] / medians["encode"]})  # fmt: skip
    lines = ["| nodes | topic | carrier | bytes | encode+decode median / p99 ms | encode / sign / verify median ms | sign, verify x encode |",
             "|---:|---|---|---:|---:|---:|---:|"]  # fmt: skip
    for r in rows:
        topic = f"{r['topic']} ({r['actions']} action{'s' * (r['actions'] != 1)})" if r["actions"] else r["topic"]
        lines.append(f"| {r['nodes']} | {topic} | {topics.TOPICS[r['topic']].type_name} | {r['bytes']} | {r['median_ms']:.3f} / {r['p99_ms']:.3f} "
                     f"| {r['encode_ms']:.3f} / {r['sign_ms']:.3f} / {r['verify_ms']:.3f} | {r['sign_x_encode']:.2f}, {r['verify_x_encode']:.2f} |")  # fmt: skip
    write_report(args.out, "bench_codecs", rows, lines)


if __name__ == "__main__":
    main()
