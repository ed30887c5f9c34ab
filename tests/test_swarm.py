"""Recovery semantics (SPEC 2.6), loop counts (2.3), meta-path sets (2.2) and attacks (2.5)."""

import itertools
import math

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp
from conftest import hand_topology, loop_topology, uncached_copy

from aus_sim import swarm
from aus_sim.attacks import SCENARIOS, plan_attack
from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.metapaths import METAPATHS
from aus_sim.model import NodeState, NodeType
from aus_sim.swarm import SwarmState
from aus_sim.topology import generate


def ids(topology, *names):
    return [topology.names.index(n) for n in names]


def test_replacement_restores_the_loop():
    topo = loop_topology()
    s = SwarmState(topo)
    assert s.performance() == 1
    d0, ds = ids(topo, "D0", "Ds")
    s.fail([d0])
    assert s.performance() == 0 and list(s.pool()) == [d0]
    out = s.apply(d0, ds)
    assert out.applied and out.replacement and out.links == 2
    assert s.state[ds] == NodeState.ACTIVE
    assert s.performance() == 1
    assert len(s.pool()) == 0  # each orphaned link is restored at most once


def test_cooperation_respects_capacity_in_documented_order():
    # D1 may take one S->D link but no D->I link: only the report link moves.
    topo = loop_topology(capacity={"D1": {"S->D/in": 1, "D->I/out": 0}})
    s = SwarmState(topo)
    d0, d1, s0 = ids(topo, "D0", "D1", "S0")
    s.fail([d0])
    preview = s.preview(d0, d1)
    assert (preview.links, preview.gain, preview.replacement) == (1, 0, False)
    out = s.apply(d0, d1)
    assert out.applied and out.links == 1 and not out.replacement
    assert s.performance() == 0
    assert list(s.pool()) == [d0]  # its D->I link is still orphaned
    assert (s0, d1) in set(zip(s.src.tolist(), s.dst.tolist()))


def test_peer_capacity_is_respected():
    # S0 already uses its only S->D slot elsewhere once D0 fails and D1 takes a report link.
    topo = hand_topology(
        [
            ("T0", "T", "active"),
            ("S0", "S", "active"),
            ("D0", "D", "active"),
            ("I0", "I", "active"),
            ("D1", "D", "active"),
        ],
        [("T0", "S0"), ("S0", "D0"), ("D0", "I0"), ("I0", "T0"), ("S0", "D1")],
        capacity={"S0": {"S->D/out": 1}},
    )
    s = SwarmState(topo)
    d0, d1 = ids(topo, "D0", "D1")
    s.fail([d0])
    # S0's slot is free again (its link to D0 is dead) but S0 already links D1: a duplicate.
    transfer = s.plan_transfer(d0, d1)
    assert [int(e) for e in transfer.edge_types] == [2]  # only D->I moves
    assert (d0, d1) in s.feasible()


def test_infeasible_actions_are_rejected_with_a_reason_and_not_applied():
    topo = loop_topology(capacity={"D1": {"S->D/in": 0, "D->I/out": 0, "D->D/in": 0, "D->D/out": 0, "D->S/out": 0}})
    s = SwarmState(topo)
    t0, s0, d0, d1, ds, ts = ids(topo, "T0", "S0", "D0", "D1", "Ds", "Ts")
    s.fail([d0])
    before = {k: v.copy() for k, v in s.arrays().items()}
    cases = {
        (s0, d1): "not failed",
        (d0, ts): "has type T",
        (d0, 99): "not a node index",
        (d0, "x"): "must be a node index",
        (d0, d1): "infeasible",
    }
    for (v, u), reason in cases.items():
        out = s.apply(v, u)
        assert not out.applied and reason in out.reason, (v, u, out.reason)
    s.fail([d1])
    assert "is failed" in s.apply(d0, d1).reason
    assert s.apply(d0, ds).applied
    assert "no orphaned link left" in s.apply(d0, ds).reason
    assert before["share"].tolist() == s.share.tolist()


def test_target_share_moves_with_its_links():
    topo = loop_topology()
    s = SwarmState(topo)
    t0, ts = ids(topo, "T0", "Ts")
    s.fail([t0])
    assert s.performance() == 0
    out = s.apply(t0, ts)
    assert out.applied and s.share[ts] == 1 and s.share[t0] == 0
    assert s.performance() == 1


def test_performance_is_capped_at_each_targets_share():
    # Two parallel loops through T0 are its redundancy 2; a third loop would not count.
    topo = hand_topology(
        [
            ("T0", "T", "active"),
            ("S0", "S", "active"),
            ("S1", "S", "active"),
            ("D0", "D", "active"),
            ("I0", "I", "active"),
            ("Ss", "S", "standby"),
        ],
        [("T0", "S0"), ("S0", "D0"), ("D0", "I0"), ("I0", "T0"), ("T0", "S1"), ("S1", "D0")],
    )
    s = SwarmState(topo)
    assert s.performance() == 2 and s.raw_performance() == 2
    s0, s1, ss = ids(topo, "S0", "S1", "Ss")
    s.fail([s0])
    assert s.performance() == 1
    assert s.preview(s0, ss).gain == 1
    s.apply(s0, ss)
    assert s.performance() == 2


def brute_force_loops(state: SwarmState) -> np.ndarray:
    live = state.live()
    g = nx.DiGraph()
    g.add_edges_from(zip(state.src[live].tolist(), state.dst[live].tolist()))
    t = state.node_type
    loops = np.zeros(len(state.members[NodeType.T]), np.int64)
    for j_pos, j in enumerate(state.members[NodeType.T]):
        if j not in g:
            continue
        for a in g.successors(j):
            for b in g.successors(a):
                for c in g.successors(b):
                    if t[a] == NodeType.S and t[b] == NodeType.D and t[c] == NodeType.I and g.has_edge(c, j):
                        loops[j_pos] += 1
    return loops


def brute_force_metapath_pairs(state: SwarmState, sequences) -> set:
    live = state.live()
    succ = {}
    for a, b in zip(state.src[live].tolist(), state.dst[live].tolist()):
        succ.setdefault(a, []).append(b)
    pairs = set()
    for seq in sequences:
        frontier = {(v, v) for v in np.flatnonzero(state.node_type == seq[0]).tolist()}
        for node_type in seq[1:]:
            frontier = {(v, w) for v, x in frontier for w in succ.get(x, []) if state.node_type[w] == node_type}
        pairs |= {(v, w) for v, w in frontier if v != w}
    return pairs


@pytest.fixture(scope="module")
def attacked_states():
    """States along random-action episodes on small generated swarms."""
    out = []
    for seed, scenario in itertools.product(range(2), SCENARIOS):
        episode = Episode(EpisodeSpec(generate(60, seed), scenario, 0.5, seed))
        rng = np.random.default_rng(seed)
        while not episode.done:
            out.append(episode.state.copy())
            pv, pu = episode.state.feasible_pairs()
            k = rng.integers(len(pv)) if len(pv) else None
            episode.step(None if k is None else (int(pv[k]), int(pu[k])))
    return out


def test_loop_counts_match_brute_force(attacked_states):
    for state in attacked_states[::7]:
        assert state.loops().tolist() == brute_force_loops(state).tolist()


def test_metapath_pairs_match_brute_force(attacked_states):
    for state in attacked_states[::11]:
        for path, pairs in zip(METAPATHS, state.metapath_pairs()):
            assert set(map(tuple, pairs.T.tolist())) == brute_force_metapath_pairs(state, path.sequences), path.name


def test_feasible_set_matches_plan_transfer(attacked_states):
    seen_blocked = 0
    for state in attacked_states[::3]:
        expected = set()
        for v in state.pool().tolist():
            for u in np.flatnonzero(
                (state.node_type == state.node_type[v]) & (state.state != NodeState.FAILED)
            ).tolist():
                if len(state.plan_transfer(v, u).records):
                    expected.add((v, u))
        pv, pu = state.feasible_pairs()
        assert set(zip(pv.tolist(), pu.tolist())) == expected
        feasible = state.feasible()
        seen_blocked += len(feasible.blocked)
        for v in feasible.nodes[:4].tolist():
            assert {(v, u) for u in feasible.candidates(v).tolist()} == {p for p in expected if p[0] == v}
        some = feasible.nodes[1::3]  # the pairs of a subset of nodes: sorted, and exactly theirs
        sub_v, sub_u = feasible.pairs(some)
        assert list(zip(sub_v.tolist(), sub_u.tolist())) == sorted(p for p in expected if p[0] in set(some.tolist()))
        for v, u in itertools.islice(expected, 5):
            assert (v, u) in feasible
    assert seen_blocked > 0  # the exclusion path (u is the peer / holds the link) was exercised


def test_the_feasible_actions_of_a_few_nodes_are_the_full_sets(attacked_states, monkeypatch):
    """`feasible_of(nodes)` on a state with no cached set builds it from those nodes' links
    only, its pairs those of `feasible()`; and the exclusions found by sorting only the
    records a few links match (FEW_LINKS: forced here for every call) are the full sort's."""
    seen_blocked = 0
    for state in attacked_states[::3]:
        full = state.feasible()
        pv, pu = full.pairs()
        for few in (10**9, swarm.FEW_LINKS):  # the path for a few links everywhere, then as shipped
            monkeypatch.setattr(swarm, "FEW_LINKS", few)
            rebuilt = uncached_copy(state).feasible()
            assert np.array_equal(rebuilt.blocked, full.blocked) and np.array_equal(rebuilt.need, full.need)
            for some in (full.nodes[:1], full.nodes[1::3], full.nodes):
                sub_v, sub_u = uncached_copy(state).feasible_of(some).pairs(some)
                mine = np.isin(pv, some)
                assert np.array_equal(sub_v, pv[mine]) and np.array_equal(sub_u, pu[mine])
        seen_blocked += len(full.blocked)
    assert seen_blocked > 0


def test_pair_at_and_best_pair_match_the_listed_pairs(attacked_states):
    """The k-th pair and the best pair by a node key, from the factored set, are those of the
    listed pairs (best: the largest key[u], ties the lowest (v, u)); blocked pairs included."""
    rng = np.random.default_rng(0)
    for state in attacked_states[::2]:
        feasible, (pv, pu) = state.feasible(), state.feasible_pairs()
        assert [feasible.pair_at(k) for k in range(len(pv))] == list(zip(pv.tolist(), pu.tolist()))
        for key in (state.degree().sum(axis=1), rng.integers(0, 3, state.n_nodes)):  # few key values: many ties
            if len(pv) == 0:
                assert feasible.best_pair(key) is None
                continue
            best = max(zip((key[pu]).tolist(), (-pv).tolist(), (-pu).tolist()))
            assert feasible.best_pair(key) == (-best[1], -best[2])


def test_pair_counts_match_the_listed_pairs(attacked_states):
    """Counting feasible pairs per node from the factored set (blocked pairs included) equals
    counting the listed pairs."""
    seen_blocked = 0
    for state in attacked_states[::2]:
        feasible = state.feasible()
        pv, pu = feasible.pairs()
        as_v, as_u = feasible.pair_counts()
        assert np.array_equal(as_v, np.bincount(np.searchsorted(feasible.nodes, pv), minlength=len(feasible.nodes)))
        assert np.array_equal(as_u, np.bincount(pu, minlength=state.n_nodes))
        seen_blocked += len(feasible.blocked)
    assert seen_blocked > 0


def test_preview_predicts_the_applied_change(attacked_states):
    checked = 0
    for state in attacked_states[::5]:
        pv, pu = state.feasible_pairs()
        for k in range(0, len(pv), max(1, len(pv) // 6)):
            v, u = int(pv[k]), int(pu[k])
            preview = state.preview(v, u)
            after = state.copy()
            f_before, raw_before = after.performance(), after.raw_performance()
            outcome = after.apply(v, u)
            assert outcome.applied and outcome.links == preview.links
            assert after.performance() - f_before == preview.gain
            assert after.raw_performance() - raw_before == preview.new_loops
            checked += 1
    assert checked > 50


def test_metapath_mask():
    topo = loop_topology()
    s = SwarmState(topo)
    d0, ds, s0, s1 = ids(topo, "D0", "Ds", "S0", "S1")
    s.fail([d0])
    assert s.preview(d0, ds).metapath  # closes the kill chain (P1)
    s2 = SwarmState(topo)
    s2.fail([s1])  # S1's only link is S1->S0: restoring it is a sensor-consensus instance (P2)
    u = topo.names.index("S0")
    assert not s2.preview(s1, u).links  # S0 is the peer: excluded
    # A lone D->I link without its report link completes nothing.
    lone = SwarmState(loop_topology(capacity={"D1": {"S->D/in": 0}}))
    lone.fail([d0])
    assert not lone.preview(d0, topo.names.index("D1")).metapath


def test_attacks_follow_spec():
    topo = generate(185, 3)
    for scenario, types in SCENARIOS.items():
        for damage in (0.25, 0.5, 0.75):
            attack = plan_attack(topo, scenario, damage, seed=3)
            assert np.all((attack.steps >= 1) & (attack.steps <= 10))
            assert np.all(topo.node_state[attack.nodes] == NodeState.ACTIVE)
            for t in NodeType:
                n_active = int(np.sum((topo.node_type == t) & (topo.node_state == NodeState.ACTIVE)))
                hit = int(np.sum(topo.node_type[attack.nodes] == t))
                assert hit == (math.ceil(damage * n_active) if t in types else 0)
            again = plan_attack(topo, scenario, damage, seed=3)
            assert np.array_equal(again.nodes, attack.nodes) and np.array_equal(again.steps, attack.steps)
    other = plan_attack(topo, "MA", 0.5, seed=4)
    assert not np.array_equal(other.nodes, plan_attack(topo, "MA", 0.5, seed=3).nodes)
    with pytest.raises(ValueError, match="unknown scenario"):
        plan_attack(topo, "XA", 0.5, 0)
    with pytest.raises(ValueError, match="damage"):
        plan_attack(topo, "SA", 1.5, 0)


def test_episode_step_order_and_horizon():
    topo = generate(185, 0)
    spec = EpisodeSpec(topo, "MA", 0.5, seed=1, horizon=12)
    episode = Episode(spec)
    assert episode.t_attack is None
    first = episode.attack.first_step
    for _ in range(first):
        report = episode.step(None)
    assert episode.t_attack == first and len(report.removed) > 0
    # A node removed at step t could not be acted upon in step t: the action came first.
    assert all(episode.state.failed_at[report.removed] == first)
    while not episode.done:
        episode.step(None)
    assert len(episode.trace) == 13 and episode.counts.noops == 12
    with pytest.raises(RuntimeError, match="episode is over"):
        episode.step(None)
    replay = Episode(spec)
    while not replay.done:
        replay.step(None)
    assert replay.trace == episode.trace  # seeded: the same episode again


def test_previews_do_not_depend_on_sparse_blocks(monkeypatch):
    """Above DENSE_MAX_NODES the typed blocks and the loop path counts are sparse (no
    |A| x |B| arrays): previews there equal the dense computation and the applied change."""
    episode, rng, checked = (
        Episode(EpisodeSpec(generate(swarm.DENSE_MAX_NODES + 100, 4), "MA", 0.5, 4)),
        np.random.default_rng(4),
        0,
    )
    while not episode.done:
        state = episode.state
        pv, pu = state.feasible_pairs()
        if len(pv) and episode.t % 4 == 0:
            sparse = uncached_copy(state)
            assert sp.issparse(sparse.blocks()[(int(NodeType.S), int(NodeType.D))])
            with monkeypatch.context() as patch:
                patch.setattr(swarm, "DENSE_MAX_NODES", 10**9)
                dense = uncached_copy(state)
                expected = dense.previews_of(pv, pu)
                assert not sp.issparse(dense.blocks()[(int(NodeType.S), int(NodeType.D))])
            got = sparse.previews_of(pv, pu)
            for name in ("links", "loop_links", "gain", "new_loops", "metapath", "replacement"):
                assert np.array_equal(getattr(got, name), getattr(expected, name)), f"t={episode.t} {name}"
            for k in rng.choice(len(pv), size=min(4, len(pv)), replace=False):
                after = state.copy()
                f_before, raw_before = after.performance(), after.raw_performance()
                assert after.apply(int(pv[k]), int(pu[k])).links == got.links[k]
                assert (after.performance() - f_before, after.raw_performance() - raw_before) == (
                    got.gain[k],
                    got.new_loops[k],
                )
            checked += 1
        k = rng.integers(len(pv)) if len(pv) else None
        episode.step(None if k is None else (int(pv[k]), int(pu[k])))
    assert checked >= 5


def test_batched_previews_equal_single_previews(attacked_states):
    for state in attacked_states[::9]:
        for v in state.feasible().nodes[:3].tolist():
            batch = state.previews(v)
            assert np.array_equal(batch.u, state.feasible().candidates(v)) and np.all(batch.links > 0)
            for k, u in enumerate(batch.u.tolist()):
                one = state.preview(v, u)
                assert (one.links, one.gain, one.new_loops, one.metapath) == (
                    batch.links[k],
                    batch.gain[k],
                    batch.new_loops[k],
                    batch.metapath[k],
                )
                assert one.links == len(state.plan_transfer(v, u).records)
