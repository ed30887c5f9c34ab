"""The vocabulary of the swarm model (SPEC 2.1): node types, node states, typed edges.

Everything else indexes into these tables, so they are the one source of truth for
"which edge types exist" and "which capacity slot belongs to which node".
"""

from __future__ import annotations

from enum import IntEnum


class NodeType(IntEnum):
    S = 0  # sensor
    D = 1  # decision
    I = 2  # influencer  # noqa: E741 - the paper's letter
    T = 3  # target


class NodeState(IntEnum):
    ACTIVE = 0
    FAILED = 1
    STANDBY = 2  # a spare with no edges until a replacement activates it


# [R] The typed directed edges of SPEC 2.1, in the order used everywhere: edge type k is
# EDGE_TYPES[k]. This order is also the documented order in which a recovering node takes
# over orphaned links when its capacity runs out (loop edges first).
EDGE_TYPES: tuple[tuple[NodeType, NodeType], ...] = (
    (NodeType.T, NodeType.S),  # 0 detection
    (NodeType.S, NodeType.D),  # 1 report
    (NodeType.D, NodeType.I),  # 2 command
    (NodeType.I, NodeType.T),  # 3 engagement
    (NodeType.S, NodeType.S),  # 4 sensor sharing
    (NodeType.D, NodeType.D),  # 5 decision coordination
    (NodeType.D, NodeType.S),  # 6 decision feedback
)
EDGE_TYPE_NAMES: tuple[str, ...] = tuple(f"{a.name}->{b.name}" for a, b in EDGE_TYPES)
N_EDGE_TYPES = len(EDGE_TYPES)
TS, SD, DI, IT, SS, DD, DS = range(N_EDGE_TYPES)

# Capacity is per (edge type, direction): slot = 2 * edge_type + direction.
OUT, IN = 0, 1
N_SLOTS = 2 * N_EDGE_TYPES


def slot(edge_type: int, direction: int) -> int:
    return 2 * edge_type + direction


def edge_type_of(src_type: int, dst_type: int) -> int | None:
    """The edge type index for a (src type, dst type) pair, or None if SPEC 2.1 has none."""
    return _EDGE_TYPE_BY_PAIR.get((int(src_type), int(dst_type)))


_EDGE_TYPE_BY_PAIR = {(int(a), int(b)): k for k, (a, b) in enumerate(EDGE_TYPES)}
