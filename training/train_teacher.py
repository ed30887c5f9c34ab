"""Train a PPO recovery agent: the MPGPD-RC teacher, or a PPO baseline / ablation (SPEC 3).

    python training/train_teacher.py --method teacher --episodes 400 --out runs/train/teacher

--method picks the agent (aus_policy.config.METHODS): teacher (MGE + relaxed meta-path
mask), wo-mask (no meta-path mask), wo-mge (GCN encoder), cgppo (GCN + CARCI-guided mask),
egcn (attention GCN, no mask). Every iteration plays --envs training episodes in lockstep
(topologies from the training seeds, scenario and damage uniform), then one PPO update.
With --warm-start-episodes N the agent first imitates --warm-start-policy (Greedy by
default) on N training episodes (behaviour cloning of the actions, the critic fitted to
their returns), then PPO takes over. Every --validate-every iterations the agent's most likely actions are scored on fixed
held-out training-range topologies (one per scenario x damage cell): the best is kept.
With --workers N each iteration's episodes are played by N worker processes, or Ray tasks
with --backend ray (aus_policy.collection: the same episodes on either backend; with one
worker, in this process as before); --compile compiles the encoder of the workers and of the
learner (torch.compile: about 1.5 x the rollouts' steps/s, `make bench`'s bench-collect, and
1.5 x faster PPO updates).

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
from functools import partial
from pathlib import Path

import numpy as np
import torch
from cli import (
    MIN_NODES,
    GracefulStop,
    KeepBest,
    RunLog,
    address_field,
    backend_field,
    check_engine,
    check_no_bags,
    create_output,
    die,
    items,
    parse_args,
    read_bags,
    require_at_least,
    require_bags,
    require_checkpoint,
    require_positive,
    run_script,
    start_run,
)

from aus_policy.agent import Agent, load_agent, parameter_count, save_agent
from aus_policy.checkpoint import CheckpointError
from aus_policy.collection import Collector, compile_encoder
from aus_policy.config import METHODS
from aus_policy.evaluate import time_left
from aus_policy.learned_policy import LearnedPolicy
from aus_policy.ppo import PPOConfig, behaviour_cloning, ppo_update
from aus_policy.registry import POLICY_NAMES, make_policy
from aus_policy.training_data import (
    VALIDATION_COLUMNS,
    bag_demonstrations,
    demonstrations,
    sample_specs,
    validation_row,
    validation_specs,
)
from aus_sim.outputs import write_atomically

PPO_METHODS = ("teacher", "wo-mask", "wo-mge", "cgppo", "egcn")
STOP_STEP = "step (a PPO iteration, or a warm-start epoch)"  # what Ctrl-C lets finish
PPO_STATS = (
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "clip_fraction",
    "explained_variance",
)  # logged per iteration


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
    snapshot_at: int = field(
        default=0,
        metadata={"help": "also keep the model after this many PPO episodes as snapshot.ckpt (0: none), e.g. a "
                          "student's teacher part-way through the run"},
    )  # fmt: skip
    threads: int = field(
        default=2, metadata={"help": "torch CPU threads of the learner (and of the rollouts with --workers 1)"}
    )
    workers: int = field(
        default=1,
        metadata={"help": "rollout workers, each playing its share of an iteration's --envs episodes in lockstep "
                          "with one torch thread (1: in this process); with --backend ray, the CPUs of its local instance"},
    )  # fmt: skip
    backend: str = backend_field()
    address: str = address_field()
    compile: bool = field(
        default=False,
        metadata={"help": "compile the encoder of the rollout workers and of the learner (torch.compile; needs a C++ "
                          "compiler): faster rollouts and PPO updates, logits within ~1e-5 of eager ones, so a sampled "
                          "action may rarely differ"},
    )  # fmt: skip
    out: str = field(
        default="runs/train/teacher",
        metadata={"help": "output directory (with --bags and a Ray cluster, one every node sees)"},
    )

    def __post_init__(self):
        if self.method not in PPO_METHODS:
            raise ValueError(f"--method must be one of {', '.join(PPO_METHODS)}, got {self.method!r}")
        require_at_least(
            self, 1, "nodes", "episodes", "envs", "dim", "update_epochs", "minibatch_states", "threads", "workers"
        )
        require_at_least(self, MIN_NODES, "nodes", why=" (the generator needs every type)")
        check_engine(self)
        if self.reconstruction_coef < 0:
            raise ValueError(f"--reconstruction-coef must be non-negative, got {self.reconstruction_coef}")
        require_at_least(
            self, 0, "validate_every", "validation_seeds", "warm_start_episodes", "warm_start_epochs", "snapshot_at"
        )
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
    if args.compile:
        compile_encoder(agent)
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
    progress = RunLog(out / "progress.csv", ["iteration", "episodes", "env_steps", "wall_s", "steps_per_s", "mean_R", "mean_R_auc", *PPO_STATS,
                                             *VALIDATION_COLUMNS], out / "tb", "train", step="episodes", counters=("iteration", "env_steps", "wall_s"))  # fmt: skip
    episodes_log = RunLog(out / "episodes.csv", ["episode", "scenario", "damage", "seed", "R", "R_auc"])
    best = KeepBest(out / "best.ckpt")
    print(
        f"{args.method}: {parameter_count(agent).total:,} parameters, {iterations} iterations x {args.envs} episodes -> {out}"
    )

    episodes, env_steps, started, completed, cloned = 0, 0, time.monotonic(), 0, 0

    def save(path: Path, validation_R: float | None = None) -> None:
        meta = {"episodes": episodes, "seed": args.seed} | (
            {} if validation_R is None else {"validation_R": validation_R}
        )
        save_agent(path, agent, args.method, meta)

    with (
        GracefulStop(STOP_STEP) as stop,
        Collector(args.workers, args.backend, args.address or None, args.compile) as rollouts,
    ):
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
            start = validation_row(LearnedPolicy(agent, args.method), validation)
            best.offer(start["validation_R"], partial(save, validation_R=start["validation_R"]))
            progress.log(dict(iteration=0, episodes=0, env_steps=0, wall_s=time.monotonic() - started, **start),
                         f"start: validation R {start['validation_R']:.4f}")  # fmt: skip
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
            trajectories = rollouts.collect(
                agent, specs, generator, bags=out / "bags" if args.bags else None, first_episode_id=episodes,
                policy_name=args.method,
            )  # fmt: skip
            collect_s = time.monotonic() - collect_start
            stats = ppo_update(agent, optimizer, trajectories, ppo, rng)
            for k, traj in enumerate(trajectories):
                spec = traj.spec
                episodes_log.log(dict(episode=episodes + k, scenario=spec.scenario, damage=spec.damage, seed=spec.seed,
                                      R=traj.R, R_auc=traj.R_auc))  # fmt: skip
            episodes += len(trajectories)
            if episodes - len(trajectories) < args.snapshot_at <= episodes:
                save(out / "snapshot.ckpt")
            steps = sum(len(t.actions) for t in trajectories)
            env_steps += steps
            validated = {}
            if validation and (
                iteration == iterations or (args.validate_every and iteration % args.validate_every == 0)
            ):
                validated = validation_row(LearnedPolicy(agent, args.method), validation)
                best.offer(validated["validation_R"], partial(save, validation_R=validated["validation_R"]))
            wall = time.monotonic() - started
            row = dict(iteration=iteration, episodes=episodes, env_steps=env_steps, wall_s=wall, steps_per_s=steps / collect_s,
                       mean_R=float(np.mean([t.R for t in trajectories])), mean_R_auc=float(np.mean([t.R_auc for t in trajectories])),
                       **{k: stats[k] for k in PPO_STATS}, **validated)  # fmt: skip
            progress.log(row, f"iter {iteration}/{iterations}  episodes {episodes}  R {row['mean_R']:.3f}  kl {stats['approx_kl']:.4f}  "
                              f"clip {stats['clip_fraction']:.2f}  ev {stats['explained_variance']:.2f}  {row['steps_per_s']:.0f} steps/s  "
                              f"{wall:.0f} s  {time_left(ppo_started, iteration, iterations)}" + (f"  validation R {validated['validation_R']:.4f} (best {best.score:.4f})" if validated else ""))  # fmt: skip
            completed = iteration
        for name in ("last.ckpt",) if best.kept else ("last.ckpt", "best.ckpt"):
            save(out / name)
        progress.close()
        episodes_log.close()
        verdict = "done"
        if stop.requested:
            verdict = (
                f"interrupted after iteration {completed}/{iterations}"
                if completed or not cloned
                else f"interrupted after warm-start epoch {cloned}/{args.warm_start_epochs}"
            )
        print(
            f"{verdict} in {time.monotonic() - started:.0f} s: {out / 'best.ckpt'} ({best.describe()}), {out / 'last.ckpt'}, "
            f"{out / 'progress.csv'}, {out / 'episodes.csv'}, {out / 'tb'}" + (f", {out / 'bags'}" if args.bags else "")
        )
    stop.exit_if_requested()


if __name__ == "__main__":
    run_script(main)
