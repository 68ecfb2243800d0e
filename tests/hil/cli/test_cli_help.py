"""What ``--help`` and ``--version`` tell a user: every option explained, every default shown."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys

import pytest

from hil.cli import COMMANDS, HelpFormatter, build_parser, main
from hil.nodeargs import period
from tests.support import child_env


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    raise AssertionError("no subcommands")


def _options(name: str) -> list[argparse.Action]:
    sub = _subparsers(build_parser(only=name))[name]
    return [
        a
        for a in sub._actions
        if a.option_strings
        and a.help != argparse.SUPPRESS
        and not isinstance(a, argparse._HelpAction)
    ]


def _shown_help(action: argparse.Action) -> str:
    fmt = HelpFormatter("dualcan")
    text = fmt._get_help_string(action)
    return fmt._expand_help(action) if "%" in text else text


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_option_has_help_text_and_shows_its_default(name: str) -> None:
    for action in _options(name):
        opt = action.option_strings[0]
        assert action.help, f"dualcan {name} {opt}: no help text"
        if action.nargs == 0:  # a flag: off unless given
            continue
        shown = _shown_help(action)
        assert "default" in shown, f"dualcan {name} {opt}: help shows no default: {shown!r}"


@pytest.mark.parametrize("name", list(COMMANDS))
def test_the_formatter_is_on_every_subcommand(name: str) -> None:
    sub = _subparsers(build_parser(only=name))[name]
    assert sub.formatter_class is HelpFormatter


def test_choices_are_listed_wherever_a_scenario_is_named() -> None:
    for name in COMMANDS:
        for action in _options(name):
            if "--scenario" in action.option_strings:
                assert action.choices, f"dualcan {name} --scenario takes free text"


def test_one_plus_minus_sign() -> None:
    for name in COMMANDS:
        for action in _options(name):
            assert "+-" not in (action.help or ""), f"dualcan {name} {action.option_strings[0]}"


def test_units_on_durations() -> None:
    """A duration option says its unit (or takes one: the duration parsers)."""
    for name in COMMANDS:
        for action in _options(name):
            if "--seconds" in action.option_strings:
                assert "[s]" in (action.help or ""), f"dualcan {name} --seconds: no unit"


def test_a_bare_period_out_of_range_says_it_wants_a_unit() -> None:
    with pytest.raises(argparse.ArgumentTypeError) as info:
        period("50")
    assert str(info.value) == "50: a period needs a unit (50ms) or seconds (0.05)"
    assert period("50ms") == pytest.approx(0.05)
    assert period("0.05") == pytest.approx(0.05)
    with pytest.raises(argparse.ArgumentTypeError, match="between 1ms and 1s"):
        period("5s")


def test_version_from_the_package_metadata(capsys: pytest.CaptureFixture[str]) -> None:
    from importlib.metadata import version

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"dualcan {version('dualcan')}"


def test_version_by_the_real_entry_point() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "hil", "--version"],
        capture_output=True,
        text=True,
        env=child_env(),
        check=True,
    ).stdout
    assert re.fullmatch(r"dualcan \d+\.\d+\S*\n", out), out
