"""The statistics of Table I: per (mode, sweep value) the cost's mean and sample
variance over trials, paired comparisons on common trials, and the paper's orderings
checked on our numbers; ``summary.json``'s content."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from hil.montecarlo.campaign import Campaign, Sweep
from hil.montecarlo.results import Row
from hil.trial import DIVERGENCE_NORM

#: Table I of the paper (100 trials, 3 min): mode -> (mean cost, variance).
PAPER_TABLE_I: dict[str, tuple[float, float]] = {
    "hce": (1602.0, 6.2e7),
    "cautious": (398.0, 186.0),
    "dual": (362.0, 33.0),
    "tna": (408.0, 1381.0),
}


#: The fewest trials each statistic needs (docs/reproduction.md, "Trials a statistic
#: needs"); below them the outputs say "n/a (needs ≥ N trials)" and give no verdict.
#: A paired z = mean/se read as a normal deviate, and any ordering of two means: at
#: n − 1 = 9 degrees of freedom Student's 97.5 % point is 2.26, within 15 % of the
#: normal's 1.96, so "|z| >= 2" still means about what it says.
MIN_TRIALS_Z = 10
#: An ordering of variances (Pitman–Morgan's t has n − 2 degrees of freedom: 9 at 11).
MIN_TRIALS_VARIANCE = 11
#: A sample variance (ddof = 1) at all.
MIN_TRIALS_SPREAD = 2


def not_enough(n: int, minimum: int) -> str | None:
    """ "n/a (needs ≥ N trials)" if ``n`` trials are fewer than ``minimum``, else None."""
    return f"n/a (needs ≥ {minimum} trials)" if n < minimum else None


def check_minimum(name: str) -> int:
    """The trials one of the paper's orderings (:func:`paper_checks`) needs."""
    return MIN_TRIALS_VARIANCE if "variance" in name else MIN_TRIALS_Z


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def cost_stats(costs: Sequence[float]) -> dict[str, Any]:
    """n, mean, sample variance (ddof = 1), std, median, min, max (None where undefined)."""
    a = np.asarray([c for c in costs if math.isfinite(c)], dtype=float)
    n = int(a.size)
    if n == 0:
        return {k: None for k in ("mean", "variance", "std", "median", "min", "max")} | {"n": 0}
    var = float(np.var(a, ddof=1)) if n > 1 else math.nan
    return {
        "n": n,
        "mean": float(a.mean()),
        "variance": _finite(var),
        "std": _finite(math.sqrt(var)) if n > 1 else None,
        "median": float(np.median(a)),
        "min": float(a.min()),
        "max": float(a.max()),
    }


def group_stats(rows: Sequence[Row]) -> dict[str, Any]:
    """Statistics of one (mode, sweep value) over its trials. Diverged trials are in."""
    st = cost_stats([r.cost for r in rows])
    kept = [r.cost for r in rows if not r.diverged]
    nd = cost_stats(kept)
    st.update(
        trials=len(rows),
        diverged=sum(r.diverged for r in rows),
        capped=sum(r.capped for r in rows),
        faults=sum(1 for r in rows if r.fault and not r.error),
        errors=sum(r.error for r in rows),
        mean_not_diverged=nd["mean"],
        variance_not_diverged=nd["variance"],
        max_torque_median=float(np.median([r.max_torque for r in rows])) if rows else None,
        max_torque_max=float(max(r.max_torque for r in rows)) if rows else None,
        wall_time_median=float(np.median([r.wall_time for r in rows])) if rows else None,
        cpu_time_median=float(np.median([r.cpu_time for r in rows])) if rows else None,
    )
    return st


def paired(a: Sequence[Row], b: Sequence[Row]) -> dict[str, Any] | None:
    """Paired comparison on common trials: cost(a) − cost(b), its standard error, wins of b."""
    cb = {r.trial: r.cost for r in b}
    d = np.asarray(
        [r.cost - cb[r.trial] for r in a if r.trial in cb and math.isfinite(r.cost - cb[r.trial])]
    )
    if d.size == 0:
        return None
    enough = d.size >= MIN_TRIALS_Z  # below it: no se, no z (never a verdict)
    se = float(d.std(ddof=1) / math.sqrt(d.size)) if enough else None
    return {
        "n": int(d.size),
        "mean_diff": float(d.mean()),
        "se": se,
        "z": float(d.mean() / se) if se else None,
        "min_trials": MIN_TRIALS_Z,
        "other_lower_in": int((d > 0).sum()),
        "ties": int((d == 0).sum()),
    }


Groups = dict[tuple[str, float | None], list[Row]]


def _groups(campaign: Campaign, rows: Sequence[Mapping[str, str]]) -> Groups:
    """The rows of the campaign's trials (not those beyond ``trials``) by (mode, value)."""
    parsed = [Row.parse(r) for r in rows if int(r["trial"]) < campaign.trials]
    by: Groups = {}
    for r in parsed:
        by.setdefault((r.mode, r.sweep_value), []).append(r)
    return by


def _modes_block(by: Groups, value: float | None, modes: Sequence[str]) -> dict[str, Any]:
    """Every mode's statistics at one sweep value, each paired with dual."""
    block: dict[str, Any] = {}
    dual_rows = by.get(("dual", value), [])
    for m in modes:
        g = by.get((m, value), [])
        st = group_stats(g)
        if m != "dual" and dual_rows:
            st["paired_vs_dual"] = paired(g, dual_rows)
        block[m] = st
    return block


def _q3_values(by: Groups, sw: Sweep) -> list[dict[str, Any]]:
    """The dual mode's statistics per q3_scale, paired with the HCE and cautious ends."""
    values = []
    for v in sw.values:
        g = by.get(("dual", v), [])
        st = group_stats(g)
        for ref in (-1.0, 0.0):
            if ref in sw.values and ref != v:
                st[f"paired_vs_q3_scale={ref:g}"] = paired(g, by.get(("dual", ref), []))
        values.append({"value": v, "dual": st})
    return values


def _definitions() -> dict[str, Any]:
    """What summary.json's numbers are, and the paper's Table I beside them."""
    return {
        "cost": "accumulated Euclidean norm of the pose error p_r,k - p_k (true pose, heading "
        "wrapped) over every step k of the run (hil.trial)",
        "variance": "sample variance of the cost over trials (ddof = 1)",
        "capping": f"a diverged trial (pose-error norm > {DIVERGENCE_NORM:g} or non-finite) is "
        f"kept and counted; from its divergence step it accrues {DIVERGENCE_NORM:g} per "
        "remaining step (capped). 'capped' counts them; '*_not_diverged' excludes them.",
        "paired_vs_dual": "per trial cost(mode) - cost(dual) on the same robot, noise and w0: "
        "mean, standard error, z = mean/se, and in how many trials dual was lower",
        "paper_table_i": {m: {"mean": v[0], "variance": v[1]} for m, v in PAPER_TABLE_I.items()},
        "min_trials": {
            "variance": MIN_TRIALS_SPREAD,
            "paired z and orderings of means": MIN_TRIALS_Z,
            "orderings of variances": MIN_TRIALS_VARIANCE,
            "below": "the statistic is null (n/a) and no ordering is judged",
        },
    }


def summarise(campaign: Campaign, rows: Sequence[Mapping[str, str]]) -> dict[str, Any]:
    """summary.json's content from the results rows of ``campaign``."""
    by = _groups(campaign, rows)
    out: dict[str, Any] = {"campaign": campaign.to_json(), **_definitions()}
    sw = campaign.sweep
    if sw is None:
        out["modes"] = _modes_block(by, None, campaign.modes)
        out["checks"] = paper_checks(out["modes"])
    elif sw.is_q3:
        out["sweep"] = {"param": sw.param, "values": _q3_values(by, sw)}
    else:
        out["sweep"] = {
            "param": sw.param,
            "values": [
                {
                    "value": v,
                    "modes": (mb := _modes_block(by, v, campaign.modes)),
                    "checks": paper_checks(mb),
                }
                for v in sw.values
            ],
        }
    return out


def paper_checks(modes: Mapping[str, Mapping[str, Any]]) -> dict[str, bool | None]:
    """The orderings Table I shows, on our numbers (None where a mode is missing or
    has fewer trials than the ordering needs, :func:`check_minimum`)."""

    def mean(m: str) -> float | None:
        ok = m in modes and modes[m].get("n", modes[m].get("trials", 0)) >= MIN_TRIALS_Z
        return modes[m]["mean"] if ok else None

    def var(m: str) -> float | None:
        ok = m in modes and modes[m].get("n", modes[m].get("trials", 0)) >= MIN_TRIALS_VARIANCE
        return modes[m]["variance"] if ok else None

    def lt(a: float | None, b: float | None) -> bool | None:
        return None if a is None or b is None else bool(a < b)

    d = mean("dual")
    vd = var("dual")
    others = [var(m) for m in modes if m != "dual"]
    return {
        "mean dual < cautious": lt(d, mean("cautious")),
        "mean dual < tna": lt(d, mean("tna")),
        "mean dual < hce": lt(d, mean("hce")),
        "variance of dual lowest": None
        if vd is None or any(v is None for v in others) or not others
        else bool(all(vd < v for v in others if v is not None)),
        "variance hce >= 10 x dual": None
        if vd is None or var("hce") is None
        else bool(var("hce") >= 10.0 * vd),  # type: ignore[operator]
    }
