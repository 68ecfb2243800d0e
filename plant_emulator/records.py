"""What the emulator records for the run's verdict and its timing: the truth and the
estimates it sent.

The truth is the true pose at float64 with the torques applied after it (the run's
cost is computed from it), one row per step instant; the estimate records are every
Get_Encoder_Estimates frame sent, with the wall time before its send and how many
torque commands the state it reports has integrated (``hil.timing.e2e``). Both are
preallocated (``truth_capacity``, ``estimate_capacity`` rows) and stop filling when
full. Its own room because it changes with what a run reports, not with how the
robot steps or what the bus carries. Pure but for ``time.time_ns``: no I/O.
"""

from __future__ import annotations

import time

import can
import numpy as np

from plant_emulator.physics.plant import Plant


class Records:
    """The preallocated truth and estimate records of one run."""

    __slots__ = (
        "clock",
        "est_applied",
        "est_data",
        "est_rows",
        "est_side",
        "est_wall_ns",
        "truth",
        "truth_rows",
    )

    def __init__(self, truth_capacity: int, estimate_capacity: int, clock: str) -> None:
        self.clock = clock
        # step, x, y, φ, τ_r, τ_l (τ applied after the pose), t: the instant of the pose
        # (lockstep: simulated s; realtime: CLOCK_MONOTONIC s, one row per step h)
        self.truth = np.zeros((truth_capacity, 7))
        self.truth_rows = 0
        # Every estimate sent: side, payload (little-endian u64), wall time before the
        # send, and how many torque commands of that axis the state it reports has
        # integrated (the axis' command count at the last integration step): the
        # firmware's "torque sent -> estimate that reflects it" latency (hil.timing.e2e).
        m = estimate_capacity
        self.est_side = np.zeros(m, dtype=np.int8)
        self.est_data = np.zeros(m, dtype=np.uint64)
        self.est_wall_ns = np.zeros(m, dtype=np.int64)
        self.est_applied = np.zeros(m, dtype=np.int64)
        self.est_rows = 0

    def truth_row(self, step: int, plant: Plant, t: float) -> None:
        """The true pose at step ``step``, the instant ``t`` it represents."""
        i = self.truth_rows
        if i < self.truth.shape[0]:
            x, y, phi = plant.true_pose
            row = self.truth[i]
            row[0], row[1], row[2], row[3], row[6] = step, x, y, phi, t
            self.truth_rows = i + 1

    def torque(self, tr: float, tl: float) -> None:
        """The wheel torques applied after the last pose recorded [N·m]."""
        i = self.truth_rows - 1
        if 0 <= i < self.truth.shape[0]:
            self.truth[i, 4], self.truth[i, 5] = tr, tl

    def estimate(self, side: int, msg: can.Message, applied: int) -> None:
        """An estimate frame about to be sent by axis ``side``."""
        i = self.est_rows
        if i < self.est_side.shape[0]:
            self.est_side[i] = side
            self.est_data[i] = int.from_bytes(msg.data, "little")
            self.est_wall_ns[i] = time.time_ns()
            self.est_applied[i] = applied
            self.est_rows = i + 1

    def estimate_arrays(self) -> dict[str, np.ndarray]:
        """Per-estimate send records (``estimate_capacity`` rows at most), oldest first."""
        n = self.est_rows
        return {
            "est_side": self.est_side[:n].copy(),
            "est_data": self.est_data[:n].copy(),
            "est_wall_ns": self.est_wall_ns[:n].copy(),
            "est_applied": self.est_applied[:n].copy(),
        }

    def truth_arrays(self) -> dict[str, np.ndarray]:
        """Recorded truth: step, pose (x, y, φ) [m, m, rad] float64, applied τ [N·m], and
        ``t`` [s], the instant of each pose: simulated time in lockstep (one row per
        T), CLOCK_MONOTONIC in realtime (one row per internal step h), the clock the
        firmware's deadline grid is on (:mod:`hil.grid`)."""
        t = self.truth[: self.truth_rows]
        return {
            "step": t[:, 0].astype(np.int64),
            "pose": t[:, 1:4].copy(),
            "tau": t[:, 4:6].copy(),
            "t": t[:, 6].copy(),
            "clock": np.array(self.clock),
        }
