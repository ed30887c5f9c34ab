"""Command-line tools of aus_sim. `aus-topology`: build or load a swarm, summarize it, save it."""

from __future__ import annotations

import argparse
import json
import sys

from . import topology_io
from .budget import parse_budget
from .swarm import SwarmState
from .topology import DEMO_NODES, Topology, demo, generate

MIN_NODES = 8  # one active and one standby node per type
EXIT_INTERRUPTED = 130  # every command's exit status after Ctrl-C or SIGTERM (128 + SIGINT, as shells report it)


def topology_summary(topology: Topology) -> dict:
    """Counts of a topology: nodes, edges, per-type states and edges, f_0, and seed/sub-swarms when known."""
    summary = {
        "nodes": topology.n_nodes,
        "edges": topology.n_edges,
        "by_type": topology.counts_by_type(),
        "edges_by_type": topology.edges_by_type(),
        "loops": SwarmState(topology).performance(),
    }
    summary.update({key: topology.meta[key] for key in ("subswarms", "seed") if key in topology.meta})
    return summary


def int_at_least(minimum: int, why: str = ""):
    """An argparse type: an integer >= minimum (shared by the project's commands)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}{why}, got {value}")
        return value

    return parse


def budget_arg(text: str) -> int | str:
    """An argparse type: an action budget, N (a positive integer) or auto (`aus_sim.budget`)."""
    try:
        return parse_budget(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def list_items(text: str) -> list[str]:
    """An argparse helper: the items of a comma-separated list, stripped. An empty list or an
    empty item ("0.5,,0.7", "greedy,") is an error, not silently dropped."""
    items = [item.strip() for item in text.split(",")]
    if not any(items):
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}")
    if "" in items:
        raise argparse.ArgumentTypeError(f"empty item in {text!r} (two commas in a row, or one at an end)")
    return items


node_count = int_at_least(
    MIN_NODES, " (one active and one standby node per type)"
)  # an argparse type: a generated swarm's size
_node_count = node_count
_non_negative = int_at_least(0)


def _topology_path(text: str) -> str:
    try:
        topology_io.check_path(text)
    except topology_io.TopologyError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _topology_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="aus-topology",
        description="Build or load a swarm topology (SPEC 2.1), print its summary, optionally save it.",
        epilog=(
            "The summary gives node counts per type and state, edge counts per type, the\n"
            "operation loops f_0, and the seed and sub-swarm count when known.\n\n"
            "examples:\n"
            "  aus-topology --demo                      the 185-node, 399-edge demo network\n"
            "  aus-topology --nodes 1000 --seed 3 --json\n"
            "  aus-topology --file swarm.graphml --save swarm.json\n\n"
            "File formats (.json, .graphml) are described in aus_sim.topology_io.\n"
            "An invalid file prints 'error: ...' to stderr and exits with status 2, and so\n"
            "does a swarm no episode can run on: a type with no active node, or no\n"
            "operation loop (f_0 = 0). Active targets on no loop are warned about."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--demo", action="store_true", help="the demo network: 185 nodes, seed 0 (the default)")
    source.add_argument(
        "--nodes", type=_node_count, metavar="N", help=f"generate N nodes (N >= {MIN_NODES}) with the demo proportions"
    )
    source.add_argument(
        "--file", type=_topology_path, metavar="PATH", help="load a user swarm from a .json or .graphml file"
    )
    parser.add_argument(
        "--seed",
        type=_non_negative,
        metavar="S",
        help=f"generator seed (default: 0; with --nodes, or alone for {DEMO_NODES} nodes)",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.add_argument(
        "--save", type=_topology_path, metavar="PATH", help="write the topology to a .json or .graphml file"
    )
    return parser


def _table(summary: dict) -> str:
    known = [f"{key} {summary[key]}" for key in ("seed", "subswarms") if key in summary]
    lines = [
        f"{summary['nodes']} nodes, {summary['edges']} edges, f_0 = {summary['loops']} operation loops"
        + (f" ({', '.join(known)})" if known else "")
    ]
    lines.append(f"{'type':<6}{'active':>8}{'standby':>9}{'failed':>8}")
    for node_type, counts in summary["by_type"].items():
        lines.append(f"{node_type:<6}{counts['active']:>8}{counts['standby']:>9}{counts['failed']:>8}")
    lines.append("edges " + "  ".join(f"{name} {count}" for name, count in summary["edges_by_type"].items()))
    if "saved" in summary:
        lines.append(f"saved to {summary['saved']}")
    return "\n".join(lines)


def topology_main(argv: list[str] | None = None) -> int:
    """The `aus-topology` command; returns the exit status."""
    parser = _topology_parser()
    args = parser.parse_args(argv)
    if args.seed is not None and (args.demo or args.file):
        parser.error("--seed goes with the generator (--nodes), not with --demo or --file")
    try:
        if args.file:
            topology = topology_io.load(args.file)
        elif args.nodes is not None or args.seed is not None:
            topology = generate(args.nodes or DEMO_NODES, seed=args.seed or 0)
        else:
            topology = demo()
        warnings = topology_io.check_mission(topology, args.file or "topology")
        if args.save:
            topology_io.save(topology, args.save)
    except topology_io.TopologyError as exc:
        print(f"aus-topology: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. "cannot read my_swarm.graphml: No such file or directory"
        print(
            f"aus-topology: error: cannot {'write' if args.save and exc.filename == args.save else 'read'} {exc.filename}: {exc.strerror}",
            file=sys.stderr,
        )
        return 2
    summary = topology_summary(topology)
    if args.save:
        summary["saved"] = args.save
    if warnings:
        summary["warnings"] = warnings
    for warning in warnings:
        print(f"aus-topology: warning: {warning}", file=sys.stderr)
    print(json.dumps(summary) if args.json else _table(summary))
    return 0
