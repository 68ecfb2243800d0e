"""Replay settings: the run's ``summary.json`` beside the log, overridden by the caller;
a recorded ``--config`` that is gone is an error."""

from __future__ import annotations

import json

import pytest

from hil.replay.settings import build_controller_config, resolve_settings
from protocol.configtools import ConfigError


def test_settings_from_the_summary_beside_the_log(tmp_path):
    options = {"mode": "tna", "seed": 4, "scenario": "circle", "clock": "realtime",
               "period": 0.02, "config": None,
               "extra_controller": ["--torque-limit", "5.0"]}  # fmt: skip
    (tmp_path / "summary.json").write_text(json.dumps({"options": options}), encoding="utf-8")
    st, notes = resolve_settings(tmp_path / "can.log")
    assert (st.mode, st.seed, st.scenario, st.clock, st.period) == (
        "tna", 4, "circle", "realtime", 0.02)  # fmt: skip
    assert st.torque_limit == 5.0 and not notes
    cfg = build_controller_config(st)
    assert cfg.torque_limit == 5.0 and cfg.T == 0.02 and cfg.mode == "tna"
    st2, _ = resolve_settings(tmp_path / "can.log", mode="dual", seed=1)
    assert (st2.mode, st2.seed, st2.scenario) == ("dual", 1, "circle")
    assert st2.sources["mode"] == "command line" and st2.sources["scenario"] == "summary.json"
    # a run's --config that is gone is an error, not a silent default
    options["config"] = "gone.toml"
    (tmp_path / "summary.json").write_text(json.dumps({"options": options}), encoding="utf-8")
    with pytest.raises(ConfigError, match=r"gone\.toml"):
        resolve_settings(tmp_path / "can.log")
    (tmp_path / "gone.toml").write_text("[controller]\nkd = 0.1\n", encoding="utf-8")
    st3, _ = resolve_settings(tmp_path / "can.log")  # found beside the log
    assert build_controller_config(st3).kd == 0.1
