"""Fixed-step RK4 of (1) and (3) under zero-order-hold torque (Assumption 2.1).

State s = (x, y, φ, θ_r, θ_l, ν_r, ν_l) [m, m, rad, rad, rad, rad/s, rad/s]:
q̇ = S(q)ν (1) and ν̇ = M̄⁻¹(τ − V̄ν − F̄(ν)) (3). Scalar Python floats: seven
states are far too few for numpy to pay for its call overhead.
"""

from __future__ import annotations

import math

from plant_emulator.physics.model import ReducedDynamics

State = tuple[float, float, float, float, float, float, float]


class RK4:
    """Integrator of one robot's (1)+(3) with internal step ``h`` [s]."""

    def __init__(self, dyn: ReducedDynamics, h: float) -> None:
        p = dyn.p
        self.h = h
        self._hr = 0.5 * p.r
        self._wr = 0.5 * p.r / p.b
        self._c = dyn.c
        (self._m11, self._m12), (self._m21, self._m22) = dyn.M_inv.tolist()
        self._vr, self._vl = p.viscous_r, p.viscous_l
        self._cr, self._cl = p.coulomb_r, p.coulomb_l
        self._cs = p.coulomb_speed
        self.friction = True

    def deriv(self, s: State, tau_r: float, tau_l: float) -> State:
        """ṡ = (S(q)ν, M̄⁻¹(τ − V̄ν − F̄))."""
        phi, nr, nl = s[2], s[5], s[6]
        v = self._hr * (nr + nl)
        w = self._wr * (nr - nl)
        cw = self._c * w
        a0 = tau_r - cw * nl  # τ_r − (V̄ν)_r
        a1 = tau_l + cw * nr  # τ_l − (V̄ν)_l
        if self.friction:
            a0 -= self._vr * nr + self._cr * math.tanh(nr / self._cs)
            a1 -= self._vl * nl + self._cl * math.tanh(nl / self._cs)
        return (
            v * math.cos(phi),
            v * math.sin(phi),
            w,
            nr,
            nl,
            self._m11 * a0 + self._m12 * a1,
            self._m21 * a0 + self._m22 * a1,
        )

    def step(self, s: State, tau_r: float, tau_l: float) -> State:
        """One classical RK4 step of length h with the torque held."""
        h = self.h
        d = self.deriv
        k1 = d(s, tau_r, tau_l)
        s2 = tuple(a + 0.5 * h * b for a, b in zip(s, k1))
        k2 = d(s2, tau_r, tau_l)  # type: ignore[arg-type]
        s3 = tuple(a + 0.5 * h * b for a, b in zip(s, k2))
        k3 = d(s3, tau_r, tau_l)  # type: ignore[arg-type]
        s4 = tuple(a + h * b for a, b in zip(s, k3))
        k4 = d(s4, tau_r, tau_l)  # type: ignore[arg-type]
        h6 = h / 6.0
        return tuple(  # type: ignore[return-value]
            a + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4)
        )

    def advance(self, s: State, tau_r: float, tau_l: float, duration: float) -> State:
        """Integrate over ``duration`` (a whole number of steps h, rounded)."""
        n = max(1, round(duration / self.h))
        for _ in range(n):
            s = self.step(s, tau_r, tau_l)
        return s
