"""Issue 17's figure for crash-safe recording: aus-record SIGKILLed at random moments.

For each swarm size, the live system runs as separate processes on a private ROS_DOMAIN_ID:
`aus-policy --policy greedy`, `aus-sim --mode lockstep --episodes 0` (MA at 50 %, until
stopped) and a **witness** `aus-record` that is never killed (what a recorder receives: the
ground truth). Then, `--kills` times, a **victim** `aus-record --out DIR_k` is started, and
once it has opened the bag of an episode that began after it started (it has caught up
with the history the other nodes deliver to a new subscriber) it is SIGKILLed after a random delay (uniform in
`--delay`, seeded by `--seed`). When all kills are done the system is stopped and each
victim's folder is read:

- every bag (a folder with metadata.yaml or an MCAP file) by rosbags' AnyReader, by the
  mcap reader (`make_reader(...).iter_messages()`) and by `read_episodes`: a reader that
  raises counts the bag as unreadable by it (target 0); read_episodes also says whether a
  bag is damaged (cut inside a record) or unclosed (killed between two flushes: not damage);
- the messages the witness received while the victim was up (on each topic from the
  victim's first message on it: its subscriptions match one by one, up to seconds apart,
  to the kill) are looked up in the victim's bags (by topic and bytes). A missing message
  is lost, unless a later one of its topic is in the bags: a kill costs only a tail (the
  bags hold a prefix of what the recorder received), so that one was never received (a
  gap, counted apart: dropped upstream, issue 17 part 3). A lost message belongs to a
  **closed** episode if that episode's summary reached the witness more than 1 s before
  the kill, else to the **open** one, which may lose its last second (`lost > 1 s before
  the kill` is the target 0 there);
- the closed episodes that the victim saw from their first graph must read `complete`.

`--baseline REV` runs the same kills against the recorder of git revision REV (its
`aus_msgs_py` loaded from git, run as `python -c ...`; default: none) for comparison. With
`--throughput-repeats N` (default 15; 0: skip) the report also has `bench_recorder.py`'s
table: the cost of crash safety in recording throughput at 185 and 10,000 nodes.

    python benchmarks/fault_recorder_kills.py --sizes 185,1000 --kills 20 --out runs/faults [--publish]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import bench_recorder
from live import BIN, LiveRunError, live_env, stop_process, tails, wait_until
from report import add_out_argument, publish_section, write_report

from aus_msgs_py import bag, topics
from aus_msgs_py.codecs import DecodeError
from aus_msgs_py.messages import EpisodeSummary

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs" / "results" / "faults.md"
WINDOW_S = 1.0  # the open episode may lose its last second
# what a closed episode's record needs to read complete: it is 'seen whole' by a victim that matched them all
WHOLE_EPISODE_TOPICS = (topics.GRAPH, topics.ACTION, topics.APPLIED, topics.METRICS, topics.EPISODE)
SECTION = "recorder-kills"  # this report's section of docs/results/faults.md (fault_attacks.py writes another)


def digest(topic: str, data: bytes) -> bytes:
    return hashlib.blake2b(topic.encode() + b"\0" + data, digest_size=16).digest()


def recorder_command(baseline: Path | None) -> list[str]:
    if baseline is None:
        return [str(BIN / "aus-record")]
    return [
        sys.executable,
        "-c",
        f"import sys; sys.path.insert(0, {str(baseline)!r}); from aus_msgs_py_baseline.recorder import main; sys.exit(main())",
    ]


def load_baseline(rev: str, into: Path) -> Path:
    """The recorder of git revision `rev` (with the package files it imports), as the package aus_msgs_py_baseline under `into`."""
    package = into / "aus_msgs_py_baseline"
    package.mkdir(parents=True)
    for name in ("__init__.py", "bag.py", "codecs.py", "messages.py", "topics.py", "recorder.py", "runtime.py"):
        try:
            text = subprocess.run(
                ["git", "show", f"{rev}:{bench_recorder.PACKAGE}/{name}"],
                cwd=REPO,
                capture_output=True,
                text=True,
                check=True,
            ).stdout
        except (OSError, subprocess.CalledProcessError) as error:
            sys.exit(
                f"fault_recorder_kills: cannot read {name} at revision {rev} from git: {getattr(error, 'stderr', '') or error}"
            )
        (package / name).write_text(text)
    return into


def newest_episode(folder: Path) -> int:
    """The highest episode number of the bags under `folder` (episode_0012 or episode_0012_1: 12); -1 if none."""
    return max((int(p.name.split("_")[1]) for p in folder.glob("episode_*")), default=-1)


def run_kills(
    nodes: int, kills: int, delay: tuple[float, float], rng: random.Random, work: Path, baseline: Path | None
) -> list[dict]:
    """The live system with a witness recorder; `kills` victims killed at random moments. One dict per kill."""
    domain = rng.randint(100, 200)
    env = live_env(domain, work / "ros_log")
    logs = work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    procs: list[subprocess.Popen] = []

    def start(name: str, argv: list[str]) -> subprocess.Popen:
        with open(logs / f"{name}.out", "w") as out, open(logs / f"{name}.err", "w") as err:
            proc = subprocess.Popen(argv, env=env, stdout=out, stderr=err)
        procs.append(proc)
        return proc

    witness_dir, runs = work / "witness", []
    try:
        start("policy", [str(BIN / "aus-policy"), "--policy", "greedy"])
        witness = start("witness", [str(BIN / "aus-record"), "--out", str(witness_dir)])
        sim = start("sim", [str(BIN / "aus-sim"), "--mode", "lockstep", "--nodes", str(nodes), "--scenario", "MA", "--damage", "0.5",
                            "--episodes", "0", "--step-timeout", "30", "--start-timeout", "120"])  # fmt: skip
        wait_until(
            lambda: any(witness_dir.glob("episode_*")),
            180,
            "the witness recorder's first bag",
            witness,
            logs / "witness.err",
        )
        for k in range(kills):
            out, last = work / f"victim_{k:02d}", newest_episode(witness_dir)
            victim = start(f"victim_{k:02d}", [*recorder_command(baseline), "--out", str(out)])
            # The clock starts once the victim has caught up: a bag of an episode that began after it started. Before,
            # it works through the history the other nodes deliver to a new subscriber (seconds on busy cores), and
            # what it has not yet taken from DDS no recorder could keep.
            wait_until(
                lambda: newest_episode(out) > last,
                120,
                f"victim {k}'s first live bag",
                victim,
                logs / f"victim_{k:02d}.err",
            )
            wait = rng.uniform(*delay)
            time.sleep(wait)  # the random moment of the kill is what is measured
            if victim.poll() is not None:
                raise LiveRunError(
                    f"victim {k} exited with status {victim.returncode} before its kill\n{tails(logs / f'victim_{k:02d}.err')}"
                )
            killed_ns = time.time_ns()
            victim.send_signal(signal.SIGKILL)
            victim.wait()
            runs.append({"kill": k, "dir": out, "killed_ns": killed_ns, "delay_s": wait})
            if sim.poll() is not None:
                raise LiveRunError(f"aus-sim exited with status {sim.returncode}\n{tails(logs / 'sim.err')}")
    finally:
        for proc in reversed(
            procs
        ):  # the simulator first (SIGTERM), then the witness (its bags closed), then the policy
            stop_process(proc, 60)
    return runs


def readers(folder: Path) -> dict:
    """What AnyReader, the mcap reader and read_episodes make of one bag folder."""
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out = {"anyreader": True, "mcap": True, "read_episodes": True, "damaged": False, "unclosed": False, "error": ""}
    try:
        with AnyReader([folder], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            sum(1 for _ in reader.messages())
    except Exception as error:
        out["anyreader"], out["error"] = False, f"AnyReader: {type(error).__name__}: {error}"
    try:
        [file] = folder.glob("*.mcap")
        with open(file, "rb") as stream:
            sum(1 for _ in make_reader(stream).iter_messages())
    except Exception as error:
        out["mcap"] = False
        out["error"] = out["error"] or f"mcap: {type(error).__name__}: {error}"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", bag.BagWarning)
            records = bag.read_episodes(folder)
        out["damaged"], out["unclosed"] = bool(records.warnings), bool(records.unclosed)
    except Exception as error:
        out["read_episodes"] = False
        out["error"] = out["error"] or f"read_episodes: {type(error).__name__}: {error}"
    return out


def raw_messages(folder: Path) -> list[tuple[bytes, int, int | None, bool, str]]:
    """(digest, log time, episode or None, is a summary, topic) of every message of every bag under `folder` that reads."""
    out = []
    for file in sorted(folder.rglob("*.mcap")):
        scan = bag.McapScan(file)
        for m in scan.messages():
            try:
                obj = bag.decode(m.topic, m.data, m.msgtype)
                episode, summary = obj.episode, isinstance(obj, EpisodeSummary)
            except DecodeError:
                episode, summary = None, False
            out.append((digest(m.topic, m.data), m.log_time, episode, summary, m.topic))
    return out


def analyse(run: dict, witness: list, summaries_at: dict[int, int]) -> dict:
    folder, killed = run["dir"], run["killed_ns"]
    bags = sorted(
        p for p in folder.iterdir() if p.is_dir() and (any(p.glob("*.mcap")) or (p / "metadata.yaml").exists())
    )
    checks = {b.name: readers(b) for b in bags}
    victim = raw_messages(folder)
    kept = {d for d, *_ in victim}
    # Each topic is expected from the victim's first message on it: its subscriptions match one by one, up to
    # seconds apart (issue 17, part 3). What the witness got on a topic before that is "not yet matched", not lost.
    matched: dict[str, int] = {}
    for _, t, _, _, topic in victim:
        matched[topic] = min(matched.get(topic, t), t)
    closed = {e for e, at in summaries_at.items() if at < killed - WINDOW_S * 1e9}
    first = min((t for _, t, *_ in victim), default=killed)
    window = [(d, t, e, topic) for d, t, e, _, topic in witness if first <= t <= killed]
    expected = [(d, t, e) for d, t, e, topic in window if topic in matched and t >= matched[topic]]
    unmatched = len(window) - len(expected)
    # A kill can only cost a tail: what a recorder has on disk is a prefix of what it received. A message missing
    # before a kept one of its topic was never received (dropped upstream: a recorder more than a topic's history
    # behind, e.g. 102 graphs on /aus/graph, loses the oldest; issue 17, part 3): a gap, counted apart.
    at = {d: t for d, t, *_ in witness}
    last_kept = {}
    for d, _, _, _, topic in victim:
        if d in at:
            last_kept[topic] = max(last_kept.get(topic, 0), at[d])
    topic_of = {d: topic for d, t, e, topic in window}
    missing = [(d, t, e) for d, t, e in expected if d not in kept]
    gaps = [x for x in missing if x[1] < last_kept.get(topic_of[x[0]], 0)]
    lost = [(t, e) for d, t, e in missing if t >= last_kept.get(topic_of[d], 0)]
    in_closed = [x for x in expected if x[2] in closed]
    open_ = [x for x in expected if x[2] not in closed]
    lost_closed = [t for t, e in lost if e in closed]
    lost_open = [t for t, e in lost if e not in closed]
    old = [t for t in lost_open if t < killed - WINDOW_S * 1e9]
    # the closed episodes the victim saw from their first message on, with every topic a complete record needs matched
    # (graphs, actions, applied actions, metrics and the summary: a summary topic matched after an episode's end leaves
    # that episode without its summary, not lost, but not complete either): complete?
    everything = max((matched.get(t, killed) for t in WHOLE_EPISODE_TOPICS), default=killed)
    first_at: dict[int, int] = {}
    for _, t, e, _, _ in witness:
        first_at[e] = min(first_at.get(e, t), t)
    whole = [e for e in closed if first_at.get(e, 0) >= everything]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", bag.BagWarning)
        try:
            records = {r.episode: r for r in bag.read_episodes(folder)} if any(folder.rglob("*.mcap")) else {}
        except bag.BagError:
            records = {}
    open_records = [r for e, r in records.items() if e not in closed and e in first_at and first_at[e] <= killed]
    # How far the victim's callbacks ran behind the witness's (same clock): what it had not yet taken from DDS dies with it.
    lags = sorted((t, t - at[d]) for d, t, *_ in victim if d in at)
    return {
        "kill": run["kill"], "delay_s": round(run["delay_s"], 3), "killed_ns": killed, "bags": len(bags),
        "last_kept_s": round((killed - max((t for _, t, *_ in victim), default=killed)) / 1e9, 3),  # the victim's last message on disk
        "lag_max_s": round(max((lag for _, lag in lags), default=0) / 1e9, 3), "lag_last_s": round((lags[-1][1] if lags else 0) / 1e9, 3),
        "unreadable_anyreader": sum(not c["anyreader"] for c in checks.values()), "unreadable_mcap": sum(not c["mcap"] for c in checks.values()),
        "unreadable_read_episodes": sum(not c["read_episodes"] for c in checks.values()), "damaged": sum(c["damaged"] for c in checks.values()),
        "unclosed": sum(c["unclosed"] for c in checks.values()),
        "errors": sorted({c["error"] for c in checks.values() if c["error"]}),
        "not_yet_matched": unmatched, "gaps": len(gaps), "gaps_closed": sum(1 for x in gaps if x[2] in closed),
        "expected_closed": len(in_closed), "lost_closed": len(lost_closed),
        "expected_open": len(open_), "lost_open": len(lost_open), "lost_open_older_than_1s": len(old),
        "lost_open_max_age_s": round(max((killed - t for t in lost_open), default=0) / 1e9, 3),
        "closed_seen_whole": len(whole), "closed_complete": sum(1 for e in whole if e in records and records[e].complete),
        "open_episodes": len(open_records), "open_damaged": sum(r.damaged for r in open_records),
        "open_readable_unclosed": sum(r.unclosed and not r.damaged for r in open_records),
    }  # fmt: skip


def totals(rows: list[dict]) -> dict:
    keys = ("bags", "unreadable_anyreader", "unreadable_mcap", "unreadable_read_episodes", "damaged", "unclosed", "not_yet_matched", "gaps", "gaps_closed",
            "expected_closed", "lost_closed",
            "expected_open", "lost_open", "lost_open_older_than_1s", "closed_seen_whole", "closed_complete", "open_episodes", "open_damaged",
            "open_readable_unclosed")  # fmt: skip
    out = {k: sum(r[k] for r in rows) for k in keys}
    out["lost_open_max_age_s"] = max((r["lost_open_max_age_s"] for r in rows), default=0.0)
    out["lag_last_max_s"] = max((r["lag_last_s"] for r in rows), default=0.0)
    out["kills"] = len(rows)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="185,1000", help="comma-separated node counts (default: 185,1000)")
    parser.add_argument("--kills", type=int, default=20, help="SIGKILLs of the recorder per size (default: 20)")
    parser.add_argument(
        "--delay",
        default="1,8",
        metavar="LOW,HIGH",
        help="seconds from the victim's first live bag (of an episode that began after it started) to its kill, uniform (default: 1,8)",
    )
    parser.add_argument("--seed", type=int, default=17, help="seed of the kill moments and the domain id (default: 17)")
    parser.add_argument(
        "--baseline",
        metavar="REV",
        help="also kill the recorder of git revision REV (e.g. 3f8ccdc, before crash safety)",
    )
    parser.add_argument(
        "--throughput-repeats",
        type=int,
        default=15,
        metavar="N",
        help="bench_recorder.py's repeats for the throughput table (default: 15; 0: none)",
    )
    parser.add_argument(
        "--from-json",
        type=Path,
        metavar="FILE",
        help="run nothing: write the report again from an earlier run's faults.json",
    )
    parser.add_argument(
        "--keep",
        action="store_true",
        help="keep the bags (OUT/faults_work); removed by default (the logs stay: OUT/faults_logs)",
    )
    parser.add_argument(
        "--publish",
        nargs="?",
        type=Path,
        const=DOCS,
        default=None,
        metavar="PATH",
        help=f"also write the report as the section '{SECTION}' of PATH (default {DOCS.relative_to(REPO)})",
    )
    add_out_argument(parser)
    args = parser.parse_args(argv)
    try:
        sizes = [int(s) for s in args.sizes.split(",")]
        low, high = (float(x) for x in args.delay.split(","))
    except ValueError:
        parser.error("--sizes must be integers and --delay two numbers LOW,HIGH")
    if args.kills < 1 or not 0 < low <= high:
        parser.error("--kills must be at least 1 and --delay 0 < LOW <= HIGH")
    if args.from_json is not None:
        earlier = json.loads(args.from_json.read_text())
        lines = report_lines(earlier["totals"], earlier["kills"], earlier["throughput"], earlier["settings"])
        write_report(args.out, "faults", earlier, lines)
        if args.publish is not None:
            publish_section(args.publish, SECTION, lines)
            print(f"wrote {args.publish}")
        return
    rng, work = random.Random(args.seed), args.out / "faults_work"
    shutil.rmtree(work, ignore_errors=True)
    variants = [("crash-safe (this build)", None)]
    if args.baseline:
        variants.append(
            (
                f"before (git {args.baseline})",
                load_baseline(args.baseline, Path(tempfile.mkdtemp(prefix="faults_baseline_"))),
            )
        )
    rows, per_kill = [], []
    started = time.time()
    try:
        for n in sizes:
            for label, baseline in variants:
                where = work / f"{n}-{'baseline' if baseline else 'now'}"
                try:
                    runs = run_kills(n, args.kills, (low, high), rng, where, baseline)
                except LiveRunError as error:
                    sys.exit(f"fault_recorder_kills: {n} nodes, {label}: {error}")
                witness = raw_messages(where / "witness")
                summaries_at = {e: t for _, t, e, s, _ in witness if s}
                kills = [{"nodes": n, "variant": label, **analyse(run, witness, summaries_at)} for run in runs]
                per_kill += kills
                rows.append({"nodes": n, "variant": label, **totals(kills), "witness_episodes": len(summaries_at)})
                print(json.dumps(rows[-1]), flush=True)
    finally:
        if not args.keep:  # the processes' logs stay (OUT/faults_logs), the bags go
            for logs in work.glob("*/logs"):
                shutil.copytree(logs, args.out / "faults_logs" / logs.parent.name, dirs_exist_ok=True)
            shutil.rmtree(work, ignore_errors=True)
    throughput = []
    if args.throughput_repeats > 0:
        bench_recorder.main(["--repeats", str(args.throughput_repeats), "--out", str(args.out)])
        throughput = json.loads((args.out / "bench_recorder.json").read_text())
    settings = {"command": command_of(args), "seconds": round(time.time() - started)}
    lines = report_lines(rows, per_kill, throughput, settings)
    write_report(
        args.out, "faults", {"settings": settings, "totals": rows, "kills": per_kill, "throughput": throughput}, lines
    )
    if args.publish is not None:
        publish_section(args.publish, SECTION, lines)
        print(f"wrote {args.publish}")


def _messages(n: int) -> str:
    return f"{n} message" + ("" if n == 1 else "s")


def command_of(args) -> str:
    command = f"python benchmarks/fault_recorder_kills.py --sizes {args.sizes} --kills {args.kills} --delay {args.delay} --seed {args.seed}"
    command += f" --baseline {args.baseline}" if args.baseline else ""
    return command


def report_lines(rows, per_kill, throughput, settings: dict) -> list[str]:
    command, minutes = settings["command"], settings["seconds"] / 60
    kills = rows[0]["kills"] if rows else 0
    delay = command.split("--delay ")[1].split()[0].replace(",", " to ") if "--delay " in command else "?"
    repeats = throughput[0]["repeats"] if throughput else 0
    lines = [
        "# Faults: the recorder killed (issue 17, part 1)",
        "",
        f"`{command}` (`make faults`; {minutes:.0f} min on 2 cores shared with other jobs). The live system (`aus-policy --policy greedy`,",
        "`aus-sim --mode lockstep`, MA at 50 %) in separate processes on a private domain, a witness `aus-record` never killed,",
        f"and {kills} victim `aus-record`s per row, each SIGKILLed {delay} s (uniform, seeded) after it opened the bag of an episode that began after it started.",
        "A bag is unreadable by a reader that raises on it. A message is lost if the witness received it before the kill and after",
        "the victim's first message on its topic (the victim's subscriptions match one by one, up to seconds apart: what came on a topic",
        "after the victim's first message but before its first on that topic is counted as not yet matched, issue 17 part 3) and no bag",
        "of the victim holds it. A kill can only cost a tail (a recorder's bags hold a prefix of what it received): a lost message",
        "that comes before a kept one of its topic was never received (a gap: dropped upstream, when the recorder fell more than the",
        "topic's history behind, issue 17 part 3) and is counted apart from the kill's losses. *Lag*: how far the victim's callbacks",
        "ran behind the witness's at its last message on disk (the same clock).",
        f"Closed episodes: their summary reached the witness more than {WINDOW_S:g} s before the kill (target: nothing lost, complete);",
        "the open one may lose its last second.",
        "",
        "| nodes | recorder | kills | bags | unreadable: AnyReader / mcap / read_episodes | damaged / unclosed | closed episodes: lost / expected messages | closed episodes seen whole: complete | open episode: lost / expected messages | lost > 1 s before the kill | oldest lost (s before the kill) | victim's lag behind the witness at its last message (s, worst kill) | gaps (of them in closed episodes) | not yet matched |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]  # fmt: skip
    for r in rows:
        lines.append(
            f"| {r['nodes']} | {r['variant']} | {r['kills']} | {r['bags']} | {r['unreadable_anyreader']} / {r['unreadable_mcap']} / {r['unreadable_read_episodes']} | "
            f"{r['damaged']} / {r['unclosed']} | {r['lost_closed']} / {r['expected_closed']} | {r['closed_complete']} of {r['closed_seen_whole']} | "
            f"{r['lost_open']} / {r['expected_open']} | {r['lost_open_older_than_1s']} | {r['lost_open_max_age_s']:.2f} | {r.get('lag_last_max_s', float('nan')):.2f} | {r['gaps']} ({r['gaps_closed']}) | {r['not_yet_matched']} |"
        )  # fmt: skip
    errors = sorted({(r["nodes"], r["variant"], e) for r in per_kill for e in r["errors"]})
    if errors:
        lines += ["", "What the readers said of the unreadable bags (one line per kind):", ""]
        seen = set()
        for n, variant, error in errors:
            key = (n, variant, error.split(":")[0] + error.split(":")[1][:40] if ":" in error else error)
            if key not in seen:
                seen.add(key)
                lines.append(f"- {n} nodes, {variant}: {error[:200]}")
    lines += [
        "", "## What a killed or cut bag reads as", "",
        "- Killed at any moment but inside the write of a flush, an open bag is a whole MCAP file (its data up to the last flush,",
        "  then DataEnd and a footer without summary) with its metadata.yaml: AnyReader, the mcap reader and `read_episodes` read it,",
        "  the last (strict too) as `unclosed`, not damaged; its episode is `complete` if its messages were all flushed. A bag is",
        "  flushed every 0.4 s (the recorder checks every 0.1 s) and when its summary arrives, then synced in the background.",
        "- Killed inside that write (one `pwritev` per flush: well under a millisecond at 185 and 1,000 nodes), or cut by power",
        "  loss or truncation, the file ends inside a record. `read_episodes` and `read_messages` read every record up to the cut",
        "  and every whole message of a cut (uncompressed) chunk, flag the episodes that lack data `damaged` and keep the whole",
        "  ones before the cut `complete`; a cut before the first message reads as no episodes, with the warning; garbage still",
        "  raises `BagError`. AnyReader and the mcap readers need the footer and refuse such a file (no kill above landed there).",
        "  `tests/test_crash_safe_bags.py` cuts a three-episode bag at every record boundary, a byte either side, and 60 random",
        "  offsets: every prefix reads without an exception, as whole episodes and at most one cut one.",
        "- The recorder before crash safety kept a bag's file header and its chunk in progress (up to 1 MiB) in memory until it",
        "  closed the bag, a second after the episode's last message, and wrote metadata.yaml only then: a kill left each open bag",
        "  without metadata.yaml and its MCAP file empty (at 185 nodes) or cut after its last whole chunk (at 1,000 nodes).",
        "",
        "Not lost to the kill, counted apart: the *gaps* are messages a victim never received while a later one of the same",
        "topic reached it: a recorder that falls more than a topic's history behind (/aus/graph keeps 102 graphs, the other topics",
        "1,000 messages) loses the oldest it has not taken. In lockstep the simulator waits, every 51 graphs, until every",
        "reliable reader of /aus/graph has acknowledged them (`--graph-ack-timeout`, issue 17 part 3), and this build's recorder",
        "reads /aus/graph keep-all: a recorder that falls behind slows the run down instead of losing graphs, and the lag column",
        "says how far (up to about 51 steps of the slowed run; after a kill, one wait of up to 5 s for the dead reader). Gaps:",
        f"{_messages(sum(r['gaps'] for r in rows if 'before' not in r['variant']))} in this build's rows, "
        f"{sum(r['gaps'] for r in rows if 'before' in r['variant'])} with the recorder before (keep-last). *Not yet matched* are the",
        "messages of a topic before the victim's first on it (DDS matches a subscription topic by topic): a recorder that",
        "starts mid-episode marks that episode incomplete (issue 17, part 3).",
    ]  # fmt: skip
    if throughput:
        lines += ["", "## What crash safety costs in recording throughput", "",
                  f"`python benchmarks/bench_recorder.py --repeats {repeats}` (its docstring has the rules): the recorder's own work per",
                  "message (the routing decode and the write), no DDS, one MA-50 episode, median of the repeats; baseline = the writer and codecs",
                  f"before issue 17 (git {bench_recorder.BASELINE}), which wrote nothing to disk before a bag was closed and never synced.", "",
                  "| nodes | variant | MB per episode | episode median s | MB/s | messages/s | x baseline | extra ms per step |",
                  "|---:|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
        lines[-2:-2] = ["At 185 nodes the new writer is faster than the old: that one spent about 65 ms per bag on ruamel's YAML (each",
                        "channel's QoS, 2.5 ms, and the metadata twice, 25 ms), which the new writer's own YAML does in under 1 ms. At 10,000 nodes",
                        "the cost is the copies into the mcap writer's chunks, their CRCs and the background sync: *extra ms per step*",
                        "against a live step of about a second there (the student's). Medians of a machine shared with other jobs: runs of",
                        "this benchmark on the same day gave 1.1 to 1.5 x at 10,000 nodes.", ""]  # fmt: skip
        for r in throughput:
            variant = r["variant"] + (f" (a step = {r['step_s']:g} s)" if r["step_s"] else "")
            lines.append(f"| {r['nodes']} | {variant} | {r['mb']:.2f} | {r['median_s']:.3f} | {r['mb_per_s']:.0f} | {r['messages_per_s']:.0f} | "
                         f"{r['x_baseline']:.2f} | {r['extra_ms_per_step']:+.2f} |")  # fmt: skip
    return lines


if __name__ == "__main__":
    main()
