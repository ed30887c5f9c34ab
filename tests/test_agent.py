"""Learned agents: observations and batching, the action distributions (joint, relaxed mask,
factored, shortlist), LearnedPolicy over whole episodes, sampling, checkpoints and the registry."""

import dataclasses
import itertools

import numpy as np
import pytest
import torch

from aus_policy.agent import Agent, load_agent, save_agent, with_noop
from aus_policy.batching import collate
from aus_policy.checkpoint import CheckpointError, save_checkpoint
from aus_policy.config import METHODS
from aus_policy.distributions import ActionLogProbs, normalise
from aus_policy.evaluate import policy_labels
from aus_policy.learned_policy import LearnedPolicy
from aus_policy.registry import make_policy
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.metapaths import METAPATHS
from aus_sim.model import NodeState
from aus_sim.observation import N_FEATURES, N_PAIR_FEATURES, features_of, observe, repair_features
from aus_sim.topology import generate

torch.set_num_threads(1)  # the machine's cores are shared: one thread is also the fastest here

HORIZON = 50
SMALL = {"dim": 16, "hidden": 16, "gru_hidden": 16}
K = len(METAPATHS)


def small(method: str, **changes):
    return dataclasses.replace(METHODS[method], **SMALL, **changes)


def make_agent(config, seed=0) -> Agent:
    torch.manual_seed(seed)
    return Agent(config).eval()


def spec_of(seed=3, scenario="MA", damage=0.5) -> EpisodeSpec:
    return EpisodeSpec(generate(60, seed), scenario, damage, seed)


def state_at(seed, scenario, steps):
    """The state of a no-op episode after `steps` steps."""
    run = Episode(spec_of(seed, scenario))
    for _ in range(steps):
        run.step(None)
    return run.state


@pytest.fixture(scope="module")
def states():
    """Three different attacked states (different topologies, attacks and times), each with feasible pairs."""
    out = [state_at(3, "MA", 3), state_at(4, "DA", 6), state_at(5, "SA", 10)]
    assert all(len(s.feasible_pairs()[0]) > 0 for s in out)
    return out


def test_repair_features_count_candidates_and_orphaned_links(states):
    for state in states:
        repair = np.expm1(repair_features(state))
        pv, _ = state.feasible_pairs()
        _, v, _, _, etype = state.orphans()
        for node in np.unique(v)[:10]:
            assert repair[node, 0] == pytest.approx(np.sum(pv == node))
            assert repair[node, 1] == pytest.approx(np.sum(v == node))
            assert repair[node, 2] == pytest.approx(np.sum((v == node) & (etype <= 3)))  # TS, SD, DI, IT are 0..3
        assert (repair[state.state != NodeState.FAILED] == 0).all()  # only failed nodes have orphaned links


def forward(agent, observations, code=None):
    with torch.no_grad():
        return agent(collate(observations), code)


def per_graph(log_probs: ActionLogProbs, b: int) -> torch.Tensor:
    """Log-probabilities of graph b, the no-op first."""
    start, count = int(log_probs.pair_start[b]), int((log_probs.pair_graph == b).sum())
    return torch.cat([log_probs.noop[b : b + 1], log_probs.pairs[start : start + count]])


# ----- observations and batches --------------------------------------------------------------
@pytest.mark.parametrize("method", ["teacher", "wo-mge"])
def test_observation_shapes(states, method):
    config = small(method)
    state = states[0]
    obs = observe(state, HORIZON, config)
    n = state.n_nodes
    pv, pu = state.feasible_pairs()
    assert obs.x.shape == (n, N_FEATURES)
    assert len(obs.edge_sets) == config.channels == (K if method == "teacher" else 1)
    assert all(e.ndim == 2 and e.shape[0] == 2 and e.dtype == np.int64 for e in obs.edge_sets)
    assert np.array_equal(obs.pv, pv) and np.array_equal(obs.pu, pu)
    assert obs.features.shape == (obs.n_pairs, N_PAIR_FEATURES) and np.isfinite(obs.features).all()
    assert obs.guide.shape == (obs.n_pairs,) and obs.guide.dtype == bool
    assert obs.node_mask.shape == (n,) and not obs.node_mask.all()  # some nodes have failed
    assert obs.time == pytest.approx(state.t / HORIZON)
    assert obs.orphan_edges.shape[0] == 2 and (~obs.node_mask[obs.orphan_edges[0]]).all()
    without = observe(state, HORIZON, config, previews=False)
    assert without.features is None and without.guide is None and np.array_equal(without.pv, pv)


def test_collate_offsets_graphs(states):
    observations = [observe(s, HORIZON, small("teacher")) for s in states]
    batch = collate(observations)
    sizes = [len(o.x) for o in observations]
    pairs = [o.n_pairs for o in observations]
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    assert batch.n_graphs == 3
    assert batch.x.shape == (sum(sizes), N_FEATURES)
    assert batch.graph.tolist() == [b for b, n in enumerate(sizes) for _ in range(n)]
    assert batch.pair_graph.tolist() == [b for b, m in enumerate(pairs) for _ in range(m)]
    assert batch.pair_start.tolist() == [0, pairs[0], pairs[0] + pairs[1]]
    assert batch.features.shape == (sum(pairs), N_PAIR_FEATURES) and batch.guide.shape == (sum(pairs),)
    assert len(batch.edge_sets) == K
    for b, (o, off) in enumerate(zip(observations, offsets)):
        part = slice(int(batch.pair_start[b]), int(batch.pair_start[b]) + pairs[b])
        assert np.array_equal(batch.pv[part].numpy(), o.pv + off) and np.array_equal(batch.pu[part].numpy(), o.pu + off)
        assert (batch.graph[batch.pv[part]] == b).all()
        for k in range(K):
            start = sum(obs.edge_sets[k].shape[1] for obs in observations[:b])
            got = batch.edge_sets[k][:, start : start + o.edge_sets[k].shape[1]].numpy()
            assert np.array_equal(got, o.edge_sets[k] + off)


BATCHED_CONFIGS = {
    "joint-mge": small("teacher"),
    "factored-recurrent": small("student-factored"),
    "shortlist-recurrent": small("student"),
    "joint-recurrent": small("student-joint"),
    "gcn": small("wo-mge"),
    "egcn": small("egcn"),
}


@pytest.mark.parametrize("name", list(BATCHED_CONFIGS))
def test_a_batch_equals_each_graph_alone(states, name):
    config = BATCHED_CONFIGS[name]
    agent = make_agent(config)
    observations = [observe(s, HORIZON, config) for s in states]
    code = torch.randn(3, config.gru_hidden, generator=torch.Generator().manual_seed(1)) if config.recurrent else None
    together, values, out = forward(agent, observations, code)
    assert out.beta.shape == (3, config.channels) and out.state.shape == (3, config.dim)
    for b, obs in enumerate(observations):
        alone, value, _ = forward(agent, [obs], None if code is None else code[b : b + 1])
        mine = per_graph(together, b)
        assert mine.shape == (obs.n_pairs + 1,)
        torch.testing.assert_close(mine, per_graph(alone, 0), atol=1e-5, rtol=0)
        torch.testing.assert_close(values[b], value[0], atol=1e-5, rtol=0)


@pytest.mark.parametrize("method", ["teacher", "student", "student-factored"])
def test_a_graph_without_pairs_in_a_batch_has_only_the_noop(states, method):
    config = small(method)
    agent = make_agent(config)
    empty = observe(state_at(3, "MA", 0), HORIZON, config)  # before the attack: nothing to repair
    assert empty.n_pairs == 0
    observations = [observe(states[0], HORIZON, config), empty, observe(states[1], HORIZON, config)]
    code = torch.randn(3, config.gru_hidden, generator=torch.Generator().manual_seed(1)) if config.recurrent else None
    log_probs, _, _ = forward(agent, observations, code)
    assert log_probs.noop[1].item() == pytest.approx(0.0, abs=1e-6)
    assert log_probs.probs_of(1).shape == (1,)
    assert log_probs.mode()[1].item() == 0
    assert log_probs.sample(torch.Generator().manual_seed(0))[1].item() == 0
    for b in (0, 2):
        alone, _, _ = forward(agent, [observations[b]], None if code is None else code[b : b + 1])
        torch.testing.assert_close(per_graph(log_probs, b), per_graph(alone, 0), atol=1e-5, rtol=0)


# ----- distributions ---------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["teacher", "student", "student-factored", "cgppo"])
def test_probabilities_sum_to_one_and_entropy_is_by_hand(states, method):
    config = small(method)
    agent = make_agent(config)
    code = torch.zeros(3, config.gru_hidden) if config.recurrent else None
    log_probs, _, _ = forward(agent, [observe(s, HORIZON, config) for s in states], code)
    entropy = log_probs.entropy()
    assert entropy.shape == (3,)
    for b in range(3):
        p = log_probs.probs_of(b).double()
        assert p.sum().item() == pytest.approx(1.0, abs=1e-5)
        assert (p >= 0).all()
        by_hand = -(p * p.clamp(min=1e-300).log()).sum().item()
        assert entropy[b].item() >= 0
        assert entropy[b].item() == pytest.approx(by_hand, abs=1e-4)
    assert (entropy > 0).all()  # an untrained agent is not deterministic


def test_entropy_of_a_one_hot_distribution_is_zero():
    log_probs = normalise(
        torch.tensor([0.0]),
        torch.tensor([-1e4, -1e4]),
        torch.zeros(2, dtype=torch.long),
        torch.zeros(1, dtype=torch.long),
    )
    assert log_probs.entropy()[0].item() == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("guide", ["metapath", "carci"])
def test_relaxed_mask_scales_unguided_pairs_by_eps(states, guide):
    guided_config = small("teacher", guide=guide, eps=0.1)
    guided = make_agent(guided_config)
    unguided = Agent(dataclasses.replace(guided_config, guide="none")).eval()
    unguided.load_state_dict(guided.state_dict())
    checked = 0
    for state in states:
        obs = observe(state, HORIZON, guided_config)  # the guide is the mask m of `guide`
        mask = torch.from_numpy(obs.guide)
        if mask.all() or not mask.any():
            continue
        with_mask, _, _ = forward(guided, [obs])
        without, _, _ = forward(unguided, [obs])
        difference = (per_graph(with_mask, 0) - per_graph(without, 0)).double()
        noop, pairs = difference[0], difference[1:]
        on, off = pairs[mask], pairs[~mask]
        assert on.max() - on.min() < 1e-4 and off.max() - off.min() < 1e-4  # constant on each side
        assert (on.mean() - off.mean()).item() == pytest.approx(-np.log(0.1), abs=1e-4)
        assert noop.item() == pytest.approx(on.mean().item(), abs=1e-4)  # the no-op is never masked
        checked += 1
    assert checked > 0, "no state had both guided and unguided pairs"


def test_factored_head_is_node_then_pair(states):
    config = small("student-factored")
    agent = make_agent(config)
    observations = [observe(s, HORIZON, config) for s in states]
    code = torch.randn(3, config.gru_hidden, generator=torch.Generator().manual_seed(2))
    batch = collate(observations)
    with torch.no_grad():
        log_probs, _, _ = agent(batch, code)
        z, out = agent.encode(batch)
        context = agent.contexts(batch, out.state, code)
        noop = agent.pairs.noop(context).squeeze(-1)
    for b, obs in enumerate(observations):
        p = log_probs.probs_of(b).double()
        assert p.sum().item() == pytest.approx(1.0, abs=1e-5)
        nodes = np.unique(obs.pv)
        marginal = np.array([p[1:][torch.from_numpy(obs.pv == v)].sum().item() for v in nodes])
        # stage one by hand: softmax over [no-op] + the node logits of the nodes with a feasible pair
        global_nodes = torch.from_numpy(nodes + int((batch.graph < b).sum()))
        with torch.no_grad():
            stage_one = (
                torch.cat([noop[b : b + 1], agent.node_logits(z, context, batch.graph, global_nodes, batch.repair)])
                .double()
                .softmax(0)
            )
        assert p[0].item() == pytest.approx(stage_one[0].item(), abs=1e-5)
        np.testing.assert_allclose(marginal, stage_one[1:].numpy(), atol=1e-5)
        # stage two: within each v, a softmax over v's pairs' logits
        with torch.no_grad():
            logits = agent.pairs.pair_logits(z, context[batch.graph], batch.pv, batch.pu, batch.features)
        start = int(batch.pair_start[b])
        own = logits[start : start + obs.n_pairs].double()
        for i, v in enumerate(nodes[:5]):
            sel = torch.from_numpy(obs.pv == v)
            np.testing.assert_allclose((p[1:][sel] / marginal[i]).numpy(), own[sel].softmax(0).numpy(), atol=1e-5)


def expected_factored_action(agent, state, code):
    """The mode of the factored policy from the full distribution: argmax over v of the
    marginal (vs the no-op), then argmax over u within v."""
    obs = observe(state, HORIZON, agent.config)
    if obs.n_pairs == 0:
        return None
    log_probs, _, _ = forward(agent, [obs], code)
    p = log_probs.probs_of(0).double()
    nodes = np.unique(obs.pv)
    marginal = torch.stack([p[1:][torch.from_numpy(obs.pv == v)].sum() for v in nodes])
    if p[0] >= marginal.max():
        return None
    v = int(nodes[int(marginal.argmax())])
    candidates = np.flatnonzero(obs.pv == v)
    within = p[1:][torch.from_numpy(candidates)]
    best = candidates[(within >= within.max() * (1 - 1e-5)).numpy()]  # float32 near-ties: any of them
    return {(int(obs.pv[k]), int(obs.pu[k])) for k in best}


def expected_shortlist_actions(agent, state, code):
    """The shortlist head's decision from the full joint distribution: the pairs of the
    `shortlist` nodes with the highest node scores (all nodes if fewer) and the no-op,
    argmax of the joint probabilities among them. A set: float32 near-ties allow any."""
    obs = observe(state, HORIZON, agent.config)
    if obs.n_pairs == 0:
        return {None}
    batch = collate([obs])
    with torch.no_grad():
        z, out = agent.encode(batch)
        context = agent.contexts(batch, out.state, code)
        p = agent.log_probs(batch, z, context).probs_of(0).double()
        node_log_probs, _ = agent.shortlist_log_probs(batch, z, context)
    nodes = np.unique(obs.pv)
    kept = nodes[np.argsort(-node_log_probs.numpy())[: agent.config.shortlist]]
    listed = np.flatnonzero(np.isin(obs.pv, kept))
    best = max(p[0].item(), p[1:][torch.from_numpy(listed)].max().item())
    near = lambda q: q >= best * (1 - 1e-5)  # noqa: E731
    noop = {None} if near(p[0].item()) else set()
    return noop | {(int(obs.pv[k]), int(obs.pu[k])) for k in listed if near(p[1 + k].item())}


@pytest.mark.parametrize("shortlist", [1, 3, 10_000])
def test_learned_policy_shortlist_decides_as_the_joint_policy_among_its_nodes(shortlist):
    agent = make_agent(small("student", shortlist=shortlist), seed=1)
    with torch.no_grad():
        agent.pairs.noop[-1].bias -= 0.5  # a mix of no-ops and pairs
    spec = spec_of(3)
    policy = LearnedPolicy(agent)
    policy.reset(spec)
    run, code, chosen, narrowed = Episode(spec), torch.zeros(1, agent.config.gru_hidden), [], 0
    while not run.done:
        state = run.state
        with torch.no_grad():
            _, out = agent.encode(collate([observe(state, HORIZON, agent.config)]))
            code = agent.gru(agent.path_code_input(out), code)
        action = policy.act(state)
        assert action in expected_shortlist_actions(agent, state, code), f"step {run.t}"
        narrowed += len(np.unique(state.feasible_pairs()[0])) > shortlist
        chosen.append(action)
        run.step(action)
    assert any(a is None for a in chosen) and any(a is not None for a in chosen)
    assert (narrowed > 0) == (shortlist < 10_000)


@pytest.mark.parametrize("noop", ["context", "gate"])
def test_a_wide_shortlist_acts_as_the_joint_student(noop):
    shortlist = make_agent(small("student", shortlist=10_000, noop=noop), seed=1)
    joint = Agent(small("student-joint", noop=noop)).eval()
    with torch.no_grad():
        shortlist.pairs.noop[-1].bias -= 0.5 if noop == "gate" else 0.0  # this untrained gate never acts otherwise
    joint.load_state_dict({k: v for k, v in shortlist.state_dict().items() if not k.startswith("nodes.")})
    spec = spec_of(3)
    actions, _ = run_episode(LearnedPolicy(shortlist), spec)
    assert (actions, _) == run_episode(LearnedPolicy(joint), spec)
    assert any(a is None for a in actions[5:]) and any(
        a is not None for a in actions
    )  # both decisions occur after the attack


# ----- the no-op gate (AgentConfig.noop = "gate") ----------------------------------------------
def gate_head(seed=0):
    from aus_policy.policy_head import PairPolicyHead

    torch.manual_seed(seed)
    return PairPolicyHead(dim=8, hidden=8, n_features=N_PAIR_FEATURES, noop_gate=True)


def test_a_gate_acts_with_a_probability_that_does_not_depend_on_how_many_pairs_are_listed():
    """p(no-op) = sigmoid(gate(context, the pairs' softmax-weighted previews)): listing each
    pair twice (or only the best pairs, as a shortlist does) leaves it unchanged, and the
    pairs keep their relative probabilities; the context no-op's p(no-op) would halve."""
    head, rng = gate_head(), np.random.default_rng(0)
    s = torch.randn(2, 8, generator=torch.Generator().manual_seed(1))
    logits = torch.from_numpy(rng.normal(size=7)).float()
    features = torch.from_numpy(rng.normal(size=(7, N_PAIR_FEATURES))).float()
    graph = torch.tensor([0, 0, 0, 1, 1, 1, 1])

    def p_noop(logits, features, graph):
        with torch.no_grad():
            noop = head.noop_logits(s, logits, features, graph)
        return normalise(noop, logits, graph, torch.tensor([0, int((graph == 0).sum())])).noop.exp()

    once = p_noop(logits, features, graph)
    twice = p_noop(logits.repeat(2), features.repeat(2, 1), graph.repeat(2))
    torch.testing.assert_close(once, twice)
    assert ((0.01 < once) & (once < 0.99)).all()
    # no pairs at all: only the no-op
    assert p_noop(logits[:0], features[:0], graph[:0]).tolist() == [1.0, 1.0]


def test_a_gate_reads_the_previews_of_the_pairs_the_head_favours():
    head, rng = gate_head(seed=2), np.random.default_rng(3)
    with torch.no_grad():
        head.gate_from_pairs.weight.normal_()
    s = torch.zeros(1, 8)
    features = torch.from_numpy(rng.normal(size=(2, N_PAIR_FEATURES))).float()
    with torch.no_grad():
        favour_first = head.noop_logits(s, torch.tensor([20.0, 0.0]), features) - 20.0
        favour_second = head.noop_logits(s, torch.tensor([0.0, 20.0]), features) - 20.0
        first_alone = head.noop_logits(s, torch.tensor([0.0]), features[:1])
    torch.testing.assert_close(favour_first, first_alone, atol=1e-4, rtol=0)
    assert abs(float(favour_first - favour_second)) > 1e-3


def test_the_gated_mode_acts_iff_the_noop_is_less_likely_than_not():
    logits = ActionLogProbs(torch.log(torch.tensor([0.4, 0.6, 0.3])), torch.log(torch.tensor([0.35, 0.25, 0.2, 0.2, 0.7])),
                            torch.tensor([0, 0, 0, 1, 2]), torch.tensor([0, 3, 4]))  # fmt: skip
    assert logits.mode().tolist() == [0, 0, 1]  # the joint mode: the no-op is the likeliest single candidate of graph 0
    assert logits.mode(gated=True).tolist() == [1, 0, 1]


def test_with_noop_keeps_every_other_weight_and_a_gated_agent_round_trips(tmp_path, states):
    context_agent = make_agent(small("student"), seed=4)
    gated = with_noop(context_agent, "gate")
    assert gated.config.noop == "gate" and torch.count_nonzero(gated.pairs.gate_from_pairs.weight) == 0
    for key, value in context_agent.state_dict().items():
        assert torch.equal(gated.state_dict()[key], value), key
    assert with_noop(gated, "gate") is gated
    path = tmp_path / "gated.ckpt"
    with torch.no_grad():
        gated.pairs.gate_from_pairs.weight.normal_()
    save_agent(path, gated, "student")
    loaded, _ = load_agent(path, "student")
    spec = spec_of(4, "DA")
    assert loaded.config.gated and run_episode(LearnedPolicy(loaded), spec) == run_episode(LearnedPolicy(gated), spec)


def test_a_factored_head_has_no_gate():
    with pytest.raises(ValueError, match="factored head"):
        small("student-factored", noop="gate")
    with pytest.raises(ValueError, match="noop must be one of"):
        small("student", noop="sometimes")


@pytest.mark.parametrize("noop_shift", [0.0, -0.1, -6.0])  # all no-ops, a mix, (nearly) all pairs
def test_learned_policy_factored_mode_matches_the_full_distribution(noop_shift):
    agent = make_agent(small("student-factored"), seed=1)
    with torch.no_grad():
        agent.pairs.noop[-1].bias += noop_shift
    spec = spec_of(3)
    policy = LearnedPolicy(agent)
    policy.reset(spec)
    run, code, pairs_chosen = Episode(spec), torch.zeros(1, agent.config.gru_hidden), 0
    while not run.done:
        state = run.state
        with torch.no_grad():
            obs = observe(state, HORIZON, agent.config)
            _, out = agent.encode(collate([obs]))
            code = agent.gru(agent.path_code_input(out), code)
        expected = expected_factored_action(agent, state, code)
        action = policy.act(state)
        assert action == expected if expected is None else action in expected, f"step {run.t}"
        torch.testing.assert_close(policy.code, code, atol=1e-6, rtol=0)
        pairs_chosen += action is not None
        run.step(action)
    if noop_shift < -1:
        assert pairs_chosen > 10


# ----- LearnedPolicy ---------------------------------------------------------------------------
def run_episode(policy, spec):
    run = Episode(spec)
    policy.reset(spec)
    actions = []
    while not run.done:
        state = run.state
        action = policy.act(state)
        assert action is None or action in state.feasible(), f"{policy.name} step {run.t}: infeasible {action}"
        assert action is None or state.check(*action) is None
        actions.append(action)
        run.step(action)
    return actions, run.result().R


@pytest.mark.parametrize("method", list(METHODS))
@pytest.mark.parametrize("sample", [False, True])
def test_learned_policy_only_takes_feasible_actions(method, sample):
    agent = make_agent(small(method))
    with torch.no_grad():
        agent.pairs.noop[-1].bias -= 3.0  # make it act, so that there are actions to check
    actions, R = run_episode(LearnedPolicy(agent, name=method, sample=sample, seed=4), spec_of(3))
    assert len(actions) == HORIZON and np.isfinite(R)
    assert sum(a is not None for a in actions) > 0


def test_recurrent_code_changes_and_reset_zeroes_it():
    agent = make_agent(small("student"))
    policy = LearnedPolicy(agent)
    spec = spec_of(3)
    policy.reset(spec)
    assert policy.code.shape == (1, agent.config.gru_hidden) and (policy.code == 0).all()
    run, codes = Episode(spec), []
    for _ in range(6):
        run.step(policy.act(run.state))
        codes.append(policy.code.clone())
    assert all(not torch.equal(a, b) for a, b in itertools.pairwise(codes))
    assert not (codes[-1] == 0).all()
    policy.reset(spec)
    assert (policy.code == 0).all()
    # the code is part of the policy's state: after reset, the first step repeats itself
    policy.act(Episode(spec).state)
    torch.testing.assert_close(policy.code, codes[0], atol=0, rtol=0)


def test_non_recurrent_policy_has_no_code():
    policy = LearnedPolicy(make_agent(small("teacher")))
    policy.reset(spec_of(3))
    assert policy.code is None


@pytest.mark.parametrize("method", ["teacher", "student", "student-joint", "student-factored"])
def test_sampling_is_reproducible_by_seed(method):
    agent = make_agent(small(method))
    with torch.no_grad():
        agent.pairs.noop[-1].bias -= 2.0
    spec = spec_of(3)
    first, _ = run_episode(LearnedPolicy(agent, sample=True, seed=7), spec)
    again, _ = run_episode(LearnedPolicy(agent, sample=True, seed=7), spec)
    same_policy_again, _ = run_episode(policy := LearnedPolicy(agent, sample=True, seed=7), spec)
    assert first == again == same_policy_again
    assert run_episode(policy, spec)[0] == first  # reset reseeds from (seed, spec)
    others = [run_episode(LearnedPolicy(agent, sample=True, seed=s), spec)[0] for s in (8, 9)]
    assert any(o != first for o in others)


# ----- ActionLogProbs.sample -------------------------------------------------------------------
# ----- action lists (SPEC 2.7) ------------------------------------------------------------------
BUDGET = 4


def budget_states(n_steps=8, seed=3):
    """States of a no-op MA-50 episode after the attack (several failed nodes to repair)."""
    run = Episode(spec_of(seed))
    for _ in range(n_steps):
        run.step(None)
    return run.state


def acting(method, seed=0, **changes):
    """An agent that acts whenever it can, so that lists are long; a gate acts as the previews
    of its favoured pairs say (its preview weights scaled up), stopping some lists early."""
    agent = make_agent(small(method, **changes), seed=seed)
    with torch.no_grad():
        if agent.config.gated:
            agent.pairs.gate_from_pairs.weight.mul_(30.0)
            agent.pairs.noop[-1].bias += 2.5
        else:
            agent.pairs.noop[-1].bias -= 6.0
    return agent


def ready(policy: LearnedPolicy) -> LearnedPolicy:
    policy.reset(spec_of(3))
    return policy


@pytest.mark.parametrize("method", list(METHODS))
def test_action_lists_are_feasible_in_order_and_step_the_code_once(method):
    agent, state = acting(method), budget_states()
    listing, single = ready(LearnedPolicy(agent)), ready(LearnedPolicy(agent))
    before = state.copy()
    actions = listing.act_list(state, BUDGET)
    assert all(np.array_equal(a, b) for a, b in zip(state.arrays().values(), before.arrays().values()))  # unchanged
    assert len(actions) == BUDGET and len(set(actions)) == BUDGET
    assert actions[0] == single.act(state)  # the first choice is the single-action decision
    virtual = state.copy()
    for action in actions:
        assert virtual.apply(*action).applied, f"{method}: {action} infeasible after {actions}"
    if agent.config.recurrent:
        torch.testing.assert_close(listing.code, single.code, atol=0, rtol=0)


def test_a_budget_of_one_is_the_single_action_decision():
    agent, spec = acting("student"), spec_of(3)
    lists, singles = LearnedPolicy(agent), LearnedPolicy(agent)
    lists.reset(spec), singles.reset(spec)
    run = Episode(spec)
    while not run.done:
        action = singles.act(run.state)
        assert lists.act_list(run.state, 1) == ([] if action is None else [action])
        run.step(action)


def test_reencoding_a_memoryless_policy_is_re_observing_after_each_choice():
    from aus_policy.policy import sequential_actions

    agent, state = acting("teacher"), budget_states()
    reencoding, plain = ready(LearnedPolicy(agent, reencode=True)), ready(LearnedPolicy(agent))
    assert reencoding.act_list(state, BUDGET) == sequential_actions(plain.act, state, BUDGET)


def test_later_choices_reuse_the_first_embeddings_on_the_updated_pairs():
    agent, state = acting("teacher"), budget_states()
    first, second = ready(LearnedPolicy(agent)).act_list(state, 2)
    virtual = state.copy()
    virtual.apply(*first)
    with torch.no_grad():
        z, out = agent.encode(collate([observe(state, HORIZON, agent.config)]))
        view = collate([observe(virtual, HORIZON, agent.config)])  # the pairs and previews after the first choice
        log_probs = agent.log_probs(view, z, agent.contexts(view, out.state, None))
    k = int(log_probs.mode()[0])
    assert k > 0 and second == (int(view.pv[k - 1]), int(view.pu[k - 1]))
    assert ready(LearnedPolicy(agent, reencode=True)).act_list(state, 2)[0] == first


def reference_shortlist_list(agent, state, budget):
    """The shortlist head's list the slow way: before each choice the candidates of the
    shortlist (the node scorer's top `shortlist` nodes, then one more of its order per choice
    made since it ranked) are listed and previewed again on the copy, a new ranking when they
    have none left, all scored with the step's embeddings."""
    shortlist = agent.config.shortlist
    with torch.no_grad():
        obs = observe(state, HORIZON, agent.config, pairs=False)
        batch = collate([obs])
        z, out = agent.encode(batch)
        code = agent.gru(agent.path_code_input(out), torch.zeros(1, agent.config.gru_hidden))
        context = agent.contexts(batch, out.state, code)
        one_graph = torch.zeros(len(z), dtype=torch.long)
        chosen, virtual, ranked, width = [], state.copy(), np.empty(0, np.int64), 0

        def candidates():
            groups = [np.sort(ranked[:shortlist])] + [ranked[k : k + 1] for k in range(shortlist, width)]
            pairs = [virtual.feasible().pairs(group) for group in groups]
            return np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs])

        while len(chosen) < budget:
            pv, pu = candidates()
            if len(pv) == 0:
                nodes = virtual.feasible().acting_nodes()
                if len(nodes) == 0:
                    break
                scores = agent.node_logits(
                    z, context, one_graph, torch.from_numpy(nodes), torch.from_numpy(repair_features(virtual))
                )
                top = scores.topk(min(shortlist, len(nodes))).indices.numpy()
                rest = [k for k in np.argsort(-scores.numpy(), kind="stable") if k not in set(top)]
                ranked, width = np.concatenate([nodes[top], nodes[rest]]).astype(np.int64), shortlist
                pv, pu = candidates()
            features = torch.from_numpy(features_of(virtual.previews_of(pv, pu)))
            logits = agent.pairs.pair_logits(z, context[0], torch.from_numpy(pv), torch.from_numpy(pu), features)
            noop = agent.pairs.noop_logits(context, logits, features)
            if agent.config.gated:  # p(no-op) = sigmoid(gate) >= 1/2
                k = 0 if noop[0] - logits.logsumexp(0) >= 0 else 1 + int(logits.argmax())
            else:
                k = int(torch.cat([noop, logits]).argmax())
            if k == 0:
                break
            chosen.append((int(pv[k - 1]), int(pu[k - 1])))
            assert virtual.apply(*chosen[-1]).applied
            width = min(width + 1, len(ranked))
    return chosen


def choices_as_previewed(state, actions):
    """Each choice of a list as its failed node and its preview where it was made: two lists
    equal up to interchangeable nodes (standby nodes of one type have the same features and
    embeddings, and which of two equal logits is the larger depends on the batch they are
    computed in)."""
    virtual, out = state.copy(), []
    for v, u in actions:
        out.append((v, *features_of(virtual.previews_of(np.array([v]), np.array([u])))[0].tolist()))
        assert virtual.apply(v, u).applied
    return out


@pytest.mark.parametrize("shortlist", [2, 24])
@pytest.mark.parametrize("noop", ["context", "gate"])
def test_the_incremental_shortlist_list_equals_listing_and_previewing_again(shortlist, noop):
    agent = acting("student", seed=2, noop=noop)
    agent.config = dataclasses.replace(agent.config, shortlist=shortlist)
    spec, checked = spec_of(3), 0
    policy = ready(LearnedPolicy(agent))
    run = Episode(dataclasses.replace(spec, budget=6))
    while not run.done:
        expected = reference_shortlist_list(agent, run.state, 6)
        code = policy.code
        policy.code = torch.zeros_like(code)  # the reference starts from a zero code: compare one step at a time
        got = policy.act_list(run.state, 6)
        assert choices_as_previewed(run.state, got) == choices_as_previewed(run.state, expected), f"step {run.t}"
        checked += len(expected) > 2
        run.step(expected)
    assert checked > 3


def test_an_action_list_stops_at_the_first_noop():
    agent, state = make_agent(small("teacher")), budget_states()
    with torch.no_grad():
        agent.pairs.noop[-1].bias += 20.0  # the no-op always wins
    assert ready(LearnedPolicy(agent)).act_list(state, BUDGET) == []


def small_distribution(copies: int) -> tuple[ActionLogProbs, list[np.ndarray]]:
    """`copies` copies of two graphs: [no-op] + 3 pairs and [no-op] + 1 pair."""
    noop = torch.tensor([0.5, -1.0]).repeat(copies)
    one = torch.tensor([1.0, -0.5, 0.0])
    two = torch.tensor([0.3])
    pairs = torch.cat([torch.cat([one, two])] * copies)
    pair_graph = torch.tensor([0, 0, 0, 1]).repeat(copies) + 2 * torch.arange(copies).repeat_interleave(4)
    pair_start = torch.tensor([0, 3]).repeat(copies) + 4 * torch.arange(copies).repeat_interleave(2)
    expected = [torch.cat([noop[:1], one]).softmax(0).numpy(), torch.cat([noop[1:2], two]).softmax(0).numpy()]
    return normalise(noop, pairs, pair_graph, pair_start), expected


def test_sample_is_reproducible_with_a_generator():
    dist, _ = small_distribution(50)
    a = dist.sample(torch.Generator().manual_seed(3))
    b = dist.sample(torch.Generator().manual_seed(3))
    c = dist.sample(torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_sample_frequencies_match_the_probabilities():
    copies = 4000
    dist, expected = small_distribution(copies)
    for b in range(2):
        np.testing.assert_allclose(dist.probs_of(b).numpy(), expected[b], atol=1e-6)
    draws = dist.sample(torch.Generator().manual_seed(0)).numpy()
    assert dist.mode()[:2].tolist() == [int(np.argmax(expected[0])), int(np.argmax(expected[1]))]
    for graph, probs in enumerate(expected):
        counts = np.bincount(draws[graph::2], minlength=len(probs))
        assert len(counts) == len(probs)  # never an index past the graph's candidates
        chi2 = float(((counts - copies * probs) ** 2 / (copies * probs)).sum())
        assert chi2 < 20.0, (counts, copies * probs)  # df <= 3: p < 0.001
    # log_prob of the drawn indices is the log of their probability
    lp = dist.log_prob(torch.from_numpy(draws)).exp().numpy()
    np.testing.assert_allclose(lp[0::2], expected[0][draws[0::2]], atol=1e-6)
    np.testing.assert_allclose(lp[1::2], expected[1][draws[1::2]], atol=1e-6)


@pytest.mark.parametrize("sample", [False, True])
def test_pick_on_raw_logits_chooses_as_the_normalised_distribution(sample):
    """LearnedPolicy._pick (one graph, unnormalised logits) against ActionLogProbs' mode and
    sample on the same logits and the same random numbers: ties and a -inf no-op included."""
    one_graph, start = torch.zeros(1, dtype=torch.long), torch.zeros(1, dtype=torch.long)
    policy = LearnedPolicy(make_agent(small("student")), sample=sample)
    rng = np.random.default_rng(0)
    cases = [(torch.tensor([0.5]), torch.tensor([0.5, 0.5, 0.1])), (torch.tensor([0.0]), torch.tensor([0.2, 0.7, 0.7])),
             (torch.tensor([float("-inf")]), torch.tensor([-3.0, -3.0]))]  # fmt: skip
    cases += [
        (torch.from_numpy(rng.normal(size=1)).float(), torch.from_numpy(rng.normal(size=40)).float()) for _ in range(50)
    ]
    picked, expected = [], []
    for noop, logits in cases:
        state = torch.Generator().manual_seed(11)
        policy.generator = torch.Generator().manual_seed(11)
        picked.append(policy._pick(noop, logits))
        dist = normalise(noop, logits, one_graph.expand(len(logits)), start)
        expected.append(int((dist.sample(state) if sample else dist.mode())[0]))
    assert picked == expected
    if not sample:
        assert picked[:3] == [0, 2, 1]  # the first of equal maxima; the no-op wins its ties
    assert len(set(picked)) > 5  # the random cases do not all pick one index


# ----- checkpoints and the registry -----------------------------------------------------------
@pytest.fixture(scope="module")
def student_checkpoint(tmp_path_factory):
    agent = make_agent(small("student"), seed=5)
    with torch.no_grad():
        agent.pairs.noop[-1].bias -= 3.0
    path = tmp_path_factory.mktemp("ckpt") / "student.ckpt"
    save_agent(path, agent, "student", extra={"note": "test"})
    return path, agent


def test_save_load_round_trip_gives_the_same_actions(student_checkpoint):
    path, agent = student_checkpoint
    loaded, checkpoint = load_agent(path, "student")
    assert checkpoint.kind == "student" and checkpoint.extra == {"note": "test"}
    assert loaded.config == agent.config and not loaded.training
    for key, value in agent.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    spec = spec_of(4, "DA")
    original, _ = run_episode(LearnedPolicy(agent), spec)
    assert run_episode(LearnedPolicy(loaded), spec)[0] == original
    assert sum(a is not None for a in original) > 0


def test_load_agent_refuses_another_kind(student_checkpoint):
    path, _ = student_checkpoint
    with pytest.raises(CheckpointError, match="expected 'teacher'"):
        load_agent(path, "teacher")


def test_load_agent_refuses_a_config_that_is_not_an_agent(tmp_path):
    path = tmp_path / "odd.ckpt"
    save_checkpoint(path, kind="teacher", config={"encoder": "nope"}, state_dict={"w": torch.zeros(2)})
    with pytest.raises(CheckpointError, match="not an agent") as error:
        load_agent(path)
    assert str(path) in str(error.value) and error.value.path == str(path)
    unknown = tmp_path / "unknown.ckpt"
    save_checkpoint(unknown, kind="teacher", config={"colour": "red"}, state_dict={"w": torch.zeros(2)})
    with pytest.raises(CheckpointError, match="not an agent"):
        load_agent(unknown)


def test_load_agent_refuses_weights_of_another_shape(tmp_path):
    path = tmp_path / "shape.ckpt"
    agent = make_agent(small("teacher"))
    save_checkpoint(
        path, kind="teacher", config=dataclasses.replace(agent.config, dim=8).as_dict(), state_dict=agent.state_dict()
    )
    with pytest.raises(CheckpointError, match="not an agent"):
        load_agent(path, "teacher")


def test_registry_builds_learned_policies(student_checkpoint, tmp_path):
    path, agent = student_checkpoint
    policy = make_policy(f"student:{path}")
    assert isinstance(policy, LearnedPolicy) and policy.name == "student" and not policy.sample
    assert policy.agent.config == agent.config
    spec = spec_of(4, "DA")
    assert run_episode(policy, spec)[0] == run_episode(LearnedPolicy(agent), spec)[0]
    teacher_path = tmp_path / "teacher.ckpt"
    save_agent(teacher_path, make_agent(small("teacher")), "teacher")
    any_kind = make_policy(f"learned:{teacher_path}")
    assert any_kind.name == "teacher" and any_kind.agent.config.head == "joint"
    assert make_policy(f"learned:{path}").name == "student"
    sampling = make_policy(f"student:{path}", seed=3, sample=True)
    assert sampling.sample and sampling.seed == 3


def test_registry_shortlist_option_decodes_with_that_many_nodes(student_checkpoint, tmp_path):
    path, agent = student_checkpoint
    spec = spec_of(3)
    for size in (1, 3):
        resaved = tmp_path / f"student-{size}.ckpt"
        save_agent(resaved, make_agent(dataclasses.replace(agent.config, shortlist=size)), "student")
        same_weights, _ = load_agent(resaved)
        same_weights.load_state_dict(agent.state_dict())
        policy = make_policy(f"student:{path}", shortlist=size)
        assert policy.shortlist == size and policy.agent.config.shortlist == agent.config.shortlist
        assert run_episode(policy, spec) == run_episode(LearnedPolicy(same_weights), spec)
    assert run_episode(make_policy(f"student:{path}", shortlist=1), spec) != run_episode(
        make_policy(f"student:{path}", shortlist=3), spec
    )


def test_only_a_shortlist_head_takes_a_shortlist_size(student_checkpoint, tmp_path):
    path, _ = student_checkpoint
    teacher_path = tmp_path / "teacher.ckpt"
    save_agent(teacher_path, make_agent(small("teacher")), "teacher")
    with pytest.raises(ValueError, match="only a shortlist head takes one"):
        make_policy(f"teacher:{teacher_path}", shortlist=4)
    with pytest.raises(ValueError, match="at least 1"):
        make_policy(f"student:{path}", shortlist=0)
    with pytest.raises(ValueError, match="only 'sample', 'shortlist' and 'reencode'"):
        make_policy(f"student:{path}", width=3)


def test_registry_refuses_a_checkpoint_of_another_kind(student_checkpoint):
    path, _ = student_checkpoint
    with pytest.raises(CheckpointError, match="expected 'teacher'"):
        make_policy(f"teacher:{path}")


@pytest.mark.parametrize(
    "name, message",
    [
        ("bogus:/some/file.ckpt", r"unknown learned policy kind 'bogus'.*valid kinds are .*student"),
        ("student:", r"give a checkpoint path after 'student:'"),
        ("student:/no/such/file.ckpt", r"/no/such/file.ckpt: no such file"),
    ],
)
def test_registry_errors_are_value_errors_with_a_reason(name, message):
    with pytest.raises(ValueError, match=message):
        make_policy(name)


def test_policy_labels_take_a_given_label():
    names = ["expert=student:/a/b.ckpt", "student:/c/d.ckpt", "student:/e=f.ckpt"]
    assert policy_labels(names) == {names[0]: "expert", names[1]: names[1], names[2]: names[2]}
    assert policy_labels(names[:2]) == {names[0]: "expert", names[1]: "student"}


def test_policy_labels_shorten_learned_names():
    assert policy_labels(["greedy", "student:/a/b.ckpt"]) == {"greedy": "greedy", "student:/a/b.ckpt": "student"}
    two = ["student:/a/b.ckpt", "student:/c/d.ckpt", "teacher:/e.ckpt"]
    assert policy_labels(two) == {
        "student:/a/b.ckpt": "student:/a/b.ckpt",
        "student:/c/d.ckpt": "student:/c/d.ckpt",
        "teacher:/e.ckpt": "teacher",
    }
