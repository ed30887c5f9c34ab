"""The examples run on a tiny budget (skipped without their optional libraries:
`pip install -r requirements-examples.txt`) and report R against RN and Greedy."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

from aus_policy.evaluate import Job, run_episode

ROOT = Path(__file__).resolve().parent.parent
TINY_EVAL = [
    "--eval-seeds",
    "1",
    "--eval-scenarios",
    "DA",
    "--eval-damages",
    "0.25",
    "--candidates",
    "8",
    "--seed",
    "3",
]


def run_example(script: str, *args: str) -> dict[str, float]:
    """Run examples/`script`; the mean R of each policy row of its report."""
    done = subprocess.run(
        [sys.executable, str(ROOT / "examples" / script), *args], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]
    rows = dict(re.findall(r"^\| ([\w-]+) \| [\d.]+ \| ([\d.]+) \| \d+% \|$", done.stdout, re.M))
    return {name: float(r) for name, r in rows.items()}, done.stdout


def greedy_r() -> str:
    return f"{run_episode(Job('greedy', 'DA', 0.25, 1_000_000, 50, 185))['R']:.3f}"


def test_maskable_ppo_example_trains_and_reports():
    pytest.importorskip("sb3_contrib")
    rows, out = run_example("maskable_ppo.py", "--steps", "128", "--n-steps", "64", *TINY_EVAL)
    assert re.search(r"step +128/128: training episodes +2, mean R [\d.]+$", out, re.M)
    assert set(rows) == {"maskable-ppo", "rn", "greedy"} and 0 <= rows["maskable-ppo"] <= 1
    assert f"{rows['greedy']:.3f}" == greedy_r()


def test_han_example_trains_and_reports():
    pytest.importorskip("torch_geometric")
    rows, out = run_example("han_policy.py", "--episodes", "2", "--rounds", "2", "--epochs", "1", *TINY_EVAL)
    assert "round 2/2: 1 episodes by the policy" in out
    assert set(rows) == {"han-dagger", "rn", "greedy"} and 0 <= rows["han-dagger"] <= 1
    assert f"{rows['greedy']:.3f}" == greedy_r()
