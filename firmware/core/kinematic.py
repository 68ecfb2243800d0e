"""Kinematic control (§III-A): tracking error e_k, law (6), and Remark 3.1.

All functions are pure and work on Python floats: the vectors are length 2 or 3
and the interpreter's float arithmetic beats numpy's per-call overhead there.
"""

from __future__ import annotations

import math


def wrap_angle(a: float) -> float:
    """Wrap an angle to (−π, π]."""
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


def tracking_error(
    x_r: float, y_r: float, phi_r: float, x: float, y: float, phi: float
) -> tuple[float, float, float]:
    """e_k = Rot(φ_k)ᵀ (p_r,k − p_k) of §III-A; e3 wrapped to (−π, π]."""
    c, s = math.cos(phi), math.sin(phi)
    dx, dy = x_r - x, y_r - y
    return c * dx + s * dy, -s * dx + c * dy, wrap_angle(phi_r - phi)


def velocity_conversion(v: float, omega: float, r: float, b: float) -> tuple[float, float]:
    """ν = C [v ω]ᵀ with C = [[1/r, b/r], [1/r, −b/r]] (§III-A): wheel rates [rad/s]."""
    return (v + b * omega) / r, (v - b * omega) / r


def kinematic_law(
    e1: float,
    e2: float,
    e3: float,
    v_r: float,
    omega_r: float,
    k1: float,
    k2: float,
    k3: float,
    r: float,
    b: float,
) -> tuple[float, float]:
    """Law (6): ν_c = C [v_r cos e3 + k1 e1,  ω_r + k2 v_r e2 + k3 v_r sin e3]ᵀ."""
    v = v_r * math.cos(e3) + k1 * e1
    w = omega_r + k2 * v_r * e2 + k3 * v_r * math.sin(e3)
    return velocity_conversion(v, w, r, b)


def first_order_hold(
    x: float, y: float, phi: float, nu_r: float, nu_l: float, T: float, r: float, b: float
) -> tuple[float, float, float]:
    """p̂_k+1 from p_k by a first-order hold of the kinematics (1) (Remark 3.1)."""
    v = 0.5 * r * (nu_r + nu_l)
    w = 0.5 * r / b * (nu_r - nu_l)
    return x + T * v * math.cos(phi), y + T * v * math.sin(phi), phi + T * w
