"""Shared helpers: small hand-built swarms, a read-only folder, the test suite's key."""

import os
from pathlib import Path

import numpy as np
import pytest

from aus_msgs_py.auth import KEY_ENV
from aus_sim.model import EDGE_TYPE_NAMES, IN, N_SLOTS, OUT, NodeState, NodeType, edge_type_of, slot
from aus_sim.topology import Topology


def hand_topology(nodes, edges, capacity=None, default_capacity=3) -> Topology:
    """nodes: [(name, "S"|"D"|"I"|"T", "active"|"standby"|"failed")]; edges: [(src, dst)].

    capacity: {name: {"S->D/in": 1, ...}} overrides; every other slot that fits the
    node's type gets `default_capacity`.
    """
    names = [n for n, _, _ in nodes]
    index = {n: i for i, n in enumerate(names)}
    node_type = np.array([NodeType[t] for _, t, _ in nodes], np.int8)
    node_state = np.array([NodeState[s.upper()] for _, _, s in nodes], np.int8)
    src = np.array([index[a] for a, _ in edges], np.int32)
    dst = np.array([index[b] for _, b in edges], np.int32)
    etype = np.array([edge_type_of(node_type[a], node_type[b]) for a, b in zip(src, dst)], np.int8)
    cap = np.zeros((len(names), N_SLOTS), np.int32)
    for e, name in enumerate(EDGE_TYPE_NAMES):
        a, b = name.split("->")
        cap[node_type == NodeType[a], slot(e, OUT)] = default_capacity
        cap[node_type == NodeType[b], slot(e, IN)] = default_capacity
    for node, slots in (capacity or {}).items():
        for key, value in slots.items():
            name, direction = key.split("/")
            cap[index[node], slot(EDGE_TYPE_NAMES.index(name), OUT if direction == "out" else IN)] = value
    return Topology(tuple(names), node_type, node_state, cap, src, dst, etype)


def uncached_copy(state):
    """A copy of a `SwarmState` that recomputes every derived cache (`copy` shares them)."""
    fresh = state.copy()
    fresh._changed()
    return fresh


def loop_topology(**kwargs) -> Topology:
    """One operation loop T0->S0->D0->I0->T0, spares of each type, one extra active D."""
    nodes = [
        ("T0", "T", "active"),
        ("S0", "S", "active"),
        ("D0", "D", "active"),
        ("I0", "I", "active"),
        ("D1", "D", "active"),
        ("Ds", "D", "standby"),
        ("Ts", "T", "standby"),
        ("S1", "S", "active"),
    ]
    edges = [("T0", "S0"), ("S0", "D0"), ("D0", "I0"), ("I0", "T0"), ("S1", "S0")]
    return hand_topology(nodes, edges, **kwargs)


@pytest.fixture
def read_only_dir(tmp_path, monkeypatch):
    """A folder nobody may write into (mode 0555). Root writes anyway, so for root the
    writability check (`os.access`) is told the truth a normal user would see."""
    folder = tmp_path / "read-only"
    folder.mkdir(mode=0o555)
    if os.geteuid() == 0:
        real_access = os.access

        def access(path, mode, *args, **kwargs):
            inside = Path(path).resolve() == folder.resolve() or folder.resolve() in Path(path).resolve().parents
            return False if inside and mode & os.W_OK else real_access(path, mode, *args, **kwargs)

        monkeypatch.setattr(os, "access", access)
    yield folder
    folder.chmod(0o755)


TEST_KEY = b"the AUS test suite's shared key (not a secret)"


@pytest.fixture(autouse=True, scope="session")
def aus_key_file(tmp_path_factory):
    """Every node the tests start, in process or as a subprocess ($AUS_KEY_FILE is inherited),
    signs with TEST_KEY: no test makes or reads the user's default key file."""
    path = tmp_path_factory.mktemp("aus-key") / "key"
    path.write_bytes(TEST_KEY)
    path.chmod(0o600)
    before = os.environ.get(KEY_ENV)
    os.environ[KEY_ENV] = str(path)
    yield path
    if before is None:
        os.environ.pop(KEY_ENV, None)
    else:
        os.environ[KEY_ENV] = before
