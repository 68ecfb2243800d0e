"""Robot physics (1)-(3): the reduction, energy, constraints, integration accuracy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware.core import tna
from firmware.core.config import Geometry, NominalDynamics
from plant_emulator.physics import model
from plant_emulator.physics.model import ReducedDynamics
from plant_emulator.physics.params import ParameterSpread, RobotParams, sample_robot
from plant_emulator.physics.plant import DEFAULT_H, Plant, PlantConfig
from plant_emulator.physics.sensors import EncoderConfig, quantise_position


def _closed_form_M_bar(p: RobotParams) -> np.ndarray:
    k = p.r**2 / (4 * p.b**2)
    d = k * (p.m * p.b**2 + p.I) + p.I_w
    o = k * (p.m * p.b**2 - p.I)
    return np.array([[d, o], [o, d]])


@pytest.mark.parametrize("seed", range(5))
def test_M_bar_and_V_bar_from_the_full_model_match_the_closed_forms(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = sample_robot(RobotParams(), ParameterSpread(geometry=0.2), seed)
    q = rng.normal(size=5) * 3
    nu = rng.normal(size=2) * 5
    Mb = model.M_bar_reduced(p, q)
    np.testing.assert_allclose(Mb, _closed_form_M_bar(p), rtol=1e-13, atol=1e-15)
    # V̄ = c φ̇ [[0, 1], [-1, 0]], c = m_c r² d / (2b): skew-symmetric (DESIGN.md point 1)
    c = p.m_c * p.r**2 * p.d / (2 * p.b)
    phi_dot = p.r / (2 * p.b) * (nu[0] - nu[1])
    Vb = model.V_bar_reduced(p, q, nu)
    np.testing.assert_allclose(Vb, c * phi_dot * np.array([[0, 1], [-1, 0]]), atol=1e-13)
    assert ReducedDynamics(p).c == pytest.approx(c, rel=1e-13)


def test_firmware_nominal_model_agrees_with_the_plant_reduction() -> None:
    """TNA's closed forms (firmware) equal M̄, V̄ν, F̄ derived from (2) (plant)."""
    p = RobotParams()
    g, n = Geometry(b=p.b, r=p.r), NominalDynamics()
    assert n.m_c == p.m_c and n.I_c == p.I_c and n.viscous == p.viscous_r
    np.testing.assert_allclose(
        np.reshape(tna.M_bar(g, n), (2, 2)), model.M_bar_reduced(p, np.zeros(5))
    )
    nu = np.array([3.0, -1.5])
    np.testing.assert_allclose(
        tna.V_bar_nu(g, n, *nu), model.V_bar_reduced(p, np.zeros(5), nu) @ nu
    )
    assert tna.friction(n, 2.5) == model.F_bar(p, 2.5, 0.0)[0]


def test_S_spans_the_null_space_of_A() -> None:
    p = RobotParams()
    for phi in np.linspace(-4, 4, 9):
        q = np.array([1.0, 2.0, phi, 0.3, -0.2])
        np.testing.assert_allclose(model.A(p, q) @ model.S(p, q), 0.0, atol=1e-15)


def test_energy_is_conserved_without_torque_and_friction() -> None:
    """With τ = 0 and no friction, ½νᵀM̄ν is conserved over 10 s (V̄ does no work)."""
    cfg = PlantConfig(randomise=False, eps_sigma=0.0, friction=False)
    plant = Plant(cfg)
    plant.state = (0.0, 0.0, 0.0, 0.0, 0.0, 9.0, 3.0)  # turning while driving
    E0 = plant.kinetic_energy()
    for _ in range(200):  # 200 × 50 ms = 10 s
        plant.advance(0.0, 0.0)
    assert abs(plant.kinetic_energy() - E0) / E0 < 1e-6
    # ... and the Coriolis coupling really acted (energy moved between the wheels)
    assert abs(plant.nu[0] - 9.0) > 0.1


def test_energy_test_would_catch_the_printed_symmetric_V_bar() -> None:
    """The same-sign V̄ of the extracted text does work and breaks conservation."""
    cfg = PlantConfig(randomise=False, eps_sigma=0.0, friction=False)
    plant = Plant(cfg)
    plant.state = (0.0, 0.0, 0.0, 0.0, 0.0, 9.0, 3.0)
    rk = plant.rk4
    orig = rk.rates

    def symmetric_V(phi, nr, nl, tr, tl):  # type: ignore[no-untyped-def]
        # V̄ν = (cω ν_l, +cω ν_r) instead of (cω ν_l, −cω ν_r): row l changes by −2cω ν_r
        d = list(orig(phi, nr, nl, tr, tl))
        extra = -2.0 * rk._c * rk._wr * (nr - nl) * nr
        d[3] += rk._m12 * extra
        d[4] += rk._m22 * extra
        return tuple(d)

    rk.rates = symmetric_V  # type: ignore[method-assign]
    E0 = plant.kinetic_energy()
    for _ in range(40):
        plant.advance(0.0, 0.0)
    assert not abs(plant.kinetic_energy() - E0) / E0 < 1e-3  # grows (or overflows)


def test_constraints_hold_along_a_simulated_run() -> None:
    """A(q)q̇ = 0 along a run with torques, friction and disturbance."""
    plant = Plant(PlantConfig(robot_seed=3, noise_seed=4))
    p = plant.params
    for k in range(100):
        plant.advance(1.0 + math.sin(0.1 * k), 0.5)
        s = plant.state
        q = np.array(s[:5])
        q_dot = np.array(plant.rk4.deriv(s, 0.0, 0.0)[:5])
        np.testing.assert_allclose(model.A(p, q) @ q_dot, 0.0, atol=1e-12)


def _run_10s(h: float) -> tuple[float, ...]:
    cfg = PlantConfig(randomise=True, robot_seed=1, eps_sigma=0.0, h=h)
    plant = Plant(cfg)
    for k in range(200):
        plant.advance(2.0 * math.sin(0.05 * k) + 1.0, 2.0 * math.cos(0.07 * k) + 0.8)
    return plant.state


def test_rk4_step_halving_changes_the_10s_state_by_less_than_the_documented_tolerance() -> None:
    """DEFAULT_H = 5 ms: halving it changes the 10-s state by < 1e-7 (m, rad, rad/s).

    (Measured 1.5e-8; one encoder count is 7.7e-4 rad, so the integration error is
    far below what any sensor reports.)
    """
    a = np.array(_run_10s(DEFAULT_H))
    b = np.array(_run_10s(DEFAULT_H / 2))
    assert np.max(np.abs(a - b)) < 1e-7
    # and a step 10× too coarse would be visibly worse (the test has teeth)
    c = np.array(_run_10s(0.05))
    assert np.max(np.abs(c - b)) > 100 * np.max(np.abs(a - b))


def test_disturbance_realises_eps_as_a_velocity_increment() -> None:
    """τ_d = M̄ε/T over one interval adds ≈ ε to ν (5): compare runs with/without it."""
    base = PlantConfig(randomise=False, eps_sigma=0.0)
    noisy = PlantConfig(randomise=False, eps_sigma=0.05, noise_seed=9)
    p0, p1 = Plant(base), Plant(noisy)
    incs = []
    eps = []
    for _ in range(400):
        p1.state = p0.state
        p0.advance(0.5, 0.3)
        p1.advance(0.5, 0.3)
        incs.append(np.subtract(p1.nu, p0.nu) - np.array(p1.eps))
        eps.append(p1.eps)
    # The realised increment equals ε up to the coupling through V̄ and friction
    # over T (largest near standstill, where Coulomb friction is steep).
    moving = np.abs(incs[40:])
    assert np.max(moving) < 0.02 * 0.05
    assert np.mean(np.abs(incs)) < 0.01 * 0.05
    assert np.std(eps) == pytest.approx(0.05, rel=0.1)


def test_randomised_robots_are_seeded_and_vary() -> None:
    a = sample_robot(RobotParams(), ParameterSpread(), 5)
    b = sample_robot(RobotParams(), ParameterSpread(), 5)
    c = sample_robot(RobotParams(), ParameterSpread(), 6)
    assert a == b and a != c
    assert a.m_c != RobotParams().m_c and a.b == RobotParams().b


def test_encoder_quantises_positions_and_rounds_to_float32() -> None:
    cfg = EncoderConfig(cpr=8192, vel_noise=0.0)
    turns = quantise_position(2 * math.pi * 1.00003, cfg.cpr)
    assert turns * 8192 == round(turns * 8192)
    plant = Plant(PlantConfig(randomise=False, encoder=cfg))
    plant.advance(1.0, 1.0)
    pr, _pl, vr, _vl = plant.encoders()
    assert vr == float(np.float32(plant.nu[0] / (2 * math.pi)))
    assert pr == float(np.float32(pr))


def test_rk4_step_written_out_equals_the_tuple_form_bit_for_bit() -> None:
    """The scalar RK4 step is s + h/6·(k1 + 2k2 + 2k3 + k4) of ``deriv``, to the bit."""
    plant = Plant(PlantConfig(robot_seed=5, noise_seed=6))
    rk = plant.rk4
    s = (0.3, -0.2, 1.1, 4.0, 5.5, 7.5, -3.25)
    for k in range(50):
        tr, tl = 2.0 * math.sin(0.3 * k), -1.5 + 0.1 * k
        h, d = rk.h, rk.deriv
        k1 = d(s, tr, tl)
        k2 = d(tuple(a + 0.5 * h * b for a, b in zip(s, k1)), tr, tl)  # type: ignore[arg-type]
        k3 = d(tuple(a + 0.5 * h * b for a, b in zip(s, k2)), tr, tl)  # type: ignore[arg-type]
        k4 = d(tuple(a + h * b for a, b in zip(s, k3)), tr, tl)  # type: ignore[arg-type]
        want = tuple(
            a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
            for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4)
        )
        got = rk.step(s, tr, tl)
        assert got == want  # exact equality, every component
        s = got
