"""``table1.txt``: Table I in the paper's layout beside the paper's figures, the Q3
sweep's table, a field sweep's table per value; the text printed at the end of a run."""

from __future__ import annotations

import math
import textwrap
from collections.abc import Iterable, Mapping
from typing import Any

from hil.montecarlo.campaign import DEFAULT_MODES, Campaign
from hil.montecarlo.protocol import caveat
from hil.montecarlo.stats import (
    MIN_TRIALS_SPREAD,
    MIN_TRIALS_Z,
    PAPER_TABLE_I,
    check_minimum,
    not_enough,
)
from hil.trial import DIVERGENCE_NORM

W0 = 22  #: width of the row labels


def _num(x: float | None, width: int = 11) -> str:
    if x is None or not math.isfinite(x):
        return "—".rjust(width)
    ax = abs(x)
    s = f"{x:.3g}" if ax != 0 and (ax >= 1e5 or ax < 1e-2) else f"{x:.4g}"
    if "e" in s:
        s = f"{x:.2e}"
    return s.rjust(width)


def _row(label: str, vals: Iterable[float | None]) -> str:
    return label.ljust(W0) + "".join(_num(v) for v in vals)


def _paired_rows(modes: Mapping[str, Mapping[str, Any]], cols: list[str]) -> list[str]:
    """Each mode's paired difference with dual, its z (n/a below the trials a z
    needs), and in how many trials dual won."""
    diffs, zs = [], []
    for m in cols:
        p = modes[m].get("paired_vs_dual")
        diffs.append((f"{p['mean_diff']:+.3g}" if p else "—").rjust(11))
        zs.append((f"{p['z']:+.1f}" if p and p["z"] is not None else "—").rjust(11))
    ns = [p["n"] for m in cols if (p := modes[m].get("paired_vs_dual"))]
    short = not_enough(max(ns, default=0), MIN_TRIALS_Z)
    return [
        "Paired - dual".ljust(W0) + "".join(diffs),
        "  z (paired)".ljust(W0) + (" " + short if short else "".join(zs)),
        "Dual lower in".ljust(W0)
        + "".join(
            (
                f"{p['other_lower_in']}/{p['n']}" if (p := modes[m].get("paired_vs_dual")) else "—"
            ).rjust(11)
            for m in cols
        ),
    ]


def _means_and_variances(modes: Mapping[str, Mapping[str, Any]], cols: list[str]) -> list[str]:
    """Mean cost and variance, ours and the paper's, and the means relative to dual."""
    dual = modes.get("dual", {}).get("mean")
    pd = PAPER_TABLE_I["dual"][0]
    lines = [
        _row("Mean cost     ours", (modes[m]["mean"] for m in cols)),
        _row("              paper", (PAPER_TABLE_I.get(m, (None,))[0] for m in cols)),
        _variance_row(modes, cols),
        _row("              paper", (PAPER_TABLE_I.get(m, (0, None))[1] for m in cols)),
    ]
    if dual:
        lines.append(
            _row(
                "Mean / dual   ours",
                (modes[m]["mean"] / dual if modes[m]["mean"] else None for m in cols),
            )
        )
        lines.append(
            _row(
                "              paper",
                (PAPER_TABLE_I[m][0] / pd if m in PAPER_TABLE_I else None for m in cols),
            )
        )
    return lines


def _variance_row(modes: Mapping[str, Mapping[str, Any]], cols: list[str]) -> str:
    """Our sample variances, or n/a below the two trials a variance needs."""
    n = max((modes[m].get("n", modes[m]["trials"]) for m in cols), default=0)
    short = not_enough(n, MIN_TRIALS_SPREAD)
    if short:
        return "Variance      ours".ljust(W0) + " " + short
    return _row("Variance      ours", (modes[m]["variance"] for m in cols))


def _verdict(name: str, ok: bool | None, trials: int, yes: str = "yes", no: str = "NO") -> str:
    """An ordering's verdict, or "n/a (needs ≥ N trials)" below its minimum."""
    short = not_enough(trials, check_minimum(name))
    return short or (yes if ok else no if ok is False else "—")


def format_table_i(
    modes: Mapping[str, Mapping[str, Any]], campaign: Campaign, title: str | None = None
) -> str:
    """Table I in the paper's layout (mean cost, variance per mode) beside the paper's."""
    cols = [m for m in DEFAULT_MODES if m in modes] + [m for m in modes if m not in DEFAULT_MODES]
    sc = campaign.scenario
    head = title or (
        f"TABLE I  MONTE CARLO ANALYSIS RESULTS  ({campaign.trials} trials x {sc.seconds:g} s, "
        f"T = {sc.T * 1000:g} ms, scenario '{sc.name}')"
    )
    note = caveat(campaign) if title is None else None
    lines = [head, *(textwrap.wrap(note, 88) if note else []), ""]
    lines.append(" " * W0 + "".join(m.upper().rjust(11) for m in cols))
    lines += _means_and_variances(modes, cols)
    lines.append(
        "Diverged (capped)".ljust(W0)
        + "".join(f"{modes[m]['capped']}/{modes[m]['trials']}".rjust(11) for m in cols)
    )
    if any(modes[m]["faults"] or modes[m]["errors"] for m in cols):
        lines.append(
            "Faults / errors".ljust(W0)
            + "".join(f"{modes[m]['faults']}/{modes[m]['errors']}".rjust(11) for m in cols)
        )
    if modes.get("dual", {}).get("mean") is not None:
        lines += _paired_rows(modes, cols)
    lines += [
        "",
        "Cost: accumulated Euclidean norm of the true pose error over every step (T) of a trial.",
        "Variance: sample variance over trials (ddof = 1). Diverged trials are kept; from the",
        f"divergence step they accrue {DIVERGENCE_NORM:g} per remaining step (cost capped); "
        "the row above counts them.",
    ]
    return "\n".join(lines)


def format_q3_sweep(summary: Mapping[str, Any], campaign: Campaign) -> str:
    sc = campaign.scenario
    lines = [
        f"Q3 SWEEP  dual mode with Q3 = q3_scale·Q1 ({campaign.trials} trials x {sc.seconds:g} s,"
        f" scenario '{sc.name}'; q3_scale -1 = HCE, 0 = cautious, -0.8 = the paper's dual)",
        "",
        "q3_scale".rjust(9)
        + "mean".rjust(11)
        + "variance".rjust(11)
        + "capped".rjust(9)
        + "  vs -1 (z)".rjust(16)
        + "  vs 0 (z)".rjust(16),
    ]
    vals = summary["sweep"]["values"]
    means = [v["dual"]["mean"] for v in vals if v["dual"]["mean"] is not None]
    best = min(means) if means else None
    for v in vals:
        st = v["dual"]

        def pz(key: str, st: Mapping[str, Any] = st) -> str:
            p = st.get(key)
            if not p:
                return "—".rjust(16)
            z = "—" if p["z"] is None else f"{p['z']:+.1f}"
            return f"{p['mean_diff']:+.3g} ({z})".rjust(16)

        lowest = st["mean"] is not None and st["mean"] == best
        mark = " <- lowest mean" if lowest and st.get("n", 0) >= MIN_TRIALS_Z else ""
        lines.append(
            f"{v['value']:9.3g}"
            + _num(st["mean"])
            + _num(st["variance"])
            + f"{st['capped']}/{st['trials']}".rjust(9)
            + pz("paired_vs_q3_scale=-1")
            + pz("paired_vs_q3_scale=0")
            + mark
        )
    short = not_enough(campaign.trials, MIN_TRIALS_Z)
    lines += [
        "",
        *([f"vs -1 / vs 0 (z): {short}; the paired mean is shown, '—' for its z"] if short else []),
        "vs -1 / vs 0: paired mean of cost(this) - cost(q3_scale = -1 or 0) on the same trials,",
        "with z = mean / standard error; negative = this setting is better. Sample variance",
        "(ddof = 1); diverged trials kept and capped.",
    ]
    return "\n".join(lines)


def format_field_sweep(summary: Mapping[str, Any], campaign: Campaign) -> str:
    sw = summary["sweep"]
    parts = []
    for v in sw["values"]:
        parts.append(
            format_table_i(
                v["modes"],
                campaign,
                title=f"{sw['param']} = {v['value']:g}  ({campaign.trials} trials x "
                f"{campaign.scenario.seconds:g} s)",
            ).split("\n\nCost:")[0]
        )
        checks = v["checks"]
        parts.append(
            "paper's orderings: "
            + ", ".join(
                f"{k}: {_verdict(k, ok, campaign.trials, no='no')}" for k, ok in checks.items()
            )
        )
        parts.append("")
    parts.append(
        "Sample variance (ddof = 1); diverged trials kept, capped at "
        f"{DIVERGENCE_NORM:g} per remaining step."
    )
    return "\n".join(parts)


def format_report(summary: Mapping[str, Any], campaign: Campaign) -> str:
    if campaign.sweep is not None and not campaign.sweep.is_q3:
        note = caveat(campaign)
        assert note is not None  # a sweep is never the paper's protocol
        return "\n".join(textwrap.wrap(note, 88)) + "\n\n" + format_field_sweep(summary, campaign)
    if campaign.sweep is None:
        text = format_table_i(summary["modes"], campaign)
        checks = summary["checks"]
        text += "\n\nThe paper's orderings on our numbers:\n" + "\n".join(
            f"  {k:28s} {_verdict(k, ok, campaign.trials)}" for k, ok in checks.items()
        )
        return text
    if campaign.sweep.is_q3:
        return format_q3_sweep(summary, campaign)
    return format_field_sweep(summary, campaign)
