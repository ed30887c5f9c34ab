"""Distil the MPGPD-RC student from a teacher's MCAP episodes (SPEC 3, Algorithm 1).

    python training/train_student.py --teacher runs/train/teacher/best.ckpt --out runs/train/student

Algorithm 1: the teacher fills an episode buffer with its rollouts, written as MCAP bags
(live encoding plus /aus/teacher: its distribution over the feasible pairs and its
meta-path embeddings) and read back from them; the student trains offline on the buffer
with lambda_KD KL(pi_T || pi_S) + lambda_PaC InfoNCE(c_S, c_T), AdamW with cosine
annealing; every --replace-every epochs the teacher plays fresh episodes (and, with
--teacher-updates, takes a PPO step on them) that replace 25 % of the buffer.
With --bags DIR the student distils from existing bags only (no teacher needed); bags
without /aus/teacher (e.g. `record_demos.py --policy greedy --budget auto`, at several sizes)
are behaviour cloning of their own action lists, every choice of every list, with the
--encoder's meta-path embeddings as PaC's teacher codes.

--method student (lambda_KD = 2 lambda_PaC), kd-only (lambda_PaC = 0) or pac-only
(lambda_KD = 0) sets the loss weights unless --lambda-kd / --lambda-pac are given.

Writes to --out: best.ckpt, last.ckpt, progress.csv (per epoch: loss, KL, InfoNCE, the
student's agreement with (one of) the teacher's most likely actions, validation R, wall time),
tb/ (TensorBoard) and bags/ (the teacher episodes it trained on). Ctrl-C or SIGTERM: the
epoch in progress finishes, the same files are written, exit status 130.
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
    check_no_bags,
    create_output,
    die,
    parse_args,
    read_bags,
    require_at_least,
    require_bags,
    require_checkpoint,
    require_positive,
    run_script,
    start_run,
    swarm_sizes,
)

from aus_policy.agent import Agent, load_agent, parameter_count, save_agent, with_noop, with_rerank
from aus_policy.checkpoint import CheckpointError
from aus_policy.collection import compile_encoder
from aus_policy.config import METHODS, NOOPS
from aus_policy.distill import KD_TARGETS, DistillConfig, EpisodeBuffer, TeacherCode, bag_episodes, distillation_loss
from aus_policy.evaluate import time_left
from aus_policy.learned_policy import LearnedPolicy
from aus_policy.ppo import ROLLOUT_BATCH, PPOConfig, collect, ppo_update
from aus_policy.training_data import VALIDATION_COLUMNS, sample_specs, validation_row, validation_specs
from aus_sim.budget import HELP as BUDGET_HELP
from aus_sim.budget import parse_budget
from aus_sim.outputs import write_atomically

LOSS_WEIGHTS = {"student": (1.0, 0.5), "kd-only": (1.0, 0.0), "pac-only": (0.0, 0.5)}
STUDENT_AGENTS = ("student", "student-joint", "student-factored")
STOP_STEP = "epoch (or batch of teacher rollouts)"  # what Ctrl-C lets finish


@dataclass
class Args:
    teacher: str = field(default="runs/train/teacher/best.ckpt", metadata={"help": "the teacher's checkpoint"})
    bags: str = field(
        default="", metadata={"help": "distil from these bags only (a bag, .mcap or folder); no teacher rollouts"}
    )
    method: str = field(default="student", metadata={"help": f"loss weights: {', '.join(LOSS_WEIGHTS)}"})
    agent: str = field(
        default="student",
        metadata={
            "help": "student network: student (a node scorer shortlists failed nodes, the pair head scores only their candidates), student-joint (scores every feasible pair) or student-factored (one failed node, then its candidates)"
        },
    )
    init: str = field(
        default="",
        metadata={
            "help": "start from this student checkpoint of the same --method (DAgger rounds; --agent is then the checkpoint's)"
        },
    )
    noop: str = field(
        default="",
        metadata={
            "help": "the student's no-op logit: context (an MLP of the context) or gate (p(no-op) = sigmoid(MLP of the context and the previews of the pairs it favours), decided before the pair; from --init: its other weights kept); default: --init's, else context"
        },
    )
    rerank: int = field(
        default=0,
        metadata={
            "help": "K >= 1: the student chooses among Greedy's top K pairs and the no-op only, scored by a joint pair head (from --init: its node scorer dropped); distil a rollout planner of the same K (its options), or clone a policy that acts among them (greedy2's demonstrations); 0: every feasible pair (default: --init's)"
        },
    )
    lambda_kd: float | None = field(default=None, metadata={"help": "KL weight (default: from --method)"})
    lambda_pac: float | None = field(default=None, metadata={"help": "InfoNCE weight (default: from --method)"})
    kd_target: str = field(
        default="distribution",
        metadata={
            "help": "the KD term: distribution (KL to the teacher's distribution) or support (-log of the student's mass on the actions the teacher gives any probability: for a planner uniform over its tied best actions)"
        },
    )
    seed: int = field(default=1, metadata={"help": "seeds torch, the episode draws and the batches"})
    nodes: int = field(default=185, metadata={"help": "swarm size of the teacher's episodes"})
    encoder: str = field(
        default="models/teacher.ckpt",
        metadata={
            "help": "with --bags: the agent whose meta-path embeddings are PaC's teacher codes in bags without /aus/teacher (behaviour cloning)"
        },
    )
    validation_nodes: str = field(
        default="", metadata={"help": "swarm sizes of the validation episodes, comma-separated (default: --nodes)"}
    )
    budget: str = field(default="1", metadata={"help": "validation episodes' action budget: " + BUDGET_HELP})
    buffer_episodes: int = field(default=64, metadata={"help": "episodes in the buffer"})
    epochs: int = field(default=30, metadata={"help": "passes over the buffer"})
    replace_every: int = field(
        default=3, metadata={"help": "K: epochs between replacing 25 %% of the buffer (0: never)"}
    )
    teacher_updates: bool = field(
        default=True, metadata={"help": "PPO-update the teacher on its fresh rollouts (Algorithm 1)"}
    )
    batch_episodes: int = field(
        default=4, metadata={"help": "episodes per gradient step (InfoNCE negatives: this minus 1)"}
    )
    learning_rate: float = field(default=3e-3, metadata={"help": "AdamW step size, cosine-annealed to 0"})
    validate_every: int = field(default=3, metadata={"help": "epochs between validations (0: only at the end)"})
    validation_seeds: int = field(
        default=1, metadata={"help": "held-out topologies per scenario x damage cell (0: no validation, best = last)"}
    )
    threads: int = field(default=2, metadata={"help": "torch CPU threads"})
    compile: bool = field(
        default=False,
        metadata={"help": "compile the encoders of the student and of the teacher (torch.compile; needs a C++ compiler): "
                          "about 1.5 x faster batches after a start-up of about 40 s, logits within ~1e-5 of eager ones"},
    )  # fmt: skip
    out: str = field(default="runs/train/student", metadata={"help": "output directory"})

    def __post_init__(self):
        if self.agent not in STUDENT_AGENTS:
            raise ValueError(f"--agent must be one of {', '.join(STUDENT_AGENTS)}, got {self.agent!r}")
        if self.kd_target not in KD_TARGETS:
            raise ValueError(f"--kd-target must be one of {', '.join(KD_TARGETS)}, got {self.kd_target!r}")
        if self.noop and self.noop not in NOOPS:
            raise ValueError(f"--noop must be one of {', '.join(NOOPS)}, got {self.noop!r}")
        if self.noop == "gate" and self.agent == "student-factored" and not self.init:
            raise ValueError(
                "--noop gate: a factored head chooses its node before any pair is listed, so it has no gate"
            )
        if self.method not in LOSS_WEIGHTS:
            raise ValueError(f"--method must be one of {', '.join(LOSS_WEIGHTS)}, got {self.method!r}")
        require_at_least(self, 1, "nodes", "buffer_episodes", "epochs", "batch_episodes", "threads")
        if self.batch_episodes < 2 and self.method != "kd-only":
            raise ValueError("--batch-episodes must be at least 2: InfoNCE needs negatives")
        require_at_least(self, 0, "replace_every", "validate_every", "validation_seeds", "rerank")
        if self.rerank and not self.bags:
            raise ValueError(
                "--rerank: a reranking student learns from bags (--bags: a rollout planner's, or a policy's demonstrations), not from the PPO teacher's distributions"
            )
        require_positive(self, "learning_rate")
        self.validation_sizes = (
            swarm_sizes(self.validation_nodes, "--validation-nodes") if self.validation_nodes else [self.nodes]
        )
        try:
            parse_budget(self.budget)
        except ValueError as error:
            raise ValueError(f"--budget: {error}") from None
        if self.bags:
            require_bags(self.bags, "--bags")
        if self.init:
            require_checkpoint(self.init, "--init", self.method)
        if not self.bags:
            require_checkpoint(
                self.teacher, "--teacher", hint=" (train one with training/train_teacher.py, or give --bags)"
            )


def finite_mean(values: list[float]) -> float:
    """The mean of the finite values (nan if none: e.g. the shortlist recall of other heads)."""
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def main(argv=None) -> None:
    args = parse_args(Args, __doc__.split("\n\n")[0], argv, epilog=GracefulStop.help(STOP_STEP))
    rng, generator = start_run(args.seed, args.threads)
    bags_dir, played = Path(args.out) / "bags", 0
    default_kd, default_pac = LOSS_WEIGHTS[args.method]
    loss_config = DistillConfig(args.lambda_kd if args.lambda_kd is not None else default_kd,
                                args.lambda_pac if args.lambda_pac is not None else default_pac, kd_target=args.kd_target)  # fmt: skip

    if not args.bags:
        check_no_bags(bags_dir)
    student = Agent(METHODS[args.agent])
    if args.init:
        try:
            student, _ = load_agent(args.init, args.method)
        except CheckpointError as error:
            die(str(error))
    if args.noop:
        try:
            student = with_noop(student, args.noop)
        except ValueError as error:
            die(f"--noop {args.noop}: {error} ({args.init})")
    if args.rerank:
        student = with_rerank(student, args.rerank)
    if args.compile:
        compile_encoder(student)
    teacher = encoder = None
    if args.bags and args.encoder:
        try:
            encoder, _ = load_agent(args.encoder)
        except CheckpointError as error:
            die(str(error))
    if not args.bags:
        try:
            teacher, teacher_checkpoint = load_agent(args.teacher)
        except CheckpointError as error:
            die(str(error))
        if args.compile:
            compile_encoder(teacher)
        teacher_optimizer = torch.optim.Adam(
            teacher.parameters(), lr=teacher_checkpoint.extra.get("learning_rate", 1e-4), eps=1e-5
        )
    buffer = EpisodeBuffer(args.buffer_episodes)
    stop = GracefulStop(STOP_STEP)

    def teacher_episodes(count: int, update: bool) -> list:
        """Fresh teacher rollouts -> MCAP bags -> the student's episodes (read back from the
        bags); fewer if a stop is requested meanwhile."""
        nonlocal played
        episodes = []
        for start in range(0, count, ROLLOUT_BATCH):
            if stop.requested:
                break
            trajectories = collect(teacher, sample_specs(rng, min(ROLLOUT_BATCH, count - start), args.nodes), generator, record=True,
                                   first_episode_id=played, policy_name=teacher_checkpoint.kind)  # fmt: skip
            if update:
                ppo_update(teacher, teacher_optimizer, trajectories, PPOConfig(), rng)
            for traj in trajectories:
                path = traj.log.write_into(bags_dir)
                loaded, skipped = bag_episodes(path, student)
                if skipped:
                    die("; ".join(skipped))
                episodes += loaded
                played += 1
        return episodes

    started = time.monotonic()
    if args.bags:
        episodes = read_bags(
            lambda path, agent, progress: bag_episodes(path, agent, encoder, progress), args.bags, student
        )
        if len(episodes) < 2:
            die(f"{args.bags}: {len(episodes)} distillable episodes (need at least 2)")
        buffer = EpisodeBuffer(len(episodes))
        buffer.add(episodes)
    out = create_output(args.out)
    with stop:
        if not args.bags:
            print(f"filling the buffer with {args.buffer_episodes} teacher episodes ({args.teacher}) -> {bags_dir}")
            buffer.add(teacher_episodes(args.buffer_episodes, update=False))
            if stop.requested:
                print(
                    f"interrupted while filling the buffer: no student trained; the {played} teacher episodes played are bags in {bags_dir}"
                )
                stop.exit_if_requested()
        print(f"{args.method}: {parameter_count(student).total:,} parameters; buffer {len(buffer)} episodes "
              f"(teacher mean R {np.mean([e.R for e in buffer.episodes]):.4f}); {time.monotonic() - started:.0f} s")  # fmt: skip

        teacher_code = TeacherCode(buffer.episodes[0].teacher_codes.shape[1], student.config.gru_hidden)
        parameters = [*student.parameters(), *teacher_code.parameters()]
        optimizer = torch.optim.AdamW(parameters, lr=args.learning_rate)
        steps_per_epoch = -(-len(buffer) // args.batch_episodes)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=args.epochs * steps_per_epoch)
        validation = validation_specs(args.validation_sizes, args.validation_seeds, budget=args.budget)
        write_atomically(
            out / "config.json",
            json.dumps(
                {"args": asdict(args), "agent": student.config.as_dict(), "loss": asdict(loss_config)}, indent=2
            ),
        )
        columns = ("loss", "kl", "node_ce", "info_nce", "agreement", "shortlist_recall")
        progress = RunLog(out / "progress.csv", ["epoch", "episodes", "wall_s", *columns, "buffer_teacher_R", *VALIDATION_COLUMNS],
                          out / "tb", "distill", step="epoch", counters=("episodes", "wall_s"))  # fmt: skip
        best = KeepBest(out / "best.ckpt")
        completed, epochs_started = 0, time.monotonic()

        def save(path: Path, epoch: int, validation_R: float | None = None) -> None:
            meta = {"epoch": epoch, "seed": args.seed} | (
                {} if validation_R is None else {"validation_R": validation_R}
            )
            save_agent(path, student, args.method, meta)

        for epoch in range(1, args.epochs + 1):
            if stop.requested:
                break
            student.train()
            stats = []
            for episodes in buffer.batches(args.batch_episodes, rng):
                loss, info = distillation_loss(student, teacher_code, episodes, loss_config)
                optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(parameters, 1.0)
                optimizer.step()
                schedule.step()
                stats.append(info)
            mean = {key: finite_mean([s[key] for s in stats]) for key in stats[0]}
            validated = {}
            if validation and (epoch == args.epochs or (args.validate_every and epoch % args.validate_every == 0)):
                validated = validation_row(LearnedPolicy(student, args.method), validation)
                best.offer(
                    validated["validation_R"], partial(save, epoch=epoch, validation_R=validated["validation_R"])
                )
            teacher_R = float(np.mean([e.R for e in buffer.episodes]))
            wall = time.monotonic() - started
            row = dict(
                epoch=epoch,
                episodes=played if teacher is not None else len(buffer),
                wall_s=wall,
                **{k: mean[k] for k in columns},
                buffer_teacher_R=teacher_R,
                **validated,
            )
            progress.log(row, f"epoch {epoch}/{args.epochs}  loss {mean['loss']:.4f}  kl {mean['kl']:.4f}  infonce {mean['info_nce']:.4f}  "
                              f"agree {mean['agreement']:.2f}" + (f"  node ce {mean['node_ce']:.3f}  recall@{student.config.shortlist} {mean['shortlist_recall']:.2f}" if np.isfinite(mean["shortlist_recall"]) else "")
                              + f"  {wall:.0f} s  {time_left(epochs_started, epoch, args.epochs)}" + (f"  validation R {validated['validation_R']:.4f} (best {best.score:.4f})" if validated else ""))  # fmt: skip
            if teacher is not None and args.replace_every and epoch % args.replace_every == 0 and epoch < args.epochs:
                buffer.add(teacher_episodes(buffer.replacement_count(0.25), update=args.teacher_updates))
            completed = epoch
        for name in ("last.ckpt",) if best.kept else ("last.ckpt", "best.ckpt"):
            save(out / name, completed)
        if teacher is not None and args.teacher_updates:
            save_agent(
                out / "teacher.ckpt",
                teacher,
                teacher_checkpoint.kind,
                {"note": "the teacher after Algorithm 1's PPO steps"},
            )
        progress.close()
        verdict = f"interrupted after epoch {completed}/{args.epochs}" if stop.requested else "done"
        print(
            f"{verdict} in {time.monotonic() - started:.0f} s: {out / 'best.ckpt'} ({best.describe()}), {out / 'last.ckpt'}, "
            f"{out / 'progress.csv'}, {out / 'tb'}" + ("" if args.bags else f", {bags_dir}")
        )
    stop.exit_if_requested()


if __name__ == "__main__":
    run_script(main)
