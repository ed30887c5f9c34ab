"""Observations of several states as one disjoint graph of tensors (a minibatch of PPO or
distillation, or one decision)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from aus_sim.observation import N_PAIR_FEATURES, N_REPAIR_FEATURES, Observation


class Batch(NamedTuple):
    """Observations of B graphs as one disjoint graph (node ids offset graph by graph)."""

    x: torch.Tensor
    edge_sets: list[torch.Tensor]
    orphan_edges: torch.Tensor
    node_mask: torch.Tensor
    graph: torch.Tensor  # (N_total,) graph of each node
    time: torch.Tensor  # (B,)
    pv: torch.Tensor  # (M_total,) global node ids
    pu: torch.Tensor
    pair_graph: torch.Tensor  # (M_total,) graph of each pair
    pair_start: torch.Tensor  # (B,) index of each graph's first pair
    features: torch.Tensor
    guide: torch.Tensor
    repair: torch.Tensor  # (N_total, N_REPAIR_FEATURES)

    @property
    def n_graphs(self) -> int:
        return len(self.time)


def collate(observations: list[Observation], encoder_inputs: bool = True) -> Batch:
    """One disjoint graph; `encoder_inputs=False` leaves out the node features, edge sets and
    orphan links (empty), for states scored with embeddings computed elsewhere."""
    sizes = np.array([len(o.node_mask) for o in observations])
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    pairs = np.array([o.n_pairs for o in observations])
    channels = len(observations[0].edge_sets) if encoder_inputs else 0

    def cat(arrays, dtype):
        return torch.from_numpy(np.concatenate(arrays).astype(dtype, copy=False))

    def shifted(get):
        return torch.from_numpy(np.concatenate([get(o) + off for o, off in zip(observations, offsets)], axis=-1))

    width = next((o.features.shape[1] for o in observations if o.features is not None), N_PAIR_FEATURES)
    features = [
        o.features if o.features is not None else np.zeros((o.n_pairs, width), np.float32) for o in observations
    ]
    guide = [o.guide if o.guide is not None else np.ones(o.n_pairs, bool) for o in observations]
    return Batch(
        x=cat([o.x for o in observations], np.float32)
        if encoder_inputs
        else torch.empty(0, observations[0].x.shape[1]),
        edge_sets=[shifted(lambda o, k=k: o.edge_sets[k]) for k in range(channels)],
        orphan_edges=shifted(lambda o: o.orphan_edges) if encoder_inputs else torch.empty(2, 0, dtype=torch.long),
        node_mask=cat([o.node_mask for o in observations], bool),
        graph=torch.from_numpy(np.repeat(np.arange(len(observations)), sizes)),
        time=torch.tensor([o.time for o in observations], dtype=torch.float32),
        pv=shifted(lambda o: o.pv),
        pu=shifted(lambda o: o.pu),
        pair_graph=torch.from_numpy(np.repeat(np.arange(len(observations)), pairs)),
        pair_start=torch.from_numpy(np.concatenate([[0], np.cumsum(pairs)[:-1]])),
        features=torch.from_numpy(np.concatenate(features).reshape(-1, width)),
        guide=cat(guide, bool),
        repair=torch.from_numpy(
            np.concatenate(
                [
                    o.repair if o.repair is not None else np.zeros((len(o.node_mask), N_REPAIR_FEATURES), np.float32)
                    for o in observations
                ]
            )
        ),
    )
