"""Scenarios of docs/reproduction.md: ``paper`` unchanged, ``paper-literal`` as written."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pins import CLOSED_LOOP_RTOL, close_to_pin

from firmware.core.controller import Controller
from hil.scenario import controller_config, get_scenario, with_fields
from hil.trial import run_trial
from plant_emulator.physics.params import RobotParams
from protocol.configtools import ConfigError

#: Costs of trial seed 3 (180 s) in the ``paper`` scenario, computed on the code before
#: the ``paper-literal`` scenario was added: ``paper`` must not change. Pinned on one
#: machine, so compared within the pin's tolerance on any other (tests/pins.py).
PAPER_SEED3_COST = {"dual": 67.44407015140605, "tna": 67.8502262564418}


def test_paper_scenario_cost_is_pinned() -> None:
    for mode, cost in PAPER_SEED3_COST.items():
        got = run_trial(mode, seed=3, scenario="paper").cost  # type: ignore[arg-type]
        assert close_to_pin(got, cost, CLOSED_LOOP_RTOL), (mode, got, cost)


def test_paper_literal_tna_gets_nominal_values_and_no_friction() -> None:
    sc = get_scenario("paper-literal")
    n = controller_config(sc, "tna", seed=0).nominal
    assert (n.viscous, n.coulomb) == (0.0, 0.0)
    nom = RobotParams()  # §IV's list
    assert (n.d, n.m_c, n.m_w, n.I_c, n.I_w, n.I_m) == (
        nom.d, nom.m_c, nom.m_w, nom.I_c, nom.I_w, nom.I_m,
    )  # fmt: skip
    # ... and it reaches law (7): the same TNA trial with friction knowledge differs
    knows = with_fields(sc, tna_friction=True, seconds=2.0)
    a = run_trial("tna", seed=1, scenario=with_fields(sc, seconds=2.0)).cost
    assert a != run_trial("tna", seed=1, scenario=knows).cost
    # the 'paper' scenario's TNA keeps the friction model it always had
    p = controller_config(get_scenario("paper"), "tna", seed=0).nominal
    assert (p.viscous, p.coulomb) == (nom.viscous_r, nom.coulomb_r)


def test_paper_literal_prior_agrees_with_its_w0_draw() -> None:
    sc = get_scenario("paper-literal")
    est = controller_config(sc, "dual", seed=0).estimator
    assert (est.g1_mean, est.g2_mean) == (0.0, 0.0)  # w̄0 = 0: no preliminary information
    assert est.p0_f >= est.w0_sigma_f**2 and est.p0_g >= est.w0_sigma_g**2
    # P0 also covers the distance of w̄0 = 0 from the truth: E[g1²] over the robots
    assert est.p0_g >= est.w0_sigma_g**2 + 0.125**2 * 0.6
    # the draw really has the spread the prior claims (200 trials' ŵ0)
    L = sc.rbf.L_f
    w = np.array([Controller(controller_config(sc, "dual", seed=s)).w0 for s in range(200)])
    assert abs(w[:, : 2 * L].std() / est.w0_sigma_f - 1.0) < 0.02
    assert abs(w[:, 2 * L :].std() / est.w0_sigma_g - 1.0) < 0.1
    # ... and the firmware's own check refuses a prior narrower than the draw
    with pytest.raises(ConfigError, match="p0_g"):
        controller_config(with_fields(sc, p0_g=0.05), "dual", seed=0)
    # the prior is broader than 'paper''s (the choice documented in docs/reproduction.md)
    paper = get_scenario("paper")
    assert sc.w0_sigma_g > paper.w0_sigma_g and sc.p0_g > paper.p0_g


def test_paper_literal_differs_from_paper_only_in_its_documented_fields() -> None:
    a = dataclasses.asdict(get_scenario("paper"))
    b = dataclasses.asdict(get_scenario("paper-literal"))
    changed = {k for k in a if a[k] != b[k]}
    assert changed == {"name", "tna_friction", "w0_sigma_f", "w0_sigma_g", "p0_f", "p0_g"}
