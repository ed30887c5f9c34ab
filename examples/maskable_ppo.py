"""MaskablePPO (sb3-contrib) on SwarmRecoveryEnv, as the libraries take it: no wrapper of ours.

    .venv/bin/pip install -r requirements-examples.txt
    .venv/bin/python examples/maskable_ppo.py --seed 0 --steps 30000

The env: candidate actions (`actions="candidates"`: the K best feasible pairs by Greedy's
key, index 0 the no-op, a 1 + K mask) and the "dict" observation, on 185-node training
topologies, every attack mode and damage ratio. SB3's own `make_vec_env` builds the vector
env (DummyVecEnv, its Monitor: `info["episode"]` is SB3's, the env's summary is in
`info["aus"]`), sb3-contrib reads the masks through `action_masks()`.

The policy: `MultiInputPolicy` with a small graph features extractor (`GraphExtractor`):
two rounds of mean message passing over the live links (in both directions) from the node
features, then each candidate's embedding from its features and its two ends' node
embeddings, concatenated with the mean node embedding and the time. SB3's actor and critic
heads (one hidden layer of 64 each) read that. Hyper-parameters are SB3's defaults but
n_steps = 256 per env (2 envs), batch 128, 4 epochs, entropy 0.01.

It prints each rollout's mean R of the finished training episodes, then evaluates the
deterministic policy, RN and Greedy on the fixed evaluation episodes (`common.py`).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from common import add_common_arguments, evaluate_and_report
from gymnasium import spaces
from sb3_contrib import MaskablePPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from aus_sim.env import EPISODE_INFO_KEY, SwarmRecoveryEnv

N_ENVS = 2


class GraphExtractor(BaseFeaturesExtractor):
    """Node embeddings by mean message passing over the live links, candidate embeddings from
    them (module docstring). Output: K * per_candidate + hidden + 1 features."""

    def __init__(self, observation_space: spaces.Dict, hidden: int = 32, per_candidate: int = 8, rounds: int = 2):
        n_candidates, n_candidate_features = observation_space["candidate_features"].shape
        super().__init__(observation_space, n_candidates * per_candidate + hidden + 1)
        n_features = observation_space["node_features"].shape[1]
        self.horizon = float(observation_space["t"].high[0])
        self.embed = nn.Linear(n_features, hidden)
        self.rounds = nn.ModuleList(nn.Linear(2 * hidden, hidden) for _ in range(rounds))
        self.candidate = nn.Sequential(
            nn.Linear(n_candidate_features + 2 * hidden, 32), nn.ReLU(), nn.Linear(32, per_candidate), nn.ReLU()
        )

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        x = obs["node_features"]
        batch, n_nodes, _ = x.shape
        h = torch.relu(self.embed(x)).reshape(batch * n_nodes, -1)
        offset = (torch.arange(batch, device=x.device) * n_nodes)[:, None]
        live = obs["edge_live"].reshape(-1, 1)  # SB3 hands every key over as float
        src = (obs["edges"][..., 0].long() + offset).reshape(-1)
        dst = (obs["edges"][..., 1].long() + offset).reshape(-1)
        ends, peers = torch.cat([src, dst]), torch.cat([dst, src])
        weight = torch.cat([live, live])
        degree = torch.zeros(batch * n_nodes, 1, device=x.device).index_add_(0, ends, weight).clamp(min=1.0)
        for layer in self.rounds:
            mean = torch.zeros_like(h).index_add_(0, ends, h[peers] * weight) / degree
            h = torch.relu(layer(torch.cat([h, mean], dim=1)))
        pairs = obs["candidate_pairs"].long()
        filled = (pairs[..., 0] >= 0).unsqueeze(-1)
        ends_of = (pairs.clamp(min=0) + offset[:, :, None]).reshape(batch, -1)  # (batch, 2K) rows of h
        h_pairs = h[ends_of].reshape(batch, pairs.shape[1], -1)
        c = self.candidate(torch.cat([obs["candidate_features"], h_pairs], dim=-1)) * filled
        pooled = h.reshape(batch, n_nodes, -1).mean(dim=1)
        return torch.cat([c.flatten(1), pooled, obs["t"] / self.horizon], dim=1)


class ProgressR(BaseCallback):
    """Prints each rollout's mean R of the training episodes that finished in it."""

    def __init__(self, total: int):
        super().__init__()
        self.total, self.finished = total, []

    def _on_step(self) -> bool:
        self.finished += [info[EPISODE_INFO_KEY]["R"] for info in self.locals["infos"] if EPISODE_INFO_KEY in info]
        return True

    def _on_rollout_end(self) -> None:
        mean = f"{np.mean(self.finished):.3f}" if self.finished else "-"
        print(
            f"step {self.num_timesteps:>7,}/{self.total:,}: training episodes {len(self.finished):>3}, mean R {mean}",
            flush=True,
        )
        self.finished = []


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    add_common_arguments(parser)
    parser.add_argument("--steps", type=int, default=30_000, help="environment steps of training (all envs together)")
    parser.add_argument("--n-steps", type=int, default=256, help="PPO rollout length per env")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    torch.set_num_threads(1)
    env_kwargs = {"actions": "candidates", "max_candidates": args.candidates}
    venv = make_vec_env(SwarmRecoveryEnv, n_envs=N_ENVS, seed=args.seed, env_kwargs=env_kwargs)
    model = MaskablePPO(
        "MultiInputPolicy",
        venv,
        n_steps=args.n_steps,
        batch_size=min(128, args.n_steps * N_ENVS),
        n_epochs=4,
        ent_coef=0.01,
        seed=args.seed,
        policy_kwargs={"features_extractor_class": GraphExtractor, "net_arch": {"pi": [64], "vf": [64]}},
    )
    model.set_logger(Logger(None, []))  # progress is ProgressR's: no SB3 log folder left in /tmp
    print(f"MaskablePPO, {args.steps:,} steps, K = {args.candidates}, seed {args.seed}", flush=True)
    model.learn(args.steps, callback=ProgressR(args.steps))
    venv.close()

    def choose(env, obs):
        action, _ = model.predict(obs, action_masks=env.action_masks(), deterministic=True)
        return int(action)

    evaluate_and_report("maskable-ppo", SwarmRecoveryEnv(**env_kwargs), choose, args, started)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
