"""Soak: one hour of simulated lockstep time in process (72 000 steps of T = 50 ms).

The controller core closed around the plant physics, exactly the lockstep loop of the
two nodes (hil.trial) without the transport, in dual mode on the paper's path:

* the estimator's P stays symmetric positive definite: a Cholesky factorisation every
  3 000 steps, and P equal to its transpose;
* no non-finite value anywhere: every torque; at each check the weights, P, the
  innovation, the pose, the wheel rates and the tracking error;
* memory flat: tracemalloc over short windows spread over the hour (it slows Python
  down ~5x, so not over the whole hour) sees no allocation that survives the window,
  the count of live objects and the resident set stay where they were after warm-up.

It also tracks: the run stays on the path (no divergence) for the whole hour.
"""

from __future__ import annotations

import gc
import json
import math
import os
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from firmware.core.controller import Controller
from firmware.core.reference import Reference
from hil.scenario import controller_config, get_scenario, plant_config
from hil.trial import DIVERGENCE_NORM, pose_error_norm
from plant_emulator.physics.plant import Plant

#: 1 h at T = 50 ms: ~45 s on an idle 2-core machine (much more on a loaded one);
#: DUALCAN_SOAK_STEPS=N (>= 6000) for a quicker look; the default is the honest hour
STEPS = int(os.environ.get("DUALCAN_SOAK_STEPS", 72_000))
CHECK_EVERY = 3_000
#: tracemalloc windows start at these steps: after warm-up, a third, two thirds, the end
WINDOWS = (2_000, STEPS // 3, 2 * STEPS // 3, STEPS - 1_000)
WINDOW = 200
WARM = 50  # steps into a window before its reference point
FIGURES = os.environ.get("DUALCAN_FIGURES")


def rss_kib() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") // 1024


@pytest.mark.slow
@pytest.mark.timeout(1800)  # CPU-bound: 72 000 core steps, minutes on a loaded 2-core machine
def test_one_hour_of_lockstep_time_in_process() -> None:
    sc = get_scenario("paper", seconds=STEPS * 0.05)
    assert sc.steps == STEPS and STEPS >= 6_000
    ctrl = Controller(controller_config(sc, "dual", 0))
    plant = Plant(plant_config(sc, 0))
    ref = Reference(sc.reference)
    rk = np.zeros(5)
    est = ctrl.estimator
    isfinite = math.isfinite
    checks = 0
    window_growth: list[int] = []
    objects: list[int] = []
    rss: list[int] = []
    cost = 0.0
    worst_err = 0.0
    min_eig = math.inf
    t0 = time.perf_counter()
    for k in range(STEPS):
        if k in WINDOWS:
            gc.collect()
            objects.append(len(gc.get_objects()))
            rss.append(rss_kib())
            tracemalloc.start()
        ref.sample(k * sc.T, rk)
        err = pose_error_norm(rk, plant.true_pose)
        cost += err
        tau = ctrl.step(*plant.encoders())
        assert isfinite(tau[0]) and isfinite(tau[1]), k
        plant.advance(tau[0], tau[1])
        if k - WARM + 1 in WINDOWS:  # the arrays the step replaces are all born by now
            settled, _peak = tracemalloc.get_traced_memory()
        if k - WINDOW + 1 in WINDOWS:
            current, _peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            window_growth.append(current - settled)
        if k % CHECK_EVERY == CHECK_EVERY - 1:
            checks += 1
            P = est.P
            assert np.array_equal(P, P.T), k  # re-symmetrised after every update
            np.linalg.cholesky(P)  # raises LinAlgError unless positive definite
            min_eig = min(min_eig, float(np.linalg.eigvalsh(P)[0]))
            values = {"w": est.w, "P": P, "innovation": ctrl.innovation, "e": ctrl.e,
                      "pose": plant.true_pose, "nu": plant.nu}  # fmt: skip
            for name, v in values.items():
                assert np.all(np.isfinite(v)), (name, k)
            assert ctrl.fault is None, (ctrl.fault, k)
            assert err < DIVERGENCE_NORM, (err, k)
            worst_err = max(worst_err, err)
    wall = time.perf_counter() - t0
    gc.collect()
    objects.append(len(gc.get_objects()))
    rss.append(rss_kib())
    assert checks == STEPS // CHECK_EVERY
    assert min_eig > 0.0
    # memory: in each window, once the arrays a step replaces (filterpy's P, K, ...)
    # have all been reborn, nothing more accumulates, at the start of the hour as at
    # its end; live objects and the resident set stay flat
    assert max(window_growth) < 16 * 1024, window_growth
    assert max(objects) - min(objects) < 200, objects
    assert rss[-1] - rss[0] < 8 * 1024, rss
    figures = {
        "steps": STEPS, "simulated_s": STEPS * sc.T, "wall_s": wall,
        "steps_per_s": STEPS / wall, "cost": cost, "final_error": err,
        "worst_checked_error": worst_err, "min_eig_P": min_eig, "trace_P": ctrl.trace_P(),
        "window_growth_bytes": window_growth, "live_objects": objects, "rss_kib": rss,
    }  # fmt: skip
    print("SOAK", json.dumps(figures))
    if FIGURES:
        Path(FIGURES, "soak.json").write_text(json.dumps(figures, indent=1))
