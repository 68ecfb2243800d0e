"""The ``dualcan jitter`` report (``jitter.json``) of one run, from its records.

:func:`build_report` reads the dry run's ``summary.json`` figures and records
(``timing.npz``, ``emulator_timing.npz``) and cyclictest's samples, and puts together
what :mod:`hil.timing.loop`, :mod:`hil.timing.e2e` and :mod:`hil.timing.compare`
compute and decide. Keys are documented in docs/timing.md. Definitions (all per
executed cycle unless noted):

- **lateness**: wake-up lateness ``wake − deadline`` of every start attempt, the
  stalled ones included (:meth:`firmware.looprecords.CycleRecords.wake_lateness_ns`):
  what cyclictest samples. ``lateness_cycles``: executed cycles only (``< T``).
- **core_compute**: the pure controller step (``Controller.step``), in the node.
- **cycle_work**: the loop's ``compute_ns``, wake to end of cycle: drain, RTR
  sample, checks, core, torque send, telemetry.
- **send**: handing both torque frames to the bus.
- **feedback_age**: at use, wall time minus the bus timestamp of the older of the
  two estimates the core step used.
- **sample_rtt**: RTR requests sent → replies of both axes received (cycles whose
  replies missed ``sample_timeout`` are counted in ``late_samples``, not here).
- **e2e** (strict): from just before the cycle's torque pair is sent to the bus
  arrival (bus timestamp) of the first estimates of *both* axes that the emulator
  computed with that torque applied: the emulator records, for every estimate it
  sends, how many torque commands of that axis its state has integrated (at least
  one integration step h with the command in force); estimates are matched to the
  firmware's receive records by side and payload. ``e2e_read``: the same to when
  the firmware read them (it reads the bus only at its deadlines: this is the
  latency the control law sees). ``e2e_first_after_send``: the node's own
  ``rec_e2e_ns``, the first estimate (either axis) whose bus timestamp is after the
  send, whether or not it reflects the torque (a lower bound, kept for comparison).

Counts: ``cycles + skipped == deadlines_elapsed`` (every grid deadline was run or
skipped), ``misses = missed_cycles + skipped``; drift: every deadline is on
``t0 + k·T``. Comparison with cyclictest over the same window (its samples are
placed on our clock and trimmed to our loop's deadlines,
:func:`hil.timing.timeline.trim_cyclictest`):
ratios per percentile and the acceptance rules (like-for-like in deadlines, the
preferred one, and in events; the work-adjusted model).
"""

from __future__ import annotations

import os
import platform
import re
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from hil.timing.compare import acceptance, compare, miss_runs_cyclictest, work_adjusted_misses
from hil.timing.compare import to_json as compare_to_json
from hil.timing.cyclictest import CYCLICTEST_MISSING, CyclictestResult
from hil.timing.e2e import strict_e2e
from hil.timing.loop import analyse_loop, injected_stall
from hil.timing.options import JitterOptions
from hil.timing.summary import summarize_ns
from hil.timing.timeline import trim_cyclictest

SCHEMA = "dualcan.jitter/1"

#: The metrics of ``jitter.json["metrics"]``, in table order, with their labels.
METRICS: dict[str, str] = {
    "lateness": "wake-up lateness (all starts)",
    "lateness_cycles": "lateness, executed cycles",
    "core_compute": "core step compute",
    "cycle_work": "cycle work (wake -> done)",
    "send": "bus send (torque pair)",
    "feedback_age": "feedback age at use",
    "sample_rtt": "sample wait (RTR or listen)",
    "e2e": "e2e torque -> reflecting est.",
    "e2e_read": "e2e ... read by firmware",
    "e2e_first_after_send": "e2e first est. after send",
}

#: Top-level keys of ``jitter.json`` (documented in docs/timing.md).
REPORT_KEYS = (
    "schema",
    "created",
    "command",
    "host",
    "options",
    "run",
    "bus_load",
    "realtime",
    "loop",
    "accounting",
    "drift",
    "metrics",
    "late_samples",
    "sampling",
    "phase",
    "e2e_matching",
    "injected_stall",
    "cyclictest",
    "comparison",
    "acceptance",
    "notes",
    "files",
)


def load_npz(path: Path) -> dict[str, np.ndarray] | None:
    """The arrays of an ``.npz`` file, or None when it is absent or unreadable."""
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError):
        return None


def to_json(report: dict[str, Any]) -> dict[str, Any]:
    """The report without its in-memory parts (keys starting with ``_``)."""
    return compare_to_json({k: v for k, v in report.items() if not k.startswith("_")})


def build_report(
    opts: JitterOptions,
    out: Path,
    summary: dict[str, Any],
    ct: CyclictestResult | None,
    ct_status: str,
    *,
    notes: list[str] | None = None,
    argv: list[str] | None = None,
    host_extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The report of one run from the dry run's summary and records (see docs/timing.md).

    The loop analysis and the per-cycle metrics first, then the comparison with
    cyclictest over the loop's window, then the acceptance rules.
    """
    notes = list(notes or [])
    ctl = summary.get("controller") or {}
    loop = ctl.get("loop")
    report = _head(opts, out, summary, ct, argv, host_extra)
    z = load_npz(out / "timing.npz")
    if z is None or loop is None or "loop_k" not in z:
        return _without_records(report, ct, ct_status, notes)
    report["realtime"] = _realtime(opts, loop, notes)
    report["realtime"]["twin"] = (summary.get("emulator") or {}).get("scheduler")
    report["loop"] = {k: v for k, v in loop.items() if k != "realtime"}
    completed = ctl.get("fault") is None and summary.get("interrupted") is None
    la = analyse_loop(z, loop, round(opts.seconds / opts.period) if completed else None)
    report["accounting"] = la["accounting"]
    report["drift"] = la["drift"]
    e2e, e2e_read, report["e2e_matching"] = strict_e2e(
        z, load_npz(out / "emulator_timing.npz"), notes
    )
    series = _series(z, e2e, e2e_read)
    report["metrics"] = {name: summarize_ns(v) for name, v in series.items()}
    report["late_samples"] = {
        "count": int(ctl.get("late_samples", 0)),
        "of": z["core_ns"].size,
        "sample_timeout_s": (ctl.get("config") or {}).get("sample_timeout")
        or min(opts.period / 4, 5e-3),
    }
    report["sampling"] = summary.get("sampling")  #: the run's (hil/launcher/summary.py)
    #: where the grid started and why (firmware/streamphase.py), and the warm-up's lead
    report["phase"] = {"deadlines": ctl.get("phase"), "warm_lead_s": ctl.get("warm_lead_s")}
    report["injected_stall"] = injected_stall(z, ctl.get("inject_stall") or {})
    ct_window = None
    if ct is not None:
        start = int(loop["t0_ns"])
        end = start + int(la["accounting"]["deadlines_elapsed"]) * int(loop["period_ns"])
        ct, ct_window = trim_cyclictest(ct, start, end)
    report["cyclictest"] = _cyclictest_section(ct, ct_status, ct_window)
    if ct_status == "missing":
        notes.append("cyclictest is absent: no comparison, our side only")
    _compare_with_cyclictest(report, opts, loop, z, series, ct, la)
    report["notes"] = notes
    report["_samples"] = {
        **series,
        "cyclictest_lateness": None if ct is None else ct.lateness_ns,
    }
    return report


def _head(
    opts: JitterOptions,
    out: Path,
    summary: dict[str, Any],
    ct: CyclictestResult | None,
    argv: list[str] | None,
    host_extra: dict[str, Any] | None,
) -> dict[str, Any]:
    """What every report has, records or not: schema, host, options, the run, files."""
    ctl = summary.get("controller") or {}
    return {
        "schema": SCHEMA,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": list(argv) if argv is not None else None,
        "host": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
            **(host_extra or {}),
        },
        "options": asdict(opts),
        "run": {
            "ok": summary.get("ok"),
            "out": str(out),
            "wall_time_s": summary.get("wall_time_s"),
            "controller": (summary.get("processes") or {}).get("controller"),
            "emulator": (summary.get("processes") or {}).get("emulator"),
            "fault": ctl.get("fault"),
            "bus": "embedded relay (Unix socket)"
            + (f", a CAN wire at {opts.bitrate // 1000} kbit/s" if opts.bitrate else "")
            if opts.interface in (None, "dualcan") and opts.channel is None
            else "embedded python-can-remote on 127.0.0.1"
            if opts.interface == "remote" and opts.channel is None
            else f"{opts.interface or 'auto'}:{opts.channel or ''}",
        },
        "bus_load": summary.get("bus_load"),  #: the run's (hil/bitrate.py)
        "files": {
            "json": str(out / "jitter.json"),
            "timing": str(out / "timing.npz"),
            "emulator_timing": str(out / "emulator_timing.npz"),
            "summary": str(out / "summary.json"),
            "cyclictest": str(out / "cyclictest.npz") if ct is not None else None,
            "png": None,
        },
    }


def _without_records(
    report: dict[str, Any], ct: CyclictestResult | None, ct_status: str, notes: list[str]
) -> dict[str, Any]:
    """The report of a run whose controller wrote no timing records: an error."""
    report["error"] = "no timing records: the controller did not run its realtime loop"
    for key in REPORT_KEYS:
        report.setdefault(key, None)
    report["cyclictest"] = _cyclictest_section(ct, ct_status, None)
    report["notes"] = [*notes, report["error"]]
    return report


def _realtime(opts: JitterOptions, loop: dict[str, Any], notes: list[str]) -> dict[str, Any]:
    """Realtime options requested and applied (the loop's read-back); notes what was not."""
    rt = loop.get("realtime")
    errors = [] if rt is None else [e for e in (rt["affinity_error"], rt["priority_error"]) if e]
    section = {
        "requested": {"affinity": opts.affinity, "fifo_priority": opts.fifo},
        "report": rt,
        "applied": None
        if rt is None
        else {
            "affinity": _cpu_list(rt.get("applied_affinity")),
            "policy": rt.get("applied_policy"),
            "priority": rt.get("applied_priority"),
        },
        "errors": errors,
        "spin_margin_ns": loop.get("spin_margin_ns"),
        "gc_policy": loop.get("gc_policy"),
    }
    if rt is None:
        notes.append("no realtime option requested: SCHED_OTHER, no affinity change")
    for e in errors:
        notes.append(f"realtime option not applied: {e}")
    return section


def _series(
    z: dict[str, np.ndarray], e2e: np.ndarray | None, e2e_read: np.ndarray | None
) -> dict[str, np.ndarray]:
    """The per-cycle samples (ns) of every metric of :data:`METRICS`."""
    cycles_n = z["core_ns"].size

    def valid(a: np.ndarray | None) -> np.ndarray:
        return np.zeros(0, np.int64) if a is None else a[a >= 0]

    return {
        "lateness": z["wake_lateness_ns"].astype(np.int64),
        "lateness_cycles": z["loop_lateness_ns"].astype(np.int64),
        "core_compute": z["core_ns"].astype(np.int64),
        "cycle_work": z["loop_compute_ns"][:cycles_n].astype(np.int64),
        "send": z["send_ns"].astype(np.int64),
        "feedback_age": z["feedback_age_ns"].astype(np.int64),
        "sample_rtt": valid(z["sample_ns"].astype(np.int64)),
        "e2e": np.zeros(0, np.int64) if e2e is None else e2e,
        "e2e_read": np.zeros(0, np.int64) if e2e_read is None else e2e_read,
        "e2e_first_after_send": valid(z["e2e_ns"].astype(np.int64)),
    }


def _compare_with_cyclictest(
    report: dict[str, Any],
    opts: JitterOptions,
    loop: dict[str, Any],
    z: dict[str, np.ndarray],
    series: dict[str, np.ndarray],
    ct: CyclictestResult | None,
    la: dict[str, Any],
) -> None:
    """``_compare``, ``comparison`` and ``acceptance`` of the report (ct: trimmed)."""
    T = int(loop["period_ns"])
    cmp = compare(
        series["lateness"],
        ct,
        period_ns=T,
        ours_misses=int(loop["misses"]),
        ours_compute_ns=series["cycle_work"],
        meta={"seconds": opts.seconds, "spin_margin_ns": loop.get("spin_margin_ns"),
              "gc_policy": loop.get("gc_policy"), "sched": _sched(loop.get("realtime"))},
    )  # fmt: skip
    report["_compare"] = cmp
    ct_runs = None if ct is None else miss_runs_cyclictest(ct.lateness_ns, T)
    work_med = int(np.median(series["cycle_work"])) if series["cycle_work"].size else 0
    ct_work = None if ct is None else work_adjusted_misses(ct.lateness_ns, T, work_med)
    report["comparison"] = {
        "ratio": cmp["ratio"],
        "late_wakeups": cmp["late_wakeups"],
        "missed_deadlines": cmp["missed_deadlines"],
        "miss_runs": {"ours": la["miss_runs"], "cyclictest": ct_runs},
        # our misses split by cause: deadlines skipped because a start came >= T late
        # (what cyclictest's equivalent counts for a loop without work) and executed
        # cycles whose work ran past the next deadline (cyclictest has no work)
        "decomposition": {
            "skipped": int(loop["skipped"]),
            "cyclictest_equivalent": cmp["missed_deadlines"]["cyclictest"],
            "overrun_cycles": int(loop["missed_cycles"]),
            "overrun_with_late_sample": _overrun_late_sample(z),
        },
        "work_adjusted_missed_deadlines": {
            "ours": int(loop["misses"]),
            "cyclictest": ct_work,
            "work_ns": work_med,
        },
        "missed_deadlines_ratio": None
        if ct is None or not cmp["missed_deadlines"]["cyclictest"]
        else int(loop["misses"]) / int(cmp["missed_deadlines"]["cyclictest"]),
    }
    report["acceptance"] = acceptance(report, cmp, ct_runs, ct_work, la)


def _overrun_late_sample(z: dict[str, np.ndarray]) -> int:
    """Overrun cycles whose RTR replies were late (the drive or the bus did not answer
    within ``sample_timeout``: typically the machine stalled during the cycle)."""
    n = z["core_ns"].size
    return int((z["loop_missed"][:n].astype(bool) & (z["sample_ns"][:n] < 0)).sum())


def _cpu_list(value: Any) -> list[int] | None:
    """CPUs as a sorted list (the node's summary.json holds a frozenset as its str)."""
    if value is None:
        return None
    if isinstance(value, str):
        return sorted(int(c) for c in re.findall(r"\d+", value))
    return sorted(int(c) for c in value)


def _sched(rt: dict[str, Any] | None) -> str:
    if rt is None:
        return "SCHED_OTHER"
    return f"{rt.get('applied_policy')} {rt.get('applied_priority')}"


def _cyclictest_section(
    ct: CyclictestResult | None, status: str, window: dict[str, Any] | None
) -> dict[str, Any]:
    sec: dict[str, Any] = {"present": ct is not None, "status": status}
    if ct is None:
        sec["message"] = {
            "missing": CYCLICTEST_MISSING,
            "disabled": "cyclictest not run (--no-cyclictest)",
            "not saved": "cyclictest ran, but its samples were not saved with the run",
        }.get(status, "cyclictest did not run")
        return sec
    sec.update(
        command=" ".join(ct.command),
        priority=ct.priority,
        cycles=ct.cycles,
        samples=ct.samples,
        returncode=ct.returncode,
        notes=list(ct.notes),
        window=window,
        lateness=summarize_ns(ct.lateness_ns),
    )
    return sec
