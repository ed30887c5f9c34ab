"""The SPEC 2.1 generator: the demo network, loops, capacities, determinism, scaling."""

import numpy as np
import pytest
import scipy.sparse as sp

from aus_sim.model import EDGE_TYPE_NAMES, EDGE_TYPES, NodeState, NodeType, edge_type_of
from aus_sim.topology import DEMO_ACTIVE, DEMO_EDGE_BUDGET, DEMO_NODES, DEMO_STANDBY, demo, generate, slot_degrees

ARRAYS = ("node_type", "node_state", "capacity", "src", "dst", "edge_type")
LOOP = (NodeType.T, NodeType.S, NodeType.D, NodeType.I)


@pytest.fixture(scope="module")
def net():
    return demo()


@pytest.fixture(scope="module", params=[1_000, 10_000])
def big(request):
    return generate(request.param, seed=1)


def on_a_loop(topology) -> np.ndarray:
    """Per node: does it lie on an operation loop T->S->D->I->T?"""
    n = topology.n_nodes
    blocks = []
    for k, a in enumerate(LOOP):  # the loop edge T->S, S->D, D->I, I->T
        e = topology.edge_type == edge_type_of(a, LOOP[(k + 1) % 4])
        blocks.append(sp.csr_array((np.ones(e.sum()), (topology.src[e], topology.dst[e])), shape=(n, n)))
    result = np.zeros(n, bool)
    for k in range(4):  # closed walks starting at the k-th loop type
        walk = blocks[k]
        for step in range(1, 4):
            walk = walk @ blocks[(k + step) % 4]
        result |= walk.diagonal() > 0
    return result


def test_demo_counts(net):
    assert net.n_nodes == DEMO_NODES == 185
    assert net.n_edges == 399
    assert net.counts_by_type() == {
        "S": {"active": 50, "standby": 10, "failed": 0},
        "D": {"active": 15, "standby": 5, "failed": 0},
        "I": {"active": 45, "standby": 5, "failed": 0},
        "T": {"active": 50, "standby": 5, "failed": 0},
    }
    assert net.edges_by_type() == {"T->S": 90, "S->D": 60, "D->I": 60, "I->T": 90, "S->S": 40, "D->D": 14, "D->S": 45}
    assert net.meta["subswarms"] == 5 and net.meta["seed"] == 0


def test_every_active_node_is_on_a_loop(net):
    active = net.node_state == NodeState.ACTIVE
    assert on_a_loop(net)[active].all()
    assert not on_a_loop(net)[~active].any()  # the check itself: spares have no edges


def test_edges_are_typed_simple_and_sorted(net):
    assert not np.any(net.src == net.dst)
    assert len(set(zip(net.src.tolist(), net.dst.tolist()))) == net.n_edges
    expected = [edge_type_of(a, b) for a, b in zip(net.node_type[net.src], net.node_type[net.dst])]
    assert net.edge_type.tolist() == expected
    keys = list(zip(net.edge_type.tolist(), net.src.tolist(), net.dst.tolist()))
    assert keys == sorted(keys)


def test_standby_nodes_have_no_edges_and_median_capacity(net):
    standby = np.flatnonzero(net.node_state == NodeState.STANDBY)
    assert not np.isin(net.src, standby).any() and not np.isin(net.dst, standby).any()
    for t in NodeType:
        of_type = net.node_type == t
        active = of_type & (net.node_state == NodeState.ACTIVE)
        median = np.ceil(np.median(net.capacity[active], axis=0))
        assert (net.capacity[of_type & (net.node_state == NodeState.STANDBY)] == median).all()


def test_active_capacity_is_one_and_a_half_degree(net):
    degree = slot_degrees(net.n_nodes, net.src, net.dst, net.edge_type)
    active = net.node_state == NodeState.ACTIVE
    assert (net.capacity[active] == np.ceil(1.5 * degree[active])).all()


def test_seeded_and_deterministic():
    a, b, c = generate(185, seed=7), generate(185, seed=7), generate(185, seed=8)
    assert a.names == b.names
    assert all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ARRAYS)
    assert not (np.array_equal(a.src, c.src) and np.array_equal(a.dst, c.dst))
    assert c.edges_by_type() == a.edges_by_type()  # a new realization, same budget


def test_large_sizes_keep_the_proportions(big):
    n = big.n_nodes
    counts = big.counts_by_type()
    for t in NodeType:
        assert abs(counts[t.name]["active"] - DEMO_ACTIVE[t] * n / DEMO_NODES) < 1
        assert abs(counts[t.name]["standby"] - DEMO_STANDBY[t] * n / DEMO_NODES) < 1
    for name, budget in zip(EDGE_TYPE_NAMES, DEMO_EDGE_BUDGET):
        assert abs(big.edges_by_type()[name] - budget * n / DEMO_NODES) < 1.5
    assert big.meta["subswarms"] == round(n / 37)
    assert not np.any(big.src == big.dst)
    assert len(set(zip(big.src.tolist(), big.dst.tolist()))) == big.n_edges
    assert on_a_loop(big)[big.node_state == NodeState.ACTIVE].all()


def test_edge_types_cover_spec():
    assert EDGE_TYPE_NAMES == ("T->S", "S->D", "D->I", "I->T", "S->S", "D->D", "D->S")
    assert len(EDGE_TYPES) == len(DEMO_EDGE_BUDGET)


def test_too_small_is_refused():
    with pytest.raises(ValueError, match="at least 8"):
        generate(7)
    assert generate(8).n_nodes == 8
