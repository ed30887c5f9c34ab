"""The live view's functional core: graph snapshots, applied actions and metrics as Foxglove messages.

No rclpy here (`aus_policy.view_node` is the ROS shell); the optional foxglove-sdk supplies the
schemas (`pip install -e ros2_ws/src/aus_policy[foxglove]`).

The scene (`SwarmView.scene`, a foxglove `SceneUpdate`) is one entity, "swarm":
- nodes: a GraphSnapshot has no coordinates, so `layout` places them deterministically, one
  horizontal golden-angle disc per node type, stacked T (bottom), S, D, I (top): the same
  types always give the same positions, step after step. Active nodes are spheres in their
  type's colour, standby ones translucent cubes of that colour, failed ones small dark spheres
  (`NODE_COLORS[type, state]`).
- links, as three line lists (`LINK_KINDS`): live (a link the episode's first graph had, still
  there), restored (one it did not have: added by a recovery action) and lost (one it had, now
  gone: lost with a failed node).
- the step's actions: each applied (v, u) as a thick yellow line from v to u with a halo on
  both nodes, each rejected one as a thick red line.
Each line list holds the points of the nodes it touches and indices into them, so a step costs one
primitive per node and a few flat index lists (measured: README, "Live view in Foxglove").

Plots: `metrics_sample` (f_t, f_0, f_t / f_0, r_t) and `action_counts` (applied, rejected,
no-op) are plain dicts, logged as JSON on channels with `METRICS_SCHEMA` and `ACTIONS_SCHEMA`;
`foxglove_layout` is the layout that shows them all (docs/foxglove-layout.json: `aus-view --print-layout`).
"""

from __future__ import annotations

import math

import numpy as np
from foxglove.messages import (
    Color,
    CubePrimitive,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from aus_msgs_py.messages import AppliedActions, GraphSnapshot, StepMetrics
from aus_sim.model import NodeState, NodeType

SCENE_TOPIC, METRICS_TOPIC, ACTIONS_TOPIC, EPISODE_TOPIC = (
    "/aus/view/scene",
    "/aus/view/metrics",
    "/aus/view/actions",
    "/aus/view/episode",
)
FRAME = "swarm"
ENTITY = "swarm"
SPACING = 1.0  # distance between neighbouring nodes of a disc
LAYER_ORDER = (NodeType.T, NodeType.S, NodeType.D, NodeType.I)  # bottom to top
GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))

TYPE_RGB = {
    NodeType.S: (0.25, 0.55, 1.0),
    NodeType.D: (1.0, 0.6, 0.1),
    NodeType.I: (0.2, 0.8, 0.35),
    NodeType.T: (0.85, 0.3, 0.85),
}


def _node_colors() -> np.ndarray:
    """(type, state) -> RGBA: the type's colour, translucent for standby, dark for failed."""
    colors = np.zeros((len(NodeType), len(NodeState), 4))
    for node_type, rgb in TYPE_RGB.items():
        colors[node_type, NodeState.ACTIVE] = (*rgb, 1.0)
        colors[node_type, NodeState.STANDBY] = (*rgb, 0.35)
        colors[node_type, NodeState.FAILED] = (*(0.3 * np.asarray(rgb)), 0.8)
    return colors


NODE_COLORS = _node_colors()
NODE_SIZE = {NodeState.ACTIVE: 0.6, NodeState.STANDBY: 0.5, NodeState.FAILED: 0.35}
LINK_KINDS = ("live", "restored", "lost")
LINK_COLORS = {"live": (0.75, 0.75, 0.75, 0.35), "restored": (0.1, 1.0, 0.45, 1.0), "lost": (1.0, 0.15, 0.15, 0.5)}
LINK_THICKNESS = {"live": 0.05, "restored": 0.12, "lost": 0.05}
ACTION_COLOR, REJECTED_COLOR = (1.0, 0.9, 0.0, 1.0), (1.0, 0.2, 0.1, 1.0)
ACTION_THICKNESS, HALO_SIZE = 0.25, 1.4

METRICS_SCHEMA = {
    "type": "object",
    "properties": {
        k: {"type": t}
        for k, t in (
            ("episode", "integer"),
            ("step", "integer"),
            ("f", "number"),
            ("f0", "number"),
            ("f_ratio", "number"),
            ("r_t", "number"),
        )
    },
}
ACTIONS_SCHEMA = {
    "type": "object",
    "properties": {k: {"type": "integer"} for k in ("episode", "step", "applied", "rejected", "noop")}
    | {"policy": {"type": "string"}},
}


def layout(node_type: np.ndarray) -> np.ndarray:
    """(N, 3) positions: each type's nodes, in index order, on a golden-angle disc at its layer's height."""
    node_type = np.asarray(node_type)
    positions = np.zeros((len(node_type), 3))
    counts = np.bincount(node_type, minlength=len(NodeType))
    layer_gap = max(2.0, 0.6 * SPACING * math.sqrt(counts.max(initial=1)))
    for level, kind in enumerate(LAYER_ORDER):
        members = np.flatnonzero(node_type == kind)
        k = np.arange(len(members))
        radius, angle = SPACING * np.sqrt(k + 0.5), k * GOLDEN_ANGLE
        positions[members] = np.column_stack(
            (radius * np.cos(angle), radius * np.sin(angle), np.full(len(k), level * layer_gap))
        )
    return positions


def link_keys(snapshot: GraphSnapshot) -> np.ndarray:
    """One int64 per directed link (src, dst): what `link_kinds` compares between graphs."""
    return snapshot.src.astype(np.int64) * len(snapshot.names) + snapshot.dst


def link_kinds(snapshot: GraphSnapshot, reference: np.ndarray) -> dict[str, np.ndarray]:
    """kind -> (K, 2) int64 (src, dst) of its links, against the `link_keys` of the episode's first graph."""
    n, current = len(snapshot.names), link_keys(snapshot)
    in_reference = np.isin(current, reference)
    keys = {"live": current[in_reference], "restored": current[~in_reference], "lost": np.setdiff1d(reference, current)}
    return {kind: np.column_stack(np.divmod(k, n)) for kind, k in keys.items()}


def _color(rgba) -> Color:
    r, g, b, a = (float(x) for x in rgba)
    return Color(r=r, g=g, b=b, a=a)


def _cube(size: float) -> Vector3:
    return Vector3(x=size, y=size, z=size)


def _stamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


class _Layout:
    """One swarm's positions and the SDK objects that depend only on them (made once per set of node types)."""

    IDENTITY = Quaternion(w=1.0)

    def __init__(self, node_type: np.ndarray):
        self.node_type = np.array(node_type)
        self.positions = layout(node_type)
        self.points = [Point3(x=x, y=y, z=z) for x, y, z in self.positions.tolist()]
        self.poses = [
            Pose(position=Vector3(x=x, y=y, z=z), orientation=self.IDENTITY) for x, y, z in self.positions.tolist()
        ]
        self.top = float(self.positions[:, 2].max(initial=0.0)) + 3.0

    def fits(self, node_type: np.ndarray) -> bool:
        return np.array_equal(self.node_type, node_type)


class SwarmView:
    """Turns the stream of one system's messages into Foxglove messages.

    Keeps what a single message lacks: each episode's first graph (the reference of `link_kinds`)
    and the layout of the node types last seen. Feed graphs in step order per episode.
    """

    KEPT_EPISODES = 4  # reference graphs kept (episodes may overlap briefly in transit)

    def __init__(self):
        self._references: dict[int, np.ndarray] = {}
        self._layout: _Layout | None = None
        self._node_colors = {(t, s): _color(NODE_COLORS[t, s]) for t in NodeType for s in NodeState}
        self._node_sizes = {state: _cube(size) for state, size in NODE_SIZE.items()}
        self._link_colors = {kind: _color(rgba) for kind, rgba in LINK_COLORS.items()}
        self._action_colors = {True: _color(ACTION_COLOR), False: _color(REJECTED_COLOR)}
        self._halo_color, self._halo_size = _color((*ACTION_COLOR[:3], 0.45)), _cube(HALO_SIZE)

    def reference(self, snapshot: GraphSnapshot) -> np.ndarray:
        """The link keys of the first graph seen of the snapshot's episode (a step 0 replaces it: a restarted simulator)."""
        if snapshot.step == 0 or snapshot.episode not in self._references:
            self._references[snapshot.episode] = link_keys(snapshot)
            while len(self._references) > self.KEPT_EPISODES:
                del self._references[next(iter(self._references))]
        return self._references[snapshot.episode]

    def _layout_for(self, node_type: np.ndarray) -> _Layout:
        if self._layout is None or not self._layout.fits(node_type):
            self._layout = _Layout(node_type)
        return self._layout

    def scene(self, snapshot: GraphSnapshot, applied: AppliedActions | None = None) -> SceneUpdate:
        """The scene of one graph; `applied` (the same episode and step, if known) is highlighted."""
        place = self._layout_for(snapshot.node_type)
        kinds = link_kinds(snapshot, self.reference(snapshot))
        spheres, cubes = self._nodes(snapshot, place)
        lines = [
            self._lines(place, pairs, self._link_colors[kind], LINK_THICKNESS[kind]) for kind, pairs in kinds.items()
        ]
        halos: list[SpherePrimitive] = []
        if applied is not None:
            rejected = np.array([(r.v, r.u) for r in applied.rejected], dtype=np.int64).reshape(-1, 2)
            for pairs, ok in ((np.array(applied.actions, dtype=np.int64).reshape(-1, 2), True), (rejected, False)):
                pairs = pairs[
                    ((pairs >= 0) & (pairs < len(place.points))).all(axis=1)
                ]  # a bad index from a message shows nothing
                lines.append(self._lines(place, pairs, self._action_colors[ok], ACTION_THICKNESS))
                if ok:
                    halos = [
                        SpherePrimitive(pose=place.poses[i], size=self._halo_size, color=self._halo_color)
                        for i in np.unique(pairs).tolist()
                    ]
        counts = {kind: len(pairs) for kind, pairs in kinds.items()} | self._state_counts(snapshot)
        label = f"episode {snapshot.episode} step {snapshot.step}/{snapshot.horizon}: " + ", ".join(
            f"{n} {what}" for what, n in counts.items()
        )
        text = TextPrimitive(pose=Pose(position=Vector3(z=place.top), orientation=_Layout.IDENTITY), billboard=True, font_size=14.0,
                             scale_invariant=True, color=_color((1, 1, 1, 1)), text=label)  # fmt: skip
        metadata = [
            KeyValuePair(key=k, value=str(v))
            for k, v in ({"episode": snapshot.episode, "step": snapshot.step} | counts).items()
        ]
        entity = SceneEntity(timestamp=_stamp(snapshot.stamp_ns), frame_id=FRAME, id=ENTITY, metadata=metadata,
                             spheres=spheres + halos, cubes=cubes, lines=lines, texts=[text])  # fmt: skip
        return SceneUpdate(entities=[entity])

    @staticmethod
    def _state_counts(snapshot: GraphSnapshot) -> dict[str, int]:
        counts = np.bincount(snapshot.node_state, minlength=len(NodeState))
        return {state.name.lower(): int(counts[state]) for state in NodeState}

    def _nodes(self, snapshot: GraphSnapshot, place: _Layout) -> tuple[list[SpherePrimitive], list[CubePrimitive]]:
        """Active and failed nodes as spheres, standby ones as cubes, in index order within each."""
        spheres, cubes, poses = [], [], place.poses
        group = snapshot.node_type.astype(np.int64) * len(NodeState) + snapshot.node_state
        for code in np.unique(group).tolist():
            node_type, state = NodeType(code // len(NodeState)), NodeState(code % len(NodeState))
            color, size = self._node_colors[node_type, state], self._node_sizes[state]
            shape, into = (CubePrimitive, cubes) if state == NodeState.STANDBY else (SpherePrimitive, spheres)
            into.extend(shape(pose=poses[i], size=size, color=color) for i in np.flatnonzero(group == code).tolist())
        return spheres, cubes

    @staticmethod
    def _lines(place: _Layout, pairs: np.ndarray, color: Color, thickness: float) -> LinePrimitive:
        """A line list of (src, dst) pairs: the points of the nodes they touch, and indices into them."""
        nodes, indices = np.unique(pairs.reshape(-1), return_inverse=True)
        return LinePrimitive(type=LinePrimitiveLineType.LineList, pose=Pose(orientation=_Layout.IDENTITY), thickness=thickness,
                             points=[place.points[i] for i in nodes.tolist()], color=color, indices=indices.tolist())  # fmt: skip


def metrics_sample(metrics: StepMetrics) -> dict:
    """One point of the metrics plots (METRICS_SCHEMA)."""
    return {
        "episode": metrics.episode,
        "step": metrics.step,
        "f": metrics.f,
        "f0": metrics.f0,
        "f_ratio": metrics.ratio,
        "r_t": metrics.r_t,
    }


def action_counts(applied: AppliedActions) -> dict:
    """One point of the action plot (ACTIONS_SCHEMA): applied, rejected and whether the step was a no-op."""
    return {"episode": applied.episode, "step": applied.step, "applied": len(applied.v), "rejected": len(applied.rejected),
            "noop": int(not applied.v and not applied.rejected), "policy": applied.policy}  # fmt: skip


def foxglove_layout():
    """The 3D scene on the left; f_t / f_0 and r_t, and the action counts, plotted on the right."""
    import foxglove.layouts as fl  # 150 ms to import: only when a layout is asked for

    def plot(title: str, series: list[tuple[str, str]]) -> fl.SplitItem:
        paths = [fl.PlotSeries(value=path, label=label, timestamp_method="receiveTime") for path, label in series]
        return fl.SplitItem(content=fl.PlotPanel(title=title, config=fl.PlotConfig(paths=paths, show_legend=True)))

    scene = fl.ThreeDeePanel(
        title="swarm",
        config=fl.ThreeDeeConfig(
            follow_tf=FRAME, topics={SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True)}
        ),
    )
    plots = fl.SplitContainer(direction="column", items=[
        plot("performance", [(f"{METRICS_TOPIC}.f_ratio", "f_t / f_0"), (f"{METRICS_TOPIC}.r_t", "r_t")]),
        plot("actions per step", [(f"{ACTIONS_TOPIC}.applied", "applied"), (f"{ACTIONS_TOPIC}.rejected", "rejected"), (f"{ACTIONS_TOPIC}.noop", "no-op")]),
    ])  # fmt: skip
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row", items=[fl.SplitItem(proportion=2, content=scene), fl.SplitItem(content=plots)]
        )
    )
