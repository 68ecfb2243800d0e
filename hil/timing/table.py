"""Text tables on stdout: ours vs cyclictest (:func:`format_table`) and the jitter report.

Lateness and compute in µs. :func:`format_table` prints a
:func:`hil.timing.compare.compare` report; :func:`format_report` a ``dualcan jitter``
report (:func:`hil.timing.report.build_report`), which starts with that table.
"""

from __future__ import annotations

import math
from typing import Any

from hil.timing.report import METRICS
from hil.timing.summary import PERCENTILES


def _fmt(v: float | None) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    a = abs(v)
    if a == 0:
        return "0"
    if a < 1:
        return f"{v:.3f}"
    if a < 100:
        return f"{v:.2f}"
    return f"{v:.0f}"


def _fmt_ratio(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.3g}"


def format_table(report: dict[str, Any]) -> str:
    """A readable text table of a :func:`compare` report (lateness and compute in µs)."""
    T = report["period_ns"]
    meta = report.get("meta", {})
    lines = []
    head = f"period {T / 1e6:g} ms"
    if "seconds" in meta:
        head += f", {meta['seconds']:g} s"
    if "spin_margin_ns" in meta:
        head += f", spin margin {meta['spin_margin_ns'] / 1e3:g} us"
    if "gc_policy" in meta:
        head += f", gc {meta['gc_policy']}"
    if "sched" in meta:
        head += f", ours {meta['sched']}"
    lines.append(head)
    cols = ("count", *PERCENTILES, "max", "mean")
    lines.append(f"{'[us]':<22}" + "".join(f"{c:>10}" for c in cols))

    def row(name: str, s: dict[str, float] | None) -> None:
        if s is None:
            lines.append(f"{name:<22}" + f"{'(no cyclictest)':>10}")
            return
        cells = [str(int(s["count"]))] + [_fmt(s[c]) for c in cols[1:]]
        lines.append(f"{name:<22}" + "".join(f"{c:>10}" for c in cells))

    row("lateness ours", report["ours"])
    row("lateness cyclictest", report["cyclictest"])
    if report["cyclictest"] is not None:
        ratio = report["ratio"]
        cells = [""] + [_fmt_ratio(ratio.get(c)) for c in (*PERCENTILES, "max")] + [""]
        lines.append(f"{'ratio ours/cyclictest':<22}" + "".join(f"{c:>10}" for c in cells))
    if report.get("compute") is not None:
        row("compute ours", report["compute"])
    late, missed = report["late_wakeups"], report["missed_deadlines"]

    def val(x: Any) -> str:
        return "-" if x is None else str(x)

    lines.append(f"{'':<34}{'ours':>10}{'cyclictest':>12}")
    lines.append(
        f"{'wake-ups >= 1 period late':<34}{val(late['ours']):>10}{val(late['cyclictest']):>12}"
    )
    lines.append(
        f"{'missed deadlines (equiv.)':<34}{val(missed['ours']):>10}{val(missed['cyclictest']):>12}"
    )
    acc = report["acceptance"]
    if acc["like_for_like"] is not None:
        lines.append(
            f"acceptance: like-for-like: misses {missed['ours']} <= cyclictest missed-deadline "
            f"equivalent {missed['cyclictest']} + 1: {'PASS' if acc['like_for_like'] else 'FAIL'}"
        )
    info = report.get("cyclictest_info")
    if info is not None:
        lines.append(f"cyclictest: {info['command']}")
        lines.extend(f"  note: {n}" for n in info["notes"])
    lines.extend(f"note: {n}" for n in meta.get("notes", []))
    return "\n".join(lines)


# -- the jitter report ------------------------------------------------------------------


def _cell(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        a = abs(v)
        if a == 0:
            return "0"
        return f"{v:.3f}" if a < 1 else f"{v:.2f}" if a < 100 else f"{v:.0f}"
    return str(v)


def _ratio(v: float | None) -> str:
    return "-" if v is None else f"{v:.3g}"


def format_report(report: dict[str, Any]) -> str:
    """The stdout table: timing vs cyclictest, per-cycle metrics, counts, acceptance."""
    opts = report["options"]
    lines = [
        f"dualcan jitter: realtime dry run, T = {opts['period'] * 1e3:g} ms, "
        f"{opts['seconds']:g} s, mode {opts['mode']}, bus {report['run']['bus']}"
    ]
    if report.get("error"):
        lines.append(f"ERROR: {report['error']}")
        lines.extend(f"note: {n}" for n in report.get("notes") or [])
        return "\n".join(lines)
    lines.append(_loop_line(report["realtime"]))
    lines.append("")
    lines.append(format_table(report["_compare"]))
    lines.append("")
    lines += _per_cycle(report)
    lines.append("")
    lines += _counts(report)
    from hil.bitrate import load_line

    lines.append(load_line(report.get("bus_load")))
    lines += _acceptance(report)
    ct = report["cyclictest"]
    if not ct["present"]:
        lines.append(f"cyclictest: {ct['message']}")
    lines.extend(f"note: {n}" for n in report.get("notes") or [])
    return "\n".join(lines)


def _loop_line(rt: dict[str, Any]) -> str:
    """The loop's spin margin, GC policy and scheduling as applied."""
    applied = rt["applied"]
    return (
        f"loop: spin margin {rt['spin_margin_ns'] / 1e3:g} us, gc {rt['gc_policy']}, "
        + (
            "SCHED_OTHER (no realtime option requested)"
            if applied is None
            else f"{applied['policy']} {applied['priority']}, CPUs {applied['affinity']}"
        )
        + "".join(f"; NOT APPLIED: {e}" for e in rt["errors"])
        + _twin_part(rt.get("twin"))
    )


def _twin_part(twin: dict[str, Any] | None) -> str:
    """The twin's scheduling, when it was asked for (``[emulator] sched_fifo_priority``)."""
    if not twin or twin.get("requested_priority") is None:
        return ""
    if twin.get("error"):
        return f"; twin: NOT SCHED_FIFO {twin['requested_priority']}: {twin['error']}"
    return f"; twin: {twin['policy']} {twin['priority']}"


def _per_cycle(report: dict[str, Any]) -> list[str]:
    """The per-cycle metrics table and the late samples."""
    lines = []
    cols = ("count", *PERCENTILES, "max", "mean")
    lines.append(f"{'per cycle [us]':<32}" + "".join(f"{c:>10}" for c in cols))
    for name, label in METRICS.items():
        s = report["metrics"][name]
        cells = [str(int(s["count"]))] + [_cell(s[c]) for c in cols[1:]]
        lines.append(f"{label:<32}" + "".join(f"{c:>10}" for c in cells))
    ls = report["late_samples"]
    lines.append(
        f"late samples (not within {ls['sample_timeout_s'] * 1e3:g} ms of the deadline): "
        f"{ls['count']} of {ls['of']} cycles"
    )
    sm = report.get("sampling")
    if sm is not None and sm["instants"]:
        lines.append(
            f"regular samples: {sm['regular']} of {sm['instants']} instants "
            f"({100 * sm['regular_share']:.1f} %: the law ran on a fresh sample T after the "
            f"last and the estimator learnt); coasted {sm['coasted']}"
        )
    ph = (report.get("phase") or {}).get("deadlines")
    if ph is not None:
        lines.append(f"deadline phase: {ph['why']}" + ("" if ph["locked"] else "; a free grid"))
    return lines


def _counts(report: dict[str, Any]) -> list[str]:
    """Accounting (and any failed check), drift, the injected stall."""
    lines = []
    a = report["accounting"]
    lines.append(
        f"accounting: deadlines {a['deadlines_elapsed']} = cycles {a['cycles']} + skipped "
        f"{a['skipped']} (planned {a['deadlines_planned']}); misses {a['misses']} = "
        f"{a['missed_cycles']} overrun + {a['skipped']} skipped; stalls {a['stalls']}; "
        f"longest run {a['longest_miss_run']}; checks {'OK' if a['ok'] else 'FAILED'}"
    )
    for name, ok in a["checks"].items():
        if not ok:
            lines.append(f"  check FAILED: {name}")
    d = report["drift"]
    drift = (
        f"drift: deadlines on t0 + k*T: {'yes' if d['on_grid'] else 'NO'} "
        f"(max error {d['grid_error_max_ns']} ns)"
    )
    if "lateness_drift_ns_per_s" in d:
        drift += (
            f"; lateness p50 first/last tenth {d['lateness_p50_first_tenth_us']:.3f}/"
            f"{d['lateness_p50_last_tenth_us']:.3f} us over {d['span_s']:.1f} s "
            f"({d['lateness_drift_ns_per_s']:+.2f} ns/s = period error "
            f"{d['period_error_ppm']:+.5f} ppm)"
        )
    lines.append(drift)
    inj = report.get("injected_stall")
    if inj:
        if inj.get("recorded"):
            lines.append(
                f"injected stall: cycle {inj['cycle']} (k {inj['k']}): core "
                f"{inj['core_compute_us']:.0f} us, work {inj['cycle_work_us']:.0f} us, "
                f"missed {inj['missed']}, skipped after {inj['skipped_after']}"
            )
        else:
            lines.append(f"injected stall at cycle {inj['cycle']}: not reached")
    return lines


def _acceptance(report: dict[str, Any]) -> list[str]:
    """Misses by cause, then every acceptance rule with its verdict."""
    lines = []
    acc = report["acceptance"]
    dec = report["comparison"]["decomposition"]
    ct_eq = dec["cyclictest_equivalent"]
    lines.append(
        f"misses by cause: {dec['skipped']} skipped (starts >= T late; cyclictest's "
        f"equivalent {'-' if ct_eq is None else ct_eq})"
        f" + {dec['overrun_cycles']} overrun cycles (work past the next deadline; "
        f"{dec['overrun_with_late_sample']} of them with late RTR replies)"
    )
    lines.append("")
    lines.append("acceptance:")
    for key in ("like_for_like", "events", "work_adjusted"):
        r = acc[key]
        verdict = {True: "PASS", False: "FAIL", None: "n/a"}[r["holds"]]
        pref = "  (preferred)" if key == acc["preferred"] else ""
        lines.append(f"  {key:<14} {r['rule']}: {r['ours']} <= {r['bound']}: {verdict}{pref}")
    r = acc.get("regular_samples")
    if r is not None:
        share = "-" if r["ours"] is None else f"{100 * r['ours']:.1f} %"
        verdict = {True: "PASS", False: "FAIL", None: "n/a"}[r["holds"]]
        lines.append(f"  {'regular':<14} {r['rule']}: {share}: {verdict}")
    lines.append(
        f"  no drift: {'PASS' if acc['no_drift'] else 'FAIL'}; accounting: "
        f"{'PASS' if acc['accounting_ok'] else 'FAIL'}; p99 ratio {_ratio(acc['p99_ratio'])} "
        f"(target <= 2: {({True: 'PASS', False: 'FAIL', None: 'n/a'})[acc['p99_ratio_holds']]})"
        f", p50 ratio {_ratio(acc['p50_ratio'])}"
    )
    return lines
