"""The graph-native observation: a swarm state as a PyG HeteroData (aus_sim.graph_data)."""

import sys

import numpy as np
import pytest

from aus_sim.env import SwarmRecoveryEnv, state_from_observation
from aus_sim.graph_data import LINK_EDGE_TYPES, METAPATH_EDGE_TYPES, NODE_TYPES, metapath_metadata, to_hetero_data
from aus_sim.metapaths import METAPATHS
from aus_sim.model import EDGE_TYPES
from aus_sim.observation import N_FEATURES, node_features


def attacked_states(steps=14):
    """States of an MA-50 episode, one per step, after random feasible actions."""
    env = SwarmRecoveryEnv(actions="candidates")
    obs, _ = env.reset(seed=6, options={"scenario": "MA", "damage": 0.5, "topology_seed": 8, "episode_seed": 8})
    rng = np.random.default_rng(6)
    for _ in range(steps):
        yield env, state_from_observation(env.topology, obs)
        obs, *_ = env.step(int(rng.choice(np.flatnonzero(env.action_masks()))))


def global_pairs(data, relation):
    """A relation's edges as global (source, target) node pairs."""
    src_type, _, dst_type = relation
    s, d = data[relation].edge_index.numpy()
    return sorted(zip(data[src_type].node_id.numpy()[s].tolist(), data[dst_type].node_id.numpy()[d].tolist()))


def test_the_graph_holds_every_node_the_live_links_and_the_metapath_pairs():
    pytest.importorskip("torch_geometric")
    for env, state in attacked_states():
        data = to_hetero_data(state, env.horizon)
        assert data.node_types == list(NODE_TYPES) and set(data.edge_types) == {*LINK_EDGE_TYPES, *METAPATH_EDGE_TYPES}
        x = node_features(state, env.horizon)
        ids = np.concatenate([data[t].node_id.numpy() for t in NODE_TYPES])
        assert sorted(ids.tolist()) == list(range(state.n_nodes))
        for t, name in enumerate(NODE_TYPES):
            members = data[name].node_id.numpy()
            assert (state.node_type[members] == t).all()
            np.testing.assert_array_equal(data[name].x.numpy(), x[members])
        live = state.live()
        for k, relation in enumerate(LINK_EDGE_TYPES):
            assert relation == (EDGE_TYPES[k][0].name, "link", EDGE_TYPES[k][1].name)
            on = live & (state.edge_type == k)
            assert global_pairs(data, relation) == sorted(zip(state.src[on].tolist(), state.dst[on].tolist()))
        for path, (v, u) in zip(METAPATHS, state.metapath_pairs()):
            relations = [r for r in METAPATH_EDGE_TYPES if r[1] == path.name]
            got = sorted(pair for r in relations for pair in global_pairs(data, r))
            assert got == sorted(zip(u.tolist(), v.tolist()))  # the edge u -> v: v aggregates its P_k-neighbours
        assert data.time.item() == pytest.approx(state.t / env.horizon)


def test_hanconv_plugs_in_directly():
    pytest.importorskip("torch_geometric")
    import torch
    from torch_geometric.nn import HANConv

    torch.manual_seed(0)
    conv = HANConv(N_FEATURES, 16, metadata=metapath_metadata(), heads=2)
    *_, (env, state) = attacked_states()
    data = to_hetero_data(state, env.horizon)
    out = conv(data.x_dict, {r: data.edge_index_dict[r] for r in METAPATH_EDGE_TYPES})
    for name in NODE_TYPES:
        assert out[name].shape == (data[name].num_nodes, 16) and torch.isfinite(out[name]).all()
    assert any(out[name].abs().sum() > 0 for name in NODE_TYPES)


def test_without_torch_geometric_the_error_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch_geometric", None)
    monkeypatch.setitem(sys.modules, "torch_geometric.data", None)
    _, state = next(attacked_states())
    with pytest.raises(ImportError, match="requirements-examples.txt"):
        to_hetero_data(state, 50)
