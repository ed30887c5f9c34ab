"""Pre-train a PPO agent's MGE encoder on recorded graphs with the contrastive reconstruction loss (SPEC 3).

    python training/pretrain_mge.py --bags runs/live --out runs/pretrain
    python training/train_teacher.py --init runs/pretrain/encoder.ckpt --out runs/teacher-pretrained

Any bags serve: live recordings (aus-record), record_demos.py's, a student run's teacher
bags; no action, teacher distribution or complete episode is needed, every recorded graph
is one sample. The encoder learns sigmoid(z_v . z_u) -> 1 on each meta-path's pairs E_k
and -> 0 on random non-pairs (AdamW, the paper's lr 1e-3 and batches of 64 graphs). A
tenth of the episodes is held out: every epoch reports the loss and the link-prediction
AUC there (the chance that a pair of E_k scores above a random non-pair; 0.5 is chance),
epoch 0 being the untrained encoder.

Writes to --out: encoder.ckpt (a whole agent of --method: the pre-trained encoder of the
epoch with the lowest held-out loss and freshly initialised heads, which `train_teacher.py
--init` starts from, with or without a behaviour-cloning warm start), progress.csv, tb/.
Ctrl-C or SIGTERM: the epoch in progress finishes, exit status 130.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch
from cli import (
    GracefulStop,
    KeepBest,
    RunLog,
    create_output,
    die,
    parse_args,
    read_bags,
    require_at_least,
    require_bags,
    require_positive,
    run_script,
    start_run,
)

from aus_policy.agent import Agent, parameter_count, save_agent
from aus_policy.batching import collate
from aus_policy.config import METHODS
from aus_policy.evaluate import time_left
from aus_policy.mge import contrastive_reconstruction_loss, reconstruction_auc
from aus_policy.training_data import bag_observations
from aus_sim.outputs import write_atomically

MGE_METHODS = ("teacher", "wo-mask")  # the PPO agents with meta-path channels (what train_teacher.py --init takes)
HOLD_OUT_EVERY = 10  # every 10th episode is held out
STOP_STEP = "epoch"  # what Ctrl-C lets finish


@dataclass
class Args:
    bags: str = field(default="", metadata={"help": "the recorded episodes (a bag, an .mcap file or a folder of bags)"})
    method: str = field(
        default="teacher", metadata={"help": f"the agent whose encoder is trained: {', '.join(MGE_METHODS)}"}
    )
    epochs: int = field(
        default=10,
        metadata={"help": "passes over the training graphs (on 96 GA episodes the held-out loss is flat from epoch 8)"},
    )
    batch_graphs: int = field(default=64, metadata={"help": "graphs per gradient step (the paper's batch: 64)"})
    learning_rate: float = field(default=1e-3, metadata={"help": "AdamW step size (the paper's: 1e-3)"})
    seed: int = field(default=1, metadata={"help": "seeds the initialisation, the batches and the negative pairs"})
    threads: int = field(
        default=2,
        metadata={
            "help": "torch CPU threads (1: a rerun is bit-identical; with 2 the held-out loss differs in the fifth decimal)"
        },
    )
    out: str = field(default="runs/pretrain", metadata={"help": "output directory"})

    def __post_init__(self):
        if self.method not in MGE_METHODS:
            raise ValueError(
                f"--method must be one of {', '.join(MGE_METHODS)} (a PPO agent with the MGE encoder), got {self.method!r}"
            )
        require_at_least(self, 1, "epochs", "batch_graphs", "threads")
        require_positive(self, "learning_rate")
        if not self.bags:
            raise ValueError("--bags is required: the recorded episodes to pre-train on")
        require_bags(self.bags, "--bags", " (record some with aus-record or training/record_demos.py)")


def held_out_metrics(agent: Agent, graphs: list, batch_graphs: int, seed: int) -> tuple[float, float]:
    """(mean reconstruction loss, link-prediction AUC) on `graphs`, with the same negative pairs every time."""
    agent.eval()
    generator, losses, aucs = torch.Generator().manual_seed(seed), [], []
    with torch.no_grad():
        for start in range(0, len(graphs), batch_graphs):
            batch = collate(graphs[start : start + batch_graphs])
            per_path = agent.embed(batch).per_path
            losses.append(float(contrastive_reconstruction_loss(per_path, batch.edge_sets, generator)))
            aucs.append(reconstruction_auc(per_path, batch.edge_sets, generator))
    return float(np.mean(losses)), float(np.nanmean(aucs))


def main(argv=None) -> Path:
    args = parse_args(Args, __doc__.split("\n\n")[0], argv, epilog=GracefulStop.help(STOP_STEP))
    rng, generator = start_run(args.seed, args.threads)
    agent = Agent(METHODS[args.method])
    started = time.monotonic()
    episodes = read_bags(bag_observations, args.bags, agent)
    if len(episodes) < 2:
        die(f"--bags {args.bags}: {len(episodes)} readable episodes (need at least 2: one is held out)")
    out = create_output(args.out)
    held_out = [obs for k, episode in enumerate(episodes) if k % HOLD_OUT_EVERY == 0 for obs in episode]
    train = [obs for k, episode in enumerate(episodes) if k % HOLD_OUT_EVERY != 0 for obs in episode]
    print(f"{args.method} encoder: {parameter_count(agent).by_part['encoder']:,} parameters; {len(train)} training graphs, "
          f"{len(held_out)} held out ({len(episodes)} episodes from {args.bags}); {time.monotonic() - started:.0f} s")  # fmt: skip

    optimizer = torch.optim.AdamW(agent.encoder.parameters(), lr=args.learning_rate)
    write_atomically(out / "config.json", json.dumps({"args": asdict(args), "agent": agent.config.as_dict()}, indent=2))
    progress = RunLog(out / "progress.csv", ["epoch", "wall_s", "train_loss", "held_out_loss", "held_out_auc"], out / "tb",
                      "pretrain", step="epoch", counters=("wall_s",))  # fmt: skip
    best = KeepBest(out / "encoder.ckpt", what="held-out loss", minimise=True)
    train_loss = float("nan")
    with GracefulStop(STOP_STEP) as stop:
        loop_started = time.monotonic()
        for epoch in range(args.epochs + 1):  # epoch 0: the untrained encoder
            if epoch > 0:
                agent.train()
                losses = []
                order = rng.permutation(len(train))
                for start in range(0, len(order), args.batch_graphs):
                    batch = collate([train[i] for i in order[start : start + args.batch_graphs]])
                    loss = contrastive_reconstruction_loss(agent.embed(batch).per_path, batch.edge_sets, generator)
                    optimizer.zero_grad()
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(agent.encoder.parameters(), 1.0)
                    optimizer.step()
                    losses.append(loss.item())
                train_loss = float(np.mean(losses))
            held_loss, auc = held_out_metrics(agent, held_out, args.batch_graphs, args.seed)
            pretrained = {
                "epoch": epoch,
                "held_out_loss": held_loss,
                "held_out_auc": auc,
                "bags": args.bags,
                "seed": args.seed,
            }
            save = partial(save_agent, agent=agent, kind=args.method, extra={"pretrained": pretrained})
            best.offer(held_loss, save, epoch=epoch, auc=auc)
            wall = time.monotonic() - started
            trained = f"train loss {train_loss:.4f}" if epoch else "untrained"
            progress.log(dict(epoch=epoch, wall_s=wall, train_loss=train_loss, held_out_loss=held_loss, held_out_auc=auc),
                         f"epoch {epoch}/{args.epochs}  {trained}  held-out loss {held_loss:.4f}  AUC {auc:.4f}  {wall:.0f} s  "
                         f"{time_left(loop_started, epoch + 1, args.epochs + 1)}")  # fmt: skip
            completed = epoch
            if stop.requested:
                break
        progress.close()
        verdict = f"interrupted after epoch {completed}/{args.epochs}" if stop.requested else "done"
        print(f"{verdict} in {time.monotonic() - started:.0f} s: {out / 'encoder.ckpt'} (epoch {best.info['epoch']}: {best.describe()}, AUC {best.info['auc']:.4f}), "
              f"{out / 'progress.csv'}, {out / 'tb'}")  # fmt: skip
    stop.exit_if_requested()
    return out / "encoder.ckpt"


if __name__ == "__main__":
    run_script(main)
