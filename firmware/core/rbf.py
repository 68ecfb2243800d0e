"""Gaussian radial basis function network (9), Definitions 3.1-3.4.

f̂_k−1 = [φ_fᵀ(x_f,k−1) ŵ_1k,  φ_fᵀ(x_f,k−1) ŵ_2k]ᵀ with the network input
x_f,k−1 = ν_k−1 (Def. 3.1) and Gaussian basis functions (Def. 3.2)

    φ_fi = exp(−½ (x_f − m_fi)ᵀ R_f⁻¹ (x_f − m_fi)),

whose L_f centres m_fi lie on a square grid over the compact set χ_f
(Assumptions 3.1, 3.2).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from firmware.core.config import RBFConfig

F64 = npt.NDArray[np.float64]


def rbf_centres(cfg: RBFConfig) -> F64:
    """Centres m_fi, shape (L_f, 2) [rad/s], on a ``per_axis``×``per_axis`` grid over χ_f."""
    axis = np.linspace(cfg.lo, cfg.hi, cfg.per_axis)
    g0, g1 = np.meshgrid(axis, axis, indexing="ij")
    return np.column_stack([g0.ravel(), g1.ravel()])


class GaussianRBF:
    """φ_f(x_f) of Def. 3.2 with R_f = ``cfg.R_f``·I₂, evaluated into preallocated memory."""

    def __init__(self, cfg: RBFConfig) -> None:
        self.L_f = cfg.L_f
        self.m = rbf_centres(cfg)
        self._m0 = np.ascontiguousarray(self.m[:, 0])
        self._m1 = np.ascontiguousarray(self.m[:, 1])
        self._scale = -0.5 / cfg.R_f
        self._d0 = np.empty(self.L_f)
        self._d1 = np.empty(self.L_f)

    def phi(self, x0: float, x1: float, out: F64) -> F64:
        """Write φ_f(x_f) for x_f = (x0, x1) into ``out`` (shape (L_f,)) and return it."""
        d0, d1 = self._d0, self._d1
        np.subtract(x0, self._m0, out=d0)
        np.subtract(x1, self._m1, out=d1)
        np.multiply(d0, d0, out=d0)
        np.multiply(d1, d1, out=d1)
        np.add(d0, d1, out=out)
        np.multiply(out, self._scale, out=out)
        np.exp(out, out=out)
        return out
