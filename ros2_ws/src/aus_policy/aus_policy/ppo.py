"""PPO for the recovery agents (SPEC 3: the teacher, CGPPO, EGCN, the ablations), pure torch.

Its training data (episode draws, validation episodes, demonstrations) is `training_data`'s.
`collect` runs a batch of episodes from the core in lockstep, one batched forward pass per
step over all of them; `gae` is generalised advantage estimation; `ppo_update` the clipped
objective with a value loss and an entropy bonus (CleanRL's `ppo.py`, with graphs for
observations: a minibatch of states is one disjoint graph, `batching.collate`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from aus_sim.env import step_reward
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.observation import observe

from .agent import Agent, teacher_step
from .batching import collate
from .episode_log import EpisodeLog
from .mge import contrastive_reconstruction_loss
from .training_data import Trajectory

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
