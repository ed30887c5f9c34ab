"""Where the learners' episodes come from: training episodes drawn from the training seeds
(`sample_specs`), the fixed validation episodes (`validation_specs`) and a policy's mean R on
them (`mean_resilience`, and per cell `validation_row`), and demonstrations as `Trajectory`s, played by another policy
(`demonstrations`) or read from bags (`bag_demonstrations`, `bag_observations` for MGE
pre-training). PPO's own rollouts are `ppo.collect`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from aus_msgs_py.bag import EpisodeRecord
from aus_sim.attacks import SCENARIOS
from aus_sim.budget import resolve_budget
from aus_sim.env import reward, step_reward
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.observation import Observation, observe
from aus_sim.seeds import TRAIN_DRAW_SEEDS, VALIDATION_SEEDS
from aus_sim.snapshot import state_of
from aus_sim.topology import generate

from .agent import Agent
from .episode_log import EpisodeError, EpisodeLog, Progress, episode_name, from_bags
from .policy import play

SCENARIO_NAMES = tuple(SCENARIOS)
DAMAGES = (0.25, 0.5, 0.75)
VALIDATION_COLUMNS = ("validation_R", *(f"validation_R_{s}-{100 * d:g}" for s in SCENARIO_NAMES for d in DAMAGES))


def sample_specs(
    rng: np.random.Generator, count: int, nodes: int | Sequence[int], scenarios=SCENARIO_NAMES, damages=DAMAGES, budget: int | str = 1,
) -> list[EpisodeSpec]:  # fmt: skip
    """Training episodes: a topology seed from TRAIN_DRAW_SEEDS, a swarm size of `nodes`
    (one, or uniformly among several), a scenario and a damage, uniformly; the action budget
    `budget` (an int, or "auto" per size: aus_sim.budget)."""
    sizes = [nodes] if isinstance(nodes, int) else list(nodes)
    specs = []
    for _ in range(count):
        seed = int(rng.integers(TRAIN_DRAW_SEEDS.start, TRAIN_DRAW_SEEDS.stop))
        n = (
            sizes[0] if len(sizes) == 1 else int(rng.choice(sizes))
        )  # one size draws nothing: the episodes of one size stay as they were
        specs.append(
            EpisodeSpec(
                generate(n, seed),
                str(rng.choice(scenarios)),
                float(rng.choice(damages)),
                seed,
                budget=resolve_budget(budget, n),
            )
        )
    return specs


def validation_specs(
    nodes: int | Sequence[int], per_cell: int = 1, scenarios=SCENARIO_NAMES, damages=DAMAGES, budget: int | str = 1,
) -> list[EpisodeSpec]:  # fmt: skip
    """Fixed model-selection episodes: every (scenario, damage) cell on `per_cell` held-out
    topologies, at each size of `nodes` with the action budget `budget` (as in `sample_specs`)."""
    seeds = VALIDATION_SEEDS[:per_cell]
    sizes = [nodes] if isinstance(nodes, int) else list(nodes)
    return [
        EpisodeSpec(generate(n, s), sc, d, s, budget=resolve_budget(budget, n))
        for n in sizes
        for sc in scenarios
        for d in damages
        for s in seeds
    ]


def mean_resilience(policy, specs: list[EpisodeSpec]) -> float:
    """Mean R of a `Policy` over episodes (each step up to the spec's budget of actions)."""
    return float(np.mean([play(policy, Episode(spec)).result().R for spec in specs]))


def validation_row(policy, specs: list[EpisodeSpec]) -> dict[str, float]:
    """A `Policy`'s mean R over validation episodes, for a training log: `validation_R` over all
    of them and `validation_R_SA-50` etc. per scenario-damage cell (VALIDATION_COLUMNS)."""
    every_R, per_cell = [], {}
    for spec in specs:
        every_R.append(play(policy, Episode(spec)).result().R)
        per_cell.setdefault(f"validation_R_{spec.scenario}-{100 * spec.damage:g}", []).append(every_R[-1])
    return {"validation_R": float(np.mean(every_R))} | {column: float(np.mean(R)) for column, R in per_cell.items()}


@dataclass
class Trajectory:
    spec: EpisodeSpec | None  # None for an episode read from a bag
    observations: list[Observation] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)  # candidate index: 0 no-op, i the i-th pair
    log_probs: list[float] = field(default_factory=list)
    values: list[float] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    R: float = 0.0
    R_auc: float = 0.0
    log: EpisodeLog | None = None  # the episode as bag messages (collect(..., record=True))


def action_index(obs: Observation, action) -> int:
    """The candidate index of (v, u) among an observation's pairs (0 for the no-op); KeyError if infeasible."""
    if action is None:
        return 0
    v, u = action
    k = int(np.searchsorted(obs.pv * len(obs.x) + obs.pu, v * len(obs.x) + u))
    if k == obs.n_pairs or (obs.pv[k], obs.pu[k]) != (v, u):
        raise KeyError(f"{action} is not a feasible pair of this state")
    return k + 1


def demonstrations(policy, specs: list[EpisodeSpec], agent: Agent) -> list[Trajectory]:
    """Episodes of another policy (e.g. Greedy) with the agent's observations and the chosen
    candidate indices: data for `behaviour_cloning`."""
    trajectories = []
    for spec in specs:
        run, traj = Episode(spec), Trajectory(spec)
        policy.reset(spec)
        while not run.done:
            obs = observe(run.state, spec.horizon, agent.config)
            action = policy.act(run.state)
            traj.observations.append(obs)
            traj.actions.append(action_index(obs, action))
            run.step(action)
            traj.rewards.append(step_reward(run))
        result = run.result()
        traj.R, traj.R_auc = result.R, result.R_auc
        trajectories.append(traj)
    return trajectories


def bag_demonstrations(path, agent: Agent, progress: Progress | None = None) -> tuple[list[Trajectory], list[str]]:
    """Demonstrations from recorded bags (e.g. a live Greedy run recorded with aus-record):
    each complete episode's graphs and the actions answering them. Returns them and one line
    per episode that was skipped, saying why."""
    return from_bags(path, lambda record: demonstration_of(record, agent), progress)


def bag_observations(path, agent: Agent, progress: Progress | None = None) -> tuple[list[list[Observation]], list[str]]:
    """Every recorded graph of the bags as the agent's observation (no previews, no pairs),
    one list per episode: MGE pre-training data. Any bag serves, without actions or teacher
    distributions, and damaged episodes give what was recorded. Also one line per damaged
    file or episode, as `from_bags`."""

    def graphs(record: EpisodeRecord) -> list[Observation]:
        if not record.graphs:
            raise EpisodeError(f"{episode_name(record)}: no graph")
        horizon = record.graphs[0].horizon
        return [observe(state_of(graph), horizon, agent.config, previews=False, pairs=False) for graph in record.graphs]

    return from_bags(path, graphs, progress)


def demonstration_of(record: EpisodeRecord, agent: Agent) -> Trajectory:
    """One bag episode as a demonstration (EpisodeError if it is incomplete)."""
    where = episode_name(record)
    if not record.complete:
        raise EpisodeError(f"{where}: incomplete ({record.gaps or 'a damaged file'})")
    try:
        actions = {
            a.step: a.as_action() for a in record.applied_answers
        }  # what was applied (old bags: the first answer sent)
    except ValueError as error:  # an answer of several actions (B > 1)
        raise EpisodeError(f"{where}: {error} (demonstrations have one action per step)") from None
    horizon = record.graphs[0].horizon
    traj = Trajectory(spec=None)
    for graph in record.graphs:
        if graph.step >= horizon:
            break
        if graph.step + 1 not in actions:
            raise EpisodeError(f"{where}: no action answers the graph of step {graph.step}")
        obs = observe(state_of(graph), horizon, agent.config)
        try:
            traj.actions.append(action_index(obs, actions[graph.step + 1]))
        except KeyError as error:
            raise EpisodeError(f"{where}: {error.args[0]}") from None
        traj.observations.append(obs)
    metrics = {m.step: m for m in record.metrics}
    if any(t not in metrics for t in range(1, len(traj.observations) + 1)):
        raise EpisodeError(f"{where}: metrics missing for some steps")
    steps = [metrics[t] for t in range(1, len(traj.observations) + 1)]
    f_before = [steps[0].f0] + [m.f for m in steps[:-1]]
    traj.rewards = [reward(before, m.f, m.f0, m.r_t) for before, m in zip(f_before, steps)]
    traj.R = record.summary.R
    return traj
