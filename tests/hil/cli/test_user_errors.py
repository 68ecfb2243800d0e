"""People: every user error of every subcommand is exit code 2 and one clear line.

For each subcommand of ``hil.cli.COMMANDS``: a config file that is not TOML, an
unknown table, an unknown key, a wrong type, an out-of-range value, a missing file;
for those with a bus: an interface python-can does not know, a channel that does not
exist, a bad fault spec. Each must exit 2 with one line on stderr that names the
problem (the key, what was expected), never a traceback.

The full matrix runs in process through ``hil.cli.main`` (an exception escaping it is
what a user would see as a traceback, and fails the test); one case per command also
runs as ``python -m hil`` to check the real exit path. A command whose module does not
import yet is skipped as "not built yet"; one that exists but lacks an option the
matrix needs (``--config``) is an expected failure naming the gap.
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil.cli import COMMANDS, build_parser, main

ROOT = Path(__file__).resolve().parents[3]

#: arguments that keep a command short (and harmless) if an error went undetected
EXTRA: dict[str, list[str]] = {
    "run": ["--seconds", "1", "--no-progress", "--out", "{tmp}/out"],
    "sim": ["--seconds", "1"],
    "montecarlo": [
        "--trials",
        "1",
        "--seconds",
        "1",
        "--workers",
        "0",
        "--no-progress",
        "--no-plots",
        "--out",
        "{tmp}/mc",
    ],
    "jitter": [
        "--seconds",
        "1",
        "--no-cyclictest",
        "--no-progress",
        "--no-plot",
        "--out",
        "{tmp}/jitter",
    ],
    "bus": ["--port", "0"],
    "emulator": ["--idle-exit", "1s"],
    "controller": ["--seconds", "1"],
    "fuzz": ["--count", "1"],
    "replay": ["{tmp}/x.log"],
}

#: (file name, TOML text, text the message must contain); the table each command reads
CONFIG_CASES = {
    "invalid-toml": ("bad.toml", "x = [\n", ["invalid TOML"]),
    "unknown-table": ("table.toml", "[bogus]\na = 1\n", ["bogus", "unknown table"]),
    "unknown-key": ("key.toml", "[scenario]\nsekonds = 3\n", ["scenario.sekonds", "unknown key"]),
    "wrong-type": (
        "type.toml",
        '[scenario]\neps_sigma = "big"\n',
        ["scenario.eps_sigma", "expected a number"],
    ),
    "out-of-range": (
        "range.toml",
        "[scenario]\nT = -0.05\n",
        ["scenario.T", "expected a positive number"],
    ),
    "missing-file": (None, None, ["nope.toml", "no such config file"]),
}
#: table-specific cases, for the commands that read that table
TABLE_CASES = {
    "controller": (
        "ctrl.toml",
        "[controller]\nq3_scale = true\n",
        ["controller.q3_scale"],
        ("run", "sim", "montecarlo", "controller", "replay"),
    ),
    "node": (
        "node.toml",
        "[node]\nstale_periods = 0\n",
        ["node.stale_periods", ">= 1"],
        ("run", "controller", "replay"),
    ),
    "emulator": (
        "emu.toml",
        "[emulator]\nwatchdog_timeout = -1\n",
        ["emulator.watchdog_timeout", "positive"],
        ("run", "emulator"),
    ),
    "faults-type": (
        "fspec.toml",
        "[faults]\nspec = 5\n",
        ["faults.spec", "expected a string"],
        ("run", "controller", "emulator", "fuzz"),
    ),
    "faults-key": (
        "fkey.toml",
        '[faults]\nspek = "drop=0.1"\n',
        ["faults.spek", "unknown key"],
        ("run", "controller", "emulator", "fuzz"),
    ),
    "faults-spec": (
        "fbad.toml",
        '[faults]\nspec = "drop=2"\n',
        ["drop=2", "probability"],
        ("run", "controller", "emulator", "fuzz"),
    ),
    "fuzz-key": (
        "fuzz.toml",
        "[fuzz]\nsekonds = 3\n",
        ["fuzz.sekonds", "unknown key"],
        ("fuzz",),
    ),
    "fuzz-range": ("fuzzr.toml", "[fuzz]\nrate = -5\n", ["fuzz.rate", "positive"], ("fuzz",)),
}
#: bad bus options, each refused in one clear line by every command that opens a bus
BUS_CASES = {
    "unknown-interface": (["--interface", "nosuchbus"], ["unknown CAN interface 'nosuchbus'"]),
    "missing-channel": (
        ["--interface", "socketcan", "--channel", "nosuchcan0"],
        ["nosuchcan0", "does not exist"],
    ),
    "bad-fault-spec": (["--faults", "drop=2"], ["faults: drop=2", "probability in [0, 1]"]),
}


def built(name: str) -> bool:
    try:
        importlib.import_module(COMMANDS[name][0])
    except ImportError:
        return False
    return True


def options(name: str) -> set[str]:
    parser = build_parser(only=name)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return set(sub.choices[name]._option_string_actions)


def need(name: str, *opts: str) -> None:
    if not built(name):
        pytest.skip("not built yet")
    missing = [o for o in opts if o not in options(name)]
    assert not missing, f"dualcan {name} has no {', '.join(missing)} option"


def call(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """``dualcan ARGV`` in process: (exit code, stderr). Exceptions propagate (= traceback)."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 2
    return code, capsys.readouterr().err


def assert_one_clear_line(code: int, err: str, needles: list[str]) -> None:
    assert code == 2, err
    assert "Traceback" not in err
    # one line, argparse's errors included (hil.cli._Parser prints no usage)
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("dualcan") and " error: " in line, line
    for needle in needles:
        assert needle in line, (needle, line)


def argv_for(name: str, tmp: Path, *args: str) -> list[str]:
    (tmp / "x.log").write_text("(1713.0) can0 009#0000000000000000\n")
    return [name, *[a.format(tmp=tmp) for a in EXTRA.get(name, [])], *args]


def write(tmp: Path, fname: str | None, text: str | None) -> str:
    if fname is None:
        return str(tmp / "nope.toml")
    (tmp / fname).write_text(text or "")
    return str(tmp / fname)


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
@pytest.mark.parametrize("name", list(COMMANDS))
def test_config_file_errors(name: str, case: str, tmp_path: Path, capsys, monkeypatch) -> None:
    need(name, "--config")
    fname, text, needles = CONFIG_CASES[case]
    path = write(tmp_path, fname, text)
    monkeypatch.chdir(tmp_path)  # anything a command might create lands here
    code, err = call(argv_for(name, tmp_path, "--config", path), capsys)
    assert_one_clear_line(code, err, [n.replace("nope.toml", path) for n in needles])


TABLE_PARAMS = [(n, c) for c, v in sorted(TABLE_CASES.items()) for n in v[3] if n in COMMANDS]


def _has(name: str, opt: str) -> bool:
    """At collection: True unless the command is built and lacks ``opt``."""
    return not built(name) or opt in options(name)


BUS_PARAMS = [
    (n, c)
    for n in COMMANDS
    for c in sorted(BUS_CASES)
    if _has(n, "--interface") and ("--faults" not in BUS_CASES[c][0] or _has(n, "--faults"))
]  # a fault-spec case only where the command injects faults (the relay bus does not)


@pytest.mark.parametrize(("name", "case"), TABLE_PARAMS)
def test_table_errors_where_the_table_is_read(name, case, tmp_path: Path, capsys, monkeypatch):
    fname, text, needles, _readers = TABLE_CASES[case]
    need(name, "--config")
    path = write(tmp_path, fname, text)
    monkeypatch.chdir(tmp_path)
    code, err = call(argv_for(name, tmp_path, "--config", path), capsys)
    assert_one_clear_line(code, err, needles)


@pytest.mark.parametrize(("name", "case"), BUS_PARAMS)
def test_bus_errors(name: str, case: str, tmp_path: Path, capsys, monkeypatch) -> None:
    if not built(name):
        pytest.skip("not built yet")
    args, needles = BUS_CASES[case]
    monkeypatch.chdir(tmp_path)
    code, err = call(argv_for(name, tmp_path, *args), capsys)
    assert_one_clear_line(code, err, needles)


def test_every_command_is_covered() -> None:
    """The matrix above follows COMMANDS; say which are not built yet or lack --config."""
    report = {}
    for name in COMMANDS:
        if not built(name):
            report[name] = "not built yet"
        elif "--config" not in options(name):
            report[name] = "no --config"
    print("user-error matrix gaps:", report or "none")
    assert set(COMMANDS) <= set(EXTRA), "give a new command its short arguments in EXTRA"


def test_the_real_entry_point_exits_2_with_one_line(tmp_path: Path) -> None:
    """One case per built command through ``python -m hil``, all at once."""
    bad = write(tmp_path, "key.toml", "[scenario]\nsekonds = 3\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs = {}
    for name in COMMANDS:
        if not built(name):
            continue
        has_config = "--config" in options(name)
        args = ["--config", bad] if has_config else ["--interface", "nosuchbus"]
        if not has_config and "--interface" not in options(name):
            args = ["--no-such-option"]
        procs[name] = (
            subprocess.Popen(
                [sys.executable, "-m", "hil", *argv_for(name, tmp_path, *args)],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                env=env,
                cwd=tmp_path,
            ),
            has_config,
        )
    try:
        for name, (p, has_config) in procs.items():
            _, err = p.communicate(timeout=120)
            assert p.returncode == 2, (name, err)
            assert "Traceback" not in err, (name, err)
            last = err.strip().splitlines()[-1]
            assert last.startswith("dualcan") and "error:" in last, (name, err)
            if has_config:
                assert "scenario.sekonds: unknown key" in last, (name, last)
    finally:
        for p, _ in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(5)


@pytest.mark.parametrize("name", ["run", "jitter"])
@pytest.mark.parametrize("bus", [["--interface", "virtual"], ["-i", "virtual", "-c", "x"]])
def test_an_in_process_only_bus_is_refused_at_once(
    name: str, bus: list[str], tmp_path: Path, capsys, monkeypatch
) -> None:
    """python-can's virtual bus lives in one process; the nodes are processes: exit 2
    before anything starts (no output folder, no child), one line saying why."""
    monkeypatch.chdir(tmp_path)
    code, err = call(argv_for(name, tmp_path, *bus), capsys)
    assert_one_clear_line(code, err, ["virtual", "only works inside one process"])
    assert not (tmp_path / "out").exists() and not (tmp_path / "jitter").exists()
