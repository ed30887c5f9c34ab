"""The commands' shared option vocabulary (README, "One vocabulary"): old spellings kept for one release.

Every command names a thing the same way: `--seed` is the first seed, `--out` every output
folder, `--rate` steps per second (a replay's speed factor is `--speed`), `--start-timeout`
the seconds to wait for the other side before starting and `--step-timeout` those to wait
in each step. An option renamed to fit keeps its old spelling, hidden from `--help`, which
still works and warns (`add_renamed`). No ROS import.
"""

from __future__ import annotations

import argparse
import sys

REMOVED_IN = "0.3"  # the release that drops the old spellings


def deprecation(prog: str, old: str, new: str) -> str:
    return f"{prog}: warning: {old} is deprecated and will be removed in {REMOVED_IN}: use {new}"


class _Renamed(argparse.Action):
    """Stores like the option it was renamed to, after a warning on stderr."""

    def __init__(self, option_strings, dest, new: str, **kwargs):
        self.new = new
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        print(deprecation(parser.prog, option_string, self.new), file=sys.stderr)
        setattr(namespace, self.dest, values)


def add_renamed(group, old: str, new: str, dest: str, **kwargs) -> None:
    """Accept `old` as a deprecated spelling of `new` (same `dest`; give the same type and metavar), not shown in --help."""
    group.add_argument(
        old, dest=dest, action=_Renamed, new=new, default=argparse.SUPPRESS, help=argparse.SUPPRESS, **kwargs
    )
