"""Pair policy head: only feasible pairs or the no-op, normalisation, relaxed mask, log_prob,
chunking, gradients into the MGE."""

import numpy as np
import pytest
import torch

from aus_policy.mge import MGE, encode_state
from aus_policy.policy_head import PairPolicyHead, RelaxedMask, candidates
from aus_sim.attacks import LAST_ATTACK_STEP, plan_attack
from aus_sim.swarm import SwarmState
from aus_sim.topology import demo, generate

HORIZON = 50
DIM = 16


def attacked(topology, scenario, damage=0.5, seed=0) -> SwarmState:
    state = SwarmState(topology)
    attack = plan_attack(topology, scenario, damage, seed)
    for step in range(1, LAST_ATTACK_STEP + 1):
        state.fail(attack.removed_at(step))
    return state


STATES = {
    **{f"demo-{s}": (lambda s=s: attacked(demo(), s)) for s in ("SA", "DA", "IA", "MA")},
    "gen60-MA": lambda: attacked(generate(60, seed=3), "MA"),
}


@pytest.fixture(scope="module")
def models():
    torch.manual_seed(0)
    return MGE(dim=DIM), PairPolicyHead(dim=DIM, hidden=32)


@pytest.fixture(scope="module", params=list(STATES))
def case(request, models):
    """(state, z, s, pv, pu, metapath mask) with no gradient, for one attacked state."""
    state = STATES[request.param]()
    with torch.no_grad():
        out = encode_state(models[0], state, HORIZON)
    return (state, out.fused, out.state, *candidates(state))


def test_candidates_are_the_feasible_pairs(case):
    state, _, _, pv, pu, mask = case
    fv, fu = state.feasible_pairs()
    assert len(pv) > 0
    assert np.array_equal(pv.numpy(), fv) and np.array_equal(pu.numpy(), fu)
    assert mask.dtype == torch.bool and np.array_equal(mask.numpy(), state.metapath_mask(fv, fu))


@pytest.mark.parametrize("relaxed", [None, RelaxedMask(0.1), RelaxedMask(0.0)])
def test_only_feasible_pairs_or_noop_are_sampled(case, models, relaxed):
    state, z, s, pv, pu, mask = case
    with torch.no_grad():
        dist = models[1].distribution(z, s, pv, pu, mask, relaxed)
    generator = torch.Generator().manual_seed(0)
    feasible = state.feasible()
    for _ in range(100):
        action = dist.sample(generator)
        assert action is None or (action in feasible and state.check(*action) is None)
    assert dist.mode() is None or dist.mode() in feasible


@pytest.mark.parametrize("relaxed", [None, RelaxedMask(0.1), RelaxedMask(0.0)])
def test_probabilities_sum_to_one(case, models, relaxed):
    _, z, s, pv, pu, mask = case
    with torch.no_grad():
        probs = models[1].distribution(z, s, pv, pu, mask, relaxed).categorical.probs
    assert probs.shape == (len(pv) + 1,)
    assert torch.isclose(probs.sum(), torch.tensor(1.0), atol=1e-5)


def test_relaxed_mask_limits(case, models):
    _, z, s, pv, pu, mask = case
    head = models[1]
    with torch.no_grad():
        plain = head.distribution(z, s, pv, pu).categorical.probs
        one = head.distribution(z, s, pv, pu, mask, RelaxedMask(1.0)).categorical.probs
        tiny = head.distribution(z, s, pv, pu, mask, RelaxedMask(1e-9)).categorical.probs
        hard = head.distribution(z, s, pv, pu, mask, RelaxedMask(0.0)).categorical.probs
    assert torch.allclose(one, plain, atol=1e-7)
    kept = torch.cat([torch.ones(1, dtype=torch.bool), mask])  # no-op + meta-path-completing pairs
    assert tiny[kept].sum() > 1 - 1e-5
    assert hard[~kept].sum() == 0 and torch.isclose(hard.sum(), torch.tensor(1.0), atol=1e-5)
    # Renormalisation: among the kept actions the ratios are the unmasked ones.
    assert torch.allclose(hard[kept] / hard[kept].sum(), plain[kept] / plain[kept].sum(), atol=1e-6)


def test_relaxed_weights_by_hand():
    logits = torch.tensor([0.0, 1.0, 2.0, -1.0])
    mask = torch.tensor([True, False, True])
    got = RelaxedMask(0.25).apply(logits, mask).exp()
    expected = torch.tensor([1.0, np.e, 0.25 * np.e**2, np.e**-1])
    assert torch.allclose(got, expected / expected.sum())


def test_log_prob_matches_the_probability_of_the_sample(case, models):
    _, z, s, pv, pu, mask = case
    with torch.no_grad():
        dist = models[1].distribution(z, s, pv, pu, mask, RelaxedMask(0.1))
    probs = dist.categorical.probs
    generator = torch.Generator().manual_seed(1)
    for _ in range(20):
        action = dist.sample(generator)
        index = dist.index(action)
        assert dist.action(index) == action
        assert torch.isclose(dist.log_prob(action).exp(), probs[index], rtol=1e-5)
    entropy = -(probs * probs.clamp_min(1e-30).log()).sum()
    assert torch.isclose(dist.entropy(), entropy, rtol=1e-4)


def test_chunked_equals_unchunked(case, models):
    _, z, s, pv, pu, _ = case
    head = models[1]
    chunked = PairPolicyHead(dim=DIM, hidden=32, chunk_size=37)
    chunked.load_state_dict(head.state_dict())
    with torch.no_grad():
        assert torch.allclose(chunked(z, s, pv, pu), head(z, s, pv, pu), atol=1e-6, rtol=0)
    # With gradients on, chunks are checkpointed: the same values and the same gradients.
    grads = []
    for model in (head, chunked):
        zz = z.clone().requires_grad_()
        logits = model(zz, s, pv, pu)
        logits.logsumexp(0).backward()
        grads.append((logits.detach(), zz.grad))
    assert torch.allclose(grads[0][0], grads[1][0], atol=1e-6, rtol=0)
    assert torch.allclose(grads[0][1], grads[1][1], atol=1e-6, rtol=0)


def test_gradients_flow_to_the_mge(models):
    mge, head = models
    state = attacked(demo(), "MA")
    pv, pu, mask = candidates(state)
    mge.zero_grad()
    head.zero_grad()
    out = encode_state(mge, state, HORIZON)
    dist = head.distribution(out.fused, out.state, pv, pu, mask, RelaxedMask())
    action = dist.sample(torch.Generator().manual_seed(0))
    (-dist.log_prob(action) - 0.01 * dist.entropy()).backward()
    for name, parameter in mge.named_parameters():
        assert parameter.grad is not None and torch.isfinite(parameter.grad).all(), name
    for k, stack in enumerate(mge.paths):
        assert any(p.grad.abs().sum() > 0 for p in stack.parameters()), f"meta-path {k}"
    assert all(p.grad is not None for p in head.parameters())


def test_no_candidates_leaves_only_the_noop(models):
    head = models[1]
    z, s = torch.randn(5, DIM), torch.randn(DIM)
    empty = torch.zeros(0, dtype=torch.int64)
    dist = head.distribution(z, s, empty, empty, torch.zeros(0, dtype=torch.bool), RelaxedMask(0.0))
    assert dist.sample() is None and dist.mode() is None
    assert torch.isclose(dist.log_prob(None), torch.tensor(0.0)) and dist.entropy() == 0


def test_errors(models):
    head = models[1]
    z, s = torch.randn(5, DIM), torch.randn(DIM)
    pv, pu = torch.tensor([0, 1]), torch.tensor([2, 3])
    with pytest.raises(ValueError):
        RelaxedMask(1.5)
    with pytest.raises(ValueError):
        head.distribution(z, s, pv, pu, relaxed=RelaxedMask())
    with pytest.raises(KeyError):
        head.distribution(z, s, pv, pu).log_prob((0, 3))
