"""The observation a learned policy reads from a swarm state (SPEC 3), in one module of the
core: the learned policies, PPO, distillation, MGE pre-training and the env's node features
all build it here (numpy only, no torch; `aus_policy.batching` turns observations into tensors).

An `Observation` holds the node features, the encoder's edge sets (E_k per meta-path, or the
live links as one channel), the orphaned links of failed nodes, and optionally the feasible
pairs with their one-step previews (`Previews` as six features), the exploration mask m of a
guide, and per-node repair features (what the node stages of the factored and shortlist
heads read instead of pairs). What to build is an `ObservationView`: an `AgentConfig` is one.

Node features, (N, N_FEATURES) float32 in [0, 1], columns:
    0-3    node type one-hot (S, D, I, T)
    4-6    node state one-hot (active, failed, standby)
    7-20   spare capacity per slot / max(capacity, 1), slot = 2 * edge type + direction
    21     time since failure / horizon (0 if not failed)
    22     in the action pool (failed, with an orphaned link left)
    23     in a feasible pair: a failed v with a feasible candidate, or a feasible candidate u
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from .model import DI, IT, N_SLOTS, SD, TS, NodeState, NodeType
from .swarm import Previews, SwarmState

LOOP_EDGE_TYPES = np.array([TS, SD, DI, IT])
GUIDES = ("metapath", "carci", "none")  # the exploration mask m: completes a meta-path instance, raises f, none
N_PAIR_FEATURES = 6
GAIN_FEATURE = 2  # the pair feature column of the change in f (`features_of`)
N_REPAIR_FEATURES = 3  # per failed node, for the node stages (factored, shortlist)

# node_features columns (see the module docstring)
TYPE_COLS = slice(0, len(NodeType))
STATE_COLS = slice(TYPE_COLS.stop, TYPE_COLS.stop + len(NodeState))
SPARE_COLS = slice(STATE_COLS.stop, STATE_COLS.stop + N_SLOTS)
FAILED_TIME_COL = SPARE_COLS.stop
POOL_COL = FAILED_TIME_COL + 1
FEASIBLE_COL = POOL_COL + 1
N_FEATURES = FEASIBLE_COL + 1


class ObservationView(Protocol):
    """What an observation holds besides node features, orphans and pairs."""

    metapaths: bool  # edge sets E_k per meta-path (else the live links, one channel)
    guide: str  # the exploration mask of the pairs, one of GUIDES
    repair: bool  # per-node repair features


def node_features(state: SwarmState, horizon: int) -> np.ndarray:
    """The (N, N_FEATURES) float32 node features of the module docstring."""
    n = state.n_nodes
    rows = np.arange(n)
    features = np.zeros((n, N_FEATURES), np.float32)
    features[rows, TYPE_COLS.start + state.node_type] = 1.0
    features[rows, STATE_COLS.start + state.state] = 1.0
    features[:, SPARE_COLS] = state.spare() / np.maximum(state.capacity, 1)
    failed = state.state == NodeState.FAILED
    features[failed, FAILED_TIME_COL] = (state.t - state.failed_at[failed]) / horizon
    features[state.pool(), POOL_COL] = 1.0
    feasible = state.feasible()
    as_v, as_u = feasible.pair_counts()
    features[feasible.nodes[as_v > 0], FEASIBLE_COL] = 1.0
    features[as_u > 0, FEASIBLE_COL] = 1.0
    return features


@dataclass
class Observation:
    """What the agent reads from one state (numpy, no torch): built by `observe`."""

    x: np.ndarray  # (N, N_FEATURES) node features
    edge_sets: list[np.ndarray]  # one (2, M_k) [v; u] per encoder channel
    orphan_edges: np.ndarray  # (2, O) [failed v; its active peer]
    node_mask: np.ndarray  # (N,) not failed
    time: float  # t / horizon
    pv: np.ndarray  # (M,) feasible pairs, sorted by (v, u)
    pu: np.ndarray
    features: np.ndarray | None = None  # (M, N_PAIR_FEATURES), None until previewed
    guide: np.ndarray | None = None  # (M,) bool exploration mask m
    repair: np.ndarray | None = None  # (N, N_REPAIR_FEATURES) what repairing each node offers (node stages)

    @property
    def n_pairs(self) -> int:
        return len(self.pv)

    def with_pairs(self, rows: np.ndarray) -> Observation:
        """The observation with only the pairs `rows`, in that order (no longer sorted), their
        previews and mask kept."""
        pick = lambda a: None if a is None else a[rows]  # noqa: E731
        return replace(self, pv=self.pv[rows], pu=self.pu[rows], features=pick(self.features), guide=pick(self.guide))


def live_link_pairs(state: SwarmState) -> np.ndarray:
    """The live links in both directions, (2, 2L) [v; u]."""
    live = state.live()
    src, dst = state.src[live].astype(np.int64), state.dst[live].astype(np.int64)
    return np.stack([np.concatenate([dst, src]), np.concatenate([src, dst])])


def preview_features(state: SwarmState, pv: np.ndarray, pu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(features (M, 6) float32, meta-path completion (M,), raises f (M,)) of pairs, from one preview pass."""
    p = state.previews_of(pv, pu)
    return features_of(p), np.asarray(p.metapath, bool), np.asarray(p.gain > 0, bool)


def features_of(p: Previews) -> np.ndarray:
    """The (M, 6) float32 pair features of previews."""
    return np.stack(
        [
            np.log1p(p.links),
            np.log1p(p.loop_links),
            signed_log1p(p.gain),
            signed_log1p(p.new_loops),
            p.metapath,
            p.replacement,
        ],
        axis=1,
    ).astype(np.float32)


def signed_log1p(x):
    """sign(x) log(1 + |x|): counts that may be negative, on a log scale."""
    return np.sign(x) * np.log1p(np.abs(x))


def observe(
    state: SwarmState, horizon: int, view: ObservationView, previews: bool = True, pairs: bool = True
) -> Observation:
    """The agent's view of a state. `previews=False` leaves the pair features for later;
    `pairs=False` does not list the feasible pairs at all (the factored and shortlist heads
    at decision time find their candidates node by node)."""
    pv, pu = state.feasible_pairs() if pairs else (np.empty(0, np.int64), np.empty(0, np.int64))
    edge_sets = state.metapath_pairs() if view.metapaths else [live_link_pairs(state)]
    _, orphan_v, orphan_peer, _, _ = state.orphans()
    obs = Observation(
        x=node_features(state, horizon),
        edge_sets=[np.asarray(e, np.int64) for e in edge_sets],
        orphan_edges=np.stack([orphan_v, orphan_peer]).astype(np.int64),
        node_mask=state.state != NodeState.FAILED,
        time=state.t / horizon,
        pv=pv,
        pu=pu,
    )
    if previews and pairs:
        add_previews(obs, state, view.guide)
    if view.repair:
        obs.repair = repair_features(state)
    return obs


def observe_later_choice(state: SwarmState, step: Observation, view: ObservationView) -> Observation:
    """The observation of a later choice within one step (an action budget B > 1): `state`
    is the step's state with the step's earlier choices applied. Its pairs, previews and
    repair features are `state`'s; the node features and edge sets stay those of `step`,
    whose embeddings the later choices reuse (as `LearnedPolicy.act_list` decides)."""
    pv, pu = state.feasible_pairs()
    obs = replace(step, pv=pv, pu=pu, features=None, guide=None, repair=None)
    add_previews(obs, state, view.guide)
    if view.repair:
        obs.repair = repair_features(state)
    return obs


def repair_features(state: SwarmState) -> np.ndarray:
    """Per node, log1p of: its feasible candidates, its orphaned links, and those on the
    operation loop (T->S, S->D, D->I, I->T). Counted from the factored feasible set and the
    orphan list, without listing or previewing pairs: what the factored head's first stage
    knows about a failed node besides its embedding."""
    n = state.n_nodes
    feasible = state.feasible()
    as_v, _ = feasible.pair_counts()
    _, v, _, _, etype = state.orphans()
    out = np.zeros((n, N_REPAIR_FEATURES), np.float32)
    out[feasible.nodes, 0] = as_v
    out[:, 1] = np.bincount(v, minlength=n)
    out[:, 2] = np.bincount(v[np.isin(etype, LOOP_EDGE_TYPES)], minlength=n)
    return np.log1p(out)


def add_previews(obs: Observation, state: SwarmState, guide: str) -> None:
    """The pair features and the exploration mask m of `guide` (GUIDES) of `obs`'s pairs."""
    features, metapath, raises_f = preview_features(state, obs.pv, obs.pu)
    obs.features = features
    obs.guide = {"metapath": metapath, "carci": raises_f, "none": np.ones(len(obs.pv), bool)}[guide]
