"""Real time (issue 16, part 6): the live system in two processes at fixed rates.

`aus-policy` and `aus-sim --mode realtime --rate HZ` run as two OS processes over DDS on a
private ROS_DOMAIN_ID (started and stopped by `live.py`, shared with bench_latency.py).
The simulator's timer ticks at HZ whatever the policy does: an answer that has not
arrived by its tick is a missed step (a no-op), and when it arrives later the simulator
drops it as stale. This benchmark does not change those semantics; it measures them.

Two parts, every policy with the action budget --budget (default auto = ceil(N / 185),
SPEC 2.7: 6 actions per step at 1,000 nodes, 55 at 10,000), on the evaluation topologies
and attacks of aus-eval (episode k of a scenario uses seed --seed + k, 1,000,000..
by default, the same for every policy, so episodes pair):

- fixed: --fixed-nodes (1,000) at --fixed-rate (10 Hz);
- ladder: --ladder-nodes (10,000) at the fastest rate the probe policy (the student)
  sustains with no missed step. The rule: the rates of --ladder-rates are tried fastest
  first, each with one short episode of --probe-policy (--probe-scenario MA at --damage,
  seed --seed, --probe-horizon steps; a fresh pair of processes per rate); the
  first rate whose probe has 0 missed steps and a step latency p99 within --probe-headroom
  of the period is the rate of every policy there (if none passes, the slowest is used and
  the report says so). The headroom: a probe that only just keeps up does not make a rate
  sustained, since in real time one late answer leaves a step unrepaired, the next list
  longer and slower, and the policy can fall a step behind for the rest of the episode
  (seen: a 20-step probe at 2 Hz with a p99 of 0.89 of the period, then 49 of 50 steps
  missed in MA-50 episodes).

Each part runs, for every policy and scenario, one aus-sim process of --episodes episodes
against a fresh aus-policy process, which first answers a lockstep warm-up episode of
--warmup-steps steps (seed SEED_START + EPISODES, discarded): measured episodes start
from a warm process, as on a deployed node, not from its first call into torch. Per
episode (episodes.csv) the simulator's summary line (R, R_auc, missed and stale steps,
applied and rejected actions, ...) and the decision time of every answer the policy sent
(a listener node on /aus/action, which also sees the late answers the simulator drops;
answers.csv). The report (realtime.md,
with the aggregates in realtime.json) gives per policy and per policy and scenario mean
R and R_auc, R paired against --reference, missed and stale steps, decision p50/p99
(the policy's own time for its whole list of up to B actions) and the end-to-end step
latency of the answers that arrived in time (the simulator's --latency-log).
Progress goes to stderr, the report to stdout; each process's stderr and each run's
latency log are kept in OUT/logs.

    python benchmarks/bench_realtime.py                  # what `make bench-realtime` runs (~30 min to 1 h)
    python benchmarks/bench_realtime.py --fixed-nodes 185 --ladder-nodes 0 --policies greedy \\
        --scenarios MA --episodes 1 --horizon 10 --out runs/bench-realtime-small   # seconds
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import random
import shlex
import signal
import subprocess
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np
from live import ActionListener, LiveRunError, live_env, policy_process, run_sim, wait_until
from report import machine_facts, write_report

from aus_msgs_py.options import add_renamed

REPO = Path(__file__).resolve().parents[1]
STUDENT = f"student:{REPO / 'models' / 'student.ckpt'}"  # the shipped student, as `make run` deploys it
DEFAULT_POLICIES = f"{STUDENT},greedy,kcom,mdn"
DEFAULT_LADDER = "10,5,4,3,2,1,0.5"
DOCS = REPO / "docs" / "results" / "realtime.md"
NAME = "realtime"  # OUT/realtime.md and OUT/realtime.json
PROG = "bench-realtime"
MIN_NODES = 8  # aus_sim.cli.MIN_NODES (checked again by aus-sim itself)
START_TIMEOUT_S = 120  # aus-sim --start-timeout: loading a checkpoint and DDS discovery, with margin
WARMUP_TIMEOUT_S = 600  # the warm-up's --step-timeout: it waits for every answer, however slow
EPISODE_COLUMNS = ("part", "nodes", "rate_hz", "budget", "policy", "scenario", "damage", "seed", "episode", "horizon", "R", "R_auc",
                   "restored", "missed", "stale", "applied", "rejected", "malformed", "answers", "decision_p50_ms",
                   "decision_p99_ms", "latency_p50_ms", "latency_p99_ms", "wall_s", "load_1min")  # fmt: skip
ANSWER_COLUMNS = ("part", "nodes", "rate_hz", "policy", "scenario", "seed", "step", "actions", "decision_ms")


def progress(text: str) -> None:
    print(f"{PROG}: {text}", file=sys.stderr, flush=True)


# ----- arguments ----------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bench_realtime.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add = parser.add_argument
    add(
        "--policies",
        default=DEFAULT_POLICIES,
        help="comma-separated live policies, learned ones as KIND:PATH (default: the shipped student, greedy, kcom, mdn)",
    )
    add(
        "--reference",
        default="",
        help="the policy label the others are paired against (default: the first of --policies)",
    )
    add("--scenarios", default="SA,DA,IA,MA", help="comma-separated attack modes (default: %(default)s)")
    add("--damage", type=float, default=0.5, help="damage ratio of every episode (default: %(default)s)")
    add("--episodes", type=int, default=3, help="episodes per policy and scenario: seeds SEED.. (default: %(default)s)")
    add(
        "--seed",
        dest="seed_start",
        type=int,
        default=1_000_000,
        help="seed of the first episode of every scenario (default: %(default)s, the first evaluation seed)",
    )
    add_renamed(parser, "--seed-start", "--seed", "seed_start", type=int)
    add("--horizon", type=int, default=50, help="steps per episode (default: %(default)s)")
    add("--budget", default="auto", help="actions per step, N or auto = ceil(N / 185) (default: %(default)s)")
    add(
        "--fixed-nodes",
        type=int,
        default=1000,
        help="swarm size of the fixed-rate part; 0 skips it (default: %(default)s)",
    )
    add("--fixed-rate", type=float, default=10.0, help="steps per second of the fixed-rate part (default: %(default)s)")
    add(
        "--ladder-nodes",
        type=int,
        default=10000,
        help="swarm size of the part whose rate the ladder chooses; 0 skips it (default: %(default)s)",
    )
    add(
        "--ladder-rates",
        default=DEFAULT_LADDER,
        help="candidate rates in Hz, tried fastest first (default: %(default)s)",
    )
    add(
        "--probe-policy",
        default=STUDENT,
        help="the policy whose probe episodes choose the ladder rate (default: the shipped student)",
    )
    add("--probe-scenario", default="MA", help="attack mode of the probe episodes (default: %(default)s)")
    add(
        "--probe-horizon",
        type=int,
        default=20,
        help="steps of each probe episode (default: %(default)s: the attack's steps 1..10 and as many after)",
    )
    add(
        "--probe-headroom",
        type=float,
        default=0.8,
        help="fraction of the step period within which the probe's step latency p99 must stay (default: %(default)s)",
    )
    add(
        "--warmup-steps",
        type=int,
        default=2,
        help="steps of the lockstep warm-up episode each policy process answers before "
        "its measured episodes, discarded (default: %(default)s; 0: none, the first step then pays the process's cold start)",
    )
    add(
        "--time-budget",
        type=float,
        default=0.0,
        metavar="FRACTION",
        help="anytime lists: every policy process answers within FRACTION of the step period after the step's tick "
        "(aus-policy --time-budget FRACTION / HZ), its list cut short when another choice would not fit (default: 0, off: "
        "whole lists, late or not)",
    )
    add("--domain", type=int, default=None, help="ROS_DOMAIN_ID of every process (default: a random one in 150..200)")
    add(
        "--out",
        type=Path,
        default=Path("runs/bench-realtime"),
        help="folder for realtime.md, realtime.json, episodes.csv, answers.csv and logs/ (default: %(default)s)",
    )
    add("--publish", nargs="?", type=Path, const=DOCS, default=None, metavar="PATH",
        help=f"also write the report to PATH (default PATH: {DOCS.relative_to(REPO)})")  # fmt: skip
    return parser


def _floats(parser, option: str, text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        parser.error(f"{option} must be comma-separated numbers, got {text!r}")
    if not all(math.isfinite(v) and v > 0 for v in values):
        parser.error(f"{option}: every rate must be a positive number of steps per second, got {text!r}")
    return values


def parse_args(argv=None) -> argparse.Namespace:
    """The options, checked before any work: a bad one exits with status 2 and nothing written."""
    from aus_policy.evaluate import policy_labels
    from aus_policy.policy_node import PolicyError, check_live_policy
    from aus_sim.attacks import validate_scenario
    from aus_sim.budget import parse_budget
    from aus_sim.seeds import eval_seeds

    parser = build_parser()
    args = parser.parse_args(argv)
    args.policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    if not args.policies:
        parser.error("--policies names no policy")
    args.scenarios = [s.strip().upper() for s in args.scenarios.split(",") if s.strip()]
    args.probe_scenario = args.probe_scenario.strip().upper()
    for scenario in [*args.scenarios, args.probe_scenario]:
        try:
            validate_scenario(scenario, args.damage)
        except ValueError as error:
            parser.error(str(error))
    if not args.scenarios or len(set(args.scenarios)) != len(args.scenarios):
        parser.error(f"--scenarios must name each scenario once, got {','.join(args.scenarios)!r}")
    for option in ("episodes", "horizon", "probe_horizon"):
        if getattr(args, option) < 1:
            parser.error(f"--{option.replace('_', '-')} must be at least 1")
    if not 0 < args.probe_headroom <= 1:
        parser.error(f"--probe-headroom must be a fraction of the step period in (0, 1], got {args.probe_headroom}")
    if not 0 <= args.time_budget < 1:
        parser.error(f"--time-budget must be a fraction of the step period in [0, 1), got {args.time_budget}")
    if args.warmup_steps < 0:
        parser.error("--warmup-steps must be 0 (none) or more")
    try:
        eval_seeds(args.episodes, args.seed_start)
    except ValueError as error:
        parser.error(f"--seed: {error}")
    try:
        args.budget = parse_budget(args.budget)
    except ValueError as error:
        parser.error(f"--budget: {error}")
    for option in ("fixed_nodes", "ladder_nodes"):
        n = getattr(args, option)
        if n != 0 and n < MIN_NODES:
            parser.error(f"--{option.replace('_', '-')} must be 0 (skip) or at least {MIN_NODES}, got {n}")
    if not args.fixed_nodes and not args.ladder_nodes:
        parser.error("--fixed-nodes and --ladder-nodes are both 0: nothing to run")
    args.fixed_rate = _floats(parser, "--fixed-rate", str(args.fixed_rate))[0]
    args.ladder_rates = sorted(set(_floats(parser, "--ladder-rates", args.ladder_rates)), reverse=True)
    if args.domain is None:
        args.domain = random.SystemRandom().randint(150, 200)
    if not 0 <= args.domain <= 232:
        parser.error(f"--domain must be a ROS_DOMAIN_ID in 0..232, got {args.domain}")
    for name in {*args.policies, *([args.probe_policy] if args.ladder_nodes else [])}:
        try:
            check_live_policy(name)  # loads it: an unknown name or a broken checkpoint stops here, not hours later
        except PolicyError as error:
            parser.error(str(error))
        except Exception as error:  # a checkpoint that does not load (or code that does not import)
            parser.error(f"policy {name!r} does not load: {type(error).__name__}: {error}")
    labels = policy_labels(args.policies)
    if len(set(labels.values())) != len(labels):
        parser.error(f"--policies gives two policies the same label: {', '.join(labels.values())}")
    args.labels = [labels[p] for p in args.policies]
    args.reference = args.reference.strip() or args.labels[0]
    if args.reference not in args.labels:
        parser.error(f"--reference {args.reference!r} is not one of the policies' labels: {', '.join(args.labels)}")
    args.probe_label = policy_labels([args.probe_policy])[args.probe_policy]
    return args


# ----- one live run: a policy process and a simulator process ---------------------------------
@dataclass(frozen=True)
class Run:
    part: str  # "fixed", "ladder" or "probe"
    nodes: int
    rate: float
    policy: str  # as given to aus-policy
    label: str
    scenario: str
    episodes: int
    horizon: int

    @property
    def stem(self) -> str:
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in self.label)
        return f"{self.part}-{self.nodes}-{self.rate:g}hz-{safe}-{self.scenario}"


def percentiles(values) -> tuple[float, float]:
    """(p50, p99) of `values`; NaN for none."""
    values = [v for v in values if v is not None and not math.isnan(v)]
    if not values:
        return math.nan, math.nan
    return float(np.percentile(values, 50)), float(np.percentile(values, 99))


def _load_1min() -> float:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return math.nan


def episode_row(run: Run, summary: dict, answers: list[dict], latencies_ms: list[float]) -> dict:
    """One episode's CSV row: the simulator's summary line, the decision times of the answers
    of that episode (every one the listener saw) and the step latencies the simulator logged."""
    decision = percentiles([a["decision_ms"] for a in answers])
    latency = percentiles(latencies_ms)
    return {
        "part": run.part, "nodes": summary.get("nodes", run.nodes), "rate_hz": run.rate, "budget": summary.get("budget"),
        "policy": run.label, "scenario": summary["scenario"], "damage": summary["damage"], "seed": summary["seed"],
        "episode": summary["episode"], "horizon": summary.get("horizon", run.horizon), "R": summary["R"], "R_auc": summary["R_auc"],
        "restored": bool(summary.get("restored")), "missed": summary["actions_missed"], "stale": summary.get("actions_stale", 0),
        "applied": summary["actions_applied"], "rejected": summary["actions_rejected"], "malformed": summary["messages_malformed"],
        "answers": len(answers), "decision_p50_ms": decision[0], "decision_p99_ms": decision[1],
        "latency_p50_ms": latency[0], "latency_p99_ms": latency[1], "wall_s": summary.get("wall_s"),
        "load_1min": _load_1min(),  # at the end of the run: two cores are easily shared, and real time shows it
    }  # fmt: skip


class Bench:
    """The runs of one benchmark: the shared listener, environment and output folders."""

    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.logs = args.out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.env = live_env(args.domain, self.logs / "ros")
        self.listener = ActionListener(args.domain)

    def close(self) -> None:
        self.listener.close()

    def sim_args(self, run: Run, latency_log: Path) -> list[str]:
        a = self.args
        return ["--mode", "realtime", "--rate", f"{run.rate:g}", "--nodes", str(run.nodes), "--scenario", run.scenario,
                "--damage", f"{a.damage:g}", "--seed", str(a.seed_start), "--episodes", str(run.episodes),
                "--horizon", str(run.horizon), "--budget", str(a.budget), "--latency-log", str(latency_log),
                "--start-timeout", str(START_TIMEOUT_S)]  # fmt: skip

    def warmup_args(self, run: Run) -> list[str]:
        """The warm-up episode: lockstep, --warmup-steps steps, on seed SEED_START + EPISODES (none of the run's)."""
        a = self.args
        return ["--mode", "lockstep", "--step-timeout", str(WARMUP_TIMEOUT_S), "--nodes", str(run.nodes), "--scenario", run.scenario,
                "--damage", f"{a.damage:g}", "--seed", str(a.seed_start + run.episodes), "--episodes", "1",
                "--horizon", str(a.warmup_steps), "--budget", str(a.budget), "--start-timeout", str(START_TIMEOUT_S)]  # fmt: skip

    def drain_warmup(self, timeout: float = 5.0) -> None:
        """Drop the warm-up's answers, once the listener has all of them (steps 1..W; the simulator
        had them all, lockstep), so that none is counted in the measured episodes."""
        seen, end = set(), time.monotonic() + timeout
        while not set(range(1, self.args.warmup_steps + 1)) <= seen and time.monotonic() < end:
            seen |= {a.step for a in self.listener.take()}
            time.sleep(0.05)

    def run(self, run: Run) -> tuple[list[dict], list[dict]]:
        """(episode rows, answer rows) of one aus-sim run against a fresh aus-policy."""
        err_policy, err_sim = self.logs / f"{run.stem}.policy.err", self.logs / f"{run.stem}.sim.err"
        latency_log = self.logs / f"{run.stem}.latency.csv"
        latency_log.unlink(missing_ok=True)
        try:  # the previous run's policy gone from the listener's view, so that ">= 1" below is this run's
            wait_until(lambda: self.listener.publishers() == 0, 15, "the previous policy to leave /aus/action")
        except LiveRunError:
            progress("warning: a previous policy is still matched on /aus/action")
        self.listener.take()
        seed0 = self.args.seed_start

        def on_summary(s: dict) -> None:
            progress(f"  episode {s['episode']} (seed {s['seed']}): R {s['R']:.4f}, R_auc {s['R_auc']:.4f}, missed "
                     f"{s['actions_missed']}, stale {s.get('actions_stale', 0)} of {s['steps']} steps ({s.get('wall_s', 0):.1f} s)")  # fmt: skip

        anytime = ["--time-budget", f"{self.args.time_budget / run.rate:.6g}"] if self.args.time_budget else []
        with policy_process(run.policy, self.env, err_policy, extra=anytime) as proc:
            wait_until(
                lambda: self.listener.publishers() >= 1,
                START_TIMEOUT_S,
                f"aus-policy --policy {run.policy} on /aus/action",
                proc,
                err_policy,
            )
            if self.args.warmup_steps:  # lockstep: when it ends the policy has answered every graph of it, and is idle
                err_warmup = self.logs / f"{run.stem}.warmup.err"
                run_sim(
                    self.warmup_args(run),
                    self.env,
                    err_warmup,
                    self.args.warmup_steps * WARMUP_TIMEOUT_S + 300,
                    policy_err=err_policy,
                )
                self.drain_warmup()
            timeout = run.episodes * (run.horizon / run.rate + 300) + 300
            summaries = run_sim(
                self.sim_args(run, latency_log), self.env, err_sim, timeout, on_summary, policy_err=err_policy
            )
        time.sleep(0.5)  # answers the policy sent while it was being stopped
        answers = [{"part": run.part, "nodes": run.nodes, "rate_hz": run.rate, "policy": run.label, "scenario": run.scenario,
                    "seed": seed0 + a.episode, "step": a.step, "actions": a.actions, "decision_ms": a.decision_ms}
                   for a in self.listener.take() if 0 <= a.episode < run.episodes]  # fmt: skip
        latencies = defaultdict(list)
        if latency_log.exists():
            for r in csv.DictReader(latency_log.open()):
                latencies[int(r["episode"])].append(float(r["latency_ms"]))
        rows = [
            episode_row(run, s, [a for a in answers if a["seed"] == s["seed"]], latencies[s["episode"]])
            for s in summaries
        ]
        if len(rows) != run.episodes:
            raise LiveRunError(f"aus-sim reported {len(rows)} of {run.episodes} episodes ({run.stem})")
        return rows, answers


def climb_ladder(rates: list[float], probe, headroom: float) -> tuple[float, bool]:
    """The ladder rule: `probe(rate)` (an episode row) for each rate, fastest first, until one
    passes (`probe_passes`); (that rate, True), or (the slowest rate, False) if none did."""
    rates = sorted(rates, reverse=True)
    for rate in rates:
        if probe_passes(probe(rate), headroom):
            return rate, True
    return rates[-1], False


def probe_passes(row: dict, headroom: float) -> bool:
    """No missed step, and the step latency p99 within `headroom` of the period."""
    return row["missed"] == 0 and float(row["latency_p99_ms"]) <= 1e3 * headroom / row["rate_hz"]


# ----- aggregation --------------------------------------------------------------------------
def _mean(values) -> float:
    return float(np.mean(values)) if len(values) else math.nan


def aggregate(
    rows: list[dict],
    answers: list[dict],
    reference: str,
    keys: tuple[str, ...] = ("part", "nodes", "rate_hz", "policy"),
) -> list[dict]:
    """Per group of `keys` (probe episodes left out): episodes, mean and std of R, mean R_auc,
    restored share, missed and stale steps (mean per episode and totals), decision p50/p99 over
    every answer of the group's episodes (pooled, not a mean of per-episode percentiles), the
    mean of the per-episode step-latency p50 and the worst p99, and R paired against
    `reference`'s episode of the same part, size, rate, scenario and seed: mean ΔR, its
    standard error, and better / tied / worse episode counts."""
    rows = [r for r in rows if r["part"] != "probe"]
    ref_r = {
        (r["part"], r["nodes"], r["rate_hz"], r["scenario"], r["seed"]): float(r["R"])
        for r in rows
        if r["policy"] == reference
    }
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in keys), []).append(r)
    decisions = defaultdict(list)
    for a in answers:
        if a["part"] != "probe" and all(k in a for k in keys):
            decisions[tuple(a[k] for k in keys)].append(float(a["decision_ms"]))
    out = []
    for key, group in groups.items():
        R = np.array([float(r["R"]) for r in group])
        missed, stale = [int(r["missed"]) for r in group], [int(r["stale"]) for r in group]
        d50, d99 = percentiles(decisions[key])
        diffs = np.array(
            [
                float(r["R"]) - ref_r[k]
                for r in group
                if (k := (r["part"], r["nodes"], r["rate_hz"], r["scenario"], r["seed"])) in ref_r
            ]
        )
        row = dict(zip(keys, key))
        row.update({
            "budget": group[0]["budget"], "episodes": len(group), "steps": sum(int(r["horizon"]) for r in group),
            "R_mean": float(R.mean()), "R_std": float(R.std(ddof=1)) if len(R) > 1 else math.nan,
            "R_auc_mean": _mean([float(r["R_auc"]) for r in group]), "restored_share": _mean([bool(r["restored"]) for r in group]),
            "missed_mean": _mean(missed), "missed_total": sum(missed), "stale_mean": _mean(stale), "stale_total": sum(stale),
            "answers": len(decisions[key]), "decision_p50_ms": d50, "decision_p99_ms": d99,
            "latency_p50_ms": _mean([v for r in group if not math.isnan(v := float(r["latency_p50_ms"]))]),
            "latency_p99_ms": max((v for r in group if not math.isnan(v := float(r["latency_p99_ms"]))), default=math.nan),
            "paired": len(diffs), "dR_mean": float(diffs.mean()) if len(diffs) else math.nan,
            "dR_se": float(diffs.std(ddof=1) / math.sqrt(len(diffs))) if len(diffs) > 1 else math.nan,
            "better": int((diffs > 1e-9).sum()), "tied": int((abs(diffs) <= 1e-9).sum()), "worse": int((diffs < -1e-9).sum()),
        })  # fmt: skip
        out.append(row)
    return out


# ----- report -------------------------------------------------------------------------------
def _f(value, digits: int = 3, sign: bool = False) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{value:+.{digits}f}" if sign else f"{value:.{digits}f}"


def _pm(mean, se, digits: int = 3, sign: bool = False) -> str:
    return _f(mean, digits, sign) + ("" if se is None or math.isnan(se) else f" ± {_f(se, digits)}")


def _pair(a, b, digits: int = 1) -> str:
    return f"{_f(a, digits)} / {_f(b, digits)}"


def policy_table(summary: list[dict], reference: str) -> list[str]:
    lines = [f"| policy | episodes | R (mean ± std) | ΔR vs {reference} (± s.e.) | better / tied / worse | R_auc | restored | "
             "missed steps / episode | stale / episode | decision p50 / p99 ms | step latency p50 / p99 ms |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for s in summary:
        is_ref = s["policy"] == reference
        paired = "(reference)" if is_ref else _pm(s["dR_mean"], s["dR_se"], 4, True)
        counts = "" if is_ref else f"{s['better']} / {s['tied']} / {s['worse']}"
        lines.append(
            f"| {s['policy']} | {s['episodes']} | {_pm(s['R_mean'], s['R_std'])} | {paired} | "
            f"{counts} | {_f(s['R_auc_mean'])} | {_f(s['restored_share'], 2)} | "
            f"{_f(s['missed_mean'], 1)} ({s['missed_total']} of {s['steps']}) | {_f(s['stale_mean'], 1)} | "
            f"{_pair(s['decision_p50_ms'], s['decision_p99_ms'])} | {_pair(s['latency_p50_ms'], s['latency_p99_ms'])} |"
        )  # fmt: skip
    return lines


def scenario_table(summary: list[dict], policies: list[str], scenarios: list[str], damage: float) -> list[str]:
    lines = ["| scenario | policy | episodes | R | R_auc | missed / episode | stale / episode | decision p50 / p99 ms |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    by = {(s["scenario"], s["policy"]): s for s in summary}
    for scenario in scenarios:
        best = max((by[(scenario, p)]["R_mean"] for p in policies if (scenario, p) in by), default=math.nan)
        for p in policies:
            if (s := by.get((scenario, p))) is None:
                continue
            r = _pm(s["R_mean"], s["R_std"])
            r = f"**{r}**" if s["R_mean"] == best else r
            lines.append(f"| {scenario}-{100 * damage:g} | {p} | {s['episodes']} | {r} | {_f(s['R_auc_mean'])} | {_f(s['missed_mean'], 1)} | "
                         f"{_f(s['stale_mean'], 1)} | {_pair(s['decision_p50_ms'], s['decision_p99_ms'])} |")  # fmt: skip
    return lines


def ladder_section(meta: dict) -> list[str]:
    ladder = meta.get("ladder") or []
    if not ladder:
        return []
    first = ladder[0]
    lines = [f"## The rate ladder at {first['nodes']:,} nodes", "",
             f"{meta['probe_label']}, one probe episode per rate: {meta['probe_scenario']}-{100 * meta['damage']:g}, seed {first['seed']}, "
             f"{first['horizon']} steps, B = {first['budget']}.", "",
             "| rate Hz | missed steps | stale | decision p50 / p99 ms | step latency p50 / p99 ms | R (probe) | |",
             "|---:|---:|---:|---:|---:|---:|---|"]  # fmt: skip
    headroom = meta.get("probe_headroom", 1.0)
    for r in ladder:
        if r["missed"]:
            verdict = "missed steps"
        elif not probe_passes(r, headroom):
            verdict = f"p99 above {headroom:g} of the period"
        else:
            verdict = "**the rate**" if r["rate_hz"] == meta["ladder_rate"] else ""
        lines.append(f"| {r['rate_hz']:g} | {r['missed']} of {r['horizon']} | {r['stale']} | {_pair(r['decision_p50_ms'], r['decision_p99_ms'])} | "
                     f"{_pair(r['latency_p50_ms'], r['latency_p99_ms'])} | {_f(r['R'])} | {verdict} |")  # fmt: skip
    untried = [f"{x:g}" for x in meta["ladder_rates"] if x not in {r["rate_hz"] for r in ladder}]
    if untried:
        lines += ["", f"Slower rates not tried: {', '.join(untried)} Hz."]
    if not meta["ladder_sustained"]:
        lines += ["", f"**No rate of the ladder was sustained** (no probe kept up with headroom): the {first['nodes']:,}-node runs below use the "
                      f"slowest, {meta['ladder_rate']:g} Hz, and its missed steps count as the student's too."]  # fmt: skip
    return lines + [""]


def render(meta: dict, rows: list[dict], answers: list[dict]) -> tuple[list[str], list[dict]]:
    """The markdown lines of the report and the aggregate rows (per policy, then per policy
    and scenario) of `rows` (episode rows, probe ones included) and `answers`."""
    reference, policies, scenarios = meta["reference"], meta["labels"], meta["scenarios"]
    by_policy = aggregate(rows, answers, reference)
    by_scenario = aggregate(rows, answers, reference, ("part", "nodes", "rate_hz", "policy", "scenario"))
    seeds = f"{meta['seed_start']}..{meta['seed_start'] + meta['episodes'] - 1}"
    ladder_rule = (f"the fastest of {', '.join(f'{x:g}' for x in meta['ladder_rates'])} Hz at which one probe episode of "
                   f"{meta['probe_label']} ({meta['probe_scenario']} at {100 * meta['damage']:g} % damage, seed {meta['seed_start']}, "
                   f"{meta['probe_horizon']} steps) has no missed step and a step latency p99 within {meta.get('probe_headroom', 1.0):g} "
                   "of the period, the rates tried fastest first and the first that passes taken")  # fmt: skip
    lines = [
        "# Real time: the live system in two processes at fixed rates",
        "",
        f"- command: `{meta['command']}`",
        f"- date: {meta['date']}; wall time {meta['wall']}"
        + (f"; **incomplete: {meta['incomplete']}**" if meta.get("incomplete") else ""),
        f"- machine: {meta['machine']}",
        f"- code: {meta['code']}",
        f"- live system: `aus-policy --policy P` and `aus-sim --mode realtime --rate HZ` as two OS processes over DDS "
        f"(ROS_DOMAIN_ID {meta['domain']}, default executors and settings), a fresh pair per policy and scenario"
        + (
            f"; each policy process first answers a {meta['warmup_steps']}-step lockstep warm-up episode (discarded)"
            if meta.get("warmup_steps")
            else ""
        )
        + (
            f"; anytime lists: each policy answers within {meta['time_budget']:g} of the step period after its tick (`aus-policy "
            "--time-budget`), a list cut short when another choice would not fit"
            if meta.get("time_budget")
            else ""
        )
        + "; a third participant (this script) listens to /aus/action",
        f"- episodes: {', '.join(scenarios)} at {100 * meta['damage']:g} % damage x {meta['episodes']} seeds {seeds} per policy "
        f"(aus-eval's evaluation topologies and attacks, the same for every policy: ΔR pairs them), horizon {meta['horizon']}, "
        f"budget {meta['budget']} (auto = ceil(N / 185))",
        "- real time as the simulator defines it (unchanged): the answer for a step must arrive by the step's tick, else the step "
        "is **missed** (a no-op); an answer that arrives later, or for another step, is dropped as **stale**",
    ]
    if meta.get("ladder_nodes"):
        lines.append(f"- the {meta['ladder_nodes']:,}-node rate: {ladder_rule}: "
                     + (f"**{meta['ladder_rate']:g} Hz**" if meta.get("ladder_rate") else "not reached"))  # fmt: skip
    lines += [
        "",
        "Columns: R and R_auc as aus-eval's; ΔR = R(policy) − R(reference) on the same scenario and seed, mean ± standard error, "
        "and the episodes where it is better / tied / worse; restored: the share of episodes ending restored; missed steps per "
        f"episode (of {meta['horizon']}; in brackets the total of the steps); stale: answers dropped as stale per episode (counted "
        "in the episode during which they arrived); decision: the policy's own time for its whole list of up to B actions "
        "(the latency_ns it stamps on each answer: `choose_actions`, not the graph decode and state rebuild around it), "
        "p50 / p99 over every answer it sent, on time or late (the listener); step latency: graph published to answer "
        "received, over the answers that arrived in time (the simulator's --latency-log; mean of the per-episode p50, "
        "worst per-episode p99).",
        "",
    ]
    lines += ladder_section(meta)
    parts = []
    for s in by_policy:
        if (k := (s["part"], s["nodes"], s["rate_hz"])) not in parts:
            parts.append(k)
    for part, nodes, rate in parts:
        mine = [s for s in by_policy if (s["part"], s["nodes"], s["rate_hz"]) == (part, nodes, rate)]
        mine.sort(key=lambda s: policies.index(s["policy"]) if s["policy"] in policies else len(policies))
        how = "fixed rate" if part == "fixed" else "the ladder's rate"
        lines += (
            [f"## {nodes:,} nodes at {rate:g} Hz ({how}, B = {mine[0]['budget']})", ""]
            + policy_table(mine, reference)
            + [""]
        )
        cells = [s for s in by_scenario if (s["part"], s["nodes"], s["rate_hz"]) == (part, nodes, rate)]
        lines += (
            ["Per scenario (best mean R in bold):", ""]
            + scenario_table(cells, policies, scenarios, meta["damage"])
            + [""]
        )
    lines.append(f"Files in `{meta['out']}`: episodes.csv (one row per episode, probe episodes as part `probe`), answers.csv (every "
                 "answer the listener saw), realtime.json (the aggregates), logs/ (each process's stderr and the simulator's latency log per run).")  # fmt: skip
    return lines, by_policy + by_scenario


# ----- machine facts ------------------------------------------------------------------------
def code_facts() -> str:
    def git(*a) -> str:
        try:
            return subprocess.run(
                ["git", "-C", str(REPO), *a], capture_output=True, text=True, timeout=10
            ).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    commit = git("rev-parse", "--short", "HEAD") or "unknown"
    dirty = git("status", "--porcelain", "--untracked-files=no")
    return f"commit {commit}" + (" with uncommitted changes to tracked files" if dirty else "")


def load() -> str:
    try:
        return " / ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def duration(seconds: float) -> str:
    m, s = divmod(round(seconds), 60)
    return f"{m // 60} h {m % 60} min" if m >= 60 else f"{m} min {s} s"


def write_csv(path: Path, columns, rows: list[dict]) -> None:
    with path.open("w", newline="") as out:
        writer = csv.DictWriter(out, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


# ----- main ---------------------------------------------------------------------------------
def _raise_interrupt(*_):
    raise KeyboardInterrupt


def main(argv=None) -> int:
    args = parse_args(argv)
    argv = sys.argv[1:] if argv is None else list(argv)
    started, t0 = datetime.now().astimezone(), time.monotonic()
    load_start = load()
    meta = {
        "command": shlex.join(["python", "benchmarks/bench_realtime.py", *argv]),
        "reference": args.reference, "labels": args.labels, "scenarios": args.scenarios, "damage": args.damage,
        "episodes": args.episodes, "seed_start": args.seed_start, "horizon": args.horizon, "budget": args.budget,
        "domain": args.domain, "ladder_nodes": args.ladder_nodes, "ladder_rates": args.ladder_rates, "ladder_rate": None,
        "ladder_sustained": False, "ladder": [], "probe_label": args.probe_label, "probe_scenario": args.probe_scenario,
        "probe_horizon": args.probe_horizon, "probe_headroom": args.probe_headroom, "warmup_steps": args.warmup_steps, "time_budget": args.time_budget, "out": str(args.out), "code": code_facts(),
    }  # fmt: skip
    parts = [(p, n) for p, n in (("fixed", args.fixed_nodes), ("ladder", args.ladder_nodes)) if n]
    total = len(parts) * len(args.policies) * len(args.scenarios)
    steps = len(args.policies) * len(args.scenarios) * args.episodes * args.horizon
    ticks = {
        "fixed": f"{duration(steps / args.fixed_rate)} of ticks",
        "ladder": f"{duration(steps / args.ladder_rates[0])} to {duration(steps / args.ladder_rates[-1])} of ticks (fastest to slowest rate)",
    }
    progress(f"{total} runs of {args.episodes} episode(s) on ROS_DOMAIN_ID {args.domain}, writing {args.out}; "
             + ", ".join(f"{p}: {ticks[p]}" for p, _ in parts)
             + ", plus about 10 s per run to start the processes (and the ladder's probes)")  # fmt: skip
    rows: list[dict] = []
    answers: list[dict] = []
    signal.signal(signal.SIGTERM, _raise_interrupt)
    bench = Bench(args)
    done = 0
    code = 0
    try:
        for part, nodes in parts:
            rate = args.fixed_rate
            if part == "ladder":
                progress(f"rate ladder at {nodes} nodes: {args.probe_label}, {args.probe_scenario}-{100 * args.damage:g}, seed "
                         f"{args.seed_start}, {args.probe_horizon} steps, rates {', '.join(f'{x:g}' for x in args.ladder_rates)} Hz")  # fmt: skip

                def probe(rate: float, nodes=nodes) -> dict:
                    progress(f"probe at {rate:g} Hz ...")
                    new_rows, new_answers = bench.run(
                        Run(
                            "probe",
                            nodes,
                            rate,
                            args.probe_policy,
                            args.probe_label,
                            args.probe_scenario,
                            1,
                            args.probe_horizon,
                        )
                    )
                    rows.extend(new_rows)
                    answers.extend(new_answers)
                    meta["ladder"].append(new_rows[0])
                    progress(f"probe at {rate:g} Hz: {new_rows[0]['missed']} missed step(s) of {args.probe_horizon}, step latency p99 "
                             f"{float(new_rows[0]['latency_p99_ms']):.0f} ms of a {1e3 / rate:.0f} ms period")  # fmt: skip
                    return new_rows[0]

                rate, meta["ladder_sustained"] = climb_ladder(args.ladder_rates, probe, args.probe_headroom)
                meta["ladder_rate"] = rate
                if meta["ladder_sustained"]:
                    progress(
                        f"the rate at {nodes} nodes: {rate:g} Hz (the fastest probe without a missed step, within the headroom)"
                    )
                else:
                    progress(
                        f"warning: no probe of the ladder kept up with headroom; {nodes} nodes run at the slowest, {rate:g} Hz"
                    )
            for policy, label in zip(args.policies, args.labels):
                for scenario in args.scenarios:
                    done += 1
                    progress(f"[{done}/{total}] {nodes} nodes at {rate:g} Hz: {label}, {scenario}-{100 * args.damage:g}, "
                             f"{args.episodes} episode(s), seeds {args.seed_start}..{args.seed_start + args.episodes - 1}")  # fmt: skip
                    new_rows, new_answers = bench.run(
                        Run(part, nodes, rate, policy, label, scenario, args.episodes, args.horizon)
                    )
                    rows += new_rows
                    answers += new_answers
    except KeyboardInterrupt:
        meta["incomplete"] = "interrupted"
        code = 130
        progress("interrupted: the report covers the finished runs")
    except LiveRunError as error:
        meta["incomplete"] = f"stopped by an error ({str(error).splitlines()[0]})"
        code = 1
        progress(f"error: {error}")
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        bench.close()
    meta["date"] = started.strftime("%Y-%m-%d %H:%M %Z")
    meta["wall"] = duration(time.monotonic() - t0)
    meta["machine"] = f"{machine_facts()}; load average (1 / 5 / 15 min) {load_start} at the start, {load()} at the end"
    lines, aggregates = render(meta, rows, answers)
    write_report(
        args.out,
        NAME,
        [{k: None if isinstance(v, float) and math.isnan(v) else v for k, v in a.items()} for a in aggregates],
        lines,
    )
    write_csv(args.out / "episodes.csv", EPISODE_COLUMNS, rows)
    write_csv(args.out / "answers.csv", ANSWER_COLUMNS, answers)
    if args.publish is not None:
        args.publish.parent.mkdir(parents=True, exist_ok=True)
        args.publish.write_text("\n".join(lines) + "\n")
        print(f"wrote {args.publish}")
    return code


if __name__ == "__main__":
    sys.exit(main())
