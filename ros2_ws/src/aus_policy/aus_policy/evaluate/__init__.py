"""`aus-eval`: run recovery policies over scenarios x damage ratios x seeds, without ROS.

One episode (`run_episode`) is one topology (`generate(nodes, seed)` or a `--topology`
file), one seeded attack, and one policy deciding every step (up to `--budget` actions per
step, SPEC 2.7: B resolved for the swarm's size, `auto` = ceil(N / 185)); episodes run in
parallel processes, or with `--backend ray` as Ray tasks on a local instance or a cluster
(`_ray_cluster`), with the same rows. Outputs in `--out`:

- results.csv: one row per episode (R, R_auc, restoration, action counts, timing, error),
  in grid order (policy as given, then scenario, damage, seed) whatever the worker count;
- traces.csv: f_t and f_t / f_0 for every step of every episode (long format);
- summary.md: mean +- std tables per policy and scenario-damage cell, timing, paired
  per-seed differences against the reference (default the best policy; R is bimodal,
  SPEC 2.5) with their standard errors, and the reference's R relative to each policy;
- curves.png: mean f_t / f_0 over time per policy for the first cell;
- robustness.png (with two or more damage ratios): mean R +- std against the damage ratio,
  a panel per scenario.

`--merge` writes the same outputs from earlier runs' results.csv and traces.csv (one
policy rerun after a change, say) without running an episode.

Nothing is lost by mistake: --out is checked before any episode runs (`aus_sim.outputs`),
a folder holding a run is refused unless --resume, --overwrite or (an earlier merge's
outputs) --merge says what to do with it, and every file is written atomically; if --out
fails anyway after the run, the outputs go to a new temporary folder, named in the error.

The modules: `running` (the episodes: `run_episode`, and `completed`, the engine that runs
them here, in worker processes or on Ray), `results` (results.csv and traces.csv),
`report` (summary.md; `write_run`, every output), `plots` (the figures) and `cli` (the
command line, `main`; also `python -m aus_policy.evaluate`). Other code imports from here.
"""

from aus_sim.cli import EXIT_INTERRUPTED

from .cli import build_parser, check_backend, main, policy_labels, reference_label
from .plots import robustness_series
from .report import clear_cells, paired, standard_error, swarm_line, write_run
from .results import TIMING_COLUMNS, UsageError, cell_label, read_run, write_results
from .running import BACKENDS, RAY_INSTALL, Interrupted, Job, completed, engine, run_episode, run_jobs, time_left

__all__ = [
    "BACKENDS",
    "EXIT_INTERRUPTED",
    "RAY_INSTALL",
    "TIMING_COLUMNS",
    "Interrupted",
    "Job",
    "UsageError",
    "build_parser",
    "cell_label",
    "clear_cells",
    "check_backend",
    "completed",
    "engine",
    "main",
    "paired",
    "policy_labels",
    "read_run",
    "reference_label",
    "robustness_series",
    "run_episode",
    "run_jobs",
    "standard_error",
    "swarm_line",
    "time_left",
    "write_results",
    "write_run",
]
