"""The one small interface every recovery policy implements.

A policy sees the current `SwarmState` (the observation: the graph with node types,
states, capacities, typed links and target shares; everything a graph snapshot carries)
and returns an action: (failed node v, acting node u) or None for a no-op. It must not
modify the state. `reset` is called at the start of each episode with its `EpisodeSpec`;
only offline planners (GA) may use the spec's attack, online policies ignore it.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from aus_sim.episode import Action, EpisodeSpec
from aus_sim.swarm import SwarmState


@runtime_checkable
class Policy(Protocol):
    name: str

    def reset(self, spec: EpisodeSpec) -> None: ...

    def act(self, state: SwarmState) -> Action: ...


class OnlinePolicy:
    """Base for policies that need nothing from the episode spec."""

    name = "online"

    def reset(self, spec: EpisodeSpec) -> None:
        pass

    def act(self, state: SwarmState) -> Action:
        raise NotImplementedError
