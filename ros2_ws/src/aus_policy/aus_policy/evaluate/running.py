"""Running aus-eval's episodes: one (`run_episode`), and many (`completed`, `run_jobs`) in this
process, in worker processes or as Ray tasks, with progress on stderr and Ctrl-C or SIGTERM
keeping the episodes that finished.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path

import numpy as np
from tqdm import tqdm

from aus_sim.episode import Episode, EpisodeSpec
from aus_sim.topology import Topology, generate

from ..policy import play
from ..registry import make_policy

PROG = "aus-eval"
BACKENDS = ("local", "ray")  # where the episodes run: --backend
RAY_INSTALL = "pip install -e ros2_ws/src/aus_policy[ray] (or make setup-ray)"


@dataclass(frozen=True)
class Job:
    """One episode to run; picklable, so it can go to a worker process."""

    policy: str  # a make_policy name
    scenario: str
    damage: float
    seed: int
    horizon: int
    nodes: int
    topology: Topology | None = None  # a user swarm (--topology); None: generate(nodes, seed)
    options: dict = field(default_factory=dict)  # make_policy options
    label: str = ""  # the name in the outputs (default: policy)
    budget: int = 1  # B, actions per step (resolved for the swarm's size)

    @property
    def key(self) -> tuple:
        """(policy label, scenario, damage, seed): its row's KEY_COLUMNS."""
        return self.label or self.policy, self.scenario, self.damage, self.seed


def run_episode(job: Job) -> dict:
    """Play one episode and return its results.csv row plus "trace" (f_0..f_t).

    Never raises: an exception from the policy (or anything else) is recorded in the
    row's "error" column, with the counts and trace up to the failing step.
    """
    row = {
        "policy": job.label or job.policy,
        "scenario": job.scenario,
        "damage": job.damage,
        "seed": job.seed,
        "budget": job.budget,
        "error": "",
        "trace": [],
    }
    try:
        _play(job, row)
    except Exception as exc:  # one failing episode must not lose the others
        row["error"] = f"{type(exc).__name__}: {exc}"
    return row


def _play(job: Job, row: dict) -> None:
    policy = make_policy(job.policy, seed=job.seed, **job.options)
    topology = job.topology if job.topology is not None else generate(job.nodes, job.seed)
    spec = EpisodeSpec(topology, job.scenario, job.damage, job.seed, job.horizon, job.budget)
    episode, decision_ms = Episode(spec), []
    try:
        play(policy, episode, lambda answer, report, decision_s: decision_ms.append(1000.0 * decision_s))
    finally:
        row["plan_s"] = round(float(getattr(policy, "planning_seconds", 0.0)), 4)
        counts = episode.counts
        row.update(steps=episode.t, applied=counts.applied, rejected=counts.rejected, noops=counts.noops)
        row["act_ms"] = round(float(np.median(decision_ms)), 4) if decision_ms else ""
        row["trace"] = list(episode.trace)
    result = episode.result()
    row.update(R=result.R, R_auc=result.R_auc, f0=result.f0, fmin=result.fmin, restored=result.restored)
    row["t_restored"] = "" if result.t_restored is None else result.t_restored


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during `run_jobs`: `rows` are the finished episodes' rows (in job order) of
    `total` jobs. A KeyboardInterrupt, so a caller that does not keep the rows stops as on Ctrl-C."""

    def __init__(self, rows: list[dict], total: int):
        super().__init__(f"interrupted after {len(rows)} of {total} episodes")
        self.rows, self.total = rows, total


@contextmanager
def _sigterm_as_ctrl_c() -> Iterator[None]:
    """SIGTERM (a service manager, `kill`) ends a run as Ctrl-C does; restored afterwards."""

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_jobs(jobs: Sequence[Job], workers: int, backend: str = "local", address: str | None = None) -> list[dict]:
    """Rows in job order, with progress on stderr; Ctrl-C or SIGTERM raises `Interrupted`
    with the rows of the episodes that finished (the episodes in progress finish)."""
    rows: list[dict | None] = [None] * len(jobs)
    try:
        with _sigterm_as_ctrl_c(), _progress(len(jobs)) as advance:
            for index, row in completed(jobs, run_episode, workers, backend, address):
                rows[index] = row
                advance()
    except KeyboardInterrupt:
        raise Interrupted([row for row in rows if row is not None], len(jobs)) from None
    return rows


def time_left(started: float, done: int, total: int) -> str:
    """ "eta 12 min" (or "eta 40 s") for a loop begun at `started` (time.monotonic()) that
    has done `done` of its `total` steps, at its mean pace so far."""
    left = (time.monotonic() - started) / max(done, 1) * (total - done)
    return f"eta {left / 60:.0f} min" if left >= 90 else f"eta {left:.0f} s"


@contextmanager
def _progress(total: int) -> Iterator:
    """A function to call per finished episode: a progress bar on a terminal, and in a log
    (stderr not a terminal) a plain line at every tenth of the episodes."""
    if sys.stderr.isatty():
        with tqdm(total=total, desc=PROG, unit="episode", file=sys.stderr) as bar:
            yield bar.update
        return
    started, done, every = time.monotonic(), 0, max(1, total // 10)

    def advance() -> None:
        nonlocal done
        done += 1
        if done % every == 0 or done == total:
            print(
                f"{PROG}: {done}/{total} episodes, {time.monotonic() - started:.0f} s, {time_left(started, done, total)}",
                file=sys.stderr,
                flush=True,
            )

    yield advance


def completed(
    jobs: Sequence, task: Callable, workers: int, backend: str = "local", address: str | None = None
) -> Iterator[tuple[int, object]]:
    """(job index, `task(job)`) as the episodes finish: in this process (the local backend
    with workers == 1), in `workers` local processes, or as Ray tasks (`_ray_cluster`); `task`
    is a module-level function of one episode (`run_episode`, or record_demos.py's). On
    Ctrl-C the episodes in progress finish and are yielded, then KeyboardInterrupt is raised."""
    if not jobs or (backend == "local" and workers == 1):  # no jobs: a --resume of a finished run
        with _one_torch_thread_here():
            yield from enumerate(map(task, jobs))
        return
    with engine(task, min(workers, len(jobs)), backend, address) as (submit, capacity):
        yield from as_finished(jobs, submit, capacity)


Submit = Callable[[object], Future]  # starts one episode's task; the Future's result is what it returns


def engine(task: Callable, workers: int, backend: str = "local", address: str | None = None, start: str | None = None):
    """A context manager of (submit, capacity): `submit(job)` starts `task(job)` in one of
    `workers` local processes or as a Ray task (`_ray_cluster`) and returns its Future;
    capacity is how many run at once. Its workers last until it exits (their imports and
    caches too), so a caller may submit batch after batch. `start`: how local workers
    start (a multiprocessing start method; default fork, "spawn" for a parent that has
    already run torch's thread pools, which a forked child may inherit locked)."""
    if backend == "ray":
        return _ray_cluster(workers, address, task)
    return _process_pool(workers, task, None if start is None else multiprocessing.get_context(start))


LOST_WORKER_RETRIES = 3  # reruns of a local episode whose worker process died (the OOM killer, a kill -9)


def as_finished(jobs: Sequence, submit: Submit, capacity: int, what: str = "episode") -> Iterator[tuple[int, object]]:
    """(job index, row) as episodes finish, with `capacity` episodes in flight: no more,
    so that none waits in a queue when Ctrl-C comes and every one in flight is in progress.
    A local worker that dies breaks its pool: the episodes then in flight are rerun on a new
    one (`_RestartingPool`), each up to LOST_WORKER_RETRIES times, so a lost worker costs
    only their time. `what` a job is, in that message (PPO's rollouts: a chunk)."""
    queued = iter(enumerate(jobs))
    in_flight: dict[Future, int] = {}
    reruns = dict.fromkeys(range(len(jobs)), 0)

    def refill() -> None:
        for index, job in islice(queued, capacity - len(in_flight)):
            in_flight[submit(job)] = index

    try:
        refill()
        while in_flight:
            done, _ = wait(in_flight, return_when=FIRST_COMPLETED)
            for future in done:
                index = in_flight.pop(future)
                if isinstance(future.exception(), BrokenProcessPool) and reruns[index] < LOST_WORKER_RETRIES:
                    reruns[index] += 1
                    print(f"{Path(sys.argv[0]).name}: a worker process died: rerunning {what} {index + 1} of {len(jobs)}",
                          file=sys.stderr, flush=True)  # fmt: skip
                    in_flight[submit(jobs[index])] = index
                    continue
                yield index, future.result()
            refill()
    except KeyboardInterrupt:
        program = Path(sys.argv[0]).name  # aus-eval, or a script using this engine (record_demos.py)
        print(f"{program}: interrupted: finishing the episodes in progress", file=sys.stderr, flush=True)
        for future in wait(in_flight).done:
            if future.exception() is None:  # a worker lost meanwhile: its episode is lost
                yield in_flight[future], future.result()
        raise


class _RestartingPool:
    """A pool of `workers` processes running `task`, started anew when a submit finds it
    broken (a ProcessPoolExecutor whose worker died fails every pending future and takes no
    more work)."""

    def __init__(self, workers: int, task: Callable, context=None):
        self.workers, self.task, self.context = workers, task, context
        self.pool = self._start()

    def _start(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=self.workers, mp_context=self.context, initializer=_worker_setup)

    def submit(self, job) -> Future:
        try:
            return self.pool.submit(self.task, job)
        except BrokenProcessPool:
            # The broken pool's manager thread joins its surviving workers, which ignore SIGTERM
            # (_worker_setup), so it would wait for them forever (and this process at its exit):
            # they are killed; their jobs failed with the pool and are rerun anyway.
            for process in list((self.pool._processes or {}).values()):
                process.kill()
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = self._start()
            return self.pool.submit(self.task, job)


@contextmanager
def _process_pool(workers: int, task: Callable, context=None) -> Iterator[tuple[Submit, int]]:
    pool = _RestartingPool(workers, task, context)
    try:
        yield pool.submit, workers
    finally:
        pool.pool.shutdown(cancel_futures=True)


RAY_TASK_RETRIES = 3  # reruns of an episode whose Ray worker process died (a node lost, the OOM killer)


@contextmanager
def _ray_cluster(workers: int, address: str | None, task: Callable) -> Iterator[tuple[Submit, int]]:
    """Episodes as Ray tasks of one CPU each, as many in flight as the cluster has CPUs:
    on a new local Ray instance of `workers` CPUs (no dashboard, no usage report), or on
    the running cluster at `address` (--address, else RAY_ADDRESS). A task whose worker
    process dies mid-episode is rerun by Ray (`max_retries`, RAY_TASK_RETRIES times), so
    a lost worker costs only its episodes' time; an episode's own failure is its row's
    error, as locally."""
    import ray

    sigterm = signal.getsignal(signal.SIGTERM)  # ray.init installs its own
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, logging_level="WARNING")
    else:
        os.environ.setdefault(
            "RAY_USAGE_STATS_ENABLED", "0"
        )  # an instance of ours sends no usage report unless asked to
        ray.init(address="local", num_cpus=workers, include_dashboard=False, logging_level="WARNING")
    signal.signal(signal.SIGTERM, sigterm)
    try:
        remote = ray.remote(num_cpus=1, max_retries=RAY_TASK_RETRIES)(_in_ray_worker)
        yield (lambda job: remote.remote(task, job).future()), max(1, int(ray.cluster_resources().get("CPU", 1)))
    finally:
        ray.shutdown()


def _in_ray_worker(task: Callable, job):
    """`task(job)` in a Ray worker process, set up as a local worker (Ray itself sets
    OMP_NUM_THREADS=1 for a one-CPU task, which holds for torch imported by the episode)."""
    _worker_setup()
    return task(job)


def _worker_setup() -> None:
    """Worker processes already run in parallel: one torch thread each (when torch is in
    use). They ignore Ctrl-C and SIGTERM: the parent stops the run, and their episodes in
    progress finish. So that a parent killed outright leaves none behind (they would wait
    for work forever), the kernel kills them when it exits (Linux)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _die_with_the_parent()
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


PR_SET_PDEATHSIG = 1  # prctl(2): the signal this process gets when its parent exits


def _die_with_the_parent() -> None:
    """Linux: SIGKILL this process when its parent exits (elsewhere: nothing)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass


@contextmanager
def _one_torch_thread_here() -> Iterator[None]:
    """Episodes run in this process use one torch thread too, as workers do; restored afterwards."""
    torch = sys.modules.get("torch")  # imported by make_policy for learned policies only
    if torch is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
