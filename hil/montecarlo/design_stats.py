"""The map of the claims: per cell, the paper's five orderings with their paired z,
each factor's main effect on each paired difference, and what diverged.

Orderings of Table I, each with a statistic that is positive when the paper's
ordering holds, computed on the trials of one cell (paired: common random numbers):

- ``dual < cautious``, ``dual < tna``, ``dual < hce``: z = mean/se of the per-trial
  difference cost(other) − cost(dual);
- ``variance of dual lowest``: the smallest, over the other modes, of the
  Pitman–Morgan statistic for var(other) > var(dual) (paired samples: the
  correlation r of X + Y and X − Y is 0 iff the variances are equal;
  t = r·√((n − 2)/(1 − r²)), n − 2 degrees of freedom, read as a z);
- ``hce variance >= 10 x dual``: the same statistic for X = HCE, Y = √10·dual.

Main effects: for trial ``i``, the mean over the cells at a factor's high level of
cost(other) − cost(dual), minus the mean over its low-level cells; averaged over
trials. Its standard error is the larger of two: from the trials' spread of that
contrast (paired: the cells share their trials' random numbers; few degrees of
freedom when the trials are few) and as if the cells were independent (every
cell's spread; conservative under the positive correlation the shared random
numbers give).
Power: the smallest mean paired difference a cell detects at z = 2 is 2·sd(d)/√n.

Below the trials a statistic needs (:mod:`hil.montecarlo.stats`: 10 for a cell's
paired z and orderings of means, 11 for its orderings of variances, 2 for a main
effect, whose conservative standard error rests on every cell's spread, cells × (n − 1)
degrees of freedom) the statistic is NaN and the verdict None: the outputs print
"n/a (needs ≥ N trials)".
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from hil.montecarlo.design import DesignRun, cell_id
from hil.montecarlo.stats import MIN_TRIALS_SPREAD, MIN_TRIALS_VARIANCE, MIN_TRIALS_Z

F64 = npt.NDArray[np.float64]
OTHERS: tuple[str, ...] = ("cautious", "tna", "hce")
ORDERINGS: tuple[str, ...] = (
    "dual < cautious",
    "dual < tna",
    "dual < hce",
    "variance of dual lowest",
    "hce variance >= 10 x dual",
)


def cell_costs(rows: Sequence[Mapping[str, str]], trials: int, modes: Sequence[str]) -> F64:
    """Costs, shape (trials, modes), NaN where missing."""
    c = np.full((trials, len(modes)), np.nan)
    col = {m: j for j, m in enumerate(modes)}
    for r in rows:
        i = int(r["trial"])
        if i < trials and r["mode"] in col:
            c[i, col[r["mode"]]] = float(r["cost"])
    return c


def paired_z(d: F64) -> tuple[float, float, float]:
    """(mean, se, z) of paired differences ``d`` (finite entries)."""
    d = d[np.isfinite(d)]
    if d.size < 2:
        return math.nan, math.nan, math.nan
    se = float(d.std(ddof=1) / math.sqrt(d.size))
    m = float(d.mean())
    return m, se, (m / se if se > 0 else math.copysign(math.inf, m) if m else 0.0)


def pitman_morgan(x: F64, y: F64) -> float:
    """Statistic for var(x) > var(y) on paired samples (positive when it holds)."""
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    n = x.size
    if n < 3:
        return math.nan
    u, v = x + y, x - y
    su, sv = u.std(), v.std()
    if su == 0 or sv == 0:
        return 0.0
    r = float(np.mean((u - u.mean()) * (v - v.mean())) / (su * sv))
    r = max(min(r, 1.0 - 1e-15), -1.0 + 1e-15)
    return r * math.sqrt((n - 2) / (1.0 - r * r))


def _sample_variance(x: F64) -> float:
    """ddof = 1 over the finite entries; NaN below the two a variance needs."""
    x = x[np.isfinite(x)]
    return float(np.var(x, ddof=1)) if x.size >= MIN_TRIALS_SPREAD else math.nan


def _ordering(holds: bool, z: float, n: int, minimum: int) -> dict[str, Any]:
    """An ordering's verdict and statistic; below ``minimum`` trials neither (None, NaN)."""
    if n < minimum:
        return {"holds": None, "z": math.nan, "min_trials": minimum}
    return {"holds": holds, "z": z, "min_trials": minimum}


def cell_orderings(costs: F64, modes: Sequence[str]) -> dict[str, Any]:
    """The five orderings (holds, z) and the power of one cell; no verdict below the
    trials each needs (:data:`hil.montecarlo.stats.MIN_TRIALS_Z`, ``_VARIANCE``)."""
    j = {m: k for k, m in enumerate(modes)}
    dual = costs[:, j["dual"]]
    n = int(np.isfinite(dual).sum())
    out: dict[str, Any] = {"n": n, "orderings": {}, "diff": {}}
    for m in OTHERS:
        if m in j:
            mean, se, z = paired_z(costs[:, j[m]] - dual)
            if n < MIN_TRIALS_Z:
                se = z = math.nan
            out["diff"][m] = {"mean": mean, "se": se, "z": z, "detectable": 2.0 * se}
            out["orderings"][f"dual < {m}"] = _ordering(bool(mean > 0), z, n, MIN_TRIALS_Z)
    others = [m for m in modes if m != "dual"]
    var = {m: _sample_variance(costs[:, j[m]]) for m in modes}
    zs = [pitman_morgan(costs[:, j[m]], dual) for m in others]
    out["orderings"]["variance of dual lowest"] = _ordering(
        all(var[m] > var["dual"] for m in others), min(zs) if zs else math.nan, n,
        MIN_TRIALS_VARIANCE,
    )  # fmt: skip
    if "hce" in j:
        out["orderings"]["hce variance >= 10 x dual"] = _ordering(
            bool(var["hce"] >= 10.0 * var["dual"]),
            pitman_morgan(costs[:, j["hce"]], math.sqrt(10.0) * dual),
            n,
            MIN_TRIALS_VARIANCE,
        )
    out["variance"] = var
    out["mean"] = {m: _mean(costs[:, j[m]]) for m in modes}
    return out


def _mean(x: F64) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def main_effects(run: DesignRun, costs: Mapping[str, F64]) -> dict[str, dict[str, Any]]:
    """factor -> other mode -> effect on cost(other) − cost(dual): mean, se, z."""
    modes = list(run.modes)
    j = {m: k for k, m in enumerate(modes)}
    levels = np.array(run.cells, dtype=float)  # (cells, factors)
    ids = [cell_id(c) for c in run.cells]
    out: dict[str, dict[str, Any]] = {}
    for fi, f in enumerate(run.design.factors):
        out[f.name] = {}
        hi, lo = levels[:, fi] > 0, levels[:, fi] < 0
        for m in OTHERS:
            if m not in j:
                continue
            d = np.stack([costs[c][:, j[m]] - costs[c][:, j["dual"]] for c in ids], axis=1)
            keep = np.isfinite(d).all(axis=1)  # trials complete in every cell
            dk = d[keep]
            e = dk[:, hi].mean(axis=1) - dk[:, lo].mean(axis=1)
            mean, se_paired, _ = paired_z(e)
            # as if the cells were independent: conservative under the CRN's positive
            # correlation between cells, and estimated from every cell's spread
            n = dk.shape[0]
            var_cells = dk.var(axis=0, ddof=1) / n if n > 1 else np.full(dk.shape[1], np.nan)
            se_cells = float(np.sqrt(var_cells.sum()) / hi.sum())
            se = max(se_paired, se_cells)
            z = mean / se if se > 0 else math.nan  # NaN below MIN_TRIALS_SPREAD trials
            out[f.name][m] = {
                "effect": mean,
                "se": se,
                "z": z,
                "trials": n,
                "se_paired": se_paired,
                "se_independent_cells": se_cells,
            }
    return out


def _first_trials(
    run: DesignRun, rows: Mapping[str, Sequence[Mapping[str, str]]]
) -> dict[str, list[Mapping[str, str]]]:
    """Each cell's rows of trials 0 … trials−1 (a resumed design may hold more)."""
    return {c: [r for r in rs if int(r["trial"]) < run.trials] for c, rs in rows.items()}


def analyse(run: DesignRun, rows: Mapping[str, Sequence[Mapping[str, str]]]) -> dict[str, Any]:
    """The design's summary: per cell orderings and levels, main effects, divergences."""
    rows = _first_trials(run, rows)
    costs = {cid: cell_costs(r, run.trials, run.modes) for cid, r in rows.items()}
    cells = []
    for levels in run.cells:
        cid = cell_id(levels)
        st = cell_orderings(costs[cid], run.modes)
        st["cell"] = cid
        st["levels"] = {f.name: f.label(v) for f, v in zip(run.design.factors, levels, strict=True)}
        rs = rows[cid]
        st["diverged"] = {
            m: sum(1 for r in rs if r["mode"] == m and r["diverged"] == "true") for m in run.modes
        }
        st["max_torque"] = {
            m: max((float(r["max_torque"]) for r in rs if r["mode"] == m), default=math.nan)
            for m in run.modes
        }
        cells.append(st)
    return {
        "design": run.to_json(),
        "resolution": run.design.resolution,
        "cells": cells,
        "main_effects": main_effects(run, costs),
    }


def divergences(
    run: DesignRun, rows: Mapping[str, Sequence[Mapping[str, str]]], limit: int = 64
) -> dict[str, Any]:
    """Diagnose diverged trials (at most ``limit`` reruns) and count them per factor level.

    With no divergence anywhere, the costliest trial of each mode is diagnosed instead.
    """
    from hil.montecarlo.diagnose import diagnose

    rows = _first_trials(run, rows)
    camps = {cell_id(c): (c, run.campaign(c)) for c in run.cells}
    hits = [(cid, r) for cid, rs in rows.items() for r in rs if r["diverged"] == "true"]
    by_level: dict[str, dict[str, dict[str, int]]] = {}
    for fi, f in enumerate(run.design.factors):
        by_level[f.name] = {f.label(-1): {}, f.label(1): {}}
        for cid, r in hits:
            lab = f.label(camps[cid][0][fi])
            by_level[f.name][lab][r["mode"]] = by_level[f.name][lab].get(r["mode"], 0) + 1
    picked = hits[:limit]
    what = "diverged"
    if not hits:
        what = "costliest (nothing diverged)"
        picked = []
        for m in run.modes:
            best = max(
                ((cid, r) for cid, rs in rows.items() for r in rs if r["mode"] == m),
                key=lambda cr: float(cr[1]["cost"]),
                default=None,
            )
            if best is not None:
                picked.append(best)
    trials = []
    for cid, r in picked:
        camp = camps[cid][1]
        d = diagnose(camp.scenario, r["mode"], int(r["seed"]), hardware=camp.hardware)  # type: ignore[arg-type]
        d["cell"] = cid
        d["trial"] = int(r["trial"])
        trials.append(d)
    return {"count": len(hits), "diagnosed": what, "by_level": by_level, "trials": trials}
