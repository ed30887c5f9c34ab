"""The Gymnasium environment over the recovery episode (SPEC 2.4-2.6).

`SwarmRecoveryEnv` runs one `aus_sim.episode.Episode` per reset. Each reset picks a
topology (fixed, or generated from a seed drawn from `seeds.TRAIN_SEEDS`), an attack
scenario, a damage ratio and an attack seed; then one recovery action per step until
the horizon, when the episode is `terminated` (the horizon is part of the task and time
is in the observation; `truncated` is always False).

Actions: `Discrete(1 + N*N)`. 0 is the no-op and `1 + v*N + u` the pair (v, u).
`action_masks()` is the hard feasibility mask in the sb3-contrib MaskablePPO convention.
An infeasible action is rejected by the core, never applied: its reason is in
`info["rejected"]` and it is counted in `info["counts"]`.

With `budget` B > 1 (SPEC 2.7; an int or "auto" = ceil(N / 185)) one step takes an ordered
list of up to B flat actions, `MultiDiscrete([1 + N*N] * B)` (0 entries are no-ops and are
skipped; a single int is one action), applied in order by the core, each checked against
the state the previous ones left. `action_masks()` is the mask of the current state, so of
the first action only. `info["outcomes"]` lists every action's (applied, reason);
`info["applied"]` is True when actions were sent and all applied, `info["rejected"]` the
first rejection's reason (the same keys as with B = 1).

Reward: (f_t - f_{t-1}) / f_0 + shaping_weight * r_t, r_t the resilience so far. The
default weight 1/50 makes the shaping sum to at most 1 over the default horizon, the
scale of the base return (which sums to (f_te - f_0) / f_0).

Observation: a `spaces.Dict` whose shapes are fixed by N nodes and E0 link records
(links are moved by recovery, never added, so E0 is constant):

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

The integer arrays rebuild the exact state: `state_from_observation`. The meta-path
neighbour sets E_k vary in size, so they are not in the observation; an encoder
recomputes them with `state_from_observation(topology, obs).metapath_pairs()`, or reads
them from `info["metapath_pairs"]` (a list in `METAPATHS` order) with
`include_metapaths=True`.

At the end of an episode `info["episode"]` holds the `metrics.Resilience` fields (a time
that did not happen, such as `t_restored` when never restored, is -1 so that vector envs
can batch it), the episode's setup, steps and counts. Gymnasium's
`RecordEpisodeStatistics` writes the same key: give it another one
(`RecordEpisodeStatistics(env, stats_key="episode_stats")`).
"""

from __future__ import annotations

import numbers
import operator
from functools import partial

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding

from .attacks import DEFAULT_HORIZON, SCENARIOS, validate_scenario
from .budget import resolve_budget
from .episode import Episode, EpisodeSpec
from .model import N_EDGE_TYPES, N_SLOTS, NodeState, NodeType
from .observation import N_FEATURES, node_features
from .seeds import TRAIN_SEEDS
from .swarm import SwarmState
from .topology import DEMO_NODES, Topology, generate

ENV_ID = "aus_sim/SwarmRecovery-v0"
DEFAULT_DAMAGES = (0.25, 0.5, 0.75)
DEFAULT_SHAPING_WEIGHT = 1.0 / DEFAULT_HORIZON  # [R] weight of r_t in the shaped reward
MAX_FLAT_NODES = 2000  # the flat action space has 1 + N*N entries
RESET_OPTIONS = ("scenario", "damage", "topology_seed", "episode_seed")

_COUNT_MAX = np.iinfo(np.int32).max  # upper bound of capacities and shares in the spaces


def observation_space(n_nodes: int, n_links: int, horizon: int) -> spaces.Dict:
    """The observation space for N nodes, E0 link records and a horizon."""

    def ints(low, high, shape):
        return spaces.Box(low, high, shape, np.int64)

    edge_high = np.tile(np.array([n_nodes - 1, n_nodes - 1, N_EDGE_TYPES - 1], np.int64), (n_links, 1))
    return spaces.Dict(
        {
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
    )


def reward(f_before: float, f_after: float, f0: float, r_t: float, shaping_weight: float = DEFAULT_SHAPING_WEIGHT) -> float:
    """(f_t - f_{t-1}) / f_0 + shaping_weight * r_t."""
    return (f_after - f_before) / f0 + shaping_weight * r_t


def step_reward(episode: Episode, shaping_weight: float = DEFAULT_SHAPING_WEIGHT) -> float:
    """The reward of the step just taken."""
    return reward(episode.trace[-2], episode.trace[-1], episode.f0, episode.resilience_so_far(), shaping_weight)


def observe(state: SwarmState, horizon: int) -> dict[str, np.ndarray]:
    """The observation of a swarm state (fresh arrays, safe to keep)."""
    return {
        "node_features": node_features(state, horizon),
        "node_type": np.array(state.node_type, np.int64),
        "node_state": np.array(state.state, np.int64),
        "capacity": np.array(state.capacity, np.int64),
        "share": np.array(state.share, np.int64),
        "failed_at": np.array(state.failed_at, np.int64),
        "edges": np.stack([state.src, state.dst, state.edge_type], axis=1).astype(np.int64),
        "edge_live": state.live().astype(np.int8),
        "t": np.array([state.t], np.int64),
    }


def state_from_observation(topology: Topology, obs: dict) -> SwarmState:
    """Rebuild the exact `SwarmState` an observation was made from (the inverse of `observe`)."""
    edges = np.asarray(obs["edges"])
    if edges.shape != (topology.n_edges, 3) or not np.array_equal(edges[:, 2], topology.edge_type):
        raise ValueError("the observation's link records do not match this topology (different edges or edge types)")
    if not np.array_equal(obs["node_type"], topology.node_type):
        raise ValueError("the observation's node types do not match this topology")
    return SwarmState.restore(topology, obs["node_state"], edges[:, 0], edges[:, 1], obs["share"], obs["failed_at"], int(obs["t"][0]))


def check_flat_size(n_nodes: int) -> None:
    """Refuse graphs whose flat action space (1 + N*N) is too large for a dense mask."""
    if n_nodes > MAX_FLAT_NODES:
        raise ValueError(
            f"{n_nodes} nodes give a flat action space of 1 + N*N = {1 + n_nodes * n_nodes:,} entries; "
            f"SwarmRecoveryEnv supports at most {MAX_FLAT_NODES} nodes. For bigger graphs, enumerate the "
            "feasible actions with SwarmState.feasible_pairs() (a few thousand per step) instead of a flat mask."
        )


def _is_seed(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= 0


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
    ):
        """Episodes on generated topologies of `n_nodes` nodes (default 185) whose seeds are
        drawn from `topology_seeds` (default `TRAIN_SEEDS`), or on one fixed `topology`.
        Each reset draws a scenario and a damage ratio from `scenarios` and `damages`;
        `shaping_weight` is the weight of r_t in the reward; `budget` is B, actions per step
        (an int or "auto"; module docstring)."""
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
        check_flat_size(n_nodes)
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

        flat = 1 + self.n_nodes * self.n_nodes
        self.action_space = spaces.Discrete(flat) if self.budget == 1 else spaces.MultiDiscrete(np.full(self.budget, flat))
        self.observation_space = observation_space(self.n_nodes, self.n_links, horizon)
        self.episode: Episode | None = None
        self.setup: dict = {}  # the current episode's scenario, damage, topology_seed, episode_seed

    # ----- actions ------------------------------------------------------------------
    def encode_action(self, v: int, u: int) -> int:
        """The flat action of the pair (v, u)."""
        n = self.n_nodes
        if not (0 <= v < n and 0 <= u < n):
            raise ValueError(f"(v, u) = ({v}, {u}) is not a pair of node indices 0..{n - 1}")
        return 1 + int(v) * n + int(u)

    def decode_action(self, action) -> tuple[int, int] | None:
        """None for the no-op 0, else the pair (v, u)."""
        a = operator.index(action)
        flat = 1 + self.n_nodes * self.n_nodes
        if not 0 <= a < flat:
            raise ValueError(f"action {a} is outside Discrete({flat})")
        return None if a == 0 else divmod(a - 1, self.n_nodes)

    def decode_actions(self, action) -> tuple[int, int] | None | list:
        """One step's actions: `decode_action` of an int, a list of them for a sequence (B > 1)."""
        if np.ndim(action) == 0:
            return self.decode_action(action)
        return [self.decode_action(a) for a in np.asarray(action).ravel()]

    def action_masks(self) -> np.ndarray:
        """Bool (1 + N*N,): the no-op and every pair in `state.feasible_pairs()`."""
        pv, pu = self.episode.state.feasible_pairs()
        mask = np.zeros(self.action_space.n, bool)
        mask[0] = True
        mask[1 + pv * self.n_nodes + pu] = True
        return mask

    # ----- episode ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; `options` override the drawn scenario, damage, topology_seed, episode_seed."""
        super().reset(seed=seed)
        self.setup = self._setup(options or {})
        if self.fixed_topology is None:
            self.topology = generate(self.n_nodes, self.setup["topology_seed"])
            if self.topology.n_edges != self.n_links:
                raise ValueError(f"topology seed {self.setup['topology_seed']} gives {self.topology.n_edges} links, the spaces are for {self.n_links}")
        spec = EpisodeSpec(self.topology, self.setup["scenario"], self.setup["damage"], self.setup["episode_seed"], self.horizon, self.budget)
        self.episode = Episode(spec)
        info = {**self._info(self.episode.resilience_so_far()), **self.setup}
        return observe(self.episode.state, self.horizon), info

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
            "topology_seed": None if self.topology_seeds is None else int(self.topology_seeds[rng.integers(len(self.topology_seeds))]),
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
        outcomes = report.outcomes
        info = self._info(r_t)
        info["applied"] = bool(outcomes) and all(o.applied for o in outcomes)
        info["rejected"] = next((o.reason for o in outcomes if not o.applied), None)
        info["outcomes"] = [(o.applied, o.reason) for o in outcomes]
        info["removed"] = report.removed.tolist()
        if report.done:
            result = {key: -1 if value is None else value for key, value in ep.result().as_dict().items()}
            info["episode"] = {
                **result,
                **self.setup,
                "steps": ep.t,
                "counts": {**info["counts"], "rejections": list(ep.counts.rejections)},
            }
        return observe(ep.state, self.horizon), float(reward), report.done, False, info

    def _info(self, r_t: float) -> dict:
        ep = self.episode
        info = {
            "f": ep.trace[-1],
            "f0": ep.f0,
            "r_t": r_t,
            "t": ep.t,
            "counts": {"applied": ep.counts.applied, "rejected": ep.counts.rejected, "noops": ep.counts.noops},
        }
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
    """`num_envs` copies of `SwarmRecoveryEnv(**env_kwargs)` in a Sync or Async vector env.

    Env i draws its episodes as after `reset(seed=seed + i)`, so a plain `reset()` is
    reproducible; `reset(seed=s)` reseeds env i with s + i as usual.
    """
    fns = [partial(_make_seeded_env, seed + i, env_kwargs) for i in range(num_envs)]
    vec_env = gym.vector.AsyncVectorEnv(fns) if asynchronous else gym.vector.SyncVectorEnv(fns)
    vec_env.action_space.seed(seed)
    return vec_env


def vec_action_masks(vec_env: gym.vector.VectorEnv) -> np.ndarray:
    """Bool (num_envs, 1 + N*N): every sub-env's `action_masks()`."""
    return np.stack(vec_env.call("action_masks"))
