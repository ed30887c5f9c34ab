"""PPO for the recovery agents (SPEC 3: the teacher, CGPPO, EGCN, the ablations), pure torch.

`collect` runs a batch of episodes from the core in lockstep, one batched forward pass per
step over all of them; `gae` is generalised advantage estimation; `ppo_update` the clipped
objective with a value loss and an entropy bonus (CleanRL's `ppo.py`, with graphs for
observations: a minibatch of states is one disjoint graph, `batching.collate`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from aus_msgs_py.bag import EpisodeRecord
from aus_sim.attacks import SCENARIOS
from aus_sim.budget import resolve_budget
from aus_sim.env import reward, step_reward
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.observation import Observation, observe
from aus_sim.seeds import TRAIN_DRAW_SEEDS, VALIDATION_SEEDS
from aus_sim.snapshot import state_of
from aus_sim.topology import generate

from .agent import Agent, teacher_step
from .batching import collate
from .episode_log import EpisodeError, EpisodeLog, Progress, episode_name, from_bags
from .mge import contrastive_reconstruction_loss
from .policy import choose_actions

SCENARIO_NAMES = tuple(SCENARIOS)
ROLLOUT_BATCH = 8  # episodes `collect` plays in lockstep when a script records teacher rollouts


@dataclass(frozen=True)
class PPOConfig:
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    entropy_coef: float = 0.01
    value_coef: float = 0.5
    max_grad_norm: float = 0.5
    update_epochs: int = 4
    minibatch_states: int = 50  # states per gradient step (one disjoint graph)
    target_kl: float | None = 0.05  # stop an update's epochs early above this approx KL
    # weight of MGE's contrastive reconstruction loss (an auxiliary term; MGE encoders only)
    reconstruction_coef: float = 0.0


def reconstruction_term(agent: Agent, batch, out, config: PPOConfig, generator: torch.Generator) -> torch.Tensor:
    """config.reconstruction_coef x MGE's contrastive reconstruction loss on a batch (0 when off)."""
    if config.reconstruction_coef == 0 or agent.config.encoder != "mge":
        return torch.zeros(())
    return config.reconstruction_coef * contrastive_reconstruction_loss(out.per_path, batch.edge_sets, generator)


def sample_specs(
    rng: np.random.Generator, count: int, nodes: int | Sequence[int], scenarios=SCENARIO_NAMES, damages=(0.25, 0.5, 0.75), budget: int | str = 1,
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
    nodes: int | Sequence[int], per_cell: int = 1, scenarios=SCENARIO_NAMES, damages=(0.25, 0.5, 0.75), budget: int | str = 1,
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
    results = []
    for spec in specs:
        run = Episode(spec)
        policy.reset(spec)
        while not run.done:
            run.step(policy.act(run.state) if spec.budget == 1 else choose_actions(policy, run.state, spec.budget))
        results.append(run.result().R)
    return float(np.mean(results))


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


@torch.no_grad()
def collect(
    agent: Agent,
    specs: list[EpisodeSpec],
    generator: torch.Generator,
    *,
    record: bool = False,
    first_episode_id: int = 0,
    policy_name: str = "teacher",
) -> list[Trajectory]:
    """Run one episode per spec with the agent sampling its actions."""
    agent.eval()
    runs = [Episode(spec) for spec in specs]
    trajectories = [Trajectory(spec) for spec in specs]
    for k, (run, traj) in enumerate(zip(runs, trajectories)):
        traj.log = EpisodeLog(first_episode_id + k, run, policy_name) if record else None
    while not runs[0].done:  # all specs share the horizon
        started = time.perf_counter_ns()
        observations = [observe(run.state, run.spec.horizon, agent.config) for run in runs]
        batch = collate(observations)
        dist, values, out = agent(batch)
        chosen = dist.sample(generator)
        log_probs = dist.log_prob(chosen)
        latency = (time.perf_counter_ns() - started) // len(runs)
        for b, (run, traj, obs) in enumerate(zip(runs, trajectories, observations)):
            index = int(chosen[b])
            action = None if index == 0 else (int(obs.pv[index - 1]), int(obs.pu[index - 1]))
            if traj.log is not None:
                traj.log.teacher(teacher_step(traj.log.episode_id, run.t + 1, 0, dist.probs_of(b), obs, out.path_states[b], out.beta[b],
                                              float(values[b]), policy_name))  # fmt: skip
            report = run.step(action)
            traj.observations.append(obs)
            traj.actions.append(index)
            traj.log_probs.append(float(log_probs[b]))
            traj.values.append(float(values[b]))
            traj.rewards.append(step_reward(run))
            if traj.log is not None:
                traj.log.step(action, report, latency)
    for run, traj in zip(runs, trajectories):
        result = run.result()
        traj.R, traj.R_auc = result.R, result.R_auc
    return trajectories


def gae(rewards: np.ndarray, values: np.ndarray, gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and returns of one episode that ends at its last step (no bootstrap)."""
    advantages = np.zeros(len(rewards), np.float32)
    running = 0.0
    for t in reversed(range(len(rewards))):
        next_value = values[t + 1] if t + 1 < len(rewards) else 0.0
        delta = rewards[t] + gamma * next_value - values[t]
        running = delta + gamma * lam * running
        advantages[t] = running
    return advantages, advantages + values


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


def behaviour_cloning(
    agent: Agent,
    optimizer: torch.optim.Optimizer,
    trajectories: list[Trajectory],
    epochs: int,
    config: PPOConfig,
    rng: np.random.Generator,
    on_epoch: Callable[[int, dict], bool | None] | None = None,
) -> dict:
    """Fit the policy to the demonstrated actions (cross-entropy) and the critic to their
    discounted returns: a warm start for PPO. `on_epoch(epoch, stats)` follows every pass
    (progress); a true return ends the cloning there. The last pass's stats are returned."""
    observations = [obs for traj in trajectories for obs in traj.observations]
    actions = torch.tensor([a for traj in trajectories for a in traj.actions])
    returns = torch.from_numpy(
        np.concatenate([gae(np.array(t.rewards), np.zeros(len(t.rewards)), config.gamma, 1.0)[1] for t in trajectories])
    )
    agent.train()
    generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
    for epoch in range(1, epochs + 1):
        losses, hits = [], []
        order = rng.permutation(len(observations))
        for start in range(0, len(order), config.minibatch_states):
            idx = order[start : start + config.minibatch_states]
            batch = collate([observations[i] for i in idx])
            dist, values, out = agent(batch)
            loss = -dist.log_prob(actions[idx]).mean() + config.value_coef * 0.5 * (values - returns[idx]).pow(2).mean()
            loss = loss + reconstruction_term(agent, batch, out, config, generator)
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(agent.parameters(), config.max_grad_norm)
            optimizer.step()
            losses.append(loss.item())
            hits.append((dist.mode(agent.config.gated) == actions[idx]).float().mean().item())
        stats = {"loss": float(np.mean(losses)), "accuracy": float(np.mean(hits))}
        if on_epoch is not None and on_epoch(epoch, stats):
            break
    return stats


def ppo_update(
    agent: Agent,
    optimizer: torch.optim.Optimizer,
    trajectories: list[Trajectory],
    config: PPOConfig,
    rng: np.random.Generator,
) -> dict:
    """One PPO update over the states of `trajectories`; returns the CleanRL statistics."""
    observations = [obs for traj in trajectories for obs in traj.observations]
    actions = torch.tensor([a for traj in trajectories for a in traj.actions])
    old_log_probs = torch.tensor([p for traj in trajectories for p in traj.log_probs])
    values = np.array([v for traj in trajectories for v in traj.values], np.float32)
    advantages, returns = map(
        np.concatenate,
        zip(*(gae(np.array(t.rewards), np.array(t.values), config.gamma, config.gae_lambda) for t in trajectories)),
    )
    advantages, returns = torch.from_numpy(advantages), torch.from_numpy(returns)

    agent.train()
    generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
    stats = {"policy_loss": [], "value_loss": [], "entropy": [], "approx_kl": [], "clip_fraction": []}
    epochs_run = 0
    for _ in range(config.update_epochs):
        epochs_run += 1
        order = rng.permutation(len(observations))
        kls = []
        for start in range(0, len(order), config.minibatch_states):
            idx = order[start : start + config.minibatch_states]
            batch = collate([observations[i] for i in idx])
            dist, new_values, out = agent(batch)
            log_ratio = dist.log_prob(actions[idx]) - old_log_probs[idx]
            ratio = log_ratio.exp()
            adv = advantages[idx]
            adv = (adv - adv.mean()) / (adv.std() + 1e-8) if len(idx) > 1 else adv
            policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - config.clip, 1 + config.clip)).mean()
            value_loss = 0.5 * (new_values - returns[idx]).pow(2).mean()
            entropy = dist.entropy().mean()
            loss = policy_loss + config.value_coef * value_loss - config.entropy_coef * entropy
            loss = loss + reconstruction_term(agent, batch, out, config, generator)
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(agent.parameters(), config.max_grad_norm)
            optimizer.step()
            with torch.no_grad():
                approx_kl = ((ratio - 1) - log_ratio).mean().item()
            kls.append(approx_kl)
            for key, value in (("policy_loss", policy_loss), ("value_loss", value_loss), ("entropy", entropy)):
                stats[key].append(value.item())
            stats["approx_kl"].append(approx_kl)
            stats["clip_fraction"].append(((ratio - 1).abs() > config.clip).float().mean().item())
        if config.target_kl is not None and np.mean(kls) > config.target_kl:
            break
    variance = np.var(returns.numpy())
    explained = float("nan") if variance == 0 else float(1 - np.var(returns.numpy() - values) / variance)
    return {
        **{key: float(np.mean(v)) for key, v in stats.items()},
        "explained_variance": explained,
        "epochs": epochs_run,
    }
