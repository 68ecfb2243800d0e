"""What a campaign runs (hil.montecarlo.campaign): its variants and trials, sweeps of Q3
and of scenario fields, controller overrides per mode."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcruns import small_campaign

from hil.montecarlo.campaign import Campaign, parse_sweep, scenario_with
from hil.scenario import get_scenario
from protocol.configtools import ConfigError


def test_scenario_field_sweep_runs_every_mode(tmp_path: Path) -> None:
    camp = small_campaign(
        trials=1, seconds=2.0, modes=("dual", "tna"), sweep=parse_sweep("eps_sigma=0,0.02")
    )
    specs = camp.specs()
    assert [(s.mode, s.sweep_value, s.scenario.eps_sigma) for s in specs] == [
        ("dual", 0.0, 0.0), ("tna", 0.0, 0.0), ("dual", 0.02, 0.02), ("tna", 0.02, 0.02)
    ]  # fmt: skip
    nested = scenario_with(camp.scenario, "spread.friction", 0.2)
    assert nested.spread.friction == 0.2 and nested.spread.mass == camp.scenario.spread.mass
    assert specs[0].scenario.spread == camp.scenario.spread


@pytest.mark.parametrize(
    "text, match",
    [
        ("q3_scale", "expected NAME="),
        ("q3_scale=-1.5,0", "outside"),
        ("q3_scale=a", "numbers"),
        ("eps_sigma=0.1,0.1", "repeated"),
    ],
)
def test_bad_sweeps(text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_sweep(text)


def test_bad_sweep_fields() -> None:
    sc = get_scenario("paper", seconds=2.0)
    with pytest.raises(ConfigError, match="not a scenario field"):
        scenario_with(sc, "eps_sigmaa", 0.1)
    with pytest.raises(ConfigError, match="scalar numeric"):
        scenario_with(sc, "name", 1.0)
    with pytest.raises(ConfigError, match="modes"):
        Campaign(scenario=sc, modes=("dual", "lqr"))


def test_q3_override_reaches_dual_only() -> None:
    camp = small_campaign(controller_overrides={"q3_scale": -0.5, "torque_limit": 80.0})
    assert camp.overrides_for("dual", None) == {"q3_scale": -0.5, "torque_limit": 80.0}
    assert camp.overrides_for("hce", None) == {"torque_limit": 80.0}
    from hil.scenario import controller_config

    for spec in camp.specs()[:4]:  # every mode builds its controller without a ConfigError
        cfg = controller_config(spec.scenario, spec.mode, spec.seed, **spec.overrides)  # type: ignore[arg-type]
        if spec.mode == "dual":
            assert cfg.Q3 == (-0.5, -0.5)
        assert cfg.torque_limit == 80.0
