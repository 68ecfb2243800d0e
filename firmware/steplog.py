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

import numpy as np

from firmware.core.controller import Controller


class StepLog:
    """Preallocated per-step rows of the controller core (see the module doc)."""

    def __init__(self, capacity: int) -> None:
        n = max(0, int(capacity))
        self.capacity = n
        self.rows = 0
        self.overflow = 0  #: cycles not stored (capacity reached)
        self.k = np.zeros(n, dtype=np.int64)
        self.tau = np.zeros((n, 2))
        self.nu = np.zeros((n, 2))
        self.nu_c = np.zeros((n, 2))
        self.G_hat = np.zeros((n, 2))
        self.trace_P = np.zeros(n)
        self.innovation = np.zeros((n, 2))
        self.e = np.zeros((n, 3))
        self.odom = np.zeros((n, 3))
        self.lateness_ns = np.zeros(n, dtype=np.int64)
        self.misses = np.zeros(n, dtype=np.int64)
        self.saturated = np.zeros(n, dtype=bool)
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
        self.k[i] = ctrl.k - 1
        tau = ctrl.tau
        self.tau[i, 0], self.tau[i, 1] = tau
        self.nu[i, 0], self.nu[i, 1] = ctrl.nu
        self.nu_c[i, 0], self.nu_c[i, 1] = ctrl.nu_c
        if ctrl.adaptive:
            self.G_hat[i, 0], self.G_hat[i, 1] = ctrl.G_hat()
            self.trace_P[i] = ctrl.trace_P()
            self.innovation[i, 0], self.innovation[i, 1] = ctrl.innovation
        e = ctrl.e
        self.e[i, 0], self.e[i, 1], self.e[i, 2] = e[0], e[1], e[2]
        self.odom[i, 0], self.odom[i, 1], self.odom[i, 2] = ctrl.pose
        self.lateness_ns[i] = lateness_ns
        self.misses[i] = misses
        lim = ctrl.cfg.torque_limit
        self.saturated[i] = lim is not None and max(abs(tau[0]), abs(tau[1])) >= lim
        self.rows = i + 1

    def arrays(self, T: float, t0_ns: int) -> dict[str, np.ndarray]:
        """The stored rows, with the grid (``T`` [s], ``t0_ns``) and the clock offset."""
        n = self.rows
        names = ("k", "tau", "nu", "nu_c", "G_hat", "trace_P", "innovation", "e", "odom",
                 "lateness_ns", "misses", "saturated")  # fmt: skip
        out = {name: getattr(self, name)[:n].copy() for name in names}
        out["T"] = np.float64(T)
        out["t0_ns"] = np.int64(t0_ns)
        out["clock_offset_ns"] = np.int64(self.clock_offset_ns)
        out["overflow"] = np.int64(self.overflow)
        return out
