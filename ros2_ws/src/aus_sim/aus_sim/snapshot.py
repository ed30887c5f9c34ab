"""Graph snapshots (the /aus/graph message) to and from `SwarmState`: what the nodes exchange."""

from __future__ import annotations

from aus_msgs_py.messages import GraphSnapshot

from .swarm import SwarmState
from .topology import Topology


def snapshot_of(state: SwarmState, episode: int, stamp_ns: int, horizon: int = 0, budget: int = 1) -> GraphSnapshot:
    """The graph message of a state; `horizon` tells a policy when no action is wanted, `budget` how many it may send."""
    topology = state.topology
    return GraphSnapshot(
        episode=episode,
        step=state.t,
        stamp_ns=stamp_ns,
        names=topology.names,
        node_type=topology.node_type,
        node_state=state.state.copy(),
        capacity=topology.capacity,
        share=state.share.copy(),
        failed_at=state.failed_at.copy(),
        src=state.src.copy(),
        dst=state.dst.copy(),
        edge_type=topology.edge_type,
        horizon=horizon,
        budget=budget,
    )


def state_of(snapshot: GraphSnapshot) -> SwarmState:
    """The simulator state a snapshot describes: same feasible actions, previews and f.

    Link records may come in any order: the action semantics do not depend on it.
    """
    s = snapshot
    topology = Topology(s.names, s.node_type, s.node_state, s.capacity, s.src, s.dst, s.edge_type)
    return SwarmState.restore(topology, s.node_state, topology.src, topology.dst, s.share, s.failed_at, s.step)
