"""Per-trial diagnosis of a diverged (or otherwise costly) trial: how it went wrong.

Reruns the trial with its series recorded (:func:`hil.trial.run_trial`) and reports
the sign of Ĝ's diagonal ĝ1 in the first steps (a wrong sign turns the torque
around), how many steps ĝ1 took to become positive, the torque peak and when,
whether (and when) the wheel rates left the RBF network's compact set χ_f, the
largest pose-error norm (how far the robot strayed) and the fault, if any (a
drive's overspeed trip under a hardware profile).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from firmware.core import tna
from firmware.core.config import Geometry, Mode, NominalDynamics
from hil.scenario import Scenario, plant_config
from hil.trial import run_trial
from plant_emulator.physics.plant import Plant
from protocol.hardware import HardwareProfile


def true_g(sc: Scenario, seed: int) -> tuple[float, float]:
    """The trial robot's true g1, g2 of (10): Ĝ's target, T·M̄⁻¹ at the start."""
    p = Plant(plant_config(sc, seed)).params
    nd = NominalDynamics(d=p.d, m_c=p.m_c, m_w=p.m_w, I_c=p.I_c, I_w=p.I_w, I_m=p.I_m)
    _, G = tna.f_and_G(Geometry(b=p.b, r=p.r), nd, sc.T, 0.0, 0.0)
    return float(G[0]), float(G[1])


def diagnose(
    sc: Scenario, mode: Mode, seed: int, first: int = 5, hardware: HardwareProfile | None = None
) -> dict[str, Any]:
    """What happened in trial ``seed`` of ``mode`` on ``sc`` (see the module doc), run
    through the drive limits of ``hardware`` as the campaign ran it."""
    res = run_trial(mode, seed, scenario=sc, record=True, hardware=hardware)
    S = res.series
    assert S is not None
    g = S["g_hat"]
    nu = S["nu"]
    tau = np.abs(S["tau"]).max(axis=1)
    lo, hi = sc.rbf.lo, sc.rbf.hi
    outside = np.nonzero(((nu < lo) | (nu > hi)).any(axis=1))[0]
    positive = np.nonzero(g[:, 0] > 0)[0]
    g1, g2 = true_g(sc, seed)
    k_peak = int(tau.argmax()) if tau.size else -1
    return {
        "mode": mode,
        "seed": seed,
        "cost": res.cost,
        "diverged": res.diverged,
        "diverged_at_s": None if res.diverged_at is None else res.diverged_at * sc.T,
        "true_g": (g1, g2),
        "g1_sign_first_steps": "n/a (no learning)"
        if mode == "tna"
        else "".join("+" if v > 0 else "-" for v in g[:first, 0]),
        "steps_to_positive_g1": int(positive[0]) if positive.size and mode != "tna" else None,
        "torque_peak": float(tau.max()) if tau.size else math.nan,
        "torque_peak_at_s": k_peak * sc.T,
        "left_chi_f_at_s": float(outside[0] * sc.T) if outside.size else None,
        "steps_outside_chi_f": int(outside.size),
        "max_abs_nu": float(np.abs(nu).max()) if nu.size else math.nan,
        "max_error": float(S["err"].max()) if S["err"].size else math.nan,
        "fault": res.fault,
    }
