"""The mechanism design (hil.montecarlo.design.mechanism_design): its cells and what
they hand the controller, the prior mean of Ĝ (Scenario.g_mean), designs run
through a hardware profile, and the diagnosis under the drives' limits."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from firmware.core.estimator import initial_weights
from firmware.core.reference import Reference
from hil.montecarlo.design import (
    CONFIDENT_P0_G,
    DESIGN,
    FAR_POSE,
    Design,
    DesignRun,
    Factor,
    cell_id,
    load_design,
    mechanism_design,
    nominal_g,
)
from hil.montecarlo.design_report import format_design_table
from hil.montecarlo.design_run import run_design
from hil.montecarlo.design_stats import analyse
from hil.montecarlo.executors import InlineExecutor
from hil.scenario import controller_config, get_scenario, with_fields
from hil.trial import pose_error_norm
from protocol.configtools import ConfigError
from protocol.hardware import load_profile


def test_mechanism_is_a_full_two_cubed_on_paper_literal() -> None:
    d = load_design("mechanism")
    assert d == mechanism_design() and not d.half and d.base == "paper-literal"
    assert [f.name for f in d.factors] == ["g_prior", "p0_g", "initial_error"]
    cells = d.cells()
    assert len(cells) == 8 and len({tuple(c) for c in cells}) == 8


def test_nominal_g_is_the_nominal_robots_t_m_inverse() -> None:
    g1, g2 = nominal_g(0.05)
    assert g1 == pytest.approx(0.0966, abs=1e-4) and g2 == pytest.approx(0.0324, abs=1e-4)
    assert nominal_g(0.1) == pytest.approx((2 * g1, 2 * g2))  # G = T·M̄⁻¹


def test_confidently_wrong_cell_holds_the_wrong_sign_exactly() -> None:
    run = DesignRun(design=mechanism_design(), base=get_scenario("paper-literal"), trials=1)
    g1, g2 = nominal_g()
    for levels in run.cells:
        sc = run.campaign(levels).scenario
        cfg = controller_config(sc, "hce", 3)
        est = cfg.estimator
        sign = -1.0 if levels[0] > 0 else 1.0
        assert (est.g1_mean, est.g2_mean) == (sign * g1, sign * g2)
        assert est.p0_g == (CONFIDENT_P0_G if levels[1] > 0 else 0.1)
        w0 = initial_weights(cfg.rbf.L_f, est, cfg.w0_seed)
        assert tuple(w0[-2:]) == (sign * g1, sign * g2)  # held, not drawn
        ref = np.zeros(5)
        Reference(sc.reference).sample(0.0, ref)
        norm = pose_error_norm(ref, sc.initial_pose)
        assert norm == pytest.approx(4.52 if levels[2] > 0 else 1.06, abs=0.01)
    assert run.campaign((1, 1, 1)).scenario.initial_pose == FAR_POSE


def test_g_mean_is_the_prior_mean_of_the_drawn_g() -> None:
    base = get_scenario("paper-literal")
    moved = with_fields(base, g_mean=(0.1, -0.02))
    a, b = controller_config(base, "dual", 5), controller_config(moved, "dual", 5)
    wa = initial_weights(a.rbf.L_f, a.estimator, a.w0_seed)
    wb = initial_weights(b.rbf.L_f, b.estimator, b.w0_seed)
    assert (wb[:-2] == wa[:-2]).all()  # the same draw (common random numbers)
    assert wb[-2:] - wa[-2:] == pytest.approx([0.1, -0.02], abs=1e-15)
    with pytest.raises(ConfigError):
        with_fields(base, g_mean=(0.1,))


def _tiny(hardware: object = None) -> DesignRun:
    design = Design(
        name="tiny",
        factors=(Factor("eps", {"eps_sigma": 0.01}, {"eps_sigma": 0.05}),),
    )
    base = get_scenario("paper", seconds=0.5)
    return DesignRun(
        design=design,
        base=base,
        trials=2,
        modes=("hce", "cautious", "dual", "tna"),
        hardware=hardware,  # type: ignore[arg-type]
    )


def test_a_design_runs_every_cell_through_the_hardware_profile(tmp_path: Path) -> None:
    hw = load_profile()
    run = _tiny(hw)
    assert all(run.campaign(c).hardware == hw for c in run.cells)
    assert DesignRun.from_json(json.loads(json.dumps(run.to_json()))) == run
    res = run_design(run, tmp_path / "d", InlineExecutor(), progress=False)
    peaks = [float(r["max_torque"]) for rs in res.rows.values() for r in rs]
    assert max(peaks) <= hw.torque_limit
    free = run_design(_tiny(), tmp_path / "free", InlineExecutor(), progress=False)
    assert max(float(r["max_torque"]) for rs in free.rows.values() for r in rs) > hw.torque_limit
    cell = json.loads((tmp_path / "d" / "cells" / "-" / "campaign.json").read_text())
    assert cell["hardware"] == dataclasses.asdict(hw)
    # the table gives every mode's peak torque, h/c/d/t
    s = analyse(run, res.rows)
    line = next(x for x in format_design_table(s).splitlines() if x.startswith("+ "))
    want = "/".join(f"{s['cells'][1]['max_torque'][m]:.0f}" for m in run.modes)
    assert line.endswith(want) and "peak tau h/c/d/t" in format_design_table(s)


def test_a_design_saved_before_a_field_existed_still_resumes(tmp_path: Path) -> None:
    run = _tiny()
    run_design(run, tmp_path / "d", InlineExecutor(), progress=False)
    path = tmp_path / "d" / DESIGN
    saved = json.loads(path.read_text())
    del saved["hardware"], saved["base_scenario"]["g_mean"]  # as an older version wrote it
    path.write_text(json.dumps(saved))
    again = run_design(run, tmp_path / "d", InlineExecutor(), resume=True, progress=False)
    assert again.complete and again.new == 0
    with pytest.raises(ConfigError, match="different design"):
        run_design(_tiny(load_profile()), tmp_path / "d", InlineExecutor(), resume=True)


def test_hardware_option_reaches_the_design_and_is_checked(tmp_path: Path) -> None:
    from hil.cli import main

    out = tmp_path / "m"
    argv = ["montecarlo", "--design", "mechanism", "--trials", "1", "--seconds", "0.2",
            "--modes", "hce,dual", "--workers", "0", "--out", str(out), "--no-progress",
            "--no-plots", "--hardware", "default"]  # fmt: skip
    assert main(argv) == 0
    saved = json.loads((out / DESIGN).read_text())
    assert saved["hardware"] == dataclasses.asdict(load_profile())
    cell = cell_id((1, 1, 1))
    assert json.loads((out / "cells" / cell / "campaign.json").read_text())["hardware"]
    # the claims map's 20-N·m level is above the drives' 12: a clear usage error
    claims = ["montecarlo", "--design", "claims", "--hardware", "default", "--trials", "1",
              "--seconds", "0.1", "--out", str(tmp_path / "c"), "--workers", "0"]  # fmt: skip
    assert main(claims) == 2
    assert not (tmp_path / "c").exists()  # refused before anything ran


def test_diagnosis_runs_through_the_drive_limits() -> None:
    from hil.montecarlo.diagnose import diagnose

    sc = get_scenario("paper", seconds=1.0)
    hw = load_profile()
    free, limited = diagnose(sc, "hce", 2), diagnose(sc, "hce", 2, hardware=hw)
    assert free["torque_peak"] > hw.torque_limit >= limited["torque_peak"]
    assert limited["fault"] is None and free["fault"] is None
    assert 0.0 < limited["max_error"] < 2.0 and math.isfinite(free["max_error"])


def test_a_scenarios_own_torque_limit_is_kept_under_the_drives() -> None:
    from hil.trial import run_trial

    hw = load_profile()
    sc = with_fields(get_scenario("paper", seconds=0.5), torque_limit=5.0)
    r = run_trial("hce", 2, scenario=sc, hardware=hw)
    assert r.torque_limit == 5.0 and r.max_torque <= 5.0 < r.max_abs_law_torque
    with pytest.raises(ConfigError, match="above the drives' limit"):
        run_trial("hce", 2, scenario=with_fields(sc, torque_limit=20.0), hardware=hw)


def test_a_resumed_design_keeps_the_code_version_it_started_with(tmp_path: Path) -> None:
    run = _tiny()
    out = tmp_path / "d"
    run_design(run, out, InlineExecutor(), progress=False)
    old = {"commit": "0" * 40, "dirty": False}
    for p in [out / DESIGN, *out.glob("cells/*/campaign.json")]:
        data = json.loads(p.read_text())
        p.write_text(json.dumps({**data, "code": old}))
    bigger = DesignRun(design=run.design, base=run.base, trials=3, modes=run.modes)
    assert run_design(bigger, out, InlineExecutor(), resume=True, progress=False).new == 8
    assert json.loads((out / DESIGN).read_text())["code"] == old
    for p in out.glob("cells/*/campaign.json"):
        assert json.loads(p.read_text())["code"] == old
