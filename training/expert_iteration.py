"""Distil the rollout planner into the student: expert iteration with DAgger (issue 21).

    python training/expert_iteration.py --out runs/expert

1. The planner (`rollout`: Greedy's top-K and the no-op, each scored by simulating the
   rest of the episode with Greedy) plays --episodes training episodes, recorded as MCAP
   bags with its action distribution on /aus/teacher (--label: uniform over its best
   candidates, its choice alone, or a softmax over their R with --temperature) and the
   --encoder's meta-path embeddings for PaC.
2. The student (fresh, or --init) is distilled offline from those bags with the KL + PaC
   loss (train_student.py --bags) -> OUT/round-0.
3. DAgger, --dagger-rounds times: the latest student plays --dagger-episodes episodes
   while the planner labels every state it visits (the student's own states, the
   planner seeing the student's trajectory); the student is trained again on all bags so
   far, starting from the latest one -> OUT/round-K.

Episodes are drawn from the training seeds with --seed (as the other training scripts
draw theirs) and recorded in --workers processes; every stage is seeded, so the same
command gives the same bags and checkpoints. OUT/student.ckpt is the last round's best.ckpt
(validation R on held-out training topologies); OUT/rounds.csv has per round the episodes,
the mean R of the actor and the planner's labels, validation R and wall time.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import train_student
from cli import (
    EXIT_INTERRUPTED,
    MIN_NODES,
    WORKERS_HELP,
    RunLog,
    address_field,
    backend_field,
    bags_in,
    check_engine,
    check_no_bags,
    create_output,
    parse_args,
    play_episodes,
    require_at_least,
    require_checkpoint,
    require_positive,
    run_script,
)

from aus_policy.agent import load_agent
from aus_policy.checkpoint import CheckpointError, load_checkpoint
from aus_policy.config import NOOPS
from aus_policy.distill import KD_TARGETS
from aus_policy.expert import labelled_episode
from aus_policy.registry import make_policy
from aus_policy.rollout import DEFAULT_CANDIDATES, DEFAULT_LABEL, DEFAULT_TEMPERATURE, LABELS
from aus_policy.training_data import sample_specs
from aus_sim.outputs import write_atomically


@dataclass
class Args:
    encoder: str = field(
        default="models/teacher.ckpt",
        metadata={"help": "the agent whose meta-path embeddings the bags carry (PaC's teacher codes)"},
    )
    init: str = field(
        default="", metadata={"help": "round 0 fine-tunes this student checkpoint (default: a fresh student)"}
    )
    episodes: int = field(default=128, metadata={"help": "the planner's own episodes (round 0)"})
    dagger_rounds: int = field(default=2, metadata={"help": "DAgger rounds after round 0"})
    dagger_episodes: int = field(
        default=64, metadata={"help": "student episodes labelled by the planner per DAgger round"}
    )
    candidates: int = field(
        default=DEFAULT_CANDIDATES, metadata={"help": "the planner's K: Greedy's top actions scored per step"}
    )
    samples: int = field(default=0, metadata={"help": "the planner's sampled future failures per decision (0: none)"})
    label: str = field(
        default=DEFAULT_LABEL,
        metadata={
            "help": "the bags' distribution: tied (uniform over the planner's best candidates, its choice and those tied with it), choice (its choice alone: ties go to Greedy's order) or softmax (over the candidates' R / --temperature, the ties' mass on its choice)"
        },
    )
    temperature: float = field(default=DEFAULT_TEMPERATURE, metadata={"help": "the softmax label's temperature"})
    noop: str = field(
        default="",
        metadata={
            "help": "the student's no-op logit (train_student.py --noop): context or gate; default: --init's, else context"
        },
    )
    rerank: int = field(
        default=0,
        metadata={
            "help": "the student chooses among Greedy's top K pairs and the no-op only (train_student.py --rerank; at least --candidates): the planner's options; 0: every feasible pair"
        },
    )
    kd_target: str = field(
        default="distribution",
        metadata={
            "help": "the distillation's KD term (train_student.py --kd-target): distribution (KL to the bags' distribution) or support (-log of the student's mass on the planner's best candidates)"
        },
    )
    nodes: int = field(default=185, metadata={"help": "swarm size"})
    epochs: int = field(default=16, metadata={"help": "distillation epochs of round 0"})
    dagger_epochs: int = field(default=8, metadata={"help": "distillation epochs of each DAgger round"})
    batch_episodes: int = field(default=8, metadata={"help": "episodes per gradient step"})
    learning_rate: float = field(
        default=3e-3, metadata={"help": "AdamW step size of round 0 (DAgger rounds: a third of it)"}
    )
    validation_seeds: int = field(
        default=4, metadata={"help": "held-out topologies per scenario x damage cell for model selection"}
    )
    seed: int = field(default=1, metadata={"help": "seeds the episode draws, the planner and the training"})
    workers: int = field(default=2, metadata={"help": "processes that play and label episodes (" + WORKERS_HELP + ")"})
    backend: str = backend_field()
    address: str = address_field()
    threads: int = field(default=2, metadata={"help": "torch CPU threads for training"})
    out: str = field(default="runs/expert", metadata={"help": "output directory"})

    def __post_init__(self):
        require_at_least(self, 2, "episodes", "batch_episodes")
        require_at_least(self, 1, "candidates", "epochs", "workers", "threads")
        check_engine(self)
        require_at_least(
            self, 0, "dagger_rounds", "dagger_episodes", "dagger_epochs", "samples", "validation_seeds", "rerank"
        )
        if 0 < self.rerank < self.candidates:
            raise ValueError(
                f"--rerank {self.rerank} < --candidates {self.candidates}: the student must be able to choose every action the planner scores"
            )
        require_at_least(self, MIN_NODES, "nodes", why=" (the generator needs every type)")
        require_positive(self, "learning_rate")
        if self.kd_target not in KD_TARGETS:
            raise ValueError(f"--kd-target must be one of {', '.join(KD_TARGETS)}, got {self.kd_target!r}")
        if self.noop and self.noop not in NOOPS:
            raise ValueError(f"--noop must be one of {', '.join(NOOPS)}, got {self.noop!r}")
        if self.label not in LABELS:
            raise ValueError(f"--label must be one of {', '.join(LABELS)}, got {self.label!r}")
        require_positive(self, "temperature")
        for option, path, kind in (("--encoder", self.encoder, None), ("--init", self.init, "student")):
            if path or option == "--encoder":
                require_checkpoint(path, option, kind)  # the header first: no weights read
                try:
                    load_checkpoint(path, expected_kind=kind)  # and the weights' checksum, before any episode
                except CheckpointError as error:
                    raise ValueError(f"{option} {path}: {error.reason}") from None


_ENCODERS: dict = {}  # per worker process: the encoder, loaded once


def label(job: tuple) -> float:
    """In a worker: play one labelled episode, write its bag, return the actor's R."""
    actor_name, planner_options, encoder_path, spec, k, folder, label, temperature, seed = job
    torch.set_num_threads(1)
    if encoder_path not in _ENCODERS:
        _ENCODERS[encoder_path] = load_agent(encoder_path)[0]
    planner = make_policy("rollout", seed=seed, **planner_options)
    actor = planner if actor_name is None else make_policy(actor_name, seed=seed)
    log = labelled_episode(actor, planner, spec, k, _ENCODERS[encoder_path], label, temperature)
    log.write_into(folder)
    return log.run.result().R


def play_round(args: Args, actor: str | None, specs: list, first_id: int, folder: Path) -> float:
    """Label `specs` (the planner acting, or `actor`: a make_policy name) into bags in `folder`; mean R."""
    options = {"candidates": args.candidates, "samples": args.samples}
    jobs = [
        (actor, options, args.encoder, spec, first_id + k, folder, args.label, args.temperature, args.seed)
        for k, spec in enumerate(specs)
    ]
    folder.mkdir(parents=True)
    try:
        results = play_episodes(jobs, label, args.workers, args.backend, args.address or None, indent="  ")
    except KeyboardInterrupt:  # the episodes in progress have finished, some perhaps unreported: count the bags
        print(f"interrupted: {bags_in(folder)} of {len(jobs)} episodes of {folder} labelled (each bag complete)",
              file=sys.stderr)  # fmt: skip
        raise SystemExit(EXIT_INTERRUPTED) from None
    return float(np.mean(results))


def distil(args: Args, bags: Path, out: Path, epochs: int, learning_rate: float, init: Path | None) -> float:
    """train_student.py on every bag so far; the validation R of its best.ckpt."""
    argv = ["--bags", str(bags), "--out", str(out), "--epochs", str(epochs), "--batch-episodes", str(args.batch_episodes),
            "--learning-rate", str(learning_rate), "--validation-seeds", str(args.validation_seeds), "--validate-every", "2",
            "--nodes", str(args.nodes), "--seed", str(args.seed), "--threads", str(args.threads), "--kd-target", args.kd_target]  # fmt: skip
    train_student.main(
        argv
        + (["--init", str(init)] if init else [])
        + (["--noop", args.noop] if args.noop else [])
        + (["--rerank", str(args.rerank)] if args.rerank else [])
    )
    return float(load_checkpoint(out / "best.ckpt").extra.get("validation_R", float("nan")))


def main(argv=None) -> None:
    args = parse_args(Args, __doc__.split("\n\n")[0], argv,
                      epilog=f"Ctrl-C: the episodes in progress finish (every bag written is whole) or the distillation epoch does; exit status {EXIT_INTERRUPTED}.")  # fmt: skip
    check_no_bags(Path(args.out) / "bags")
    out = create_output(args.out)
    rng = np.random.default_rng(args.seed)
    rounds = RunLog(out / "rounds.csv", ["round", "episodes", "actor", "actor_R", "validation_R", "wall_s"])
    started = time.monotonic()

    print(
        f"round 0: the planner plays {args.episodes} episodes ({args.nodes} nodes, K={args.candidates}, samples={args.samples})"
    )
    actor_R = play_round(args, None, sample_specs(rng, args.episodes, args.nodes), 0, out / "bags" / "round-0")
    validation_R = distil(
        args, out / "bags", out / "round-0", args.epochs, args.learning_rate, Path(args.init) if args.init else None
    )
    rounds.log(dict(round=0, episodes=args.episodes, actor="rollout", actor_R=actor_R, validation_R=validation_R,
                    wall_s=time.monotonic() - started))  # fmt: skip
    played, latest = args.episodes, out / "round-0" / "best.ckpt"
    for k in range(1, args.dagger_rounds + 1):
        print(f"round {k}: the student ({latest}) plays {args.dagger_episodes} episodes, the planner labels them")
        actor_R = play_round(
            args,
            f"student:{latest}",
            sample_specs(rng, args.dagger_episodes, args.nodes),
            played,
            out / "bags" / f"round-{k}",
        )
        played += args.dagger_episodes
        validation_R = distil(
            args, out / "bags", out / f"round-{k}", args.dagger_epochs, args.learning_rate / 3, latest
        )
        rounds.log(dict(round=k, episodes=args.dagger_episodes, actor="student", actor_R=actor_R,
                        validation_R=validation_R, wall_s=time.monotonic() - started))  # fmt: skip
        latest = out / f"round-{k}" / "best.ckpt"
    rounds.close()
    write_atomically(out / "student.ckpt", latest.read_bytes())
    print(
        f"done in {time.monotonic() - started:.0f} s: {out / 'student.ckpt'} (from {latest}), {out / 'rounds.csv'}, bags in {out / 'bags'}"
    )


if __name__ == "__main__":
    run_script(main)
