"""MGE encoder: shapes at any N, isolated nodes, permutation equivariance, loss, determinism."""

import numpy as np
import pytest
import torch

from aus_policy.mge import (
    MGE,
    MetaPathAttention,
    contrastive_reconstruction_loss,
    edge_sets_to_tensors,
    encode_state,
    reconstruction_auc,
    segment_softmax,
)
from aus_sim.metapaths import METAPATHS
from aus_sim.model import NodeState
from aus_sim.observation import N_FEATURES, node_features
from aus_sim.swarm import SwarmState
from aus_sim.topology import demo, generate

K = len(METAPATHS)
HORIZON = 50


def damaged(topology, fraction=0.2, seed=0) -> SwarmState:
    state = SwarmState(topology)
    active = np.flatnonzero(state.state == NodeState.ACTIVE)
    state.fail(np.random.default_rng(seed).choice(active, int(fraction * len(active)), replace=False))
    return state


@pytest.fixture(scope="module")
def demo_state():
    return damaged(demo())


def inputs(state):
    return torch.from_numpy(node_features(state, HORIZON)), edge_sets_to_tensors(state.metapath_pairs())


def assert_finite(out):
    for tensor in out:
        assert torch.isfinite(tensor).all()


@pytest.mark.parametrize("n_nodes", [185, 1000])
def test_shapes_at_any_n(n_nodes, demo_state):
    state = demo_state if n_nodes == 185 else damaged(generate(n_nodes, seed=0))
    torch.manual_seed(0)
    out = encode_state(MGE(dim=32), state, HORIZON)
    assert out.per_path.shape == (K, n_nodes, 32)
    assert out.fused.shape == (n_nodes, 32)
    assert out.beta.shape == (K,) and out.state.shape == (32,)
    assert torch.isclose(out.beta.sum(), torch.tensor(1.0))
    assert_finite(out)


def test_isolated_and_failed_nodes_are_finite(demo_state):
    x, edges = inputs(demo_state)
    failed = np.flatnonzero(demo_state.state == NodeState.FAILED)
    touched = torch.cat([e.flatten() for e in edges])
    assert not torch.isin(torch.from_numpy(failed), touched).any()  # failed nodes have no pairs
    torch.manual_seed(0)
    model = MGE(dim=16)
    out = model(x, edges)
    assert_finite(out)
    assert out.fused[failed].abs().sum() > 0  # the self term keeps an input-dependent embedding
    (
        contrastive_reconstruction_loss(out.per_path, edges, torch.Generator().manual_seed(0)) + out.state.sum()
    ).backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


def test_empty_edge_sets_and_empty_mask():
    torch.manual_seed(0)
    model = MGE(dim=8)
    x = torch.rand(5, N_FEATURES)
    empty = [torch.empty(2, 0, dtype=torch.long) for _ in range(K)]
    out = model(x, empty, node_mask=torch.zeros(5, dtype=torch.bool))
    assert_finite(out)
    assert torch.equal(out.state, torch.zeros(8))
    loss = contrastive_reconstruction_loss(out.per_path, empty, torch.Generator().manual_seed(0))
    assert loss.item() == 0.0


def test_segment_softmax_is_stable_and_normalised():
    logits = torch.tensor([1000.0, 1001.0, -1000.0, 5.0])
    index = torch.tensor([0, 0, 2, 2])
    alpha = segment_softmax(logits, index, 3)
    assert torch.isfinite(alpha).all()
    sums = torch.zeros(3).index_add_(0, index, alpha)
    assert torch.allclose(sums, torch.tensor([1.0, 0.0, 1.0]))


def test_attention_layer_without_neighbours_is_self_term():
    torch.manual_seed(0)
    layer = MetaPathAttention(N_FEATURES, 8)
    h = torch.rand(4, N_FEATURES)
    out = layer(h, torch.tensor([[0, 0], [1, 2]]))  # only node 0 has neighbours
    assert torch.allclose(out[1:], torch.nn.functional.elu(layer.self_loop(h[1:])))


def test_permutation_equivariance(demo_state):
    x, edges = inputs(demo_state)
    n = x.shape[0]
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(1))  # new node i is old perm[i]
    inverse = torch.empty_like(perm)
    inverse[perm] = torch.arange(n)
    shuffled = []
    for e in edges:
        relabelled = inverse[e]
        shuffled.append(relabelled[:, torch.randperm(e.shape[1], generator=torch.Generator().manual_seed(2))])
    mask = torch.from_numpy(demo_state.state != NodeState.FAILED)
    torch.manual_seed(0)
    model = MGE(dim=16)
    a = model(x, edges, node_mask=mask)
    b = model(x[perm], shuffled, node_mask=mask[perm])
    assert torch.allclose(b.per_path, a.per_path[:, perm], atol=1e-5)
    assert torch.allclose(b.fused, a.fused[perm], atol=1e-5)
    assert torch.allclose(b.beta, a.beta, atol=1e-5)
    assert torch.allclose(b.state, a.state, atol=1e-5)


def test_node_mask_restricts_pooling(demo_state):
    x, edges = inputs(demo_state)
    mask = torch.from_numpy(demo_state.state != NodeState.FAILED)
    torch.manual_seed(0)
    model = MGE(dim=16)
    full, masked = model(x, edges), model(x, edges, node_mask=mask)
    assert not torch.allclose(full.state, masked.state)
    perturbed = x.clone()
    perturbed[~mask] += 1.0  # failed nodes have no pairs: they only reach the output through pooling
    again = model(perturbed, edges, node_mask=mask)
    assert torch.allclose(again.state, masked.state, atol=1e-6)


def test_loss_decreases_and_separates_pairs(demo_state):
    x, edges = inputs(demo_state)
    torch.manual_seed(0)
    model = MGE(dim=16)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    generator = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(30):
        loss = contrastive_reconstruction_loss(model(x, edges).per_path, edges, generator)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.8 * losses[0]
    with torch.no_grad():
        z = model(x, edges).per_path
    n = x.shape[0]
    for k, (v, u) in enumerate(edges):
        if len(v) == 0:
            continue
        rv, ru = torch.randint(n, (2, 2000), generator=generator)
        positive = torch.sigmoid((z[k, v] * z[k, u]).sum(-1)).mean()
        random = torch.sigmoid((z[k, rv] * z[k, ru]).sum(-1)).mean()
        assert positive > random, METAPATHS[k].name


def test_deterministic_with_seed(demo_state):
    x, edges = inputs(demo_state)

    def run():
        torch.manual_seed(3)
        out = MGE(dim=16)(x, edges)
        return out, contrastive_reconstruction_loss(out.per_path, edges, torch.Generator().manual_seed(4), 2)

    (a, loss_a), (b, loss_b) = run(), run()
    assert all(torch.equal(s, t) for s, t in zip(a, b))
    assert torch.equal(loss_a, loss_b)


def test_loss_masks_accidental_positives():
    # A complete graph on 3 nodes: every non-self pair is a positive, so no negative survives.
    edges = [torch.tensor([[0, 0, 1, 1, 2, 2], [1, 2, 0, 2, 0, 1]])] + [torch.empty(2, 0, dtype=torch.long)] * (K - 1)
    z = torch.ones(K, 3, 4)
    loss = contrastive_reconstruction_loss(z, edges, torch.Generator().manual_seed(0), negatives_per_positive=5)
    assert torch.isclose(loss, torch.nn.functional.softplus(torch.tensor(-4.0)))


def test_multi_layer_and_bad_inputs(demo_state):
    x, edges = inputs(demo_state)
    torch.manual_seed(0)
    out = MGE(dim=8, layers=2)(x, edges)
    assert out.fused.shape == (x.shape[0], 8)
    assert_finite(out)
    with pytest.raises(ValueError):
        MGE(dim=8)(x, edges[:-1])
    with pytest.raises(ValueError):
        edge_sets_to_tensors([np.zeros((3, 2), np.int64)])


def test_reconstruction_auc_ranks_pairs_against_random_non_pairs():
    """1 when every pair of E_k scores above every non-pair, 0 when below, 0.5 when all tie."""
    n, generator = 6, torch.Generator().manual_seed(0)
    edges = [torch.tensor([[0, 1, 2, 3], [1, 0, 3, 2]])] + [torch.empty(2, 0, dtype=torch.long)] * (K - 1)
    z = torch.zeros(K, n, 2)
    z[0, :4] = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])  # pairs: dot 1, non-pairs: dot 0
    assert reconstruction_auc(z, edges, generator) == 1.0
    z[0, 1], z[0, 3] = -z[0, 1], -z[0, 3]  # pairs: dot -1
    assert reconstruction_auc(z, edges, generator) == 0.0
    assert reconstruction_auc(torch.ones(K, n, 2), edges, generator) == 0.5
    assert np.isnan(reconstruction_auc(torch.ones(K, n, 2), [torch.empty(2, 0, dtype=torch.long)] * K, generator))
