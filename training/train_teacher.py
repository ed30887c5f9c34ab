"""Train a PPO recovery agent: the MPGPD-RC teacher, or a PPO baseline / ablation (SPEC 3).

    python training/train_teacher.py --method teacher --episodes 400 --out runs/train/teacher

--method picks the agent (aus_policy.config.METHODS): teacher (MGE + relaxed meta-path
mask), wo-mpa (no meta-path mask), wo-mge (GCN encoder), cgppo (GCN + CARCI-guided mask),
egcn (attention GCN, no mask). Every iteration plays --envs training episodes in lockstep
(topologies from the training seeds, scenario and damage uniform), then one PPO update.
With --warm-start-episodes N the agent first imitates --warm-start-policy (Greedy by
default) on N training episodes (behaviour cloning of the actions, the critic fitted to
their returns), then PPO takes over. Every --validate-every iterations the agent's most likely actions are scored on fixed
held-out training-range topologies (one per scenario x damage cell): the best is kept.

Writes to --out: best.ckpt and last.ckpt (aus-eval --policies learned:PATH), progress.csv
(one row per iteration: losses, approx KL, clip fraction, explained variance, mean R,
steps/s, validation R), episodes.csv (R of every training episode: the learning curve),
tb/ (TensorBoard), and with --bags the rollouts as MCAP bags under bags/. Ctrl-C or
SIGTERM: the step in progress finishes, the same files are written, exit status 130.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from cli import (
    MIN_NODES,
    CsvLog,
    GracefulStop,
    check_no_bags,
    create_output,
    die,
    items,
    kept_checkpoint,
    parse_args,
    read_bags,
    require_at_least,
    require_bags,
    require_checkpoint,
    require_positive,
    run_script,
    start_run,
    validated,
)
from torch.utils.tensorboard import SummaryWriter

from aus_policy.agent import Agent, load_agent, parameter_count, save_agent
from aus_policy.checkpoint import CheckpointError
from aus_policy.config import METHODS
from aus_policy.evaluate import time_left
from aus_policy.learned_policy import LearnedPolicy
from aus_policy.ppo import (
    PPOConfig,
    bag_demonstrations,
    behaviour_cloning,
    collect,
    demonstrations,
    mean_resilience,
    ppo_update,
    sample_specs,
    validation_specs,
)  # fmt: skip
from aus_policy.registry import POLICY_NAMES, make_policy
from aus_sim.outputs import write_atomically

PPO_METHODS = ("teacher", "wo-mpa", "wo-mge", "cgppo", "egcn")
STOP_STEP = "step (a PPO iteration, or a warm-start epoch)"  # what Ctrl-C lets finish


@dataclass
class Args:
    method: str = field(default="teacher", metadata={"help": f"agent to train: {', '.join(PPO_METHODS)}"})
    seed: int = field(default=1, metadata={"help": "seeds torch, the episode draws and the action samples"})
    nodes: int = field(default=185, metadata={"help": "swarm size of the training topologies"})
    episodes: int = field(default=400, metadata={"help": "training episodes in total"})
    envs: int = field(default=8, metadata={"help": "episodes per iteration, played in lockstep"})
    learning_rate: float = field(default=3e-4, metadata={"help": "Adam step size, linearly annealed to 0"})
    dim: int = field(default=128, metadata={"help": "embedding dimension (the paper's: 128)"})
    update_epochs: int = field(default=4, metadata={"help": "PPO epochs per iteration"})
    minibatch_states: int = field(default=50, metadata={"help": "states per gradient step"})
    entropy_coef: float = field(default=0.01, metadata={"help": "entropy bonus weight"})
    reconstruction_coef: float = field(
        default=0.0,
        metadata={"help": "weight of MGE's contrastive reconstruction loss, added to every update (0: off)"},
    )
    damages: str = field(
        default="0.25,0.5,0.75", metadata={"help": "comma-separated attack fractions the training episodes draw from"}
    )
    init: str = field(
        default="",
        metadata={
            "help": "start from this checkpoint of the same --method (fine-tuning; --dim is then the checkpoint's)"
        },
    )
    warm_start_episodes: int = field(
        default=0, metadata={"help": "behaviour-cloning episodes before PPO (0: PPO from scratch)"}
    )
    warm_start_epochs: int = field(default=8, metadata={"help": "behaviour-cloning passes over those episodes"})
    warm_start_lr: float = field(default=3e-3, metadata={"help": "Adam step size of the behaviour cloning"})
    warm_start_policy: str = field(
        default="greedy",
        metadata={
            "help": "the policy imitated (an aus-eval policy name; ga: the planner's choices, planned per episode given its attack)"
        },
    )
    warm_start_bags: str = field(
        default="",
        metadata={
            "help": "imitate the episodes of these bags instead (record_demos.py, or recorded live with aus-record)"
        },
    )
    validate_every: int = field(default=5, metadata={"help": "iterations between validations (0: only at the end)"})
    validation_seeds: int = field(
        default=1, metadata={"help": "held-out topologies per scenario x damage cell (0: no validation, best = last)"}
    )
    bags: bool = field(
        default=False, metadata={"help": "write every rollout as an MCAP bag with the teacher's distribution"}
    )
    threads: int = field(default=2, metadata={"help": "torch CPU threads"})
    out: str = field(default="runs/train/teacher", metadata={"help": "output directory"})

    def __post_init__(self):
        if self.method not in PPO_METHODS:
            raise ValueError(f"--method must be one of {', '.join(PPO_METHODS)}, got {self.method!r}")
        require_at_least(self, 1, "nodes", "episodes", "envs", "dim", "update_epochs", "minibatch_states", "threads")
        require_at_least(self, MIN_NODES, "nodes", why=" (the generator needs every type)")
        if self.reconstruction_coef < 0:
            raise ValueError(f"--reconstruction-coef must be non-negative, got {self.reconstruction_coef}")
        require_at_least(self, 0, "validate_every", "validation_seeds", "warm_start_episodes", "warm_start_epochs")
        require_positive(self, "learning_rate", "warm_start_lr")
        if not self.damage_fractions or not all(0 < d < 1 for d in self.damage_fractions):
            raise ValueError(f"--damages must be comma-separated fractions in (0, 1), got {self.damages!r}")
        if self.warm_start_policy not in POLICY_NAMES:
            raise ValueError(
                f"--warm-start-policy must be one of {', '.join(POLICY_NAMES)}, got {self.warm_start_policy!r}"
            )
        if self.warm_start_bags:
            require_bags(
                self.warm_start_bags, "--warm-start-bags", " (record some with training/record_demos.py or aus-record)"
            )
        if self.init:
            require_checkpoint(self.init, "--init", self.method)

    @property
    def damage_fractions(self) -> tuple[float, ...]:
        try:
            return tuple(float(d) for d in items(self.damages, "--damages"))
        except ValueError:  # not numbers, or an empty item
            return ()


def main(argv=None) -> None:
    args = parse_args(Args, __doc__.split("\n\n")[0], argv, epilog=GracefulStop.help(STOP_STEP))
    rng, generator = start_run(args.seed, args.threads)
    if args.bags:
        check_no_bags(Path(args.out) / "bags")

    if args.init:
        try:
            agent, _ = load_agent(args.init, args.method)
        except CheckpointError as error:
            die(str(error))
        config = agent.config
    else:
        config = replace(METHODS[args.method], dim=args.dim)
        agent = Agent(config)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    ppo = PPOConfig(update_epochs=args.update_epochs, minibatch_states=args.minibatch_states, entropy_coef=args.entropy_coef,
                    reconstruction_coef=args.reconstruction_coef)  # fmt: skip
    validation = validation_specs(args.nodes, args.validation_seeds)
    iterations = -(-args.episodes // args.envs)
    if args.warm_start_bags:  # read before the output folder exists: unreadable bags leave nothing behind
        demos = read_bags(bag_demonstrations, args.warm_start_bags, agent)
        if not demos:
            die(f"--warm-start-bags {args.warm_start_bags}: no usable episode")
    out = create_output(args.out)
    write_atomically(
        out / "config.json", json.dumps({"args": asdict(args), "agent": config.as_dict(), "ppo": asdict(ppo)}, indent=2)
    )
    writer = SummaryWriter(str(out / "tb"))
    progress = CsvLog(out / "progress.csv", ["iteration", "episodes", "env_steps", "wall_s", "steps_per_s", "mean_R", "mean_R_auc", "policy_loss",
                                             "value_loss", "entropy", "approx_kl", "clip_fraction", "explained_variance", "validation_R"])  # fmt: skip
    episodes_csv = CsvLog(out / "episodes.csv", ["episode", "scenario", "damage", "seed", "R", "R_auc"])
    print(
        f"{args.method}: {parameter_count(agent).total:,} parameters, {iterations} iterations x {args.envs} episodes -> {out}"
    )

    best_R, episodes, env_steps, started, completed, cloned = -1.0, 0, 0, time.monotonic(), 0, 0
    with GracefulStop(STOP_STEP) as stop:
        if args.warm_start_episodes and not args.warm_start_bags:
            demos = demonstrations(
                make_policy(args.warm_start_policy, seed=args.seed),
                sample_specs(rng, args.warm_start_episodes, args.nodes, damages=args.damage_fractions),
                agent,
            )
        if args.warm_start_bags or args.warm_start_episodes:
            source = args.warm_start_bags or args.warm_start_policy
            cloning = torch.optim.Adam(agent.parameters(), lr=args.warm_start_lr)

            def report_pass(epoch: int, stats: dict) -> bool:
                nonlocal cloned
                cloned = epoch
                print(f"warm start: epoch {epoch}/{args.warm_start_epochs}  loss {stats['loss']:.4f}  accuracy {stats['accuracy']:.2f}  "
                      f"{time.monotonic() - started:.0f} s", flush=True)  # fmt: skip
                return stop.requested

            stats = behaviour_cloning(agent, cloning, demos, args.warm_start_epochs, ppo, rng, on_epoch=report_pass)
            print(f"warm start: imitated {source} on {len(demos)} episodes (mean R {np.mean([d.R for d in demos]):.4f}), "
                  f"accuracy {stats['accuracy']:.2f}, {time.monotonic() - started:.0f} s", flush=True)  # fmt: skip
        if (
            validation and (args.init or args.warm_start_bags or args.warm_start_episodes) and not stop.requested
        ):  # PPO must beat where it starts
            best_R = mean_resilience(LearnedPolicy(agent, args.method), validation)
            save_agent(
                out / "best.ckpt", agent, args.method, {"episodes": 0, "validation_R": best_R, "seed": args.seed}
            )
            print(f"start: validation R {best_R:.4f}", flush=True)
        ppo_started = time.monotonic()
        for iteration in range(1, iterations + 1):
            if stop.requested:
                break
            for group in optimizer.param_groups:  # linear annealing, as CleanRL
                group["lr"] = args.learning_rate * (1 - (iteration - 1) / iterations)
            specs = sample_specs(
                rng, min(args.envs, args.episodes - episodes), args.nodes, damages=args.damage_fractions
            )
            collect_start = time.monotonic()
            trajectories = collect(
                agent, specs, generator, record=args.bags, first_episode_id=episodes, policy_name=args.method
            )
            collect_s = time.monotonic() - collect_start
            stats = ppo_update(agent, optimizer, trajectories, ppo, rng)
            for k, traj in enumerate(trajectories):
                episodes_csv.write(
                    [
                        episodes + k,
                        traj.spec.scenario,
                        traj.spec.damage,
                        traj.spec.seed,
                        f"{traj.R:.5f}",
                        f"{traj.R_auc:.5f}",
                    ]
                )
                if traj.log is not None:
                    traj.log.write_into(out / "bags")
            episodes += len(trajectories)
            steps = sum(len(t.actions) for t in trajectories)
            env_steps += steps
            validation_R = ""
            if validation and (
                iteration == iterations or (args.validate_every and iteration % args.validate_every == 0)
            ):
                validation_R = mean_resilience(LearnedPolicy(agent, args.method), validation)
                if validation_R > best_R:
                    best_R = validation_R
                    save_agent(
                        out / "best.ckpt",
                        agent,
                        args.method,
                        {"episodes": episodes, "validation_R": validation_R, "seed": args.seed},
                    )
            mean_R = float(np.mean([t.R for t in trajectories]))
            row = {
                "mean_R": mean_R,
                "mean_R_auc": float(np.mean([t.R_auc for t in trajectories])),
                **stats,
                "steps_per_s": steps / collect_s,
            }
            for key, value in row.items():
                writer.add_scalar(f"train/{key}", value, episodes)
            if validation_R != "":
                writer.add_scalar("validation/R", validation_R, episodes)
            wall = time.monotonic() - started
            progress.write([iteration, episodes, env_steps, f"{wall:.1f}", f"{row['steps_per_s']:.1f}", f"{mean_R:.4f}", f"{row['mean_R_auc']:.4f}"]
                           + [f"{stats[k]:.5f}" for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "explained_variance")]
                           + [validation_R if validation_R == "" else f"{validation_R:.4f}"])  # fmt: skip
            print(f"iter {iteration}/{iterations}  episodes {episodes}  R {mean_R:.3f}  kl {stats['approx_kl']:.4f}  "
                  f"clip {stats['clip_fraction']:.2f}  ev {stats['explained_variance']:.2f}  {row['steps_per_s']:.0f} steps/s  "
                  f"{wall:.0f} s  {time_left(ppo_started, iteration, iterations)}" + (f"  validation R {validation_R:.4f} (best {best_R:.4f})" if validation_R != "" else ""), flush=True)  # fmt: skip
            completed = iteration
        for name in ("last.ckpt",) if validated(best_R) else ("last.ckpt", "best.ckpt"):
            save_agent(out / name, agent, args.method, {"episodes": episodes, "seed": args.seed})
        writer.close()
        progress.close()
        episodes_csv.close()
        verdict = "done"
        if stop.requested:
            verdict = (
                f"interrupted after iteration {completed}/{iterations}"
                if completed or not cloned
                else f"interrupted after warm-start epoch {cloned}/{args.warm_start_epochs}"
            )
        print(
            f"{verdict} in {time.monotonic() - started:.0f} s: {out / 'best.ckpt'} ({kept_checkpoint(best_R)}), {out / 'last.ckpt'}, "
            f"{out / 'progress.csv'}, {out / 'episodes.csv'}, {out / 'tb'}" + (f", {out / 'bags'}" if args.bags else "")
        )
    stop.exit_if_requested()


if __name__ == "__main__":
    run_script(main)
