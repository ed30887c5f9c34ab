"""An episode run from the core, as the live system would publish it (for offline bags).

`EpisodeLog` collects the messages of the step protocol (aus_msgs_py.topics) while a
training loop drives an `Episode`: graph 0, then per step the teacher's output (if any),
the action, the failures, the metrics and the graph; the summary at the end. `write`
turns them into an MCAP bag with the live encoding, so a training bag and a bag recorded
from the live graph read the same way (`aus_msgs_py.bag.read_episodes`). `from_bags` is
the way back: every episode of some bags converted to training data, with the reasons
for those that could not be. `play_episode` logs a whole episode of any policy (e.g. GA
demonstrations for behaviour cloning, `training/record_demos.py`).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from aus_msgs_py.bag import EpisodeRecord, read_episodes, write_episode
from aus_msgs_py.messages import ActionList, EpisodeSummary, Failure, FailureBatch, StepMetrics, TeacherStep
from aus_sim.episode import Action, Actions, Episode, EpisodeSpec, StepReport
from aus_sim.snapshot import snapshot_of

from .policy import play
from .registry import make_policy

Progress = Callable[[int, int], None]  # (episodes converted, episodes in all)
STEP_NS = 100_000_000  # offline episodes are stamped as if stepped at 10 Hz


class EpisodeError(ValueError):
    """A bag episode that cannot be used for training (the message says which and why)."""


def episode_name(record: EpisodeRecord) -> str:
    return f"{record.source or 'bag'} episode {record.episode}"


def from_bags(
    path: Path | str, convert: Callable[[EpisodeRecord], object], progress: Progress | None = None
) -> tuple[list, list[str]]:
    """`convert` applied to every episode under `path` (a bag, an .mcap file or a folder of
    bags), and one line per damaged file or episode `convert` refused (EpisodeError);
    `progress(done, total)` after each episode."""
    records = read_episodes(path)
    converted, skipped = [], list(records.warnings)
    skipped += [
        f"{folder}: messages of no open episode (aus-record's stragglers), not read" for folder in records.left_out
    ]
    for done, record in enumerate(records, start=1):
        try:
            converted.append(convert(record))
        except EpisodeError as error:
            skipped.append(str(error))
        if progress is not None:
            progress(done, len(records))
    return converted, skipped


def play_episode(policy, spec: EpisodeSpec, episode_id: int) -> EpisodeLog:
    """One whole episode of `policy` (any Policy: reset, act) logged for a bag; with a
    budget B > 1 (the spec's) each step is the policy's list of up to B actions."""
    log = EpisodeLog(episode_id, Episode(spec), policy.name)
    play(policy, log.run, lambda answer, report, decision_s: log.step(answer, report))
    return log


@dataclass(frozen=True)
class RecordJob:
    """One episode to record as a bag (`record_episode`): the policy by its registry name, the
    seed of its RNG, the episode, its id, and the folder of bags (on a cluster, one every worker sees)."""

    policy: str
    seed: int
    spec: EpisodeSpec
    episode_id: int
    out: Path


def record_episode(job: RecordJob) -> float:
    """`job`'s episode played (`play_episode`) and written into `job.out` as a bag; its R.
    A task of `aus_policy.evaluate.completed`: in this process, a worker process or a Ray task."""
    log = play_episode(make_policy(job.policy, seed=job.seed), job.spec, job.episode_id)
    log.write_into(job.out)
    return log.run.result().R


class EpisodeLog:
    def __init__(self, episode_id: int, run: Episode, policy: str, t0_ns: int = 0):
        self.episode_id, self.run, self.policy, self.t0_ns = episode_id, run, policy, t0_ns
        self.messages: list = [self._graph(t0_ns)]

    def _graph(self, stamp_ns: int):
        return snapshot_of(self.run.state, self.episode_id, stamp_ns, self.run.spec.horizon, self.run.spec.budget)

    def _stamp(self, step: int, order: int) -> int:
        return self.t0_ns + step * STEP_NS + order

    def teacher(self, step: TeacherStep) -> None:
        self.messages.append(step)

    def step(self, action: Action | Actions, report: StepReport, latency_ns: int = 0) -> None:
        """Log one step the caller has just applied: `report = run.step(action)` (one action or a list)."""
        k, run, t = self.episode_id, self.run, report.t
        self.messages.append(ActionList.of(k, t, self._stamp(t, 0), action, self.policy, latency_ns))
        if len(report.removed):
            names, cause = run.spec.topology.names, f"attack {run.spec.scenario}"
            failures = tuple(Failure(int(n), names[n], cause) for n in report.removed)
            self.messages.append(FailureBatch(k, t, self._stamp(t, 1), failures))
        self.messages.append(
            StepMetrics(k, t, self._stamp(t, 2), float(report.f), float(run.f0), float(run.resilience_so_far()))
        )
        self.messages.append(self._graph(self._stamp(t, 3)))

    def summary(self, **extra) -> EpisodeSummary:
        run, result = self.run, self.run.result()
        return EpisodeSummary(
            episode=self.episode_id, scenario=run.spec.scenario, damage=run.spec.damage, seed=run.spec.seed,
            R=result.R, R_auc=result.R_auc, steps=run.t, actions_applied=run.counts.applied,
            actions_rejected=run.counts.rejected, actions_missed=0, messages_malformed=0,
            extra={"policy": self.policy, "nodes": run.spec.topology.n_nodes, "horizon": run.spec.horizon, **extra},
        )  # fmt: skip

    def write(self, path: Path | str, **extra) -> Path:
        """The finished episode as one MCAP bag at `path` (a bag directory)."""
        return write_episode(path, [*self.messages, self.summary(**extra)])

    def write_into(self, folder: Path | str, replace: bool = False) -> Path:
        """The finished episode as the bag folder/episode_NNNNN (its episode id), as every training script names them;
        `replace`: an earlier bag of that id goes first (a rerun of the same episodes after a lost worker)."""
        path = Path(folder) / f"episode_{self.episode_id:05d}"
        if replace:
            shutil.rmtree(path, ignore_errors=True)
        return self.write(path)
