"""The controller core against the paper's own equations."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest
from scipy.optimize import minimize

from firmware.core import dual, tna
from firmware.core.config import ControllerConfig, EstimatorConfig, RBFConfig
from firmware.core.controller import Controller
from firmware.core.estimator import S_inverse, WeightEstimator, fill_H, initial_weights
from firmware.core.rbf import GaussianRBF, rbf_centres
from plant_emulator.physics import model
from plant_emulator.physics.params import RobotParams


def _random_spd(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T / n + 0.1 * np.eye(n))


def _J_inn(tau, phi, w, P, y_d, Q1, Q2, Q3, R):  # type: ignore[no-untyped-def]
    """J_inn (13) from its definition, with p(y_k+1|I^k) = N(H_k ŵ, H_k P H_kᵀ + R) (Lemma 3.1).

    E{(y−y_d)ᵀQ1(y−y_d)} = (μ−y_d)ᵀQ1(μ−y_d) + tr(Q1 Σ); i = y − μ so
    E{iᵀQ3 i} = tr(Q3 Σ); Σ = H P Hᵀ + R; H = [Φ_k  Γ(τ)] (Def. 3.5).
    """
    L = phi.shape[0]
    H = np.zeros((2, 2 * L + 2))
    fill_H(H, phi, tau[0], tau[1])
    mu = H @ w
    Sigma = H @ P @ H.T + R
    d = mu - y_d
    return float(d @ Q1 @ d + np.trace(Q1 @ Sigma) + tau @ Q2 @ tau + np.trace(Q3 @ Sigma))


def _closed_form(phi, w, P, y_d, q1, q2, q4):  # type: ignore[no-untyped-def]
    L = phi.shape[0]
    G = dual.G_hat(w[2 * L], w[2 * L + 1])
    f_hat = (float(phi @ w[:L]), float(phi @ w[L : 2 * L]))
    PGG = tuple(P[2 * L :, 2 * L :].ravel())
    N = dual.N_matrix(PGG, q4)  # type: ignore[arg-type]
    kap = dual.kappa(dual.Pgf_Phi_T(P, phi), q4)
    return np.array(dual.dual_law(G, f_hat, tuple(y_d), q1, q2, N, kap)), G, N


@pytest.mark.parametrize("seed", range(12))
def test_law_14_is_the_numerical_minimiser_of_J_inn(seed: int) -> None:
    rng = np.random.default_rng(seed)
    L = 9
    phi = np.exp(-rng.uniform(0, 3, L))
    n = 2 * L + 2
    P = _random_spd(rng, n, 0.05)
    w = rng.normal(0, 0.1, n)
    w[2 * L] = rng.uniform(0.05, 0.2)  # ĝ1
    w[2 * L + 1] = rng.uniform(-0.04, 0.04)  # ĝ2
    q1 = tuple(rng.uniform(0.5, 2.0, 2))
    q2 = tuple(rng.uniform(0.0, 1e-2, 2))
    q3 = tuple(-rng.uniform(0, 1, 2) * np.array(q1))
    q4 = (q1[0] + q3[0], q1[1] + q3[1])
    y_d = rng.normal(0, 0.3, 2)
    R = np.eye(2) * 1e-3
    Q1, Q2, Q3 = np.diag(q1), np.diag(q2), np.diag(q3)

    tau_cf, G, N = _closed_form(phi, w, P, y_d, q1, q2, q4)
    J = lambda t: _J_inn(t, phi, w, P, y_d, Q1, Q2, Q3, R)  # noqa: E731
    res = minimize(J, np.zeros(2), method="BFGS", options={"gtol": 1e-13, "maxiter": 1000})
    res = minimize(J, res.x, method="Nelder-Mead", options={"xatol": 1e-13, "fatol": 1e-16})
    np.testing.assert_allclose(tau_cf, res.x, rtol=1e-6, atol=1e-9 * np.abs(res.x).max())
    assert J(tau_cf) <= J(res.x) + 1e-12
    # The Hessian of Theorem 3.1 is positive definite
    Hs = np.reshape(dual.hessian(G, q1, q2, N), (2, 2))
    assert np.all(np.linalg.eigvalsh(0.5 * (Hs + Hs.T)) > 0)
    assert Hs[0, 1] == pytest.approx(Hs[1, 0])


def test_wrong_kappa_would_not_minimise_J_inn() -> None:
    """Teeth: κ with its two elements swapped (a plausible slip) misses the minimum."""
    rng = np.random.default_rng(3)
    L = 9
    phi = np.exp(-rng.uniform(0, 3, L))
    P = _random_spd(rng, 2 * L + 2, 0.05)
    w = rng.normal(0, 0.1, 2 * L + 2)
    w[2 * L], w[2 * L + 1] = 0.1, 0.03
    q1, q2, q4 = (1.0, 1.0), (0.0, 0.0), (0.6, 0.6)
    G = dual.G_hat(0.1, 0.03)
    f_hat = (float(phi @ w[:L]), float(phi @ w[L : 2 * L]))
    N = dual.N_matrix(tuple(P[2 * L :, 2 * L :].ravel()), q4)  # type: ignore[arg-type]
    k = dual.kappa(dual.Pgf_Phi_T(P, phi), q4)
    good = dual.dual_law(G, f_hat, (0.2, 0.1), q1, q2, N, k)
    bad = dual.dual_law(G, f_hat, (0.2, 0.1), q1, q2, N, (k[1], k[0]))
    Q1, Q3 = np.eye(2), np.diag([-0.4, -0.4])
    J = lambda t: _J_inn(np.array(t), phi, w, P, np.array([0.2, 0.1]), Q1, 0 * Q1, Q3, 1e-3 * Q1)  # noqa: E731
    assert J(good) < J(bad) - 1e-9


@pytest.mark.parametrize("seed", range(5))
def test_hce_with_Q2_zero_is_certainty_equivalence(seed: int) -> None:
    """Q3 = −Q1 (Q4 = 0) and Q2 = 0: τ = Ĝ⁻¹(y_d − f̂) whatever P is."""
    rng = np.random.default_rng(seed)
    G = dual.G_hat(rng.uniform(0.05, 0.2), rng.uniform(-0.04, 0.04))
    f_hat = tuple(rng.normal(0, 0.1, 2))
    y_d = tuple(rng.normal(0, 0.3, 2))
    N = dual.N_matrix(tuple(rng.normal(size=4)), (0.0, 0.0))  # type: ignore[arg-type]
    tau = dual.dual_law(G, f_hat, y_d, (1.3, 0.7), (0.0, 0.0), N, (0.0, 0.0))  # type: ignore[arg-type]
    expect = np.linalg.solve(np.reshape(G, (2, 2)), np.subtract(y_d, f_hat))
    np.testing.assert_allclose(tau, expect, rtol=1e-12)


def test_estimator_equals_textbook_kalman_12_over_500_steps() -> None:
    rng = np.random.default_rng(0)
    L = 49
    cfg = EstimatorConfig(p0_f=0.01, p0_g=0.0125, w0_sigma_f=0.02, w0_sigma_g=0.05, R_eps=4e-4)
    w0 = initial_weights(L, cfg, 7)
    est = WeightEstimator(L, cfg, w0)
    rbf = GaussianRBF(RBFConfig())
    w, P = w0.copy(), est.P.copy()
    R = np.eye(2) * cfg.R_eps
    H = np.zeros((2, 2 * L + 2))
    phi = np.zeros(L)
    for _ in range(500):
        nu = rng.uniform(-5, 18, 2)
        tau = rng.normal(0, 2, 2)
        y = rng.normal(0, 0.2, 2)
        rbf.phi(nu[0], nu[1], phi)
        est.update(phi, tau[0], tau[1], y[0], y[1])
        # (12) as printed: K = P Hᵀ (H P Hᵀ + R)⁻¹, ŵ += K i, P −= K H P
        fill_H(H, phi, tau[0], tau[1])
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
        w = w + K @ (y - H @ w)
        P = P - K @ H @ P
    np.testing.assert_allclose(est.w, w, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(est.P, P, rtol=1e-6, atol=1e-12)


def test_S_inverse_is_numpys_inverse_and_leaves_the_singular_to_numpy() -> None:
    rng = np.random.default_rng(1)
    out = np.zeros((2, 2))
    for _ in range(2000):  # the S of (12) is symmetric positive definite; any 2x2 inverts
        A = rng.normal(0, 1, (2, 2)) * 10.0 ** rng.uniform(-6, 6)
        for S in (A @ A.T + np.eye(2) * 1e-9, A):
            got = S_inverse(S, out)
            assert got is out
            np.testing.assert_allclose(got @ S, np.eye(2), atol=1e-9 * np.linalg.cond(S))
            np.testing.assert_allclose(got, np.linalg.inv(S), rtol=1e-12 * np.linalg.cond(S))
    with pytest.raises(np.linalg.LinAlgError):  # det 0: numpy's own error, as before
        S_inverse(np.array([[1.0, 2.0], [2.0, 4.0]]), out)
    nan = S_inverse(np.array([[math.nan, 0.0], [0.0, 1.0]]), out)
    assert nan is not out and np.isnan(nan).any()  # numpy's non-finite result, as before


def test_the_estimator_inverts_S_in_closed_form_into_one_array() -> None:
    cfg = EstimatorConfig()
    est = WeightEstimator(3, cfg, initial_weights(3, cfg, 0))
    phi = np.full(3, 0.5)
    est.update(phi, 0.2, -0.1, 0.01, 0.02)
    SI = est.kf.SI
    np.testing.assert_allclose(SI, np.linalg.inv(est.kf.S), rtol=1e-12)
    est.update(phi, 0.1, 0.3, -0.02, 0.01)
    assert est.kf.SI is SI  # rewritten in place, allocated once


@pytest.mark.timeout(1800)  # CPU-bound: minutes on a loaded 2-core machine
def test_P_stays_symmetric_positive_definite_over_1e5_steps() -> None:
    L = 49
    cfg = EstimatorConfig(R_eps=4e-4)
    est = WeightEstimator(L, cfg, initial_weights(L, cfg, 1))
    rbf = GaussianRBF(RBFConfig())
    rng = np.random.default_rng(1)
    phi = np.zeros(L)
    nu = np.array([0.0, 0.0])
    for k in range(100_000):
        nu += rng.normal(0, 0.3, 2) - 0.01 * (nu - 6.0)  # a slowly wandering operating point
        rbf.phi(nu[0], nu[1], phi)
        tau = rng.normal(1.0, 1.0, 2)
        y = rng.normal(0, 0.02, 2)
        est.update(phi, tau[0], tau[1], y[0], y[1])
        if k % 5000 == 4999:
            P = est.P
            assert np.max(np.abs(P - P.T)) <= 1e-12 * np.max(np.abs(P))
            np.linalg.cholesky(P)  # raises if not positive definite
    assert np.all(np.isfinite(est.w))


def _discrete_plant_step(
    p: RobotParams, T: float, nu: np.ndarray, tau: tuple[float, float]
) -> np.ndarray:
    """The Euler model (4) of the plant's own reduction: ν_k+1 = ν_k + f_k + G τ_k."""
    Mb = model.M_bar_reduced(p, np.zeros(5))
    Vb = model.V_bar_reduced(p, np.zeros(5), nu)
    f = -T * np.linalg.solve(Mb, Vb @ nu + np.array(model.F_bar(p, nu[0], nu[1])))
    G = T * np.linalg.inv(Mb)
    out: np.ndarray = nu + f + G @ np.asarray(tau)
    return out


@pytest.mark.parametrize("kd", [0.0, 0.5, -0.3])
def test_tna_with_exact_model_follows_closed_loop_8(kd: float) -> None:
    """f, G exactly known (nominal robot, model (4), no noise).

    Then ν_k+1 = ν_c,k+1 + k_d(ν_c,k − ν_k): the closed loop (8) with ε = 0.
    """
    cfg = ControllerConfig(mode="tna", kd=kd, wire_float32=False, initial_pose=(-0.5, -0.5, 0.0))
    ctrl = Controller(cfg)
    p = RobotParams()
    T = cfg.T
    nu = np.array([0.3, -0.2])
    theta = np.zeros(2)
    worst = 0.0
    for _ in range(400):
        tau = ctrl.step(theta[0] / (2 * math.pi), theta[1] / (2 * math.pi),
                        nu[0] / (2 * math.pi), nu[1] / (2 * math.pi))  # fmt: skip
        expect = np.add(ctrl.nu_c_next, kd * (np.subtract(ctrl.nu_c, nu)))
        nu_next = _discrete_plant_step(p, T, nu, tau)
        worst = max(worst, float(np.max(np.abs(nu_next - expect)) / (1 + np.max(np.abs(expect)))))
        theta += T * nu
        nu = nu_next
    assert worst < 1e-12


def _hce_perfect(yd: str) -> list[float]:
    """HCE with Ĝ = G, f̂ = f exactly (f chosen representable by the RBF network)."""
    cfg = ControllerConfig(mode="hce", q2=(0.0, 0.0), yd=yd, wire_float32=False)  # type: ignore[arg-type]
    ctrl = Controller(cfg)
    L = ctrl.L_f
    rng = np.random.default_rng(0)
    w_true = np.r_[rng.normal(0, 0.01, 2 * L), 0.097, 0.032]
    ctrl.estimator.kf.x = w_true.reshape(-1, 1).copy()
    ctrl.estimator.kf.P = np.eye(2 * L + 2) * 1e-14  # certain: updates do not move ŵ
    rbf = GaussianRBF(cfg.rbf)
    phi = np.zeros(L)
    G = np.array([[0.097, 0.032], [0.032, 0.097]])
    nu = np.array([1.0, 1.0])  # a velocity offset at the start: ν_c,0 ≈ 0
    theta = np.zeros(2)
    errs = []
    for _ in range(60):
        tau = ctrl.step(theta[0] / (2 * math.pi), theta[1] / (2 * math.pi),
                        nu[0] / (2 * math.pi), nu[1] / (2 * math.pi))  # fmt: skip
        rbf.phi(nu[0], nu[1], phi)
        f = np.array([phi @ w_true[:L], phi @ w_true[L : 2 * L]])
        theta += cfg.T * nu
        nu = nu + f + G @ np.asarray(tau)
        errs.append(float(np.max(np.abs(nu - np.asarray(ctrl.nu_c_next)))))
    return errs


def test_printed_y_d_leaves_a_velocity_offset_uncorrected_consistent_removes_it() -> None:
    """DESIGN.md point 2: with Def. 3.9 as printed, ν − ν_c never changes."""
    printed = _hce_perfect("printed")
    consistent = _hce_perfect("consistent")
    assert min(printed) > 0.5  # the initial 1 rad/s offset persists
    assert max(consistent[1:]) < 1e-9  # k_d = 0: removed in one step (deadbeat)


def test_rbf_centres_cover_chi_f_on_a_grid() -> None:
    cfg = RBFConfig()
    m = rbf_centres(cfg)
    assert m.shape == (49, 2)
    assert m.min() == cfg.lo and m.max() == cfg.hi
    phi = GaussianRBF(cfg).phi(2.0, 3.0, np.zeros(49))
    expect = np.exp(-0.5 * np.sum((np.array([2.0, 3.0]) - m) ** 2, axis=1) / cfg.R_f)
    np.testing.assert_allclose(phi, expect, rtol=1e-14)


def test_modes_set_Q3_exactly_as_remark_3_6() -> None:
    q1 = (2.0, 3.0)
    assert ControllerConfig(mode="hce", q1=q1).Q3 == (-2.0, -3.0)
    assert ControllerConfig(mode="cautious", q1=q1).Q3 == (0.0, 0.0)
    assert pytest.approx((-1.6, -2.4)) == ControllerConfig(mode="dual", q1=q1).Q3
    assert ControllerConfig(mode="dual", q1=q1, q3_scale=-0.5).Q3 == (-1.0, -1.5)


def test_torque_limit_and_non_finite_guard() -> None:
    ctrl = Controller(ControllerConfig(mode="hce", torque_limit=3.0))
    for k in range(50):
        tau = ctrl.step(0.01 * k, 0.01 * k, 0.2, 0.2)
        assert abs(tau[0]) <= 3.0 and abs(tau[1]) <= 3.0
    assert ctrl.step(0.5, 0.5, math.nan, 0.2) == (0.0, 0.0)
    assert ctrl.fault is not None
    assert ctrl.step(0.5, 0.5, 0.2, 0.2) == (0.0, 0.0)  # latched


def test_estimator_blow_up_gives_zero_torque_not_nan() -> None:
    ctrl = Controller(ControllerConfig(mode="dual"))
    ctrl.step(0.0, 0.0, 0.1, 0.1)
    ctrl.estimator.kf.x[:] = np.inf
    assert ctrl.step(0.001, 0.001, 0.1, 0.1) == (0.0, 0.0)
    assert ctrl.fault is not None and "non-finite" in ctrl.fault


@pytest.mark.timeout(1800)  # CPU-bound: minutes on a loaded 2-core machine
def test_steady_state_step_does_not_grow_memory() -> None:
    ctrl = Controller(ControllerConfig(mode="dual"))
    pos = 0.0
    for _ in range(500):
        pos += 0.01
        ctrl.step(pos, pos, 0.2, 0.2)
    tracemalloc.start()
    try:
        for _ in range(200):
            pos += 0.01
            ctrl.step(pos, pos, 0.2, 0.2)
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(10_000):
            pos += 0.01
            ctrl.step(pos, pos, 0.2, 0.2)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after - before < 16_384, f"grew {after - before} bytes over 10^4 steps"


def test_tna_law_inverts_the_model() -> None:
    from firmware.core.config import Geometry, NominalDynamics

    g, n = Geometry(), NominalDynamics()
    f, G = tna.f_and_G(g, n, 0.05, 3.0, 2.0)
    tau = tna.tna_law(f, G, (3.5, 2.2), (3.1, 2.1), (3.0, 2.0), 0.5)
    nu_next = np.add((3.0, 2.0), np.add(f, np.reshape(G, (2, 2)) @ tau))
    np.testing.assert_allclose(
        nu_next, np.add((3.5, 2.2), 0.5 * np.subtract((3.1, 2.1), (3.0, 2.0)))
    )
