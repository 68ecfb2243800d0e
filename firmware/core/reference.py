"""The virtual vehicle (§III, after Kanayama et al. [4]): the trajectory to track.

A smooth closed path γ(θ) [m] traversed with a path parameter θ(t) whose rate
ramps smoothly from rest, θ̇(t) = Ω·(1 − e^{−t/τ})², so the virtual vehicle
starts at rest and reaches ``v_max`` (1.8 m/s by default, as in Fig. 2) where the
path is fastest. Everything is closed form, so p_r, v_r and ω_r are known at any
instant, in particular one step ahead (Remark 3.1). The virtual vehicle obeys the
same nonholonomic constraint as the robot: its heading is the path tangent.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from firmware.core.config import ReferenceConfig

#: Layout of a reference sample: x_r [m], y_r [m], φ_r [rad], v_r [m/s], ω_r [rad/s].
X, Y, PHI, V, OMEGA = range(5)


def theta_of_t(t: float, Omega: float, tau: float) -> tuple[float, float]:
    """Path parameter θ(t) and its rate θ̇(t) for θ̇ = Ω(1 − e^{−t/τ})², θ(0) = 0."""
    e = math.exp(-t / tau)
    theta = Omega * (t - 2.0 * tau * (1.0 - e) + 0.5 * tau * (1.0 - e * e))
    theta_dot = Omega * (1.0 - e) ** 2
    return theta, theta_dot


def eight(theta: float, A: float) -> tuple[float, float, float, float, float, float]:
    """Lemniscate of Gerono γ(θ) = (A sin θ, A sin θ cos θ): x, y, x', y', x'', y''."""
    s, c = math.sin(theta), math.cos(theta)
    s2, c2 = math.sin(2.0 * theta), math.cos(2.0 * theta)
    return A * s, 0.5 * A * s2, A * c, A * c2, -A * s, -2.0 * A * s2


def circle(theta: float, A: float) -> tuple[float, float, float, float, float, float]:
    """Circle γ(θ) = (A sin θ, A(1 − cos θ)) through the origin: x, y, x', y', x'', y''."""
    s, c = math.sin(theta), math.cos(theta)
    return A * s, A * (1.0 - c), A * c, A * s, -A * s, A * c


#: top of |γ'(θ)| over θ, per unit size: it sets Ω = v_max / (size · this).
_PEAK_TANGENT = {"eight": math.sqrt(2.0), "circle": 1.0}
_SHAPES = {"eight": eight, "circle": circle}


class Reference:
    """Virtual vehicle p_r(t), v_r(t), ω_r(t) for one :class:`ReferenceConfig`."""

    def __init__(self, cfg: ReferenceConfig) -> None:
        self.cfg = cfg
        self._gamma = _SHAPES[cfg.shape]
        self.Omega = cfg.v_max / (cfg.size * _PEAK_TANGENT[cfg.shape])

    def sample(self, t: float, out: npt.NDArray[np.float64]) -> None:
        """Write [x_r, y_r, φ_r, v_r, ω_r] at time t [s] into ``out`` (shape (5,))."""
        theta, theta_dot = theta_of_t(t, self.Omega, self.cfg.ramp)
        x, y, dx, dy, ddx, ddy = self._gamma(theta, self.cfg.size)
        speed2 = dx * dx + dy * dy  # |γ'|² > 0 on both shapes
        out[X] = self.cfg.origin[0] + x
        out[Y] = self.cfg.origin[1] + y
        out[PHI] = math.atan2(dy, dx)
        out[V] = theta_dot * math.sqrt(speed2)
        out[OMEGA] = theta_dot * (dx * ddy - dy * ddx) / speed2
