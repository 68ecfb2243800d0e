"""The neuro-stochastic weight estimator (11)-(12) on filterpy's ``KalmanFilter``.

State-space model (11): w*_k+1 = w*_k, y_k = H_k−1 w*_k + ε_k, with
H_k−1 = [Φ_k−1  Γ_k−1] (Def. 3.5) and the weight vector ordered as Def. 3.6,
ŵ = [ŵ_1ᵀ ŵ_2ᵀ ĝ_1 ĝ_2]ᵀ (length 2·L_f + 2). Filterpy runs the predictive-type
Kalman filter of Lemma 3.1: with F = I and Q = 0 its predict step is the
identity and is skipped; its update is (12), ŵ_k+1 = ŵ_k + K_k i_k,
P_k+1 = P_k − K_k H_k−1 P_k, as printed.

Which of filterpy's updates: ``KalmanFilter.update`` computes P in the Joseph form
(I − KH) P (I − KH)ᵀ + K R Kᵀ, two products of n × n matrices (n = 2·L_f + 2 = 100 by
default: ~80 µs of a ~200-µs controller step); ``KalmanFilter.update_correlated``
with its cross-correlation M = 0 (filterpy's default, never changed here) computes
S, K and ŵ with the same operations and P = P − K (H P), the form (12) prints, in
O(n²). We call the second: it is (12) itself, and the covariance stays symmetric
positive definite with the re-symmetrisation below (tested over 10⁵ steps, and
against a textbook (12) over random steps). After each update P is re-symmetrised,
P ← ½(P + Pᵀ), in place: rounding leaves a relative asymmetry of ~1e-12 that would
otherwise random-walk over long runs.

The inverse in K_k: filterpy inverts S = H_k−1 P_k H_k−1ᵀ + R_ε with the filter's ``inv``
(``numpy.linalg.inv`` unless set; filterpy documents it as the one to replace). S is
2 × 2 here (two wheels), and :func:`S_inverse` is its closed form, adj S / det S:
about a tenth of LAPACK's call and the error state around it (0.4 against 3.3 µs,
hot; docs/timing.md, "What was made cheaper").
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from firmware.core.config import EstimatorConfig
from firmware.core.kalman import KalmanFilter

F64 = npt.NDArray[np.float64]


def initial_weights(L_f: int, cfg: EstimatorConfig, seed: int) -> F64:
    """ŵ_0 ~ N(w̄_0, diag(w0_sigma_f², w0_sigma_g²)), shape (2·L_f + 2,) (§IV)."""
    rng = np.random.default_rng(seed)
    w0 = np.empty(2 * L_f + 2)
    w0[: 2 * L_f] = rng.normal(0.0, cfg.w0_sigma_f, 2 * L_f)
    w0[2 * L_f] = cfg.g1_mean + rng.normal(0.0, cfg.w0_sigma_g)
    w0[2 * L_f + 1] = cfg.g2_mean + rng.normal(0.0, cfg.w0_sigma_g)
    return w0


def initial_covariance(L_f: int, cfg: EstimatorConfig) -> F64:
    """P_0 = R_w0 (Assumption 3.4), diagonal, shape (2·L_f + 2, 2·L_f + 2)."""
    return np.diag(np.r_[np.full(2 * L_f, cfg.p0_f), cfg.p0_g, cfg.p0_g])


def fill_H(H: F64, phi: F64, tau_r: float, tau_l: float) -> None:
    """Write H_k−1 = [Φ_k−1 Γ_k−1] of Def. 3.5 into ``H`` (shape (2, 2·L_f + 2)).

    Only the non-zero blocks are written; the zero blocks of Φ are set once.
    """
    L = phi.shape[0]
    H[0, :L] = phi
    H[1, L : 2 * L] = phi
    H[0, 2 * L] = tau_r
    H[0, 2 * L + 1] = tau_l
    H[1, 2 * L] = tau_l
    H[1, 2 * L + 1] = tau_r


def S_inverse(S: F64, out: F64) -> F64:
    """(H_k−1 P_k H_k−1ᵀ + R_ε)⁻¹ of K_k in (12), S of shape (2, 2), written into ``out``
    (shape (2, 2)) and returned: adj S / det S. A singular or non-finite S is left to
    ``numpy.linalg.inv``, which raises or returns what it always did."""
    a, b, c, d = S.ravel().tolist()
    det = a * d - b * c
    if not (math.isfinite(det) and det != 0.0):
        return np.asarray(np.linalg.inv(S), dtype=np.float64)
    out[0, 0] = d / det
    out[0, 1] = -b / det
    out[1, 0] = -c / det
    out[1, 1] = a / det
    return out


class WeightEstimator:
    """Kalman estimator of ŵ and P (Lemma 3.1) holding a filterpy ``KalmanFilter``."""

    def __init__(self, L_f: int, cfg: EstimatorConfig, w0: F64) -> None:
        n = 2 * L_f + 2
        self.L_f = L_f
        self.kf = KalmanFilter(dim_x=n, dim_z=2)
        self.kf.x = w0.reshape(n, 1).copy()
        self.kf.P = initial_covariance(L_f, cfg)
        self.kf.R = np.eye(2) * cfg.R_eps
        self.kf.Q = np.eye(n) * cfg.q_drift
        self._drift = cfg.q_drift > 0.0
        self.H = np.zeros((2, n))  # H_k−1, rewritten in place each step
        self._z = np.zeros((2, 1))  # y_k as filterpy's column vector
        self._sym = np.zeros((n, n))  # scratch for the re-symmetrisation
        self._pht = np.zeros((n, 2))  # scratch of warm()
        self._SI = np.zeros((2, 2))  # S⁻¹, rewritten by each update (filterpy's kf.SI)
        self.kf.inv = self._S_inverse  # filterpy's hook for inverting S

    def _S_inverse(self, S: F64) -> F64:
        return S_inverse(S, self._SI)

    @property
    def w(self) -> F64:
        """ŵ (view, shape (2·L_f + 2,)), after the last update: ŵ_k+1."""
        x: F64 = self.kf.x
        return x[:, 0]

    @property
    def P(self) -> F64:
        """P (shape (n, n)) after the last update: P_k+1."""
        P: F64 = self.kf.P
        return P

    def update(self, phi_prev: F64, tau_r: float, tau_l: float, y0: float, y1: float) -> None:
        """One step of (12): measurement y_k = ν_k − ν_k−1 with H_k−1 from φ_f(ν_k−1), τ_k−1."""
        fill_H(self.H, phi_prev, tau_r, tau_l)
        if self._drift:
            self.kf.predict()
        self._z[0, 0] = y0
        self._z[1, 0] = y1
        self.kf.update_correlated(self._z, H=self.H)  # M = 0: (12) as printed
        P = self.kf.P
        np.add(P, P.T, out=self._sym)
        np.multiply(self._sym, 0.5, out=P)

    def warm(self) -> None:
        """Read what the next :meth:`update` reads, into scratch only: P (through P Hᵀ
        and the re-symmetrisation's sum), filterpy's M and H. After a sleep of one
        period the caches hold other processes' data; this brings the update's 2·n²
        doubles back. Changes no state (``_sym`` is rewritten in full before each
        use)."""
        kf = self.kf
        np.dot(kf.P, self.H.T, out=self._pht)
        np.add(kf.M, self._pht, out=self._pht)
        np.add(kf.P, kf.P.T, out=self._sym)

    def innovation(self) -> tuple[float, float]:
        """i_k = y_k − H_k−1 ŵ_k of the last update."""
        y = self.kf.y
        return float(y[0, 0]), float(y[1, 0])
