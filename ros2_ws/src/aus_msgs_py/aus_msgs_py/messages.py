"""The project's messages as plain dataclasses (no ROS import): what nodes, bags and training share.

Every message carries the episode id, the step and a stamp in nanoseconds; the codecs in
`aus_msgs_py.codecs` add the schema version. `aus_sim.snapshot` converts a graph snapshot
to and from the simulator's `SwarmState` (this package depends on nothing of the project),
so a policy node rebuilds exactly the state the simulator has.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

NO_NODE = -1  # v and u of a no-op action in schema 1 (schema 2 sends an empty list)


def _same_fields(a, b, arrays: tuple[str, ...]) -> bool:
    """Field-by-field equality of two dataclasses, the numpy fields `arrays` compared by value."""
    return all(
        np.array_equal(getattr(a, f), getattr(b, f)) if f in arrays else getattr(a, f) == getattr(b, f)
        for f in a.__dataclass_fields__
    )


@dataclass(frozen=True, eq=False)
class GraphSnapshot:
    """The swarm graph at one step: nodes (type, state, capacity, share, failure step), typed links."""

    episode: int
    step: int
    stamp_ns: int
    names: tuple[str, ...]
    node_type: np.ndarray  # int8 (N,)
    node_state: np.ndarray  # int8 (N,)
    capacity: np.ndarray  # int32 (N, N_SLOTS)
    share: np.ndarray  # int64 (N,)
    failed_at: np.ndarray  # int64 (N,), -1 if not failed
    src: np.ndarray  # int32 (E,)
    dst: np.ndarray  # int32 (E,)
    edge_type: np.ndarray  # int8 (E,)
    horizon: int = 0  # the episode's last step (0: unknown); the graph at the horizon asks for no action
    budget: int = 1  # B, the actions a policy may answer per step (SPEC 2.7; schema 1 graphs read as 1)

    def __eq__(self, other) -> bool:
        arrays = ("node_type", "node_state", "capacity", "share", "failed_at", "src", "dst", "edge_type")
        return _same_fields(self, other, arrays) if isinstance(other, GraphSnapshot) else NotImplemented


@dataclass(frozen=True)
class Failure:
    node: int
    name: str
    cause: str  # e.g. "attack MA"


@dataclass(frozen=True)
class FailureBatch:
    """The nodes that failed in one step (possibly many at once)."""

    episode: int
    step: int
    stamp_ns: int
    failures: tuple[Failure, ...] = ()


def _freeze_pairs(message, what: str) -> None:
    """A frozen message's v and u (any ints given) as tuples of ints of one length."""
    v, u = tuple(int(x) for x in message.v), tuple(int(x) for x in message.u)
    if len(v) != len(u):
        raise ValueError(f"{what} needs as many u as v, got {len(v)} v and {len(u)} u")
    object.__setattr__(message, "v", v)
    object.__setattr__(message, "u", u)


@dataclass(frozen=True)
class ActionList:
    """One policy answer for one step (schema 2): an ordered list of up to B recovery actions
    (v[i], u[i]), applied in that order; an empty list is a no-op. v and u are tuples of ints
    (lists and arrays given are converted), so answers compare and hash by value."""

    episode: int
    step: int
    stamp_ns: int
    v: tuple[int, ...]
    u: tuple[int, ...]
    policy: str
    latency_ns: int  # wall time of the whole decision (every action of the list)

    def __post_init__(self):
        _freeze_pairs(self, "an action list")

    @classmethod
    def of(cls, episode: int, step: int, stamp_ns: int, actions, policy: str, latency_ns: int = 0) -> ActionList:
        """From a policy's actions: one (v, u), None (a no-op), or a list of them (None entries left out)."""
        pairs = [a for a in (actions if isinstance(actions, list) else [actions]) if a is not None]
        return cls(
            episode, step, stamp_ns, tuple(a[0] for a in pairs), tuple(a[1] for a in pairs), policy, int(latency_ns)
        )

    def __len__(self) -> int:
        return len(self.v)

    @property
    def is_noop(self) -> bool:
        return not self.v

    @property
    def actions(self) -> list[tuple[int, int]]:
        """The ordered (v, u) pairs, as `Episode.step` takes them."""
        return list(zip(self.v, self.u))

    def as_action(self):
        """The one action of an answer of at most one (None: a no-op), as a single-action step takes it."""
        if len(self.v) > 1:
            raise ValueError(
                f"the answer for episode {self.episode} step {self.step} has {len(self.v)} actions, not one"
            )
        return (self.v[0], self.u[0]) if self.v else None


@dataclass(frozen=True)
class Rejection:
    """An action of an answer the simulator did not apply, and why (infeasible, beyond B)."""

    v: int
    u: int
    reason: str


@dataclass(frozen=True)
class AppliedActions:
    """What the simulator did with the answer for one step (one per step 1..T, on /aus/applied):
    the actions it applied, in order (v[i], u[i]; empty: a no-op), and the ones it rejected
    with their reasons. `policy` is the answer's ("" when none arrived: a missed step)."""

    episode: int
    step: int
    stamp_ns: int
    v: tuple[int, ...]
    u: tuple[int, ...]
    policy: str
    rejected: tuple[Rejection, ...] = ()

    def __post_init__(self):
        _freeze_pairs(self, "applied actions")
        object.__setattr__(self, "rejected", tuple(self.rejected))

    @property
    def actions(self) -> list[tuple[int, int]]:
        """The applied (v, u) pairs, in the order they were applied."""
        return list(zip(self.v, self.u))

    def as_answer(self) -> ActionList:
        """The applied actions as an answer (what a policy would have sent to get exactly them)."""
        return ActionList(self.episode, self.step, self.stamp_ns, self.v, self.u, self.policy, 0)


@dataclass(frozen=True, eq=False)
class TeacherStep:
    """The teacher's output behind its action for `step` (as ActionList: the graph of step s asks for s + 1).

    probs[0] is the no-op, probs[1 + i] the pair (pv[i], pu[i]); they sum to 1 within 1e-4.
    value is carried as float32.
    """

    episode: int
    step: int
    stamp_ns: int
    pv: np.ndarray  # int32 (M,): the feasible pairs the teacher chose among
    pu: np.ndarray  # int32 (M,)
    probs: np.ndarray  # float32 (M + 1,): the action distribution
    path_embeddings: np.ndarray  # float32 (K, D): the pooled embedding e_k of each meta-path
    active_path: int  # the active meta-path, 0..K-1
    value: float  # the critic's estimate
    policy: str

    def __eq__(self, other) -> bool:
        arrays = ("pv", "pu", "probs", "path_embeddings")
        return _same_fields(self, other, arrays) if isinstance(other, TeacherStep) else NotImplemented


@dataclass(frozen=True)
class StepMetrics:
    episode: int
    step: int
    stamp_ns: int
    f: float
    f0: float
    r_t: float

    @property
    def ratio(self) -> float:
        return self.f / self.f0 if self.f0 else 0.0


@dataclass(frozen=True)
class EpisodeSummary:
    """One finished episode: what `aus-sim` prints as a JSON line, and publishes."""

    episode: int
    scenario: str
    damage: float
    seed: int
    R: float
    R_auc: float
    steps: int
    actions_applied: int
    actions_rejected: int
    actions_missed: int
    messages_malformed: int
    extra: dict = field(default_factory=dict)
