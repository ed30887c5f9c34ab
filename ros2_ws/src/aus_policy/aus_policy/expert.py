"""Expert iteration: the rollout planner as the teacher the student is distilled from.

`labelled_episode` plays one episode in which an actor chooses every action (the planner
itself, or the student for DAgger on its own states) while the planner decides at every
state as well, seeing the actor's trajectory. Each step's /aus/teacher message carries the
planner's distribution over the state's feasible pairs: over the candidates it scored
(`RolloutPlanner.distribution`: its best ones, its choice or a softmax), 0 for the pairs
it did not score. A planner has no embeddings of its own, so the meta-path embeddings e_k the PaC loss aligns with come from
an encoder agent (a trained teacher's MGE) run on the same state. The bags read back like
the PPO teacher's, so `train_student.py --bags` distils from them unchanged.
"""

from __future__ import annotations

import time

import torch

from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.observation import observe
from aus_sim.swarm import SwarmState

from .agent import Agent, teacher_step
from .batching import collate
from .episode_log import EpisodeLog
from .rollout import DEFAULT_LABEL, DEFAULT_TEMPERATURE, RolloutPlanner


@torch.no_grad()
def planner_step(
    planner: RolloutPlanner,
    state: SwarmState,
    horizon: int,
    encoder: Agent,
    episode: int,
    label: str = DEFAULT_LABEL,
    temperature: float = DEFAULT_TEMPERATURE,
):
    """The planner's last decision (on `state`) as a TeacherStep over the state's feasible pairs."""
    obs = observe(state, horizon, encoder.config, previews=False)
    index = {(int(v), int(u)): k + 1 for k, (v, u) in enumerate(zip(obs.pv, obs.pu))}
    actions, weights = planner.distribution(label, temperature)
    probs = torch.zeros(obs.n_pairs + 1)
    for action, weight in zip(actions, weights):
        probs[0 if action is None else index[action]] += float(weight)
    out = encoder.embed(collate([obs]))
    return teacher_step(
        episode, state.t + 1, 0, probs, obs, out.path_states[0], out.beta[0], float(planner.values.max()), planner.name
    )


def labelled_episode(
    actor,
    planner: RolloutPlanner,
    spec: EpisodeSpec,
    episode_id: int,
    encoder: Agent,
    label: str = DEFAULT_LABEL,
    temperature: float = DEFAULT_TEMPERATURE,
) -> EpisodeLog:
    """One episode of `actor` (any Policy; the planner itself for its own episodes) with the
    planner's distribution at every state, as an EpisodeLog ready to write as a bag."""
    run = Episode(spec)
    planner.reset(spec)
    if actor is not planner:
        actor.reset(spec)
    log = EpisodeLog(episode_id, run, planner.name if actor is planner else f"{actor.name}+{planner.name}")
    while not run.done:
        started = time.perf_counter_ns()
        choice = planner.act(run.state)
        action = choice if actor is planner else actor.act(run.state)
        latency = time.perf_counter_ns() - started
        log.teacher(planner_step(planner, run.state, spec.horizon, encoder, episode_id, label, temperature))
        log.step(action, run.step(action), latency)
    return log
