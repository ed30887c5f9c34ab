"""The Gymnasium environment over the recovery episode (SPEC 2.4-2.6).

`SwarmRecoveryEnv` runs one `aus_sim.episode.Episode` per reset. Each reset picks a
topology (fixed, or generated from a seed drawn from `seeds.TRAIN_SEEDS`), an attack
scenario, a damage ratio and an attack seed; then one recovery action per step until
the horizon, when the episode is `terminated` (the horizon is part of the task and time
is in the observation; `truncated` is always False).

Actions (`actions=`):

- "flat" (the default): `Discrete(1 + N*N)`. 0 is the no-op and `1 + v*N + u` the pair
  (v, u). Simple, but 34,226 actions at 185 nodes for about 100-2,000 feasible ones, and
  a dense mask of that size every step (refused above MAX_FLAT_NODES nodes).
- "candidates": `Discrete(1 + K)`, K = `max_candidates` (default 64). Each state lists
  its feasible pairs ranked by Greedy's key: the largest one-step gain in f first, then
  the most links restored, then the lowest (v, u) (so candidate 1 is Greedy's action
  whenever its gain is positive); the first K of them are the candidates (`candidates()`,
  `info["n_feasible"]` says how many pairs there were). 0 is the no-op and i the i-th
  candidate; the mask is 1 + K bools (a rollout buffer keeps 65 mask values a step at
  185 nodes instead of 34,226), and the observation carries each candidate's features
  (below). An index past the list (its slot is empty: masked out) is rejected
  with its reason and counted, never applied. Any swarm size works (every feasible pair
  is previewed each step, as Greedy does: about 4 ms under MA-50 at 185 nodes).

`action_masks()` is the hard feasibility mask in the sb3-contrib MaskablePPO convention.
An infeasible action is rejected by the core, never applied: its reason is in
`info["rejected"]` and it is counted in `info["counts"]`.

With `budget` B > 1 (SPEC 2.7; an int or "auto" = ceil(N / 185)) one step takes an ordered
list of up to B actions, `MultiDiscrete([1 + N*N] * B)` (or `[1 + K] * B`; 0 entries are
no-ops and are skipped; a single int is one action), applied in order by the core, each
checked against the state the previous ones left (candidate indices all refer to the list
of the step's observation). `action_masks()` is the mask of the current state, so of the
first action only. `info["outcomes"]` lists every action's (applied, reason);
`info["applied"]` is True when actions were sent and all applied, `info["rejected"]` the
first rejection's reason (the same keys as with B = 1).

Reward: (f_t - f_{t-1}) / f_0 + shaping_weight * r_t, r_t the resilience so far. The
default weight 1/50 makes the shaping sum to at most 1 over the default horizon, the
scale of the base return (which sums to (f_te - f_0) / f_0).

Observation (`observation=`), "dict" (the default): a `spaces.Dict` whose shapes are
fixed by N nodes and E0 link records (links are moved by recovery, never added, so E0 is
constant):

    node_features  float32 (N, F), F = N_FEATURES = 24, values in [0, 1]: the learned
                   policies' node features (`aus_sim.observation`, which lists the columns)
    node_type      int64 (N,)      NodeType
    node_state     int64 (N,)      NodeState
    capacity       int64 (N, 14)   per slot
    share          int64 (N,)      each target's cap on f (SPEC 2.3), 0 for other types
    failed_at      int64 (N,)      step of failure, -1 if never failed
    edges          int64 (E0, 3)   every link record [src, dst, edge type]
    edge_live      int8  (E0,)     both ends active
    t              int64 (1,)      step

and with candidate actions two more:

    candidate_pairs     int64 (K, 2)     (v, u) of candidate i + 1 in row i, -1 in empty slots
    candidate_features  float32 (K, C)   C = N_CANDIDATE_FEATURES = 54: the pair's one-step
                        preview (6 columns, `observation.features_of`: links and loop links
                        restored, gain in f, new loops, completes a meta-path, replacement),
                        then v's and u's node features; 0 in empty slots

The integer arrays rebuild the exact state: `state_from_observation`. The meta-path
neighbour sets E_k vary in size, so they are not in the observation; an encoder
recomputes them with `state_from_observation(topology, obs).metapath_pairs()`, or reads
them from `info["metapath_pairs"]` (a list in `METAPATHS` order) with
`include_metapaths=True`. A graph-learning user converts a state to a PyG `HeteroData`
with `aus_sim.graph_data.to_hetero_data` (the four node types, the seven link types and
the meta-path edge sets, ready for `HANConv`).

"box": one float32 `Box` vector, for the libraries and wrappers that take nothing else
(SB3's `VecNormalize`, `MlpPolicy`, frame stacking): the node features, t / horizon, and
with candidate actions the candidate features, flattened in that order. `box_layout`
gives the slices and shapes to split it again (`BoxLayout.split`, numpy or torch, any
leading batch dimensions). It is a view for learning, not the exact state (no links).

At the end of an episode `info["aus"]` (`EPISODE_INFO_KEY`; it collides with neither
SB3's `Monitor` nor Gymnasium's `RecordEpisodeStatistics`, which write `info["episode"]`,
where this env wrote it before) holds the `metrics.Resilience` fields (a time that did not
happen, such as `t_restored` when never restored, is -1 so that vector envs can batch it),
the episode's setup, steps and counts.

Vector envs: `make_vec_env` gives Gymnasium's Sync or Async vector env. Stable-Baselines3
takes the env as it is through its own vector envs:
`stable_baselines3.common.env_util.make_vec_env(SwarmRecoveryEnv, n_envs, seed=s,
env_kwargs={...}, vec_env_cls=DummyVecEnv or SubprocVecEnv)` seeds env i with s + i as
`make_vec_env` here does (the same episodes, tested), and sb3-contrib's
`get_action_masks(vec_env)` reads the masks; `examples/` has a MaskablePPO script.
"""

from __future__ import annotations

import numbers
import operator
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding

from .attacks import DEFAULT_HORIZON, SCENARIOS, validate_scenario
from .budget import resolve_budget
from .episode import Episode, EpisodeSpec
from .model import N_EDGE_TYPES, N_SLOTS, NodeState, NodeType
from .observation import N_FEATURES, N_PAIR_FEATURES, features_of, node_features
from .seeds import TRAIN_SEEDS
from .swarm import Rejected, SwarmState
from .topology import DEMO_NODES, Topology, generate

ENV_ID = "aus_sim/SwarmRecovery-v0"
DEFAULT_DAMAGES = (0.25, 0.5, 0.75)
DEFAULT_SHAPING_WEIGHT = 1.0 / DEFAULT_HORIZON  # [R] weight of r_t in the shaped reward
MAX_FLAT_NODES = 2000  # the flat action space has 1 + N*N entries
RESET_OPTIONS = ("scenario", "damage", "topology_seed", "episode_seed")
OBSERVATIONS = ("dict", "box")
ACTIONS = ("flat", "candidates")
DEFAULT_CANDIDATES = 64  # K of the candidate actions: the best pairs by Greedy's key (module docstring)
N_CANDIDATE_FEATURES = N_PAIR_FEATURES + 2 * N_FEATURES  # a candidate's preview, then v's and u's node features
EPISODE_INFO_KEY = "aus"  # the end-of-episode summary in info (module docstring)

_COUNT_MAX = np.iinfo(np.int32).max  # upper bound of capacities and shares in the spaces
_PREVIEW_MAX = float(np.log1p(_COUNT_MAX))  # bound of the log-scaled preview columns (`features_of`)


def _candidate_bounds(max_candidates: int) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of the (K, C) candidate features: log-scaled previews, then node features in [0, 1]."""
    high = np.ones((max_candidates, N_CANDIDATE_FEATURES), np.float32)
    high[:, :N_PAIR_FEATURES] = _PREVIEW_MAX
    low = np.zeros_like(high)
    low[:, :N_PAIR_FEATURES] = -_PREVIEW_MAX
    return low, high


def observation_space(n_nodes: int, n_links: int, horizon: int, max_candidates: int | None = None) -> spaces.Dict:
    """The "dict" observation space for N nodes, E0 link records and a horizon (with
    `max_candidates` K, the candidate actions' two keys too)."""

    def ints(low, high, shape):
        return spaces.Box(low, high, shape, np.int64)

    edge_high = np.tile(np.array([n_nodes - 1, n_nodes - 1, N_EDGE_TYPES - 1], np.int64), (n_links, 1))
    keys = {
        "node_features": spaces.Box(0.0, 1.0, (n_nodes, N_FEATURES), np.float32),
        "node_type": ints(0, len(NodeType) - 1, (n_nodes,)),
        "node_state": ints(0, len(NodeState) - 1, (n_nodes,)),
        "capacity": ints(0, _COUNT_MAX, (n_nodes, N_SLOTS)),
        "share": ints(0, _COUNT_MAX, (n_nodes,)),
        "failed_at": ints(-1, horizon, (n_nodes,)),
        "edges": spaces.Box(np.zeros_like(edge_high), edge_high, dtype=np.int64),
        "edge_live": spaces.MultiBinary(n_links),
        "t": ints(0, horizon, (1,)),
    }
    if max_candidates is not None:
        keys["candidate_pairs"] = ints(-1, n_nodes - 1, (max_candidates, 2))
        keys["candidate_features"] = spaces.Box(*_candidate_bounds(max_candidates), dtype=np.float32)
    return spaces.Dict(keys)


@dataclass(frozen=True)
class BoxLayout:
    """Where each part of the "box" observation lies: name -> (slice, shape)."""

    parts: dict[str, tuple[slice, tuple[int, ...]]]

    @property
    def size(self) -> int:
        return max(sl.stop for sl, _ in self.parts.values())

    def split(self, obs) -> dict:
        """The named parts of box observations (numpy or torch, any leading batch dimensions)."""
        lead = tuple(obs.shape[:-1])
        return {name: obs[..., sl].reshape(*lead, *shape) for name, (sl, shape) in self.parts.items()}


def box_layout(n_nodes: int, max_candidates: int | None = None) -> BoxLayout:
    """The layout of the "box" observation: node_features (N, F), time (1,) = t / horizon,
    and with `max_candidates` K candidate_features (K, C)."""
    shapes = {"node_features": (n_nodes, N_FEATURES), "time": (1,)}
    if max_candidates is not None:
        shapes["candidate_features"] = (max_candidates, N_CANDIDATE_FEATURES)
    parts, start = {}, 0
    for name, shape in shapes.items():
        stop = start + int(np.prod(shape))
        parts[name] = (slice(start, stop), shape)
        start = stop
    return BoxLayout(parts)


def box_space(layout: BoxLayout) -> spaces.Box:
    """The "box" observation space of a layout: node features and time in [0, 1], the
    candidate features within their bounds."""
    bounds = {"candidate_features": _candidate_bounds}
    low, high = [], []
    for name, (_, shape) in layout.parts.items():
        lo, hi = bounds[name](shape[0]) if name in bounds else (np.zeros(shape, np.float32), np.ones(shape, np.float32))
        low.append(lo.ravel())
        high.append(hi.ravel())
    return spaces.Box(np.concatenate(low), np.concatenate(high), dtype=np.float32)


class Candidates(NamedTuple):
    """The candidate actions of a state: pairs ranked by Greedy's key, the first K kept."""

    pv: np.ndarray  # (M,) M <= K
    pu: np.ndarray
    features: np.ndarray  # (M, N_CANDIDATE_FEATURES) float32
    n_feasible: int  # feasible pairs before the cut to K


def rank_candidates(state: SwarmState, horizon: int, max_candidates: int, x: np.ndarray | None = None) -> Candidates:
    """The first `max_candidates` feasible pairs by Greedy's key (largest gain in f, most
    links restored, lowest (v, u)) with their features; `x` are the state's node features
    if already computed."""
    p = state.previews_of(*state.feasible_pairs())
    order = np.lexsort((p.u, p.v, -p.links.astype(np.int64), -p.gain.astype(np.int64)))[:max_candidates]
    x = node_features(state, horizon) if x is None else x
    pv, pu = p.v[order].astype(np.int64), p.u[order].astype(np.int64)
    features = np.concatenate([features_of(p)[order], x[pv], x[pu]], axis=1).astype(np.float32)
    return Candidates(pv, pu, features, len(p.v))


def reward(
    f_before: float, f_after: float, f0: float, r_t: float, shaping_weight: float = DEFAULT_SHAPING_WEIGHT
) -> float:
    """(f_t - f_{t-1}) / f_0 + shaping_weight * r_t."""
    return (f_after - f_before) / f0 + shaping_weight * r_t


def step_reward(episode: Episode, shaping_weight: float = DEFAULT_SHAPING_WEIGHT) -> float:
    """The reward of the step just taken."""
    return reward(episode.trace[-2], episode.trace[-1], episode.f0, episode.resilience_so_far(), shaping_weight)


def observe(state: SwarmState, horizon: int, x: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The "dict" observation of a swarm state (fresh arrays, safe to keep); `x` are its node
    features if already computed."""
    return {
        "node_features": node_features(state, horizon) if x is None else x,
        "node_type": np.array(state.node_type, np.int64),
        "node_state": np.array(state.state, np.int64),
        "capacity": np.array(state.capacity, np.int64),
        "share": np.array(state.share, np.int64),
        "failed_at": np.array(state.failed_at, np.int64),
        "edges": np.stack([state.src, state.dst, state.edge_type], axis=1).astype(np.int64),
        "edge_live": state.live().astype(np.int8),
        "t": np.array([state.t], np.int64),
    }


def candidate_arrays(candidates: Candidates, max_candidates: int) -> dict[str, np.ndarray]:
    """The "dict" observation's candidate_pairs and candidate_features, padded to K rows."""
    m = len(candidates.pv)
    pairs = np.full((max_candidates, 2), -1, np.int64)
    pairs[:m, 0], pairs[:m, 1] = candidates.pv, candidates.pu
    features = np.zeros((max_candidates, N_CANDIDATE_FEATURES), np.float32)
    features[:m] = candidates.features
    return {"candidate_pairs": pairs, "candidate_features": features}


def state_from_observation(topology: Topology, obs: dict) -> SwarmState:
    """Rebuild the exact `SwarmState` a "dict" observation was made from (the inverse of `observe`)."""
    edges = np.asarray(obs["edges"])
    if edges.shape != (topology.n_edges, 3) or not np.array_equal(edges[:, 2], topology.edge_type):
        raise ValueError("the observation's link records do not match this topology (different edges or edge types)")
    if not np.array_equal(obs["node_type"], topology.node_type):
        raise ValueError("the observation's node types do not match this topology")
    return SwarmState.restore(
        topology, obs["node_state"], edges[:, 0], edges[:, 1], obs["share"], obs["failed_at"], int(obs["t"][0])
    )


def check_flat_size(n_nodes: int) -> None:
    """Refuse graphs whose flat action space (1 + N*N) is too large for a dense mask."""
    if n_nodes > MAX_FLAT_NODES:
        raise ValueError(
            f"{n_nodes} nodes give a flat action space of 1 + N*N = {1 + n_nodes * n_nodes:,} entries; "
            f"flat actions support at most {MAX_FLAT_NODES} nodes. For bigger graphs, use "
            'SwarmRecoveryEnv(actions="candidates") (the best K feasible pairs), or enumerate the feasible '
            "actions with SwarmState.feasible_pairs() instead of a flat mask."
        )


def _is_seed(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= 0


def _choice(name: str, value, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")
    return value


class SwarmRecoveryEnv(gym.Env):
    """Online recovery of an attacked swarm: up to `budget` recovery actions per step (module docstring)."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        n_nodes: int | None = None,
        topology: Topology | None = None,
        scenarios=tuple(SCENARIOS),
        damages=DEFAULT_DAMAGES,
        horizon: int = DEFAULT_HORIZON,
        shaping_weight: float = DEFAULT_SHAPING_WEIGHT,
        topology_seeds=None,
        include_metapaths: bool = False,
        budget: int | str = 1,
        observation: str = "dict",
        actions: str = "flat",
        max_candidates: int = DEFAULT_CANDIDATES,
    ):
        """Episodes on generated topologies of `n_nodes` nodes (default 185) whose seeds are
        drawn from `topology_seeds` (default `TRAIN_SEEDS`), or on one fixed `topology`.
        Each reset draws a scenario and a damage ratio from `scenarios` and `damages`;
        `shaping_weight` is the weight of r_t in the reward; `budget` is B, actions per step
        (an int or "auto"); `observation` is "dict" or "box", `actions` "flat" or
        "candidates" (the best `max_candidates` feasible pairs); module docstring."""
        if topology is not None:
            if n_nodes not in (None, topology.n_nodes):
                raise ValueError(f"n_nodes={n_nodes} disagrees with the fixed topology's {topology.n_nodes} nodes")
            if topology_seeds is not None:
                raise ValueError("topology_seeds are for generated topologies, but a fixed topology was given")
            n_nodes = topology.n_nodes
        else:
            n_nodes = DEMO_NODES if n_nodes is None else n_nodes
            topology_seeds = TRAIN_SEEDS if topology_seeds is None else topology_seeds
            if len(topology_seeds) == 0:
                raise ValueError("topology_seeds must not be empty")
        self.observation_mode = _choice("observation", observation, OBSERVATIONS)
        self.action_mode = _choice("actions", actions, ACTIONS)
        if self.action_mode == "flat":
            check_flat_size(n_nodes)
            self.max_candidates = None
        elif not (
            isinstance(max_candidates, numbers.Integral)
            and not isinstance(max_candidates, bool)
            and max_candidates >= 1
        ):
            raise ValueError(f"max_candidates must be a positive integer, got {max_candidates!r}")
        else:
            self.max_candidates = int(max_candidates)
        self.budget = resolve_budget(budget, n_nodes)
        if horizon < 1:
            raise ValueError(f"horizon must be at least 1 step, got {horizon}")
        self.scenarios, self.damages = tuple(scenarios), tuple(float(d) for d in damages)
        if not self.scenarios or not self.damages:
            raise ValueError("scenarios and damages must not be empty")
        for scenario in self.scenarios:
            for damage in self.damages:
                validate_scenario(scenario, damage)

        self.n_nodes = n_nodes
        self.fixed_topology = topology
        self.topology_seeds = topology_seeds  # None with a fixed topology
        self.topology = topology if topology is not None else generate(n_nodes, topology_seeds[0])
        self.n_links = self.topology.n_edges
        self.horizon = horizon
        self.shaping_weight = shaping_weight
        self.include_metapaths = include_metapaths

        n_actions = 1 + (self.n_nodes * self.n_nodes if self.max_candidates is None else self.max_candidates)
        self.action_space = (
            spaces.Discrete(n_actions) if self.budget == 1 else spaces.MultiDiscrete(np.full(self.budget, n_actions))
        )
        if self.observation_mode == "box":
            self.box_layout = box_layout(self.n_nodes, self.max_candidates)
            self.observation_space = box_space(self.box_layout)
        else:
            self.box_layout = None
            self.observation_space = observation_space(self.n_nodes, self.n_links, horizon, self.max_candidates)
        self.episode: Episode | None = None
        self.setup: dict = {}  # the current episode's scenario, damage, topology_seed, episode_seed
        self._candidates: Candidates | None = None  # the current state's, with candidate actions

    # ----- actions ------------------------------------------------------------------
    @property
    def n_actions(self) -> int:
        """Choices per action: 1 + N*N (flat) or 1 + K (candidates)."""
        return int(self.action_space.n if self.budget == 1 else self.action_space.nvec[0])

    def encode_action(self, v: int, u: int) -> int:
        """The flat action of the pair (v, u) (flat actions only: a candidate's index is its
        position in `candidates()`)."""
        if self.action_mode != "flat":
            raise ValueError(
                'encode_action is for flat actions; with actions="candidates" an action is 1 + its index in candidates()'
            )
        n = self.n_nodes
        if not (0 <= v < n and 0 <= u < n):
            raise ValueError(f"(v, u) = ({v}, {u}) is not a pair of node indices 0..{n - 1}")
        return 1 + int(v) * n + int(u)

    def candidates(self) -> Candidates:
        """The current state's candidates: action i (1..K) is (pv[i - 1], pu[i - 1])."""
        if self._candidates is None:
            raise ValueError('candidates() needs actions="candidates" and a reset')
        return self._candidates

    def decode_action(self, action):
        """None for the no-op 0, else the pair (v, u); an empty candidate slot is `Rejected`."""
        a = operator.index(action)
        if not 0 <= a < self.n_actions:
            raise ValueError(f"action {a} is outside Discrete({self.n_actions})")
        if a == 0:
            return None
        if self.action_mode == "flat":
            return divmod(a - 1, self.n_nodes)
        pv, pu = self.candidates()[:2]
        if a > len(pv):
            return Rejected(f"candidate {a} is an empty slot: this state has {len(pv)} candidate(s)")
        return int(pv[a - 1]), int(pu[a - 1])

    def decode_actions(self, action):
        """One step's actions: `decode_action` of an int, a list of them for a sequence (B > 1)."""
        if np.ndim(action) == 0:
            return self.decode_action(action)
        return [self.decode_action(a) for a in np.asarray(action).ravel()]

    def action_masks(self) -> np.ndarray:
        """Bool (1 + N*N,): the no-op and every pair in `state.feasible_pairs()`; with
        candidate actions bool (1 + K,): the no-op and the filled candidate slots."""
        mask = np.zeros(self.n_actions, bool)
        mask[0] = True
        if self.action_mode == "flat":
            pv, pu = self.episode.state.feasible_pairs()
            mask[1 + pv * self.n_nodes + pu] = True
        else:
            mask[1 : 1 + len(self.candidates().pv)] = True
        return mask

    # ----- episode ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; `options` override the drawn scenario, damage, topology_seed, episode_seed."""
        super().reset(seed=seed)
        self.setup = self._setup(options or {})
        if self.fixed_topology is None:
            self.topology = generate(self.n_nodes, self.setup["topology_seed"])
            if self.topology.n_edges != self.n_links:
                raise ValueError(
                    f"topology seed {self.setup['topology_seed']} gives {self.topology.n_edges} links, the spaces are for {self.n_links}"
                )
        spec = EpisodeSpec(
            self.topology,
            self.setup["scenario"],
            self.setup["damage"],
            self.setup["episode_seed"],
            self.horizon,
            self.budget,
        )
        self.episode = Episode(spec)
        obs = self._observe()
        info = {**self._info(self.episode.resilience_so_far()), **self.setup}
        return obs, info

    def _setup(self, options: dict) -> dict:
        """Draw the episode's setup from `np_random`, then apply the options.

        Every field is drawn in the same order whatever the options, so overriding one
        field leaves the others as they would have been.
        """
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}: expected some of {list(RESET_OPTIONS)}")
        if "topology_seed" in options and self.fixed_topology is not None:
            raise ValueError("the topology_seed option needs generated topologies, but this env has a fixed topology")
        rng = self.np_random
        setup = {
            "scenario": self.scenarios[rng.integers(len(self.scenarios))],
            "damage": self.damages[rng.integers(len(self.damages))],
            "topology_seed": None
            if self.topology_seeds is None
            else int(self.topology_seeds[rng.integers(len(self.topology_seeds))]),
            "episode_seed": int(rng.integers(2**31)),
        }
        setup.update(options)
        if not isinstance(setup["damage"], numbers.Real):
            raise ValueError(f"damage must be a number in [0, 1], got {setup['damage']!r}")
        setup["damage"] = float(setup["damage"])
        validate_scenario(setup["scenario"], setup["damage"])
        for key in ("topology_seed", "episode_seed"):
            if setup[key] is not None and not _is_seed(setup[key]):
                raise ValueError(f"{key} must be a non-negative integer, got {setup[key]!r}")
        return setup

    def step(self, action):
        report = self.episode.step(self.decode_actions(action))
        ep = self.episode
        r_t = ep.resilience_so_far()
        reward = step_reward(ep, self.shaping_weight)
        obs = self._observe()
        outcomes = report.outcomes
        info = self._info(r_t)
        info["applied"] = bool(outcomes) and all(o.applied for o in outcomes)
        info["rejected"] = next((o.reason for o in outcomes if not o.applied), None)
        info["outcomes"] = [(o.applied, o.reason) for o in outcomes]
        info["removed"] = report.removed.tolist()
        if report.done:
            result = {key: -1 if value is None else value for key, value in ep.result().as_dict().items()}
            info[EPISODE_INFO_KEY] = {
                **result,
                **self.setup,
                "steps": ep.t,
                "counts": {**info["counts"], "rejections": list(ep.counts.rejections)},
            }
        return obs, float(reward), report.done, False, info

    def _observe(self):
        """The observation of the current state (and, with candidate actions, its candidates)."""
        state = self.episode.state
        x = node_features(state, self.horizon)
        if self.max_candidates is not None:
            self._candidates = rank_candidates(state, self.horizon, self.max_candidates, x)
        if self.observation_mode == "box":
            parts = [x.ravel(), np.array([state.t / self.horizon], np.float32)]
            if self.max_candidates is not None:
                parts.append(candidate_arrays(self._candidates, self.max_candidates)["candidate_features"].ravel())
            return np.concatenate(parts).astype(np.float32)
        obs = observe(state, self.horizon, x)
        if self.max_candidates is not None:
            obs.update(candidate_arrays(self._candidates, self.max_candidates))
        return obs

    def _info(self, r_t: float) -> dict:
        ep = self.episode
        info = {
            "f": ep.trace[-1],
            "f0": ep.f0,
            "r_t": r_t,
            "t": ep.t,
            "counts": {"applied": ep.counts.applied, "rejected": ep.counts.rejected, "noops": ep.counts.noops},
        }
        if self._candidates is not None:
            info["n_feasible"] = self._candidates.n_feasible
        if self.include_metapaths:
            info["metapath_pairs"] = [pairs.copy() for pairs in ep.state.metapath_pairs()]
        return info


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="aus_sim.env:SwarmRecoveryEnv")


# ----- vectorised ---------------------------------------------------------------------
def _make_seeded_env(seed: int, env_kwargs: dict) -> SwarmRecoveryEnv:
    env = SwarmRecoveryEnv(**env_kwargs)
    env.np_random, _ = seeding.np_random(seed)
    return env


def make_vec_env(num_envs: int, *, asynchronous: bool = False, seed: int = 0, **env_kwargs) -> gym.vector.VectorEnv:
    """`num_envs` copies of `SwarmRecoveryEnv(**env_kwargs)` in a Gymnasium Sync or Async
    vector env (for Stable-Baselines3, use its own: module docstring).

    Env i draws its episodes as after `reset(seed=seed + i)`, so a plain `reset()` is
    reproducible; `reset(seed=s)` reseeds env i with s + i as usual.
    """
    fns = [partial(_make_seeded_env, seed + i, env_kwargs) for i in range(num_envs)]
    vec_env = gym.vector.AsyncVectorEnv(fns) if asynchronous else gym.vector.SyncVectorEnv(fns)
    vec_env.action_space.seed(seed)
    return vec_env


def vec_action_masks(vec_env: gym.vector.VectorEnv) -> np.ndarray:
    """Bool (num_envs, n_actions): every sub-env's `action_masks()`."""
    return np.stack(vec_env.call("action_masks"))
