"""The Monte Carlo figures: the cost per mode, Fig. 2 on the representative trial (run
again, recorded), and a sweep's mean cost per value (drawn by :mod:`hil.plots`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hil.montecarlo.campaign import Campaign
from hil.montecarlo.results import Row


def representative_trial(campaign: Campaign, rows: Sequence[Mapping[str, str]]) -> int | None:
    """The trial whose dual (else first mode's) cost is nearest the median of that mode."""
    if campaign.sweep is not None:
        return None
    mode = "dual" if "dual" in campaign.modes else campaign.modes[0]
    parsed = [Row.parse(r) for r in rows if r["mode"] == mode and int(r["trial"]) < campaign.trials]
    costs = [(r.cost, r.trial) for r in parsed if math.isfinite(r.cost)]
    if not costs:
        return None
    med = float(np.median([c for c, _ in costs]))
    return min(costs, key=lambda ct: (abs(ct[0] - med), ct[1]))[1]


def _fig2(camp: Campaign, out: Path, rep: int) -> None:
    """Fig. 2 on trial ``rep``, every mode run again with its series recorded."""
    from hil.plots import plot_fig2
    from hil.trial import run_trial

    sc = camp.scenario
    series: dict[str, dict[str, np.ndarray]] = {}
    for m in camp.modes:
        res = run_trial(
            m,  # type: ignore[arg-type]
            camp.seed + rep,
            scenario=sc,
            record=True,
            controller_overrides=camp.overrides_for(m, None),
        )
        assert res.series is not None
        series[m] = res.series
    t: np.ndarray = np.arange(sc.steps) * sc.T
    full = [s for s in series.values() if len(s["ref"]) == sc.steps]
    ref = (full or list(series.values()))[0]["ref"]
    plot_fig2(
        t,
        ref[:, :2],
        {m: s["pose"][:, :2] for m, s in series.items()},
        {m: s["err"] for m, s in series.items()},
        out / "fig2.png",
        transient=(0.0, min(10.0, sc.seconds / 3.0)),
        title=f"trial {rep} (seed {camp.seed + rep}): median dual cost; scenario "
        f"'{sc.name}', {sc.seconds:g} s",
    )


def _campaign_plots(
    camp: Campaign, out: Path, rows: list[dict[str, str]], summary: dict[str, Any]
) -> list[str]:
    """cost_per_mode.png and fig2.png (which sets ``representative_trial`` in ``summary``)."""
    from hil.plots import plot_cost_distribution

    parsed = [Row.parse(r) for r in rows if int(r["trial"]) < camp.trials]
    sc = camp.scenario
    costs = {
        m: np.array([r.cost for r in parsed if r.mode == m]) for m in camp.modes
    }  # fmt: skip
    plot_cost_distribution(
        costs,
        out / "cost_per_mode.png",
        title=f"Cost per mode, {camp.trials} trials x {sc.seconds:g} s at "
        f"T = {sc.T * 1000:g} ms ('{sc.name}')",
        paper_means=None,
    )
    made = ["cost_per_mode.png"]
    rep = representative_trial(camp, rows)
    if rep is not None:
        _fig2(camp, out, rep)
        made.append("fig2.png")
        summary["representative_trial"] = rep
    return made


def _sweep_plots(
    camp: Campaign, out: Path, rows: list[dict[str, str]], summary: dict[str, Any]
) -> list[str]:
    """sweep.png (mean cost ± its standard error per value) and cost_per_mode.png."""
    from hil.plots import plot_cost_distribution, plot_sweep

    parsed = [Row.parse(r) for r in rows if int(r["trial"]) < camp.trials]
    sc = camp.scenario
    sw = camp.sweep
    assert sw is not None
    values = np.array(sw.values)
    if sw.is_q3:
        labels = ["dual"]
        groups = {"dual": [v["dual"] for v in summary["sweep"]["values"]]}
    else:
        labels = list(camp.modes)
        groups = {m: [v["modes"][m] for v in summary["sweep"]["values"]] for m in labels}
    means = {m: np.array([g["mean"] if g["mean"] is not None else np.nan for g in groups[m]])
             for m in labels}  # fmt: skip
    sems = {
        m: np.array(
            [(g["std"] / math.sqrt(g["n"])) if g["std"] is not None else np.nan for g in groups[m]]
        )
        for m in labels
    }
    title = f"{camp.trials} trials x {sc.seconds:g} s per point ('{sc.name}')"
    plot_sweep(sw.param, values, means, sems, out / "sweep.png", title=title)
    costs = {}
    for v in sw.values:
        for m in labels:
            key = f"{m}@{v:g}" if not sw.is_q3 else f"{v:g}"
            costs[key] = np.array([r.cost for r in parsed if r.mode == m and r.sweep_value == v])
    plot_cost_distribution(
        costs, out / "cost_per_mode.png", title=f"Cost per {sw.param} value ('{sc.name}')"
    )
    return ["sweep.png", "cost_per_mode.png"]


def make_plots(
    camp: Campaign, out: Path, rows: list[dict[str, str]], summary: dict[str, Any]
) -> list[str]:
    """fig2.png and cost_per_mode.png (sweep.png and cost_per_mode.png for a sweep)."""
    if camp.sweep is None:
        return _campaign_plots(camp, out, rows, summary)
    return _sweep_plots(camp, out, rows, summary)
