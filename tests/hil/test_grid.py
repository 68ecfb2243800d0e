"""Results on one grid (hil/grid.py): truth placed on the firmware's t0 + k·T by time."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from firmware.core.reference import Reference
from hil.grid import evaluate_truth, pose_at
from hil.scenario import get_scenario

H = 0.005


def _truth(path: Path, sc: object, t_emu0: float, t0: float, seconds: float) -> None:
    """Synthetic realtime truth: the emulator armed at ``t_emu0``, at rest until the
    firmware's grid starts at ``t0``, then exactly on the reference (pose = p_r(t − t0)),
    one row per step h. Its own step numbers count from ``t_emu0``."""
    ref = Reference(sc.reference)  # type: ignore[attr-defined]
    rk = np.zeros(5)
    t = t_emu0 + np.arange(round((t0 - t_emu0 + seconds) / H)) * H
    pose = np.empty((len(t), 3))
    for i, ti in enumerate(t):
        ref.sample(max(0.0, ti - t0), rk)
        pose[i] = rk[:3]
    step = ((t - t_emu0) / sc.T).astype(np.int64)  # type: ignore[attr-defined]
    np.savez(path, step=step, pose=pose, tau=np.zeros((len(t), 2)), t=t, clock=np.array("realtime"))


def test_truth_starting_before_the_loop_is_evaluated_on_the_firmware_grid(tmp_path: Path) -> None:
    sc = get_scenario("paper", seconds=10.0)
    T_ns = round(sc.T * 1e9)
    t0_ns = 1_000_000 * T_ns + 123_456  # the grid is not on the emulator's ticks
    t0 = t0_ns * 1e-9
    path = tmp_path / "truth.npz"
    _truth(path, sc, t0 - 0.8, t0, 10.0)  # the emulator started 0.8 s (16 T) earlier
    loop = {"t0_ns": t0_ns, "period_ns": T_ns, "cycles": sc.steps - 3, "skipped": 3}
    on_grid = evaluate_truth(path, sc, sc.steps, {"loop": loop})
    by_count = evaluate_truth(path, sc, sc.steps, None)  # the emulator's own step numbers
    assert on_grid is not None and by_count is not None
    assert on_grid["steps_evaluated"] == sc.steps  # skipped deadlines are evaluated too
    assert on_grid["skipped_deadlines"] == 3
    assert math.isclose(on_grid["truth_starts_before_grid_s"], 0.8, abs_tol=H)
    # the robot is on the reference at every t0 + k·T: only interpolation error remains
    assert on_grid["final_error"] < 1e-3
    assert on_grid["cost"] < 1e-3 * sc.steps
    # counted from the emulator's start, the same records are 16 steps off
    assert by_count["cost"] > 50 * on_grid["cost"]


def test_grid_ends_where_the_truth_ends(tmp_path: Path) -> None:
    sc = get_scenario("paper", seconds=10.0)
    T_ns = round(sc.T * 1e9)
    t0_ns = 10**12
    path = tmp_path / "truth.npz"
    _truth(path, sc, t0_ns * 1e-9 - 0.3, t0_ns * 1e-9, 4.0)  # the emulator died after 4 s
    loop = {"t0_ns": t0_ns, "period_ns": T_ns, "cycles": sc.steps, "skipped": 0}
    r = evaluate_truth(path, sc, sc.steps, {"loop": loop})
    assert r is not None
    assert abs(r["steps_evaluated"] - round(4.0 / sc.T)) <= 1


def test_pose_at_interpolates_the_heading_across_the_wrap() -> None:
    t = np.array([0.0, 1.0])
    pose = np.array([[0.0, 0.0, math.pi - 0.1], [1.0, 2.0, -math.pi + 0.1]])
    got, inside = pose_at(t, pose, np.array([0.5, -0.1, 2.0]))
    assert inside.tolist() == [True, False, False]
    assert np.allclose(got[0, :2], [0.5, 1.0])
    assert math.isclose(abs(got[0, 2]), math.pi, abs_tol=1e-12)  # through π, not through 0
    assert np.isnan(got[1:]).all()
