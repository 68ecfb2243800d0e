"""Fixed-step RK4 of (1) and (3) under zero-order-hold torque (Assumption 2.1).

State s = (x, y, φ, θ_r, θ_l, ν_r, ν_l) [m, m, rad, rad, rad, rad/s, rad/s]:
q̇ = S(q)ν (1) and ν̇ = M̄⁻¹(τ − V̄ν − F̄(ν)) (3). Scalar Python floats: seven
states are far too few for numpy to pay for its call overhead.
"""

from __future__ import annotations

import math

from plant_emulator.physics.model import ReducedDynamics

State = tuple[float, float, float, float, float, float, float]
Rates = tuple[float, float, float, float, float]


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

    def rates(self, phi: float, nr: float, nl: float, tau_r: float, tau_l: float) -> Rates:
        """The non-trivial part of ṡ: (ẋ, ẏ, φ̇, ν̇_r, ν̇_l); θ̇_r, θ̇_l are ν_r, ν_l."""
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
            self._m11 * a0 + self._m12 * a1,
            self._m21 * a0 + self._m22 * a1,
        )

    def deriv(self, s: State, tau_r: float, tau_l: float) -> State:
        """ṡ = (S(q)ν, M̄⁻¹(τ − V̄ν − F̄))."""
        dx, dy, dphi, dnr, dnl = self.rates(s[2], s[5], s[6], tau_r, tau_l)
        return dx, dy, dphi, s[5], s[6], dnr, dnl

    def step(self, s: State, tau_r: float, tau_l: float) -> State:
        """One classical RK4 step of length h with the torque held (:meth:`step_by`)."""
        return self.step_by(s, tau_r, tau_l, self.h)

    # long because the four stages are written out, one line per state, in scalars
    def step_by(self, s: State, tau_r: float, tau_l: float, h: float) -> State:
        """One classical RK4 step of length ``h`` [s] with the torque held (the
        realtime twin integrates part of a step h up to an event inside it).

        Written out in scalars: a stage needs only φ, ν_r, ν_l of the state before it
        (ṡ does not depend on x, y, θ), so the other four intermediate states are never
        formed. Every value is the same expression, in the same order, as the tuple
        form s_i = s + c·h·k_i, s' = s + h/6·(k1 + 2k2 + 2k3 + k4): the same bits.
        """
        hh = 0.5 * h  # the value of ``0.5 * h`` in ``a + 0.5 * h * b``
        f = self.rates
        x, y, ph, tr, tl, nr, nl = s
        x1, y1, p1, r1, l1 = f(ph, nr, nl, tau_r, tau_l)
        ph2, nr2, nl2 = ph + hh * p1, nr + hh * r1, nl + hh * l1
        x2, y2, p2, r2, l2 = f(ph2, nr2, nl2, tau_r, tau_l)
        ph3, nr3, nl3 = ph + hh * p2, nr + hh * r2, nl + hh * l2
        x3, y3, p3, r3, l3 = f(ph3, nr3, nl3, tau_r, tau_l)
        ph4, nr4, nl4 = ph + h * p3, nr + h * r3, nl + h * l3
        x4, y4, p4, r4, l4 = f(ph4, nr4, nl4, tau_r, tau_l)
        h6 = h / 6.0
        return (
            x + h6 * (x1 + 2.0 * x2 + 2.0 * x3 + x4),
            y + h6 * (y1 + 2.0 * y2 + 2.0 * y3 + y4),
            ph + h6 * (p1 + 2.0 * p2 + 2.0 * p3 + p4),
            tr + h6 * (nr + 2.0 * nr2 + 2.0 * nr3 + nr4),
            tl + h6 * (nl + 2.0 * nl2 + 2.0 * nl3 + nl4),
            nr + h6 * (r1 + 2.0 * r2 + 2.0 * r3 + r4),
            nl + h6 * (l1 + 2.0 * l2 + 2.0 * l3 + l4),
        )

    def advance(self, s: State, tau_r: float, tau_l: float, duration: float) -> State:
        """Integrate over ``duration`` (a whole number of steps h, rounded)."""
        n = max(1, round(duration / self.h))
        for _ in range(n):
            s = self.step(s, tau_r, tau_l)
        return s
