"""Configuration: frozen dataclasses from TOML, with one clear line for each mistake."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware.core.config import ControllerConfig
from hil.runconfig import load_run_config
from protocol.configtools import ConfigError, from_mapping, load_toml


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"T": -0.05}, "T: expected a positive number"),
        ({"q1": [1.0, 0.0]}, "Q1 must be positive definite"),
        ({"q1": [1.0, -2.0]}, "Q1 must be positive definite"),
        ({"mode": "dual", "q3": [-1.5, 0.0]}, "q3: element 0 is -1.5, expected in [-q1, 0]"),
        ({"mode": "dual", "q3": [0.1, 0.0]}, "q3: element 0"),
        ({"mode": "dual", "q3_scale": 0.5}, "q3_scale: expected a number in [-1, 0]"),
        ({"mode": "hce", "q3_scale": -0.5}, "fixed by mode 'hce'"),
        ({"mode": "duel"}, "mode: expected one of"),
        ({"kd": 1.0}, "kd: expected -1 < kd < 1"),
        ({"Tt": 0.05}, "Tt: unknown key"),
        ({"T": "fast"}, "T: expected a number, got 'fast'"),
        ({"q1": [1.0]}, "q1: expected a list of 2"),
        ({"gains": {"k1": -1.0}}, "gains.k1: expected a positive number"),
        ({"estimator": {"p0_g": 1e-6}}, "claims less uncertainty"),
        ({"torque_limit": 0.0}, "torque_limit: expected a positive number"),
        ({"T": float("nan")}, "expected a finite number"),
    ],
)
def test_bad_controller_values_are_named(data: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as exc:
        from_mapping(ControllerConfig, data, "controller")
    assert needle in str(exc.value)
    assert "\n" not in str(exc.value)


def test_valid_toml_round_trip(tmp_path: Path) -> None:
    p = tmp_path / "run.toml"
    p.write_text(
        "[scenario]\nseconds = 12.5\neps_sigma = 0.02\n[scenario.spread]\nfriction = 0.3\n"
        "[controller]\nq3_scale = -0.5\ntorque_limit = 20.0\n"
    )
    sc, ctrl = load_run_config(str(p))
    assert sc.seconds == 12.5 and sc.spread.friction == 0.3 and sc.eps_sigma == 0.02
    cfg = from_mapping(ControllerConfig, {"mode": "dual", **ctrl})
    assert cfg.Q3 == (-0.5, -0.5) and cfg.torque_limit == 20.0


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[scenario\nseconds=1", "invalid TOML"),
        ("[scenaro]\nseconds = 1\n", "scenaro: unknown table"),
        ("[scenario]\nsecnds = 1\n", "scenario.secnds: unknown key"),
        ("[scenario]\nseconds = -1\n", "scenario.seconds: expected a positive number"),
        ("[scenario.spread]\nmass = 2.0\n", "scenario.spread.mass: expected a relative spread"),
        ("[controller]\nmode = 'hce'\n", "set the mode with --mode"),
        ("scenario = 3\n", "scenario: expected a table"),
    ],
)
def test_bad_files_are_one_clear_line(tmp_path: Path, text: str, needle: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_run_config(str(p))
    assert needle in str(exc.value)


def test_missing_file() -> None:
    with pytest.raises(ConfigError, match="no such config file"):
        load_toml("/nonexistent/x.toml")
