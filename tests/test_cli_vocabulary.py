"""One CLI vocabulary (issue 19, part 3; README "One vocabulary"): every default shown the same way, and
every renamed option still accepted for one release, with a warning, into the new option's value."""

from __future__ import annotations

import argparse

import pytest
from test_readme import parsers


@pytest.mark.parametrize("command", sorted(parsers()))
def test_every_default_is_shown_as_default_colon(command):
    parser = parsers()[command]()
    unshown = []
    for action in parser._actions:
        if action.help in (None, argparse.SUPPRESS) or isinstance(
            action, (argparse._HelpAction, argparse._StoreFalseAction)
        ):
            continue
        if (
            action.default not in (None, False, argparse.SUPPRESS)
            and "(default: " not in action.help
            and "(the default)" not in action.help
        ):
            unshown.append(f"{'/'.join(action.option_strings)} (default {action.default!r})")
    assert not unshown, f"{command}: {', '.join(unshown)}"


@pytest.mark.parametrize("command, old, new, value", [
    ("aus-eval", ["--seed-start", "1000100"], ["--seed", "1000100"], 1_000_100),
    ("aus-replay", ["bag", "--rate", "2"], ["bag", "--speed", "2"], 2.0),
    ("aus-replay", ["bag", "--wait", "3"], ["bag", "--start-timeout", "3"], 3.0),
    ("aus-sim", ["--wait-policy", "4"], ["--start-timeout", "4"], 4.0),
    ("aus-sim", ["--action-timeout", "5"], ["--step-timeout", "5"], 5.0),
    ("aus-run", ["--action-timeout", "5"], ["--step-timeout", "5"], 5.0),
])  # fmt: skip
def test_an_old_spelling_gives_the_new_option_its_value_and_a_warning(command, old, new, value, capsys):
    dest = new[-2].lstrip("-").replace("-", "_")
    assert getattr(parsers()[command]().parse_args(new), dest) == value
    assert "deprecated" not in capsys.readouterr().err
    assert getattr(parsers()[command]().parse_args(old), dest) == value
    assert (
        f"{command}: warning: {old[-2]} is deprecated and will be removed in 0.3: use {new[-2]}"
        in capsys.readouterr().err
    )


def test_an_old_spelling_is_not_shown_in_help():
    shown = (
        parsers()["aus-replay"]().format_help()
        + parsers()["aus-sim"]().format_help()
        + parsers()["aus-eval"]().format_help()
    )
    for old in ("--rate", "--wait ", "--wait-policy", "--action-timeout", "--seed-start"):
        assert old not in shown.replace("--rate HZ", ""), old
