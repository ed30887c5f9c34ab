"""A swarm state as a PyG `HeteroData`: the graph-native observation for graph-learning users.

`to_hetero_data(state, horizon)` gives one heterogeneous graph:

- four node types "S", "D", "I", "T" (`NodeType` names), every node of the swarm (active,
  failed, standby): `x` its (N_t, N_FEATURES) node features (`aus_sim.observation`, whose
  docstring lists the columns; type, state and spare capacity included) and `node_id` its
  global node index (to map embeddings back to the env's node ids and candidate pairs);
- the seven link types of SPEC 2.1 as relations (src type, "link", dst type), e.g.
  ("T", "link", "S") for detection: the live links only (both ends active), in their
  direction (`LINK_EDGE_TYPES`);
- the meta-path edge sets E_k of SPEC 2.2 (`SwarmState.metapath_pairs()`), one relation
  per meta-path and pair of end types, named by the meta-path: ("S", "P1", "S") ...
  ("T", "P1", "T") for the kill chain's rotations, ("S", "P2", "S"), ("D", "P3", "D"),
  ("S", "P4", "S") (`METAPATH_EDGE_TYPES`, from the `METAPATHS` list). A pair (v, u) of
  E_k (u is a P_k-neighbour of v) is the PyG edge u -> v, so v aggregates its
  P_k-neighbours, as the project's MGE does;
- the graph attribute `time` = t / horizon.

Every relation is present in every graph (empty ones with a (2, 0) `edge_index`), so
`data.metadata()` is the same for every state and a model is built once.
`HANConv(N_FEATURES, out, metadata=metapath_metadata())` runs on
`{k: data.edge_index_dict[k] for k in METAPATH_EDGE_TYPES}` (HAN's meta-path graphs);
a heterogeneous GNN over the links takes `LINK_EDGE_TYPES` the same way.

torch-geometric is optional (`pip install -r requirements-examples.txt`): it is imported
by `to_hetero_data` only, and its absence is a clear ImportError.
"""

from __future__ import annotations

import numpy as np

from .metapaths import METAPATHS
from .model import EDGE_TYPES, NodeType
from .observation import node_features
from .swarm import SwarmState

NODE_TYPES = tuple(t.name for t in NodeType)
LINK_RELATION = "link"
LINK_EDGE_TYPES = tuple((a.name, LINK_RELATION, b.name) for a, b in EDGE_TYPES)
# (type of u, P_k, type of v) per meta-path and end types, in METAPATHS order
METAPATH_EDGE_TYPES = tuple(
    dict.fromkeys(
        (NodeType(seq[-1]).name, path.name, NodeType(seq[0]).name) for path in METAPATHS for seq in path.sequences
    )
)
INSTALL_HINT = "to_hetero_data needs torch-geometric, an optional dependency: pip install -r requirements-examples.txt"


def metapath_metadata() -> tuple[list[str], list[tuple[str, str, str]]]:
    """(node types, meta-path edge types): the `metadata` of a `HANConv` over the meta-path graphs."""
    return list(NODE_TYPES), list(METAPATH_EDGE_TYPES)


def to_hetero_data(state: SwarmState, horizon: int):
    """The `HeteroData` of a swarm state (module docstring); `horizon` scales the time features."""
    try:
        import torch
        from torch_geometric.data import HeteroData
    except ImportError as error:
        raise ImportError(f"{INSTALL_HINT} ({error})") from error

    x = node_features(state, horizon)
    node_type = np.asarray(state.node_type)
    local = np.zeros(state.n_nodes, np.int64)  # each node's index within its type
    data = HeteroData()
    for t, name in enumerate(NODE_TYPES):
        members = np.flatnonzero(node_type == t)
        local[members] = np.arange(len(members))
        data[name].x = torch.from_numpy(x[members])
        data[name].node_id = torch.from_numpy(members.astype(np.int64))

    def edges(src: np.ndarray, dst: np.ndarray):
        return torch.from_numpy(np.stack([local[src], local[dst]]).astype(np.int64))

    live = state.live()
    src, dst, etype = np.asarray(state.src)[live], np.asarray(state.dst)[live], np.asarray(state.edge_type)[live]
    for k, relation in enumerate(LINK_EDGE_TYPES):
        data[relation].edge_index = edges(src[etype == k], dst[etype == k])
    pairs = {path.name: p for path, p in zip(METAPATHS, state.metapath_pairs())}
    for relation in METAPATH_EDGE_TYPES:
        u_type, name, v_type = relation
        v, u = pairs[name]
        keep = (node_type[u] == NodeType[u_type]) & (node_type[v] == NodeType[v_type])
        data[relation].edge_index = edges(u[keep], v[keep])
    data.time = torch.tensor([state.t / horizon], dtype=torch.float32)
    return data
