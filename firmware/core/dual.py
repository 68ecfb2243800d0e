"""The dual adaptive control law (14) with N (Def. 3.14) and κ (Def. 3.13).

τ_k = (Ĝ_kᵀ Q1 Ĝ_k + Q2 + N_k+1)⁻¹ (Ĝ_kᵀ Q1 (y_d,k+1 − f̂_k) − κ_k+1),

which minimises the innovation cost J_inn (13) (Theorem 3.1). All matrices are
2×2 and Q1, Q2, Q3, Q4 are diagonal (Def. 3.10, 3.11); they are passed by their
diagonals. ``Pgf_Phi`` is P_gf,k+1 Φ_kᵀ (2×2), the only place where the large
covariance enters.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
Pair = tuple[float, float]
Mat2 = tuple[float, float, float, float]  # row-major (a11, a12, a21, a22)


def G_hat(g1: float, g2: float) -> Mat2:
    """Ĝ of (10): symmetric with equal diagonal, [[ĝ1, ĝ2], [ĝ2, ĝ1]]."""
    return (g1, g2, g2, g1)


def Pgf_Phi_T(P: F64, phi: F64) -> Mat2:
    """P_gf,k+1 Φ_kᵀ (Def. 3.12, 3.5): rows ĝ1, ĝ2; columns output 1, 2. P shape (n, n)."""
    L = phi.shape[0]
    Pgf = P[2 * L : 2 * L + 2]
    a = Pgf[:, :L] @ phi
    c = Pgf[:, L : 2 * L] @ phi
    return (float(a[0]), float(c[0]), float(a[1]), float(c[1]))


def kappa(Pgf_Phi: Mat2, q4: Pair) -> Pair:
    """κ_k+1 of Def. 3.13: B = P_gf Φ_kᵀ Q4, κ = [b11 + b22, b12 + b21]ᵀ."""
    b11 = Pgf_Phi[0] * q4[0]
    b12 = Pgf_Phi[1] * q4[1]
    b21 = Pgf_Phi[2] * q4[0]
    b22 = Pgf_Phi[3] * q4[1]
    return b11 + b22, b12 + b21


def N_matrix(P_GG: Mat2, q4: Pair) -> Mat2:
    """N_k+1 of Def. 3.14 from P_GG,k+1 (row-major) and diag Q4."""
    p11, p12, p21, p22 = P_GG
    n11 = q4[0] * p11 + q4[1] * p22
    n22 = q4[0] * p22 + q4[1] * p11
    n12 = 0.5 * (q4[0] * p12 + q4[0] * p21 + q4[1] * p12 + q4[1] * p21)
    return (n11, n12, n12, n22)


def hessian(G: Mat2, q1: Pair, q2: Pair, N: Mat2) -> Mat2:
    """½ ∂²J_inn/∂τ² = Ĝᵀ Q1 Ĝ + Q2 + N (proof of Theorem 3.1)."""
    g11, g12, g21, g22 = G
    # (Ĝᵀ Q1 Ĝ)_ij = Σ_m g_mi q1_m g_mj
    a11 = g11 * q1[0] * g11 + g21 * q1[1] * g21 + q2[0] + N[0]
    a12 = g11 * q1[0] * g12 + g21 * q1[1] * g22 + N[1]
    a21 = g12 * q1[0] * g11 + g22 * q1[1] * g21 + N[2]
    a22 = g12 * q1[0] * g12 + g22 * q1[1] * g22 + q2[1] + N[3]
    return (a11, a12, a21, a22)


def solve2(A: Mat2, rhs: Pair) -> Pair:
    """A⁻¹ rhs for a 2×2 A by Cramer's rule; NaN if A is singular."""
    a11, a12, a21, a22 = A
    det = a11 * a22 - a12 * a21
    if det == 0.0 or not math.isfinite(det):
        return math.nan, math.nan
    return (a22 * rhs[0] - a12 * rhs[1]) / det, (a11 * rhs[1] - a21 * rhs[0]) / det


def dual_law(G: Mat2, f_hat: Pair, y_d: Pair, q1: Pair, q2: Pair, N: Mat2, kap: Pair) -> Pair:
    """Law (14): τ_k = (ĜᵀQ1Ĝ + Q2 + N)⁻¹ (ĜᵀQ1(y_d − f̂) − κ)."""
    g11, g12, g21, g22 = G
    e0 = q1[0] * (y_d[0] - f_hat[0])
    e1 = q1[1] * (y_d[1] - f_hat[1])
    rhs = (g11 * e0 + g21 * e1 - kap[0], g12 * e0 + g22 * e1 - kap[1])
    return solve2(hessian(G, q1, q2, N), rhs)


def y_d_printed(nu_c_next: Pair, nu_c: Pair) -> Pair:
    """Definition 3.9 as printed: y_d,k+1 = ν_c,k+1 − ν_c,k.

    It leaves the velocity error ν_c − ν uncorrected (DESIGN.md point 2).
    """
    return nu_c_next[0] - nu_c[0], nu_c_next[1] - nu_c[1]


def y_d_consistent(nu_c_next: Pair, nu_c: Pair, nu: Pair, kd: float) -> Pair:
    """y_d,k+1 = ν_c,k+1 − ν_k + k_d(ν_c,k − ν_k) (DESIGN.md point 2).

    With it, HCE with Q2 = 0 and exact f, G is law (7).
    """
    return (
        nu_c_next[0] - nu[0] + kd * (nu_c[0] - nu[0]),
        nu_c_next[1] - nu[1] + kd * (nu_c[1] - nu[1]),
    )
