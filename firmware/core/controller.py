"""The controller core: one ``step()`` per sampling instant k, pure and deterministic.

Input: the two encoder estimates as a motor controller reports them (positions in
turns, velocities in turns/s). Output: the two wheel torques τ_k [N·m], already
limited and rounded to float32 (what the CAN frame carries), so that the same core
gives the same numbers in process and over CAN. No clock, no I/O: the caller
decides when k happens.

Per step (symbols of the paper):

1. ν_k [rad/s] from the velocity estimates; p_k from odometry (exact arc of (1)).
2. p_r, v_r, ω_r at k and k+1 from the virtual vehicle; e_k; ν_c,k by (6);
   p̂_k+1 by a first-order hold and ν_c,k+1 by (6) (Remark 3.1).
3. TNA: τ_k by (7) with the nominal model. Adaptive modes: the Kalman update (12)
   with y_k = ν_k − ν_k−1 and H_k−1 = [Φ_k−1 Γ_k−1]; f̂_k by (9), Ĝ_k by (10);
   y_d,k+1 (Def. 3.9 or DESIGN.md point 2); τ_k by (14).
4. Saturation at ±torque_limit (the drives' limit, from the hardware profile),
   rounded to float32 inside the limit; the core counts the saturated steps per
   wheel and the largest |τ| the law asked for. The estimator's Γ_k of the next
   update is built from this τ_k, the torque actually commanded. A non-finite
   torque or estimate is never output: the core latches ``fault`` and returns
   zeros from then on.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from firmware.core import dual, tna
from firmware.core.config import ControllerConfig
from firmware.core.estimator import WeightEstimator, initial_weights
from firmware.core.kinematic import first_order_hold, kinematic_law, tracking_error
from firmware.core.odometry import Odometry
from firmware.core.rbf import GaussianRBF
from firmware.core.reference import Reference

F64 = npt.NDArray[np.float64]
TWO_PI = 2.0 * math.pi
_F32 = np.float32


def f32(x: float) -> float:
    """x rounded to IEEE-754 binary32, as a Python float (what CAN carries)."""
    return float(_F32(x))


def f32_at_most(x: float) -> float:
    """The largest float32 value <= x (x > 0), as a Python float."""
    y = _F32(x)
    if float(y) > x:
        y = np.nextafter(y, _F32(0.0))
    return float(y)


class Controller:
    """Dual adaptive dynamic controller (HCE / cautious / dual) or TNA, one robot."""

    def __init__(self, cfg: ControllerConfig) -> None:
        self.cfg = cfg
        g = cfg.geometry
        self.r, self.b, self.T = g.r, g.b, cfg.T
        self.adaptive = cfg.mode != "tna"
        self.q1, self.q2, self.q4 = cfg.q1, cfg.q2, cfg.Q4
        self.reference = Reference(cfg.reference)
        self.odometry = Odometry(cfg.initial_pose, g.r, g.b)
        self.rbf = GaussianRBF(cfg.rbf)
        L = cfg.rbf.L_f
        self.L_f = L
        self.w0 = initial_weights(L, cfg.estimator, cfg.w0_seed)
        self.estimator = WeightEstimator(L, cfg.estimator, self.w0)
        # Preallocated state -------------------------------------------------
        self.k = 0
        self.ref_k = np.zeros(5)  # [x_r, y_r, φ_r, v_r, ω_r] at k
        self.ref_k1 = np.zeros(5)  # the same at k+1
        self.phi_k = np.zeros(L)  # φ_f(ν_k)
        self.phi_prev = np.zeros(L)  # φ_f(ν_k−1)
        self.e = [0.0, 0.0, 0.0]  # e_k
        #: Σ_k ‖e_k‖: the paper's cost (§IV) on the controller's own pose estimate
        #: (odometry), not the true pose; the emulator's truth gives the real one
        self.cost_estimate = 0.0
        self.nu = (0.0, 0.0)  # ν of the last step: ν_k−1 while step k runs
        self.nu_c = (0.0, 0.0)  # ν_c,k
        self.nu_c_next = (0.0, 0.0)  # ν_c,k+1
        self.f_hat = (0.0, 0.0)  # f̂_k
        self.tau = (0.0, 0.0)  # τ_k (as output)
        self.innovation = (0.0, 0.0)  # i_k
        self.fault: str | None = None
        lim = cfg.torque_limit
        #: the limit as the largest float32 <= torque_limit (rounding never exceeds it)
        self.lim32 = None if lim is None else f32_at_most(lim)
        self.saturated = [0, 0]  #: steps whose law output exceeded the limit, per wheel
        self.max_abs_law = 0.0  #: largest |τ| the law asked for (before saturation)
        self._resync = False  # after skipped instants: y_k would span several T
        #: what the last step did, for the node's Controller_Instant frame and replay:
        #: the Kalman update (12) ran; each wheel's torque was clipped at the limit
        self.learnt = False
        self.clipped = (False, False)

    # ------------------------------------------------------------------ step
    def step(
        self, pos_r: float, pos_l: float, vel_r: float, vel_l: float, learn: bool = True
    ) -> tuple[float, float]:
        """Run instant k on encoder estimates [turns, turns/s]; return τ_k [N·m].

        ``learn=False``: the interval k−1 → k did not satisfy model (5) (the caller's
        clock says so: :mod:`firmware.sampling`), so the Kalman update (12) is not
        made; the law runs on this (current) sample as usual.
        """
        if self.fault is not None:
            return 0.0, 0.0
        if not learn:
            self._resync = True
        self.learnt = False
        self.clipped = (False, False)
        cfg, T = self.cfg, self.T
        nu = (TWO_PI * vel_r, TWO_PI * vel_l)
        if not (math.isfinite(nu[0]) and math.isfinite(nu[1])):
            return self._latch("non-finite encoder velocity")
        od = self.odometry
        od.update(TWO_PI * pos_r, TWO_PI * pos_l)
        x, y, phi = od.x, od.y, od.phi

        t = self.k * T
        rk, rk1 = self.ref_k, self.ref_k1
        self.reference.sample(t, rk)
        self.reference.sample(t + T, rk1)
        gn = cfg.gains
        e1, e2, e3 = tracking_error(rk[0], rk[1], rk[2], x, y, phi)
        self.e[0], self.e[1], self.e[2] = e1, e2, e3
        self.cost_estimate += math.sqrt(e1 * e1 + e2 * e2 + e3 * e3)
        nu_c = kinematic_law(e1, e2, e3, rk[3], rk[4], gn.k1, gn.k2, gn.k3, self.r, self.b)
        xp, yp, php = first_order_hold(x, y, phi, nu[0], nu[1], T, self.r, self.b)
        f1, f2, f3 = tracking_error(rk1[0], rk1[1], rk1[2], xp, yp, php)
        nu_c_next = kinematic_law(f1, f2, f3, rk1[3], rk1[4], gn.k1, gn.k2, gn.k3, self.r, self.b)

        if self.adaptive:
            tau = self._adaptive(nu, nu_c, nu_c_next)
        else:
            f, G = tna.f_and_G(cfg.geometry, cfg.nominal, T, nu[0], nu[1])
            tau = tna.tna_law(f, G, nu_c_next, nu_c, nu, cfg.kd)

        if not (math.isfinite(tau[0]) and math.isfinite(tau[1])):
            return self._latch("non-finite torque from the control law")
        tau = self._saturate(tau)
        if cfg.wire_float32:
            tau = (f32(tau[0]), f32(tau[1]))
        if not (math.isfinite(tau[0]) and math.isfinite(tau[1])):
            return self._latch("torque overflows float32")
        self.nu = nu
        self.nu_c, self.nu_c_next = nu_c, nu_c_next
        self._resync = False
        self.tau = tau
        self.k += 1
        return tau

    def _saturate(self, tau: tuple[float, float]) -> tuple[float, float]:
        """τ_k clipped to ±lim32, counted per wheel; the law's |τ| peak kept."""
        a = max(abs(tau[0]), abs(tau[1]))
        if a > self.max_abs_law:
            self.max_abs_law = a
        lim = self.lim32
        if lim is None:
            return tau
        r, l_ = tau
        self.clipped = (bool(abs(r) > lim), bool(abs(l_) > lim))
        if abs(r) > lim:
            self.saturated[0] += 1
            r = lim if r > 0 else -lim
        if abs(l_) > lim:
            self.saturated[1] += 1
            l_ = lim if l_ > 0 else -lim
        return r, l_

    def _adaptive(
        self, nu: tuple[float, float], nu_c: tuple[float, float], nu_c_next: tuple[float, float]
    ) -> tuple[float, float]:
        est, L = self.estimator, self.L_f
        if self.k > 0 and not self._resync:
            # (12) with y_k = ν_k − ν_k−1 (Def. 3.7) and H_k−1 = [Φ_k−1 Γ_k−1]
            est.update(
                self.phi_prev,
                self.tau[0],
                self.tau[1],
                nu[0] - self.nu[0],
                nu[1] - self.nu[1],
            )
            self.innovation = est.innovation()
            self.learnt = True
        w, P = est.w, est.P
        phi = self.rbf.phi(nu[0], nu[1], self.phi_k)
        # (9): f̂_k = [φ_fᵀ(ν_k) ŵ_1, φ_fᵀ(ν_k) ŵ_2]; (10): Ĝ_k from ĝ1, ĝ2
        f_hat = (float(phi @ w[:L]), float(phi @ w[L : 2 * L]))
        G = dual.G_hat(float(w[2 * L]), float(w[2 * L + 1]))
        if not (math.isfinite(f_hat[0]) and math.isfinite(f_hat[1]) and math.isfinite(G[0] + G[1])):
            return math.nan, math.nan
        self.f_hat = f_hat
        if self.cfg.yd == "consistent":
            y_d = dual.y_d_consistent(nu_c_next, nu_c, nu, self.cfg.kd)
        else:
            y_d = dual.y_d_printed(nu_c_next, nu_c)
        q4 = self.q4
        P_GG = (float(P[2 * L, 2 * L]), float(P[2 * L, 2 * L + 1]),
                float(P[2 * L + 1, 2 * L]), float(P[2 * L + 1, 2 * L + 1]))  # fmt: skip
        N = dual.N_matrix(P_GG, q4)
        kap = dual.kappa(dual.Pgf_Phi_T(P, phi), q4) if q4 != (0.0, 0.0) else (0.0, 0.0)
        tau = dual.dual_law(G, f_hat, y_d, self.q1, self.q2, N, kap)
        # Keep φ_f(ν_k) for H_k at the next step (swap the preallocated buffers).
        self.phi_prev, self.phi_k = self.phi_k, self.phi_prev
        return tau

    def warm(self) -> None:
        """Bring the next step's largest data back into cache (the estimator's P);
        read-only, so calling it or not changes no result (a realtime loop calls it
        while it spins onto the deadline)."""
        if self.adaptive and self.fault is None:
            self.estimator.warm()

    def skip(self, n: int) -> None:
        """Instants k … k+n−1 passed without a step (a realtime stall).

        The reference clock moves on; the next Kalman update is skipped, because
        y = ν_k − ν_k−n would not be the one-step output of (11).
        """
        if n > 0:
            self.k += n
            self._resync = True

    def coast(self) -> tuple[float, float]:
        """Instant k on a stale sample: command zero torque, learn nothing.

        No dead-beat correction is computed from data that predates this instant;
        the reference moves on as for a skipped instant and the next interval,
        which begins with a zero torque of unknown duration, is not learnt from.
        Returns τ_k = (0, 0) [N·m].
        """
        if self.fault is None:
            self.k += 1
            self._resync = True
        self.tau = (0.0, 0.0)
        self.learnt = False
        self.clipped = (False, False)
        return 0.0, 0.0

    def _latch(self, why: str) -> tuple[float, float]:
        self.fault = why
        self.tau = (0.0, 0.0)
        return 0.0, 0.0

    # ------------------------------------------------------------- telemetry
    @property
    def pose(self) -> tuple[float, float, float]:
        """Odometry pose p_k (x, y, φ) [m, m, rad]."""
        return self.odometry.x, self.odometry.y, self.odometry.phi

    def trace_P(self) -> float:
        """trace P_k+1 (estimator health)."""
        return float(self.estimator.P.trace()) if self.adaptive else 0.0  # np.trace's own call

    def G_hat(self) -> tuple[float, float]:
        """(ĝ1, ĝ2) of the current estimate."""
        w = self.estimator.w
        return float(w[2 * self.L_f]), float(w[2 * self.L_f + 1])
