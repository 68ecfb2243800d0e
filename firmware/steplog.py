"""The firmware's per-step record: what the core computed at each instant k.

Allocated once (``capacity`` rows), one row written after each cycle's torques
are sent, never grown; rows past the capacity are counted, not stored. Saved at
exit (``dualcan controller --steps-out``) for the run's MCAP recording
(docs/visualising.md), so nothing in the control loop writes a file.

Columns (row i = the i-th cycle, shapes (n,) or (n, m)):

* ``k`` (n,) int64: the instant k of the cycle (the reference clock; in realtime it
  includes instants skipped in a stall), grid time t0 + k·T;
* ``tau`` (n, 2) [N·m]: τ_k (right, left), as sent;
* ``nu`` (n, 2) [rad/s]: ν_k from the encoder velocities;
* ``nu_c`` (n, 2) [rad/s]: ν_c,k of the kinematic law (6);
* ``G_hat`` (n, 2): (ĝ1, ĝ2) of Ĝ_k (10) (zeros for TNA);
* ``trace_P`` (n,): trace of the estimator covariance P (12);
* ``innovation`` (n, 2) [rad/s]: the Kalman innovation i_k;
* ``e`` (n, 3) [m, m, rad]: the tracking error e_k in the robot frame;
* ``odom`` (n, 3) [m, m, rad]: the odometry pose p_k;
* ``lateness_ns`` (n,) int64: wake-up lateness of the cycle (0 in lockstep);
* ``misses`` (n,) int64: deadline misses so far;
* ``saturated`` (n,) bool: a wheel torque at the torque limit.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the record is handed a controller; importing it pulls in filterpy
    from firmware.core.controller import Controller

#: columns of a row and their widths, in order (see the module doc)
COLUMNS = (("k", 1), ("tau", 2), ("nu", 2), ("nu_c", 2), ("G_hat", 2), ("trace_P", 1),
           ("innovation", 2), ("e", 3), ("odom", 3), ("lateness_ns", 1), ("misses", 1),
           ("saturated", 1))  # fmt: skip
WIDTH = sum(w for _, w in COLUMNS)
_INTS = {"k": np.int64, "lateness_ns": np.int64, "misses": np.int64, "saturated": bool}


class StepLog:
    """Preallocated per-step rows of the controller core (see the module doc).

    One float64 row per cycle, written by one slice assignment (integers up to 2^53
    are exact in float64); :meth:`arrays` splits the columns."""

    def __init__(self, capacity: int) -> None:
        n = max(0, int(capacity))
        self.capacity = n
        self.rows = 0
        self.overflow = 0  #: cycles not stored (capacity reached)
        self.table = np.zeros((n, WIDTH))
        #: wall minus monotonic clock [ns], taken at the first row: maps frame
        #: timestamps (wall) onto the loop's monotonic grid
        self.clock_offset_ns = 0

    def record(self, ctrl: Controller, lateness_ns: int, misses: int) -> None:
        """Store the step the core just ran (after ``ctrl.step``)."""
        i = self.rows
        if i >= self.capacity:
            self.overflow += 1
            return
        if i == 0:
            self.clock_offset_ns = time.time_ns() - time.monotonic_ns()
        tau, nu, nu_c, e, pose = ctrl.tau, ctrl.nu, ctrl.nu_c, ctrl.e, ctrl.pose
        if ctrl.adaptive:
            g, tr, inn = ctrl.G_hat(), ctrl.trace_P(), ctrl.innovation
        else:
            g, tr, inn = (0.0, 0.0), 0.0, (0.0, 0.0)
        lim = ctrl.cfg.torque_limit
        sat = lim is not None and max(abs(tau[0]), abs(tau[1])) >= lim
        self.table[i] = (ctrl.k - 1, tau[0], tau[1], nu[0], nu[1], nu_c[0], nu_c[1],
                         g[0], g[1], tr, inn[0], inn[1], e[0], e[1], e[2],
                         pose[0], pose[1], pose[2], lateness_ns, misses, sat)  # fmt: skip
        self.rows = i + 1

    def arrays(self, T: float, t0_ns: int) -> dict[str, np.ndarray]:
        """The stored rows by column, with the grid (``T`` [s], ``t0_ns``) and the
        clock offset. Shapes (n,) for width-1 columns, else (n, width)."""
        t = self.table[: self.rows]
        out: dict[str, np.ndarray] = {}
        j = 0
        for name, w in COLUMNS:
            col = t[:, j] if w == 1 else t[:, j : j + w]
            out[name] = col.astype(_INTS[name]) if name in _INTS else col.copy()
            j += w
        out["T"] = np.array(T, dtype=np.float64)
        out["t0_ns"] = np.array(t0_ns, dtype=np.int64)
        out["clock_offset_ns"] = np.array(self.clock_offset_ns, dtype=np.int64)
        out["overflow"] = np.array(self.overflow, dtype=np.int64)
        return out
