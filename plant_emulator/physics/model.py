"""The full dynamic model (1)-(2) of the robot and its reduction to (3).

Generalised coordinates q = [x y φ θ_r θ_l]ᵀ (§II). The matrices below come from
the Lagrangian of the platform (centre of mass P_c at distance d ahead of P_o)
and the two wheels; (3) follows by q̇ = S(q)ν, q̈ = Ṡν + Sν̇ and premultiplying
(2) by Sᵀ, which removes the constraint forces (SᵀAᵀ = 0):

    M̄ = SᵀMS,   V̄ν = Sᵀ(MṠ + VS)ν,   F̄ = SᵀF.

The emulator integrates (3) with M̄ and V̄ *computed* by this reduction, so the
closed forms printed in the paper are checked against it, not assumed.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from plant_emulator.physics.params import RobotParams

F64 = npt.NDArray[np.float64]


def A(p: RobotParams, q: F64) -> F64:
    """Constraint matrix A(q) (3×5) of A(q)q̇ = 0: no side slip, rolling without slipping."""
    phi = q[2]
    s, c = math.sin(phi), math.cos(phi)
    return np.array([[-s, c, 0.0, 0.0, 0.0], [c, s, p.b, -p.r, 0.0], [c, s, -p.b, 0.0, -p.r]])


def S(p: RobotParams, q: F64) -> F64:
    """S(q) (5×2) spanning the null space of A(q): q̇ = S(q)ν, kinematics (1)."""
    phi = q[2]
    h = 0.5 * p.r
    return np.array(
        [
            [h * math.cos(phi), h * math.cos(phi)],
            [h * math.sin(phi), h * math.sin(phi)],
            [h / p.b, -h / p.b],
            [1.0, 0.0],
            [0.0, 1.0],
        ]
    )


def S_dot(p: RobotParams, q: F64, phi_dot: float) -> F64:
    """Ṡ(q, q̇) = ∂S/∂φ · φ̇ (5×2)."""
    phi = q[2]
    h = 0.5 * p.r * phi_dot
    out = np.zeros((5, 2))
    out[0, :] = -h * math.sin(phi)
    out[1, :] = h * math.cos(phi)
    return out


def M(p: RobotParams, q: F64) -> F64:
    """Inertia matrix M(q) (5×5) of (2)."""
    phi = q[2]
    a = p.m_c * p.d
    s, c = math.sin(phi), math.cos(phi)
    return np.array(
        [
            [p.m, 0.0, -a * s, 0.0, 0.0],
            [0.0, p.m, a * c, 0.0, 0.0],
            [-a * s, a * c, p.I, 0.0, 0.0],
            [0.0, 0.0, 0.0, p.I_w, 0.0],
            [0.0, 0.0, 0.0, 0.0, p.I_w],
        ]
    )


def V(p: RobotParams, q: F64, q_dot: F64) -> F64:
    """Centripetal and Coriolis matrix V(q, q̇) (5×5) of (2)."""
    phi, phi_dot = q[2], q_dot[2]
    a = p.m_c * p.d * phi_dot
    out = np.zeros((5, 5))
    out[0, 2] = -a * math.cos(phi)
    out[1, 2] = -a * math.sin(phi)
    return out


E = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
"""Input transformation E (5×2): each torque drives its wheel."""


def wheel_friction(viscous: float, coulomb: float, speed: float, nu: float) -> float:
    """Friction torque on one wheel [N·m]: viscous·ν + coulomb·tanh(ν/speed)."""
    return viscous * nu + coulomb * math.tanh(nu / speed)


def F_bar(p: RobotParams, nu_r: float, nu_l: float) -> tuple[float, float]:
    """F̄ = SᵀF; F acts on the wheel coordinates only, so F̄ = (F_r(ν_r), F_l(ν_l))."""
    return (
        wheel_friction(p.viscous_r, p.coulomb_r, p.coulomb_speed, nu_r),
        wheel_friction(p.viscous_l, p.coulomb_l, p.coulomb_speed, nu_l),
    )


def M_bar_reduced(p: RobotParams, q: F64) -> F64:
    """M̄ = Sᵀ(q) M(q) S(q) (2×2), constant in q (Remark 2.1)."""
    Sq = S(p, q)
    out: F64 = Sq.T @ M(p, q) @ Sq
    return out


def V_bar_reduced(p: RobotParams, q: F64, nu: F64) -> F64:
    """V̄ (2×2) from the reduction, V̄ν = Sᵀ(MṠ + VS)ν at state (q, ν)."""
    Sq = S(p, q)
    q_dot = Sq @ nu
    out: F64 = Sq.T @ (M(p, q) @ S_dot(p, q, q_dot[2]) + V(p, q, q_dot) @ Sq)
    return out


class ReducedDynamics:
    """(3) for one robot, with M̄ and the V̄ coefficient taken from the reduction.

    V̄ = c·φ̇·[[0, 1], [−1, 0]]: the reduction at ν = (1, 0) gives c. (The text of the
    paper prints both off-diagonal terms with the same sign; the reduction, and
    energy conservation, give the skew-symmetric form: DESIGN.md point 1.)
    """

    def __init__(self, p: RobotParams) -> None:
        q0 = np.zeros(5)
        Mb = M_bar_reduced(p, q0)
        self.M_bar = Mb
        self.M_inv = np.linalg.inv(Mb)
        nu = np.array([1.0, 0.0])
        phi_dot = p.r / (2.0 * p.b)
        self.c = float(V_bar_reduced(p, q0, nu)[0, 1] / phi_dot)
        self.p = p
