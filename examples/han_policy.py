"""A PyG `HANConv` policy fed from the graph converter, trained by imitation of Greedy (DAgger).

    .venv/bin/pip install -r requirements-examples.txt
    .venv/bin/python examples/han_policy.py --seed 0 --episodes 60

The state: `aus_sim.graph_data.to_hetero_data` of the env's "dict" observation (rebuilt
with `state_from_observation`): the four node types with their node features and the
meta-path edge sets E_k, on which one `HANConv` (HAN: per-meta-path attention, then
semantic attention; 2 heads, 32 channels) runs as it is, plus a linear skip of the node
features. The actions: the env's candidate actions (`actions="candidates"`, K best feasible
pairs, 0 the no-op). Each candidate's logit comes from an MLP over its features (its
one-step preview and its ends' node features), its two ends' embeddings and the mean
embedding; the no-op's from the mean embedding and the time.

Training [a choice of this example, not the project's method]: imitation of the registry's
Greedy (`make_policy("greedy")`) by DAgger. The first round follows Greedy, every later one
the policy being trained; every state visited with a decision to make (a candidate exists)
is labelled with Greedy's action as a candidate index, the rounds' states are aggregated,
and the network is trained by cross-entropy over the masked candidates after each round.
`--episodes` is the number of training episodes, `--rounds` the DAgger rounds they are
split into. It prints each round's loss, agreement with Greedy and the mean R of the
round's own episodes, then evaluates the deterministic policy (argmax), RN and Greedy on
the fixed evaluation episodes (`common.py`).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F
from common import add_common_arguments, evaluate_and_report
from torch import nn
from torch_geometric.data import Batch
from torch_geometric.nn import HANConv

from aus_policy.registry import make_policy
from aus_sim.env import EPISODE_INFO_KEY, N_CANDIDATE_FEATURES, SwarmRecoveryEnv, state_from_observation
from aus_sim.graph_data import METAPATH_EDGE_TYPES, NODE_TYPES, metapath_metadata, to_hetero_data
from aus_sim.observation import N_FEATURES


class HANPolicy(nn.Module):
    """Logits over the no-op and the K candidates of a batch of states (module docstring)."""

    def __init__(self, hidden: int = 32, heads: int = 2):
        super().__init__()
        self.conv = HANConv(N_FEATURES, hidden, metadata=metapath_metadata(), heads=heads)
        self.skip = nn.Linear(N_FEATURES, hidden)
        self.score = nn.Sequential(nn.Linear(N_CANDIDATE_FEATURES + 3 * hidden, 64), nn.ReLU(), nn.Linear(64, 1))
        self.noop = nn.Sequential(nn.Linear(hidden + 1, 32), nn.ReLU(), nn.Linear(32, 1))
        self.hidden = hidden

    def forward(self, graphs: Batch, pairs: torch.Tensor, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """graphs: a batch of B `to_hetero_data` graphs; pairs (B, K, 2) global node ids (-1:
        empty slot), features (B, K, C), mask (B, 1 + K) bool."""
        n_graphs = pairs.shape[0]
        n_nodes = sum(graphs[t].num_nodes for t in NODE_TYPES) // n_graphs
        z = self.conv(graphs.x_dict, {r: graphs.edge_index_dict[r] for r in METAPATH_EDGE_TYPES})
        h = torch.zeros(n_graphs * n_nodes, self.hidden)
        for t in NODE_TYPES:
            h[graphs[t].node_id + graphs[t].batch * n_nodes] = z[t] + self.skip(graphs[t].x)
        pooled = h.reshape(n_graphs, n_nodes, -1).mean(dim=1)
        rows = (pairs.clamp(min=0) + (torch.arange(n_graphs) * n_nodes)[:, None, None]).reshape(n_graphs, -1)
        ends = h[rows].reshape(n_graphs, pairs.shape[1], -1)
        k = pairs.shape[1]
        candidates = self.score(torch.cat([features, ends, pooled[:, None].expand(-1, k, -1)], dim=-1)).squeeze(-1)
        noop = self.noop(torch.cat([pooled, graphs.time[:, None]], dim=1))
        return torch.cat([noop, candidates], dim=1).masked_fill(~mask, float("-inf"))


def sample(env: SwarmRecoveryEnv, obs: dict) -> tuple:
    """The network's input for one state: its graph, candidate pairs, features and mask."""
    graph = to_hetero_data(state_from_observation(env.topology, obs), env.horizon)
    return (
        graph,
        torch.from_numpy(obs["candidate_pairs"]),
        torch.from_numpy(obs["candidate_features"]),
        torch.from_numpy(env.action_masks()),
    )


def logits_of(policy: HANPolicy, samples: list[tuple]) -> torch.Tensor:
    graphs, pairs, features, masks = zip(*samples)
    return policy(Batch.from_data_list(list(graphs)), torch.stack(pairs), torch.stack(features), torch.stack(masks))


def greedy_label(env: SwarmRecoveryEnv, greedy) -> int:
    """Greedy's action in this state as a candidate index (0: its no-op)."""
    action = greedy.act(env.episode.state)
    if action is None:
        return 0
    cand = env.candidates()
    hit = np.flatnonzero((cand.pv == action[0]) & (cand.pu == action[1]))
    if len(hit) == 0:
        raise RuntimeError(f"Greedy's action {action} is not among the {len(cand.pv)} candidates")
    return 1 + int(hit[0])


def collect(
    env: SwarmRecoveryEnv, policy: HANPolicy | None, greedy, episodes: int
) -> tuple[list[tuple], list[int], list[float]]:
    """`episodes` episodes acted by `policy` (None: by Greedy); the states with a decision
    to make, Greedy's labels, and each episode's R."""
    samples, labels, returns = [], [], []
    for _ in range(episodes):
        obs, _ = env.reset()
        done = False
        while not done:
            mask = env.action_masks()
            if mask[1:].any():
                samples.append(sample(env, obs))
                labels.append(greedy_label(env, greedy))
                if policy is None:
                    action = labels[-1]
                else:
                    with torch.no_grad():
                        action = int(logits_of(policy, samples[-1:]).argmax())
            else:
                action = 0
            obs, _, done, _, info = env.step(action)
        returns.append(info[EPISODE_INFO_KEY]["R"])
    return samples, labels, returns


def train(
    policy: HANPolicy, optimiser, samples: list[tuple], labels: list[int], epochs: int, batch: int, rng
) -> tuple[float, float]:
    """Cross-entropy epochs over the aggregated data; (last epoch's mean loss, its accuracy)."""
    target = torch.tensor(labels)
    for _ in range(epochs):
        losses, hits = [], 0
        order = rng.permutation(len(samples))
        for start in range(0, len(samples), batch):
            idx = order[start : start + batch]
            logits = logits_of(policy, [samples[i] for i in idx])
            loss = F.cross_entropy(logits, target[idx])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            losses.append(loss.item() * len(idx))
            hits += int((logits.argmax(1) == target[idx]).sum())
    return sum(losses) / len(samples), hits / len(samples)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    add_common_arguments(parser)
    parser.add_argument("--episodes", type=int, default=60, help="training episodes, over all DAgger rounds")
    parser.add_argument("--rounds", type=int, default=6, help="DAgger rounds (the first follows Greedy)")
    parser.add_argument("--epochs", type=int, default=2, help="passes over the aggregated states after each round")
    parser.add_argument("--batch", type=int, default=32, help="states per gradient step")
    args = parser.parse_args(argv)
    if not 1 <= args.rounds <= args.episodes:
        parser.error("--rounds must be between 1 and --episodes")
    started = time.perf_counter()
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    env = SwarmRecoveryEnv(actions="candidates", max_candidates=args.candidates)
    env.reset(seed=args.seed)
    policy = HANPolicy()
    optimiser = torch.optim.Adam(policy.parameters(), lr=1e-3)
    greedy = make_policy("greedy")
    samples, labels = [], []
    print(
        f"HANConv policy, imitation of Greedy: {args.episodes} episodes in {args.rounds} DAgger rounds, K = {args.candidates}, seed {args.seed}",
        flush=True,
    )
    for k, episodes in enumerate(np.diff(np.linspace(0, args.episodes, args.rounds + 1).round().astype(int))):
        new_samples, new_labels, returns = collect(env, None if k == 0 else policy, greedy, int(episodes))
        samples += new_samples
        labels += new_labels
        loss, accuracy = train(policy, optimiser, samples, labels, args.epochs, args.batch, rng)
        actor = "Greedy" if k == 0 else "the policy"
        print(
            f"round {k + 1}/{args.rounds}: {episodes} episodes by {actor} (mean R {np.mean(returns):.3f}), {len(samples)} states, loss {loss:.3f}, agreement with Greedy {accuracy:.1%}",
            flush=True,
        )

    def choose(env, obs):
        if not env.action_masks()[1:].any():
            return 0
        with torch.no_grad():
            return int(logits_of(policy, [sample(env, obs)]).argmax())

    policy.eval()
    evaluate_and_report(
        "han-dagger", SwarmRecoveryEnv(actions="candidates", max_candidates=args.candidates), choose, args, started
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
