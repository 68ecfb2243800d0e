"""The map of the claims (hil.montecarlo.design, design_run, design_stats, design_report):
design, runner, analysis."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from mcruns import strip_wall, tiny_design

from hil.montecarlo.campaign_run import run_campaign
from hil.montecarlo.design import (
    DesignRun,
    cell_id,
    claims_design,
    load_design,
)
from hil.montecarlo.design_run import run_design
from hil.montecarlo.design_stats import analyse, cell_costs, paired_z, pitman_morgan
from hil.montecarlo.executors import InlineExecutor
from hil.scenario import get_scenario


def test_half_fraction_is_the_resolution_vi_design() -> None:
    d = claims_design()
    cells = np.array(d.cells())
    assert cells.shape == (32, 6) and d.resolution == 6
    assert len({tuple(c) for c in cells}) == 32
    assert (cells.prod(axis=1) == 1).all()  # I = ABCDEF
    for a, b in itertools.combinations(range(6), 2):  # main effects orthogonal
        assert (cells[:, a] * cells[:, b]).sum() == 0
    for k in range(1, 6):  # no effect of fewer than 6 factors is aliased with the mean
        for sub in itertools.combinations(range(6), k):
            assert cells[:, list(sub)].prod(axis=1).sum() == 0


def test_cell_scenarios_take_the_factor_levels() -> None:
    d = claims_design()
    run = DesignRun(design=d, base=get_scenario("paper-literal"), trials=1)
    lo = run.campaign((-1,) * 5 + (-1,)).scenario
    hi = run.campaign((1,) * 6).scenario
    assert (lo.tna_friction, hi.tna_friction) == (False, True)
    assert (lo.w0_sigma_g, hi.w0_sigma_g) == (0.05, 0.3)  # tight ('paper') / broad
    assert lo.initial_pose == (0.0, 0.0, 0.7853981633974483)
    assert hi.initial_pose == (-0.5, -0.5, 0.0)
    assert (lo.spread.mass, hi.spread.inertia) == (0.3, 0.5)
    assert (lo.encoder.vel_noise, hi.encoder.vel_noise) == (0.002, 0.01)
    assert lo.torque_limit is None and hi.torque_limit == 20.0
    assert lo.R_eps < hi.R_eps  # R_ε follows the velocity noise


def test_design_cells_equal_each_cells_campaign_alone(tmp_path: Path) -> None:
    run = tiny_design()
    res = run_design(run, tmp_path / "d", InlineExecutor(), progress=False)
    assert res.complete and res.new == 4 * 2 * 2
    for c in run.cells:
        alone = tmp_path / f"alone{cell_id(c)}"
        run_campaign(run.campaign(c), alone, InlineExecutor(), progress=False)
        assert strip_wall(alone / "results.csv") == strip_wall(
            tmp_path / "d" / "cells" / cell_id(c) / "results.csv"
        )
    # the cells differ (the factors reach the trials) and share their robots (CRN)
    costs = {cell_id(c): cell_costs(res.rows[cell_id(c)], 2, run.modes) for c in run.cells}
    assert costs["--"][0, 1] != costs["-+"][0, 1]  # TNA's friction knowledge
    assert costs["--"][0, 0] == costs["-+"][0, 0]  # dual does not use TNA's model


def test_main_effect_is_high_minus_low_of_the_cells_paired_means() -> None:
    run = tiny_design(trials=4)
    rng = np.random.default_rng(1)
    rows = {}
    for c in run.cells:
        rs = []
        for i in range(4):
            for m in run.modes:
                cost = 10 + rng.normal() + (0.5 * c[1] if m == "tna" else 0.0)
                rs.append({"trial": str(i), "seed": str(i), "mode": m, "cost": repr(cost),
                           "diverged": "false", "max_torque": "1.0"})  # fmt: skip
        rows[cell_id(c)] = rs
    s = analyse(run, rows)
    cell_mean = {c["cell"]: c["diff"]["tna"]["mean"] for c in s["cells"]}
    want = (cell_mean["-+"] + cell_mean["++"]) / 2 - (cell_mean["--"] + cell_mean["+-"]) / 2
    got = s["main_effects"]["tna_friction"]["tna"]["effect"]
    assert got == pytest.approx(want, rel=1e-12)
    assert got == pytest.approx(1.0, abs=1.0)  # the planted effect of +0.5 per level


def test_orderings_statistics() -> None:
    rng = np.random.default_rng(0)
    y = rng.normal(size=400)
    x = 3.0 * y + rng.normal(size=400)  # var(x) ≈ 10 var(y)
    assert pitman_morgan(x, y) > 5 and pitman_morgan(y, x) < -5
    assert abs(pitman_morgan(y + rng.normal(scale=1e-3, size=400), y)) < 3
    m, _se, z = paired_z(np.array([1.0, 2.0, 3.0]))
    assert (m, z) == (2.0, pytest.approx(2.0 / (1.0 / np.sqrt(3.0))))


def test_toml_design_and_cli(tmp_path: Path) -> None:
    from hil.cli import main

    f = tmp_path / "d.toml"
    f.write_text(
        'name = "two"\n[[factor]]\nname = "eps"\nlow = {eps_sigma = 0.01}\n'
        'high = {eps_sigma = 0.05}\n[[factor]]\nname = "tf"\nlow = {tna_friction = false}\n'
        "high = {tna_friction = true}\n"
    )
    assert [x.name for x in load_design(str(f)).factors] == ["eps", "tf"]
    out = tmp_path / "cli"
    argv = ["montecarlo", "--design", str(f), "--trials", "3", "--seconds", "1",
            "--modes", "hce,dual,tna", "--workers", "0", "--out", str(out),
            "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    s = json.loads((out / "design_summary.json").read_text())
    assert len(s["cells"]) == 4 and "dual < hce" in s["cells"][0]["orderings"]
    assert (out / "design.png").stat().st_size > 10_000
    assert "MAIN EFFECTS" in (out / "design.txt").read_text()
    assert main(argv) == 2  # the folder holds a design: usage error
    bad = tmp_path / "bad.toml"
    bad.write_text('[[factor]]\nname = "x"\nlow = {nope = 1}\nhigh = {}\n')
    assert main(["montecarlo", "--design", str(bad), "--out", str(tmp_path / "b")]) == 2
    assert main(["montecarlo", "--design", "no-such-design"]) == 2


def test_diagnosis_reads_the_trial() -> None:
    from hil.montecarlo.diagnose import diagnose
    from hil.trial import run_trial

    sc = get_scenario("paper-literal", seconds=2.0)
    d = diagnose(sc, "hce", seed=1)
    r = run_trial("hce", 1, scenario=sc)
    assert d["cost"] == r.cost and d["torque_peak"] == r.max_torque
    g1, g2 = d["true_g"]
    assert 0.05 < g1 < 0.2 and 0.0 < g2 < g1  # T·M̄⁻¹ of a robot near nominal
    signs = d["g1_sign_first_steps"]
    assert len(signs) == 5 and set(signs) <= {"+", "-"}
    first_plus = signs.find("+")
    assert d["steps_to_positive_g1"] == first_plus or first_plus == -1
    assert (d["left_chi_f_at_s"] is None) == (d["steps_outside_chi_f"] == 0)
    assert diagnose(sc, "tna", seed=1)["steps_to_positive_g1"] is None
