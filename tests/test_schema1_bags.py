"""Bags of the previous message schema (1: one action per step, no budget in the graph) still
read, replay and train. The fixture is a real schema 1 bag: a Greedy episode (60 nodes, MA at
50 %, seed 3, horizon 20) written by `EpisodeLog.write` at commit f28c0d5, before schema 2."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from ros_helpers import replay_to_live_greedy

from aus_msgs_py import bag, codecs
from aus_msgs_py.bag import read_episodes, write_episode
from aus_msgs_py.topics import ACTION, GRAPH
from aus_policy.agent import Agent
from aus_policy.config import METHODS
from aus_policy.ppo import PPOConfig, behaviour_cloning
from aus_policy.registry import make_policy
from aus_policy.training_data import bag_demonstrations, bag_observations, demonstrations
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.snapshot import state_of
from aus_sim.topology import generate

SCHEMA1_BAG = Path(__file__).parent / "fixtures" / "schema1_greedy_60"
SPEC = EpisodeSpec(generate(60, 3), "MA", 0.5, 3, 20)  # the episode the fixture recorded


def greedy_answers(spec: EpisodeSpec) -> tuple[list, float]:
    """Greedy's action per step in the core today, and the episode's R."""
    run, policy, actions = Episode(spec), make_policy("greedy"), []
    policy.reset(spec)
    while not run.done:
        actions.append(policy.act(run.state))
        run.step(actions[-1])
    return actions, run.result().R


def test_the_fixture_is_schema_1():
    raw = bag.read_messages(SCHEMA1_BAG)
    action = next(m for m in raw.messages if m.topic == ACTION)
    values = {kv.key: kv.value for kv in bag._typestore().deserialize_cdr(action.data, action.msgtype).status[0].values}
    assert values["schema"] == "1" and "count" not in values
    graph = next(m for m in raw.messages if m.topic == GRAPH)
    table = codecs._unpack(bag._typestore().deserialize_cdr(graph.data, graph.msgtype), "graph")
    assert np.frombuffer(table["header"][1], "<i8").tolist()[0] == 1


def test_a_schema_1_bag_reads_as_lists_of_at_most_one_action():
    [record] = read_episodes(SCHEMA1_BAG, strict=True)
    assert record.complete and read_episodes(SCHEMA1_BAG).malformed == 0
    assert [g.step for g in record.graphs] == list(range(SPEC.horizon + 1)) and {g.budget for g in record.graphs} == {1}
    actions, R = greedy_answers(SPEC)
    assert [a.as_action() for a in record.actions] == actions and all(len(a) <= 1 for a in record.actions)
    assert any(a.is_noop for a in record.actions) and record.summary.R == pytest.approx(R)
    assert state_of(record.graphs[-1]).performance() == int(record.metrics[-1].f)


def test_a_schema_1_bag_rewritten_is_a_schema_2_bag_with_the_same_messages(tmp_path):
    [record] = read_episodes(SCHEMA1_BAG)
    [again] = read_episodes(write_episode(tmp_path / "v2", record))
    assert again.messages() == record.messages()
    action = next(m for m in bag.read_messages(tmp_path / "v2").messages if m.topic == ACTION)
    values = {kv.key: kv.value for kv in bag._typestore().deserialize_cdr(action.data, action.msgtype).status[0].values}
    assert values["schema"] == str(codecs.SCHEMA_VERSION) == "2" and "count" in values


def test_a_schema_1_bag_trains():
    """Behaviour cloning and MGE pre-training data from the old bag: the same as playing Greedy in the core."""
    torch.manual_seed(0)
    agent = Agent(dataclasses.replace(METHODS["teacher"], dim=16, hidden=16, gru_hidden=16))
    (from_bag,), skipped = bag_demonstrations(SCHEMA1_BAG, agent)
    (played,) = demonstrations(make_policy("greedy"), [SPEC], agent)
    assert skipped == [] and from_bag.actions == played.actions and any(from_bag.actions)
    assert np.allclose(from_bag.rewards, played.rewards)
    (graphs,), skipped = bag_observations(SCHEMA1_BAG, agent)
    assert skipped == [] and len(graphs) == SPEC.horizon + 1
    optimizer = torch.optim.Adam(agent.parameters(), lr=3e-3)
    stats = behaviour_cloning(agent, optimizer, [from_bag], 2, PPOConfig(minibatch_states=20), np.random.default_rng(0))
    assert np.isfinite(stats["loss"])


def test_a_schema_1_bag_replays_in_lockstep_to_a_live_policy(tmp_path):
    """aus-replay publishes the schema 1 graphs as recorded; a schema 2 policy answers each (B = 1) with Greedy's action."""
    [record] = read_episodes(SCHEMA1_BAG)
    answers = replay_to_live_greedy(SCHEMA1_BAG, len(record.actions), tmp_path, timeout=60)
    assert [(a.episode, a.step, a.actions) for a in answers] == [(a.episode, a.step, a.actions) for a in record.actions]
