"""Ours vs cyclictest over the same window, and the acceptance rules.

- :func:`compare`: our wake-up lateness against cyclictest's at each percentile,
  wake-ups later than one period, missed deadlines (cyclictest's as the equivalent
  our skip policy would count) and the like-for-like rule; :func:`to_json`.
- Miss events and the work-adjusted model of cyclictest's samples, and the rules
  a ``dualcan jitter`` run is judged by (:func:`acceptance`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from hil.timing.cyclictest import CyclictestResult
from hil.timing.summary import COMPARED, summarize_ns

PREFERRED_RULE = "like_for_like"
WHY_PREFERRED = (
    "it compares the same unit: deadlines lost by our loop against the deadlines the "
    "machine took from a loop with no work (cyclictest's wake-ups L >= T late counted as "
    "floor(L/T)+1, what our skip policy counts for the same wake-up). The retired rule "
    "misses <= cyclictest's late wake-ups + 1 compared our lost deadlines with late events; "
    "one stall of n periods is one event for cyclictest and n missed deadlines for us, so "
    "it failed by construction on a machine whose stalls are longer than 2T."
)


def late_wakeups(lateness_ns: npt.ArrayLike, period_ns: int) -> int:
    """Wake-ups at least one period late (the next deadline had already passed)."""
    return int((np.asarray(lateness_ns, np.int64) >= period_ns).sum())


def missed_deadlines_equiv(lateness_ns: npt.ArrayLike, period_ns: int) -> int:
    """Deadlines passed by late wake-ups: ``floor(L/T) + 1`` for each ``L >= T``.

    This is what :class:`~firmware.scheduler.FixedRateLoop` counts as skipped for
    a start ``L`` late, applied to a loop with no work (cyclictest).
    """
    v = np.asarray(lateness_ns, np.int64)
    late = v[v >= period_ns]
    return int((late // period_ns + 1).sum())


def compare(
    ours_ns: npt.ArrayLike,
    cyclictest: CyclictestResult | None,
    *,
    period_ns: int | None = None,
    ours_misses: int | None = None,
    ours_compute_ns: npt.ArrayLike | None = None,
    meta: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Ours vs cyclictest in the same run. ``ours_ns``: our wake-up lateness (ns).

    Pass :meth:`CycleRecords.wake_lateness_ns` (it includes stalled starts, as
    cyclictest does) and ``ours_misses = LoopStats.misses``. Returns a dict:
    ``period_ns``; ``ours``/``cyclictest``/``compute``: :func:`summarize_ns` (µs);
    ``ratio``: ours/cyclictest per percentile and max (None where cyclictest's is 0
    or absent); ``late_wakeups`` (lateness >= T) and ``missed_deadlines`` for both
    (cyclictest's via :func:`missed_deadlines_equiv`); ``acceptance``: the
    like-for-like rule ``ours misses <= cyclictest missed-deadline equivalent + 1``;
    ``samples``: the arrays (for :func:`hil.timing.plot.plot_jitter`; dropped by
    :func:`to_json`); ``meta``.
    """
    ours = np.asarray(ours_ns, np.int64).ravel()
    if period_ns is None:
        if cyclictest is None:
            raise ValueError("period_ns is required without a cyclictest result")
        period_ns = cyclictest.period_ns
    T = int(period_ns)
    ct = cyclictest.lateness_ns if cyclictest is not None else None
    s_ours = summarize_ns(ours)
    s_ct = summarize_ns(ct) if ct is not None else None
    missed = {
        "ours": ours_misses,
        "cyclictest": None if ct is None else missed_deadlines_equiv(ct, T),
    }
    acceptance: dict[str, bool | None] = {"like_for_like": None}
    if ours_misses is not None and ct is not None:
        acceptance["like_for_like"] = ours_misses <= int(missed["cyclictest"] or 0) + 1
    compute = None if ours_compute_ns is None else np.asarray(ours_compute_ns, np.int64)
    return {
        "period_ns": T,
        "ours": s_ours,
        "cyclictest": s_ct,
        "compute": None if compute is None else summarize_ns(compute),
        "ratio": _ratios(s_ours, s_ct),
        "late_wakeups": {
            "ours": late_wakeups(ours, T),
            "cyclictest": None if ct is None else late_wakeups(ct, T),
        },
        "missed_deadlines": missed,
        "acceptance": acceptance,
        "cyclictest_info": _cyclictest_info(cyclictest),
        "meta": dict(meta or {}),
        "samples": {"ours_lateness_ns": ours, "cyclictest_lateness_ns": ct, "compute_ns": compute},
    }


def _ratios(s_ours: dict[str, float], s_ct: dict[str, float] | None) -> dict[str, float | None]:
    """Ours / cyclictest's at each compared percentile (None where theirs is 0 or absent)."""
    ratio: dict[str, float | None] = {}
    for key in COMPARED:
        den = s_ct[key] if s_ct is not None else math.nan
        ratio[key] = s_ours[key] / den if s_ct is not None and den > 0 else None
    return ratio


def _cyclictest_info(cyclictest: CyclictestResult | None) -> dict[str, Any] | None:
    if cyclictest is None:
        return None
    return {
        "command": " ".join(cyclictest.command),
        "priority": cyclictest.priority,
        "cycles": cyclictest.cycles,
        "samples": cyclictest.samples,
        "notes": list(cyclictest.notes),
    }


def to_json(report: dict[str, Any]) -> dict[str, Any]:
    """The report without the sample arrays (JSON-serialisable; NaN becomes null)."""

    def clean(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if isinstance(x, (set, frozenset)):
            return sorted(clean(v) for v in x)
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, np.generic):
            return x.item()
        return x

    out: dict[str, Any] = clean({k: v for k, v in report.items() if k != "samples"})
    return out


def miss_runs_cyclictest(lateness_ns: npt.ArrayLike, period_ns: int) -> int:
    """Runs of missed deadlines of cyclictest: late samples not preceded by a late one."""
    late = np.asarray(lateness_ns, np.int64) >= period_ns
    if not late.size:
        return 0
    return int(late[0] + ((late[1:]) & ~late[:-1]).sum())


def work_adjusted_misses(lateness_ns: npt.ArrayLike, period_ns: int, work_ns: int) -> int:
    """Deadlines a loop whose cycles take ``work_ns`` would lose to these wake-ups.

    Our skip policy applied to cyclictest's samples with a constant work ``W``: a
    wake-up ``L >= T`` late skips ``floor(L/T) + 1`` deadlines (the loop then resumes
    on time); one ``L < T`` late finishes at ``L + W`` and loses ``floor((L + W)/T)``.
    A model: it charges the machine's wake-up lateness for our typical work, not the
    stalls that hit while the work runs (cyclictest cannot see those).
    """
    L = np.maximum(np.asarray(lateness_ns, np.int64), 0)
    T, W = int(period_ns), max(0, int(work_ns))
    lost = np.where(L >= T, L // T + 1, (L + W) // T)
    return int(lost.sum())


#: The share of instants on which the law must run on a regular sample: a loop that
#: meets its deadlines but coasts or stops learning on more than 1 % of them does not
#: control the robot as the paper's model (5) assumes (docs/timing.md, "Acceptance").
REGULAR_SHARE_MIN = 0.99


def regular_samples_rule(sampling: dict[str, Any] | None) -> dict[str, Any]:
    """``{rule, ours, bound, holds}`` on the share of regular instants (None: the
    controller reported no instants, e.g. it faulted before its loop)."""
    share = None if sampling is None else sampling.get("regular_share")
    return {
        "rule": "share of instants on which the law ran on a regular sample >= 99 %",
        "ours": share,
        "bound": REGULAR_SHARE_MIN,
        "holds": None if share is None else share >= REGULAR_SHARE_MIN,
    }


def _rule(text: str, value: int | None, bound: int | None) -> dict[str, Any]:
    holds = None if value is None or bound is None else value <= bound
    return {"rule": text, "ours": value, "bound": bound, "holds": holds}


def acceptance(
    report: dict[str, Any],
    cmp: dict[str, Any],
    ct_runs: int | None,
    ct_work: int | None,
    la: dict[str, Any],
) -> dict[str, Any]:
    """The rules a ``dualcan jitter`` run is judged by, each ``{rule, ours, bound, holds}``.

    Like-for-like in deadlines (the preferred one) and in events, the work-adjusted
    model; then no drift, the accounting and the p99 ratio. ``report`` holds the
    run's ``drift`` and ``accounting``, ``cmp`` is :func:`compare`'s, ``la``
    :func:`hil.timing.loop.analyse_loop`'s.
    """
    ours = cmp["missed_deadlines"]["ours"]
    miss_ct = cmp["missed_deadlines"]["cyclictest"]
    ratio = cmp["ratio"]
    p99 = ratio.get("p99")
    return {
        "like_for_like": _rule(
            "our misses <= cyclictest missed-deadline equivalent (sum floor(L/T)+1) + 1",
            ours,
            None if miss_ct is None else miss_ct + 1,
        ),
        "events": _rule(
            "our runs of consecutive missed deadlines <= cyclictest's + 1",
            la["miss_runs"],
            None if ct_runs is None else ct_runs + 1,
        ),
        "work_adjusted": _rule(
            "our misses <= what cyclictest's wake-ups would cost a loop doing our median "
            "cycle work, + 1",
            ours,
            None if ct_work is None else ct_work + 1,
        ),
        "regular_samples": regular_samples_rule(report.get("sampling")),
        "preferred": PREFERRED_RULE,
        "why": WHY_PREFERRED,
        "no_drift": bool(report["drift"]["on_grid"] and not report["drift"]["accumulates"]),
        "accounting_ok": bool(report["accounting"]["ok"]),
        "p99_ratio": p99,
        "p50_ratio": ratio.get("p50"),
        "p99_ratio_target": 2.0,
        "p99_ratio_holds": None if p99 is None else p99 <= 2.0,
    }


def failed_rules(acc: dict[str, Any]) -> list[str]:
    """The acceptance rules a run failed, each named with its numbers (empty: none
    failed; a rule without a verdict, e.g. without cyclictest, fails nothing). A
    ``dualcan jitter`` whose acceptance failed exits 1 naming them."""
    out = []
    for key in ("like_for_like", "events", "work_adjusted"):
        r = acc.get(key) or {}
        if r.get("holds") is False:
            out.append(f"{key}: {r['ours']}, the rule allows {r['bound']} ({r['rule']})")
    r = acc.get("regular_samples") or {}
    if r.get("holds") is False:
        out.append(f"regular_samples: {100 * r['ours']:.1f} % of the instants, the rule asks "
                   f">= {100 * r['bound']:.0f} % ({r['rule']})")  # fmt: skip
    if acc.get("no_drift") is False:
        out.append("no_drift (the deadlines left the grid or drift accumulates)")
    if acc.get("accounting_ok") is False:
        out.append("accounting (deadlines != cycles run + skipped)")
    if acc.get("p99_ratio_holds") is False:
        out.append(f"p99_ratio (ours/cyclictest {acc['p99_ratio']:.2f} > target 2)")
    return out
