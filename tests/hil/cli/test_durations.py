"""Run lengths: at least one period, at most 24 h; outside that, exit 2 and one line.

Everywhere a duration is accepted: ``--seconds`` of sim, run, montecarlo, jitter,
controller and emulator, ``[scenario] seconds`` and ``[node] seconds`` of a config
file. (Before: ``1e308`` was an OverflowError traceback; ``1e-9`` a run of 0 steps
that "succeeded" with final error nan.)
"""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.cli import main
from protocol.configtools import MAX_SECONDS

#: the other arguments of each command (nothing is started: the check comes first)
ARGS = {
    "sim": ["sim"],
    "run": ["run", "--no-progress"],
    "montecarlo": ["montecarlo", "--trials", "1", "--workers", "0", "--no-progress", "--no-plots"],
    "jitter": ["jitter", "--no-cyclictest", "--no-progress", "--no-plot"],
    "controller": ["controller"],
    "emulator": ["emulator"],
}
BAD = {"1e308": "at most 86400 s", "inf": "a finite number", "86401": "at most",
       "1e-9": "at least one period", "0.049": "at least one period"}  # fmt: skip


def one_line(err: str, *needles: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], err


@pytest.mark.parametrize("value", sorted(BAD))
@pytest.mark.parametrize("name", sorted(ARGS))
def test_seconds_out_of_range(name: str, value: str, tmp_path: Path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main([*ARGS[name], "--seconds", value]) == 2
    one_line(capsys.readouterr().err, "--seconds", BAD[value])
    assert not (tmp_path / "runs").exists()  # refused before any output or process


def test_the_period_given_is_the_one_checked(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--no-progress", "--period", "10ms", "--seconds", "0.005"]) == 2
    one_line(capsys.readouterr().err, "--seconds", "T = 0.01 s")
    assert main(["jitter", "--no-cyclictest", "--period", "1s", "--seconds", "0.5"]) == 2
    one_line(capsys.readouterr().err, "--seconds", "T = 1 s")


@pytest.mark.parametrize("name", ["sim", "run", "montecarlo", "controller", "emulator"])
def test_scenario_seconds_in_the_file(name: str, tmp_path: Path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for value, needle in (("1e308", "at most"), ("1e-9", "at least one period")):
        cfg = tmp_path / "c.toml"
        cfg.write_text(f"[scenario]\nseconds = {value}\n")
        assert main([*ARGS[name], "--config", str(cfg)]) == 2
        one_line(capsys.readouterr().err, "scenario.seconds", needle)


def test_node_seconds_in_the_file(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "n.toml"
    cfg.write_text("[node]\nseconds = 1e308\n")
    assert main(["controller", "--config", str(cfg)]) == 2
    one_line(capsys.readouterr().err, "node.seconds", "86400")


def test_the_bounds_themselves_are_accepted(capsys) -> None:
    """One period (one step, a defined cost) and the ceiling's check itself."""
    assert main(["sim", "--seconds", "0.05", "--json"]) == 0
    assert '"seconds": 0.05' in capsys.readouterr().out
    assert main(["sim", "--seconds", "0.05"]) == 0  # the text line names the length given
    assert "on paper, 0.05 s: cost" in capsys.readouterr().out
    from protocol.configtools import check_seconds

    assert check_seconds(MAX_SECONDS, 0.05) == MAX_SECONDS
