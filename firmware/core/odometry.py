"""Odometry: the pose p_k from the two wheel positions, by exact arc integration of (1).

Between two encoder samples each wheel turns by Δθ. If the wheel rates were
constant over the interval (which (1) then integrates exactly), the midpoint P_o
moves along a circular arc of length Δs = r(Δθ_r + Δθ_l)/2 while the heading turns
by Δφ = r(Δθ_r − Δθ_l)/(2b); the chord of that arc is Δs·sinc(Δφ/2) at angle
φ + Δφ/2.
"""

from __future__ import annotations

import math


def arc_increment(
    phi: float, d_theta_r: float, d_theta_l: float, r: float, b: float
) -> tuple[float, float, float]:
    """(Δx, Δy, Δφ) of the exact arc for wheel increments Δθ_r, Δθ_l [rad]."""
    ds = 0.5 * r * (d_theta_r + d_theta_l)
    dphi = 0.5 * r / b * (d_theta_r - d_theta_l)
    half = 0.5 * dphi
    chord = ds if abs(half) < 1e-9 else ds * math.sin(half) / half
    heading = phi + half
    return chord * math.cos(heading), chord * math.sin(heading), dphi


class Odometry:
    """Pose (x, y, φ) [m, m, rad] integrated from absolute wheel positions [rad].

    The first call sets the baseline: encoder positions are absolute and start
    anywhere; the pose starts at the known initial pose.
    """

    def __init__(self, initial_pose: tuple[float, float, float], r: float, b: float) -> None:
        self.r, self.b = r, b
        self.x, self.y, self.phi = initial_pose
        self._initial = initial_pose
        self._theta_r = 0.0
        self._theta_l = 0.0
        self._started = False

    def reset(self) -> None:
        self.x, self.y, self.phi = self._initial
        self._started = False

    def update(self, theta_r: float, theta_l: float) -> None:
        """Advance the pose to the wheel positions θ_r, θ_l [rad]."""
        if self._started:
            dx, dy, dphi = arc_increment(
                self.phi, theta_r - self._theta_r, theta_l - self._theta_l, self.r, self.b
            )
            self.x += dx
            self.y += dy
            self.phi += dphi
        self._theta_r, self._theta_l = theta_r, theta_l
        self._started = True
