"""Nonadaptive dynamic control (§III-B): the nominal model (3)-(4) and law (7).

Tuned non-adaptive (TNA) control assumes f_k and G_k perfectly known and equal to
those of the nominal robot (§IV). The firmware holds its own copy of the nominal
model in the closed forms printed under (3), with V̄ skew-symmetric
(DESIGN.md point 1); the plant emulator derives the same matrices independently
from the full model (2), and a test checks that the two agree.
"""

from __future__ import annotations

import math

from firmware.core.config import Geometry, NominalDynamics
from firmware.core.dual import Mat2, Pair, solve2


def M_bar(g: Geometry, n: NominalDynamics) -> Mat2:
    """M̄ of (3): [[r²/(4b²)(mb²+I)+I_w, r²/(4b²)(mb²−I)], [sym]] (row-major)."""
    m = n.m_c + 2.0 * n.m_w
    I = (n.I_c + n.m_c * n.d**2) + 2.0 * (n.I_m + n.m_w * g.b**2)
    k = g.r**2 / (4.0 * g.b**2)
    diag = k * (m * g.b**2 + I) + n.I_w
    off = k * (m * g.b**2 - I)
    return (diag, off, off, diag)


def V_bar_nu(g: Geometry, n: NominalDynamics, nu_r: float, nu_l: float) -> Pair:
    """V̄(q̇)ν with V̄ = [[0, c φ̇], [−c φ̇, 0]], c = m_c r² d/(2b), φ̇ = r(ν_r − ν_l)/(2b)."""
    c = n.m_c * g.r**2 * n.d / (2.0 * g.b)
    phi_dot = g.r / (2.0 * g.b) * (nu_r - nu_l)
    return c * phi_dot * nu_l, -c * phi_dot * nu_r


def friction(n: NominalDynamics, nu: float) -> float:
    """Wheel friction F̄_i(ν_i) = viscous·ν + coulomb·tanh(ν/coulomb_speed) [N·m]."""
    return n.viscous * nu + n.coulomb * math.tanh(nu / n.coulomb_speed)


def f_and_G(
    g: Geometry, n: NominalDynamics, T: float, nu_r: float, nu_l: float
) -> tuple[Pair, Mat2]:
    """f_k = −T M̄⁻¹(V̄ν_k + F̄) and G_k = T M̄⁻¹ of the Euler model (4)."""
    M = M_bar(g, n)
    v0, v1 = V_bar_nu(g, n, nu_r, nu_l)
    fa = solve2(M, (v0 + friction(n, nu_r), v1 + friction(n, nu_l)))
    det = M[0] * M[3] - M[1] * M[2]
    G = (T * M[3] / det, -T * M[1] / det, -T * M[2] / det, T * M[0] / det)
    return (-T * fa[0], -T * fa[1]), G


def tna_law(f: Pair, G: Mat2, nu_c_next: Pair, nu_c: Pair, nu: Pair, kd: float) -> Pair:
    """Law (7): τ_k = G_k⁻¹(ν_c,k+1 − ν_k − f_k + k_d(ν_c,k − ν_k))."""
    rhs = (
        nu_c_next[0] - nu[0] - f[0] + kd * (nu_c[0] - nu[0]),
        nu_c_next[1] - nu[1] - f[1] + kd * (nu_c[1] - nu[1]),
    )
    return solve2(G, rhs)
