"""Rollouts on many workers for PPO (issue 20, parts 1 and 2): `Collector`.

`ppo.collect` plays a batch of episodes in lockstep in this process, with one forward pass
per step for all of them. A `Collector` splits an iteration's episodes into one chunk per
worker and plays each chunk that way, in a local worker process or as a Ray task (the
engine of `aus-eval --backend`), each worker with one torch thread. Its workers live as long
as the Collector, so their imports, their copy of the agent and its compiled encoder are
made once; each chunk carries the learner's current weights. With --bags each worker writes
its episodes' bags into the folder it is given (on a cluster, a path every node sees).

Determinism: a chunk samples its actions from its own generator. With one chunk that is the
learner's (its state goes out and comes back), so one worker gives exactly what `ppo.collect`
gives in this process; with several, generators seeded by draws from the learner's. The same
seed and number of workers give the same episodes on either backend. A chunk whose worker dies
(the OOM killer, a lost node) is played again from the same generator state, on a new local
pool (`evaluate.running.as_finished`) or by Ray's task retries: the same episodes, only later.

`compile=True` runs the workers' encoders through `torch.compile` with dynamic shapes (one
compiled graph serves every batch; it needs a C++ compiler, and the first batch of a worker
takes seconds): about twice as fast a forward pass at 185 nodes, with logits within about
1e-5 of eager ones, so a sampled action may, rarely, differ from an eager run's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import torch

from aus_sim.episode import EpisodeSpec

from .agent import Agent
from .config import AgentConfig
from .evaluate import engine
from .evaluate.running import as_finished
from .ppo import collect
from .training_data import Trajectory


@dataclass(frozen=True)
class Chunk:
    """The episodes one worker plays in lockstep, with what it needs to play them."""

    config: dict  # the agent's AgentConfig.as_dict()
    weights: dict[str, torch.Tensor]  # the learner's state_dict
    specs: list[EpisodeSpec]
    generator_state: torch.Tensor  # the action samples' torch generator
    first_episode_id: int
    policy_name: str
    bags: str | None  # the folder each episode's bag is written into (None: no bags)
    compile: bool


def play_chunk(chunk: Chunk) -> tuple[list[Trajectory], torch.Tensor]:
    """The chunk's trajectories (bags written, not returned) and its generator's final state."""
    agent = _rollout_agent(chunk.config, chunk.compile)
    agent.load_state_dict(chunk.weights)
    generator = torch.Generator()
    generator.set_state(chunk.generator_state)
    trajectories = collect(
        agent,
        chunk.specs,
        generator,
        record=chunk.bags is not None,
        first_episode_id=chunk.first_episode_id,
        policy_name=chunk.policy_name,
    )
    for traj in trajectories:
        if traj.log is not None:  # replacing what an earlier try of this chunk may have written before its worker died
            traj.log.write_into(chunk.bags, replace=True)
            traj.log = None
    return trajectories, generator.get_state()


_ROLLOUT_AGENTS: dict[tuple[str, bool], Agent] = {}  # this process's copies, by config and compilation


def _rollout_agent(config: dict, compiled: bool) -> Agent:
    key = (json.dumps(config, sort_keys=True), compiled)
    if key not in _ROLLOUT_AGENTS:
        agent = Agent(AgentConfig(**config)).eval()
        if compiled:
            compile_encoder(agent)
        _ROLLOUT_AGENTS[key] = agent
    return _ROLLOUT_AGENTS[key]


def compile_encoder(agent: Agent) -> Agent:
    """`agent` with its encoder's forward compiled (torch.compile, dynamic shapes) for batches
    of several graphs; its parameters and state_dict unchanged, so loading weights later
    needs no recompilation. A batch of one graph runs eagerly: torch 2.13's inductor fails
    to generate the code of that specialisation (an atomic scatter into K x 1)."""
    eager, compiled = agent.encoder.forward, torch.compile(agent.encoder.forward, dynamic=True)

    def forward(x, edge_sets, node_mask=None, graph=None, n_graphs=1):
        return (compiled if n_graphs > 1 else eager)(x, edge_sets, node_mask, graph, n_graphs)

    agent.encoder.forward = forward
    return agent


class Collector:
    """Plays PPO's rollouts on `workers` local processes or on Ray (`backend`, `address` as
    aus-eval's); one local worker plays them in this process. A context manager: the
    workers start on entry and stop on exit."""

    def __init__(self, workers: int = 1, backend: str = "local", address: str | None = None, compile: bool = False):
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        self.workers, self.backend, self.address, self.compile = workers, backend, address, compile
        self._engine = self._submit = None
        self._capacity = 1

    task = staticmethod(play_chunk)  # what a worker runs on a chunk

    def __enter__(self) -> Collector:
        if self.workers > 1 or self.backend == "ray":
            # spawned, not forked: the learner has run torch's thread pools before its first iteration
            self._engine = engine(self.task, self.workers, self.backend, self.address, start="spawn")
            self._submit, self._capacity = self._engine.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self._engine is not None:
            self._engine.__exit__(*exc)
            self._engine = self._submit = None

    def chunks(
        self,
        agent: Agent,
        specs: list[EpisodeSpec],
        generator: torch.Generator,
        *,
        bags: str | None = None,
        first_episode_id: int = 0,
        policy_name: str = "teacher",
    ) -> list[Chunk]:
        """The episodes of `specs` split into one chunk per worker, in order, with `agent`'s
        current weights and each chunk's generator (module docstring); draws from `generator`
        when there are several."""
        parts = [part for part in np.array_split(np.arange(len(specs)), min(self.workers, len(specs))) if len(part)]
        if len(parts) == 1:
            states = [generator.get_state()]
        else:
            seeds = torch.randint(2**62, (len(parts),), generator=generator).tolist()
            states = [torch.Generator().manual_seed(seed).get_state() for seed in seeds]
        weights = {name: value.detach().clone() for name, value in agent.state_dict().items()}
        return [
            Chunk(agent.config.as_dict(), weights, [specs[i] for i in part], state, first_episode_id + int(part[0]),
                  policy_name, None if bags is None else str(bags), self.compile)
            for part, state in zip(parts, states)
        ]  # fmt: skip

    def collect(
        self, agent: Agent, specs: list[EpisodeSpec], generator: torch.Generator, **chunking
    ) -> list[Trajectory]:
        """One trajectory per spec, in spec order, played with `agent`'s current weights
        (`chunking`: the keyword arguments of `chunks`)."""
        chunks = self.chunks(agent, specs, generator, **chunking)
        if self._submit is None:
            results = [self.task(chunk) for chunk in chunks]
        else:  # a chunk whose local worker died is played again, the same episodes (its generator state)
            finished = dict(as_finished(chunks, self._submit, self._capacity, what="chunk"))
            results = [finished[k] for k in range(len(chunks))]
        if len(chunks) == 1:
            generator.set_state(results[0][1])
        return [traj for trajectories, _ in results for traj in trajectories]
