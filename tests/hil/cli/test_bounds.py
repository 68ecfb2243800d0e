"""Bounds: every number a user gives, from a config file or the command line, meets
one set of bounds (``protocol.configtools``), and memory preallocated from a user's
numbers is bounded before it is allocated.

A refusal is exit 2 and one line naming the key; a wrong-typed option is one line too
(``dualcan CMD: error: ...``), never argparse's whole usage. The cases that on an
unbounded build would allocate gigabytes run in a child whose address space is
limited (``RLIMIT_AS``), so a regression fails the test instead of the machine.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from firmware.nodeconfig import NodeConfig
from hil.cli import main
from plant_emulator.config import EmulatorNodeConfig
from protocol.configtools import ConfigError, from_mapping

ROOT = Path(__file__).resolve().parents[3]


def one_line(err: str, *needles: str) -> str:
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def toml(tmp_path: Path, text: str) -> str:
    p = tmp_path / "c.toml"
    p.write_text(text)
    return str(p)


# -- the period: one bound, from the file as from --period ------------------------------
@pytest.mark.parametrize("T", ["0.0001", "2.0", "0.0009"])
@pytest.mark.parametrize("cmd", ["run", "sim", "controller", "emulator", "jitter"])
def test_a_config_files_period_meets_the_bound_of_period(
    tmp_path: Path, capsys, monkeypatch, cmd: str, T: str
) -> None:
    monkeypatch.chdir(tmp_path)
    extra = {
        "run": ["--seconds", "3", "--clock", "realtime", "--no-progress", "--out", "o"],
        "sim": ["--seconds", "0.01"],
        "controller": ["--seconds", "0.01", "--interface", "virtual"],
        "emulator": ["--idle-exit", "1s", "--interface", "virtual"],
        "jitter": ["--seconds", "1", "--no-cyclictest", "--no-plot", "--out", "j"],
    }[cmd]
    assert main([cmd, "--config", toml(tmp_path, f"[scenario]\nT = {T}\n"), *extra]) == 2
    one_line(capsys.readouterr().err, f"dualcan {cmd}: error:", "scenario.T", "1 ms and 1 s")


def limited(argv: list[str], cwd: Path, gib: float = 1.5) -> subprocess.CompletedProcess[str]:
    """``python -m hil ARGV`` in a child that cannot map more than ``gib`` GiB."""
    cap = int(gib * 2**30)

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "hil", *argv],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=limit,
    )


def test_a_nanosecond_period_is_refused_before_any_memory_is_asked_for(tmp_path: Path) -> None:
    """T = 1e-9 once grew the controller to 24 GB: now one line, exit 2."""
    cfg = toml(tmp_path, "[scenario]\nT = 1e-9\n")
    for argv in (["sim", "--config", cfg, "--seconds", "3", "--out", "s"],
                 ["controller", "--config", cfg, "--seconds", "3", "--interface", "virtual",
                  "--steps-out", "steps.npz"]):  # fmt: skip
        r = limited(argv, tmp_path)
        assert r.returncode == 2, r.stderr[-2000:]
        one_line(r.stderr, "scenario.T", "1 ms and 1 s")


def test_a_record_sized_by_seconds_over_T_is_bounded_before_it_is_allocated(
    tmp_path: Path,
) -> None:
    """24 h at 1 ms is 86.4 M rows (13 GB of recorded series): refused, naming why."""
    cfg = toml(tmp_path, "[scenario]\nT = 0.001\n")
    for argv in (["sim", "--config", cfg, "--seconds", "86400", "--out", "s"],
                 ["run", "--period", "1ms", "--seconds", "86400", "--no-progress", "--out", "r"],
                 ["controller", "--period", "1ms", "--seconds", "86400", "--interface",
                  "virtual", "--steps-out", "steps.npz"]):  # fmt: skip
        r = limited(argv, tmp_path)
        assert r.returncode == 2, r.stderr[-2000:]
        one_line(r.stderr, "seconds", "rows", "preallocate")


@pytest.mark.parametrize(
    ("table", "key", "value", "says"),
    [
        ("node", "record_capacity", "1000000000", "rows"),
        ("node", "rx_record_capacity", "1000000000", "rows"),
        ("emulator", "truth_capacity", "1000000000", "rows"),
        ("emulator", "estimate_capacity", "1000000000", "rows"),
    ],
)
def test_record_sizes_in_a_file_are_bounded(table: str, key: str, value: str, says: str) -> None:
    cls = NodeConfig if table == "node" else EmulatorNodeConfig
    with pytest.raises(ConfigError, match=f"{table}.{key}: .*{says}"):
        from_mapping(cls, {key: int(value)}, table)


# -- limits and detectors: positive, finite, under a ceiling ---------------------------
@pytest.mark.parametrize(
    ("cls", "table", "key", "values"),
    [
        (EmulatorNodeConfig, "emulator", "overspeed", [-1.0, 0.0, 1e300, 1001.0]),
        (EmulatorNodeConfig, "emulator", "idle_exit", [-1.0, 0.0, 1e300]),
        (EmulatorNodeConfig, "emulator", "truth_period", [-1.0, 0.0, 1e300]),
        (NodeConfig, "node", "max_speed", [-1.0, 0.0, 1e300]),
        (NodeConfig, "node", "max_position", [-1.0, 0.0, 1e300]),
        (NodeConfig, "node", "stale_floor", [-1.0, 1e300]),
    ],
)
def test_a_limit_or_detector_cannot_be_switched_off(
    cls: type, table: str, key: str, values: list[float]
) -> None:
    for v in values:
        with pytest.raises(ConfigError, match=f"^{table}.{key}: "):
            from_mapping(cls, {key: v}, table)
    from_mapping(cls, {key: 0.5}, table)  # a sensible value stays accepted


def test_a_spin_margin_is_at_most_one_period(tmp_path: Path, capsys) -> None:
    with pytest.raises(ConfigError, match=r"^node\.spin_margin: "):
        from_mapping(NodeConfig, {"spin_margin": 1e300}, "node")
    argv = ["controller", "--period", "10ms", "--spin-margin", "20ms", "--seconds", "1",
            "--interface", "virtual"]  # fmt: skip
    assert main(argv) == 2
    one_line(capsys.readouterr().err, "spin_margin", "T = 0.01 s")


def test_overspeed_1e300_is_refused_by_a_run_before_it_starts(tmp_path: Path, capsys) -> None:
    cfg = toml(tmp_path, "[emulator]\noverspeed = 1e300\n")
    argv = ["run", "--config", cfg, "--seconds", "1", "--no-progress", "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    one_line(capsys.readouterr().err, "emulator.overspeed", "ceiling")


def test_stale_floor_zero_is_accepted_and_documented_so() -> None:
    """0 means no floor (the limit is then stale_periods·T, still a detector): the code
    and docs/config.md say the same."""
    assert from_mapping(NodeConfig, {"stale_floor": 0.0}, "node").stale_floor == 0.0
    with pytest.raises(ConfigError, match=r"0 \(no floor"):
        from_mapping(NodeConfig, {"stale_floor": -1.0}, "node")
    row = next(
        x for x in (ROOT / "docs/config.md").read_text().splitlines() if "| `stale_floor` |" in x
    )
    assert "0 (no floor" in row, row


# -- argparse's errors: one line, every command -----------------------------------------
BAD_ARGS = [
    ["run", "--watchdog", "nan"],
    ["run", "--period", "1e9"],
    ["run", "--period", "abc"],
    ["run", "--seconds", "abc"],
    ["run", "--torque-limit", "abc"],
    ["run", "--seed", "x"],
    ["run", "--mode", "bogus"],
    ["run", "--clock", "sometimes"],
    ["run", "--no-such-flag"],
    ["sim", "--seed", "1.5"],
    ["sim", "--seconds", "abc"],
    ["sim", "--mode", "x"],
    ["sim", "--torque-limit", "abc"],
    ["sim", "--scenario", "nope"],
    ["montecarlo", "--trials", "abc"],
    ["montecarlo", "--workers", "x"],
    ["montecarlo", "--seed", "1e3"],
    ["jitter", "--period", "10s"],
    ["jitter", "--period", "abc"],
    ["jitter", "--seconds", "x"],
    ["bus", "--port", "70000"],
    ["bus", "--port", "abc"],
    ["bus", "--measure", "abc"],
    ["bus", "--burst", "9"],
    ["bus", "--bogus"],
    ["emulator", "--watchdog", "nan"],
    ["emulator", "--idle-exit", "-1"],
    ["emulator", "--period", "5s"],
    ["controller", "--torque-limit", "abc"],
    ["controller", "--period", "1e9"],
    ["controller", "--stale-periods", "x"],
    ["controller", "--seed", "y"],
    ["fuzz", "--count", "abc"],
    ["fuzz", "--seed", "z"],
    ["replay"],
    ["replay", "x.log", "--period", "abc"],
]


@pytest.mark.parametrize("argv", BAD_ARGS, ids=[" ".join(a) for a in BAD_ARGS])
def test_a_wrong_option_is_one_line_not_the_usage(argv: list[str], capsys) -> None:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own exit
        code = exc.code  # type: ignore[assignment]
    assert code == 2
    line = one_line(capsys.readouterr().err, f"dualcan {argv[0]}: error: ")
    assert not line.startswith("usage")


def test_an_unknown_option_is_named_by_its_command(capsys) -> None:
    assert main(["sim", "--no-such-flag"]) == 2
    one_line(capsys.readouterr().err, "dualcan sim: error: unrecognized arguments: --no-such-flag")


def test_the_bus_takes_c_for_its_channel_like_every_command() -> None:
    from hil.cli import build_parser

    args = build_parser(only="bus").parse_args(["bus", "-c", "/tmp/x.sock"])
    assert args.channel == "/tmp/x.sock"
