"""Closed loop in one process: convergence, determinism, the cost."""

from __future__ import annotations

import numpy as np
import pytest

from hil.trial import run_trial

#: Documented bound: within 60 s on the default scenario, from an initial pose error
#: of (0.5 m, 0.5 m, 45°), the pose-error norm is below this for the last 10 s.
SETTLED_BOUND = 0.05


@pytest.mark.parametrize("mode", ["dual", "cautious", "tna"])
def test_modes_converge_from_a_non_zero_initial_error(mode: str) -> None:
    res = run_trial(mode, seed=0, seconds=60, record=True)  # type: ignore[arg-type]
    assert res.series is not None and not res.diverged and res.fault is None
    err = res.series["err"]
    assert err[0] > 0.7  # the initial pose error really is large
    assert np.max(err[-200:]) < SETTLED_BOUND


def test_fixed_seed_is_bit_identical_and_seeds_differ() -> None:
    a = run_trial("dual", seed=4, seconds=20, record=True)
    b = run_trial("dual", seed=4, seconds=20, record=True)
    c = run_trial("dual", seed=5, seconds=20, record=True)
    assert a.series is not None and b.series is not None and c.series is not None
    assert a.cost == b.cost
    for key in a.series:
        assert np.array_equal(a.series[key], b.series[key]), key
    assert a.cost != c.cost


def test_cost_is_the_accumulated_pose_error_norm() -> None:
    res = run_trial("tna", seed=1, seconds=10, record=True)
    assert res.series is not None
    assert res.cost == pytest.approx(float(np.sum(res.series["err"])), rel=1e-12)
    ref, pose = res.series["ref"], res.series["pose"]
    dphi = np.angle(np.exp(1j * (ref[:, 2] - pose[:, 2])))
    norm = np.sqrt((ref[:, 0] - pose[:, 0]) ** 2 + (ref[:, 1] - pose[:, 1]) ** 2 + dphi**2)
    np.testing.assert_allclose(res.series["err"], norm, rtol=1e-12, atol=1e-15)


def test_common_random_numbers_same_robot_for_every_mode() -> None:
    from hil.scenario import get_scenario, plant_config

    sc = get_scenario("paper")
    assert plant_config(sc, 3) == plant_config(sc, 3)
    assert plant_config(sc, 3) != plant_config(sc, 4)
    a = run_trial("hce", seed=3, seconds=1, record=True)
    b = run_trial("tna", seed=3, seconds=1, record=True)
    assert a.series is not None and b.series is not None
    # identical robot and initial state: the first pose is the same
    assert np.array_equal(a.series["pose"][0], b.series["pose"][0])


def test_a_custom_scenario_keeps_its_fields_when_the_duration_is_given() -> None:
    """Regression: run_trial(scenario=<Scenario>, seconds=S) used to fall back to the
    named defaults, silently dropping the scenario's own fields."""
    from hil.scenario import get_scenario, with_fields

    quiet = with_fields(get_scenario("paper"), eps_sigma=0.0)
    a = run_trial("tna", seed=0, seconds=5, scenario=quiet)
    b = run_trial("tna", seed=0, scenario=with_fields(quiet, seconds=5))
    c = run_trial("tna", seed=0, seconds=5)
    assert a.cost == b.cost and a.steps == 100
    assert a.cost != c.cost
