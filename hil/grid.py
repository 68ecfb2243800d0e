"""Results on one grid: the emulator's truth placed on the firmware's deadlines.

The cost of the paper, Σ_k ‖p_r(kT) − p(kT)‖, is evaluated at the firmware's
sampling instants k. In lockstep they are the emulator's steps (simulated time k·T).
In realtime the firmware's instant k is the monotonic deadline t0 + k·T of its loop
(``loop.t0_ns``, ``loop.period_ns`` in controller.json), and the emulator counts its
steps from its own start, earlier by the start-up gap: so truth is placed by time,
never by the emulator's count. All processes of a run read the same
CLOCK_MONOTONIC (one machine); the emulator records the instant of each true pose
(one row per internal step h, ``t`` in truth.npz), and the pose at t0 + k·T is
interpolated linearly between the two rows around it (h = 5 ms; the heading
unwrapped first). Every grid index is evaluated, run or skipped: the robot moved
through the skipped instants too; the summary says how many were skipped.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from firmware.core.reference import Reference
from hil.trial import pose_error_norm

F64 = npt.NDArray[np.float64]


def pose_at(t: F64, pose: F64, when: F64) -> tuple[F64, npt.NDArray[np.bool_]]:
    """True pose at the instants ``when`` [s], linear between the records.

    ``t``: shape (n,) increasing [s]; ``pose``: shape (n, 3) [m, m, rad];
    ``when``: shape (m,). Returns the poses, shape (m, 3), and which instants lie
    inside the recorded span (the others are NaN).
    """
    inside = (when >= t[0]) & (when <= t[-1]) if len(t) else np.zeros(len(when), bool)
    out = np.full((len(when), 3), math.nan)
    if len(t):
        phi = np.unwrap(pose[:, 2])
        for j, col in enumerate((pose[:, 0], pose[:, 1], phi)):
            out[inside, j] = np.interp(when[inside], t, col)
    return out, inside


def grid_instants(loop: dict[str, Any], n: int) -> F64:
    """t0 + k·T [s, monotonic] for k = 0 … n−1 from the firmware's ``LoopStats``."""
    t0, T = int(loop["t0_ns"]), int(loop["period_ns"])
    return ((t0 + np.arange(n, dtype=np.int64) * T) * 1e-9).astype(np.float64)


def reference_path(sc: Any, n_steps: int) -> F64:
    """(x_r, y_r) of the virtual vehicle at k·T, k = 0 … n−1, shape (n, 2) [m]."""
    ref = Reference(sc.reference)
    rk = np.zeros(5)
    xy = np.empty((n_steps, 2))
    for k in range(n_steps):
        ref.sample(k * sc.T, rk)
        xy[k] = rk[:2]
    return xy


def cost_on_grid(scenario: Any, poses: F64) -> tuple[float, float, F64]:
    """Σ_k ‖p_r(kT) − p_k‖, the last error and the per-k errors, for poses (n, 3)."""
    ref = Reference(scenario.reference)
    rk = np.zeros(5)
    errs = np.empty(len(poses))
    for k, p in enumerate(poses):
        ref.sample(k * scenario.T, rk)
        errs[k] = pose_error_norm(rk, (float(p[0]), float(p[1]), float(p[2])))
    cost = 0.0
    for e in errs:  # in order, as the in-process trial sums: lockstep stays bit for bit
        cost += float(e)
    last = float(errs[-1]) if len(errs) else math.nan
    return cost, last, errs


def evaluate_truth(
    truth_path: Path, scenario: Any, n_steps: int, controller: dict[str, Any] | None = None
) -> dict[str, Any] | None:
    """The paper's cost from the emulator's float64 truth, on the firmware's grid.

    Lockstep (or no firmware loop): the emulator's steps 0 … n−1. Realtime: the pose
    at t0 + k·T for the firmware's k = 0 … (last grid index) within the truth's span.
    """
    try:
        with np.load(truth_path) as z:
            data = {name: z[name] for name in z.files}
    except (OSError, KeyError, ValueError):
        return None
    loop = (controller or {}).get("loop")
    realtime = str(data.get("clock", "lockstep")) == "realtime" and "t" in data
    if not realtime or not loop:
        step, pose = data["step"], data["pose"]
        used = pose[: int(np.searchsorted(step, n_steps))] if len(step) else pose[:0]
        cost, final, _ = cost_on_grid(scenario, used)
        return {"cost": cost, "final_error": final, "steps_evaluated": len(used),
                "pose": used, "grid": "emulator steps (simulated time k·T)"}  # fmt: skip
    ran = int(loop.get("cycles", 0)) + int(loop.get("skipped", 0))
    when = grid_instants(loop, min(n_steps, ran))
    poses, inside = pose_at(data["t"], data["pose"], when)
    n = int(np.argmin(inside)) if not inside.all() else len(inside)  # first gap ends it
    cost, final, _ = cost_on_grid(scenario, poses[:n])
    start_gap = (when[0] - data["t"][0]) if len(when) and len(data["t"]) else None
    return {
        "cost": cost,
        "final_error": final,
        "steps_evaluated": n,
        "pose": poses[:n],
        "grid": "firmware deadlines t0 + k·T (CLOCK_MONOTONIC)",
        "skipped_deadlines": int(loop.get("skipped", 0)),
        "truth_starts_before_grid_s": start_gap,
    }
