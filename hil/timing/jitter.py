"""``dualcan jitter``: the realtime dry run, timed cycle by cycle, beside cyclictest.

One run = the HIL dry run of :func:`hil.launcher.run_hil` with ``clock="realtime"``
(emulator and controller processes on the chosen bus) while ``cyclictest`` runs at
the same period (:class:`hil.timing.analysis.CyclictestRun`). Afterwards the firmware's
per-cycle records (``timing.npz``) and the emulator's per-estimate records
(``emulator_timing.npz``) are turned into one report (``jitter.json``, a text
table, ``jitter.png``). Definitions (all per executed cycle unless noted; see
``docs/timing.md``):

- **lateness**: wake-up lateness ``wake − deadline`` of every start attempt, the
  stalled ones included (:meth:`firmware.scheduler.CycleRecords.wake_lateness_ns`):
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
:func:`hil.timing.analysis.trim_cyclictest`):
ratios per percentile and three acceptance rules (the issue's, like-for-like in
deadlines, like-for-like in events).
"""

from __future__ import annotations

import json
import math
import os
import platform
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from hil.timing import analysis as timing
from hil.timing.analysis import CyclictestResult, CyclictestRun, summarize_ns

I64 = npt.NDArray[np.int64]

SCHEMA = "dualcan.jitter/1"

#: The metrics of ``jitter.json["metrics"]``, in table order, with their labels.
METRICS: dict[str, str] = {
    "lateness": "wake-up lateness (all starts)",
    "lateness_cycles": "lateness, executed cycles",
    "core_compute": "core step compute",
    "cycle_work": "cycle work (wake -> done)",
    "send": "bus send (torque pair)",
    "feedback_age": "feedback age at use",
    "sample_rtt": "sample RTT (RTR -> both)",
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
    "realtime",
    "loop",
    "accounting",
    "drift",
    "metrics",
    "late_samples",
    "e2e_matching",
    "injected_stall",
    "cyclictest",
    "comparison",
    "acceptance",
    "notes",
    "files",
)

PREFERRED_RULE = "like_for_like"
WHY_PREFERRED = (
    "it compares the same unit: deadlines lost by our loop against the deadlines the "
    "machine took from a loop with no work (cyclictest's wake-ups L >= T late counted as "
    "floor(L/T)+1, what our skip policy counts for the same wake-up). The issue's rule "
    "compares our lost deadlines with cyclictest's late events; one stall of n periods is "
    "one event for cyclictest and n missed deadlines for us, so it fails by construction "
    "on a machine whose stalls are longer than 2T."
)


@dataclass(frozen=True)
class JitterOptions:
    """What ``dualcan jitter`` runs. ``interface=None``: the embedded default bus."""

    period: float = 0.05
    seconds: float = 60.0
    mode: str = "dual"
    seed: int = 0
    scenario: str = "paper"
    interface: str | None = None
    channel: str | None = None
    out: str | None = None
    faults: str | None = None
    config: str | None = None  #: TOML run configuration (as dualcan run)
    torque_limit: float | None = None  #: the controller's --torque-limit [N·m]
    hardware: str | None = None  #: both nodes' --hardware profile (None: the packaged one)
    spin_margin: float | None = None  #: None: the controller's default (200 µs)
    gc: str | None = None  #: freeze | disable | off (None: the default, freeze)
    affinity: tuple[int, ...] | None = None
    fifo: int | None = None  #: SCHED_FIFO priority for our loop (and cyclictest)
    inject_stall: str | None = None  #: "CYCLE:DURATION", the controller's test hook
    cyclictest: bool = True
    cyclictest_binary: str | None = None  #: None: find it (PATH, /usr/bin)
    cyclictest_cpu: int | None = None
    plot: bool = True
    progress: bool = False


def default_out(opts: JitterOptions) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}-jitter-{opts.period * 1e3:g}ms-{opts.mode}"


# -- the run ------------------------------------------------------------------------------


def _start_cyclictest(opts: JitterOptions, notes: list[str]) -> tuple[CyclictestRun | None, str]:
    """(run, status): status is "running", "disabled" or "missing"."""
    if not opts.cyclictest:
        notes.append("cyclictest not run (--no-cyclictest): our side only")
        return None, "disabled"
    binary = opts.cyclictest_binary
    if binary is not None:
        found = binary if os.path.isfile(binary) and os.access(binary, os.X_OK) else None
    else:
        found = timing.find_cyclictest()
    if found is None:
        notes.append(timing.CYCLICTEST_MISSING)
        return None, "missing"
    run = CyclictestRun.start(
        opts.period, priority=opts.fifo, cpu=opts.cyclictest_cpu, binary=found
    )
    if run is None:  # pragma: no cover - found above
        notes.append(timing.CYCLICTEST_MISSING)
        return None, "missing"
    return run, "running"


def _controller_flags(opts: JitterOptions) -> list[str]:
    """Extra flags for the controller process."""
    flags: list[str] = []
    if opts.spin_margin is not None:  # 0 = pure sleep
        flags += ["--spin-margin", f"{opts.spin_margin!r}"]
    if opts.gc is not None:
        flags += ["--gc", opts.gc]
    if opts.affinity:
        flags += ["--affinity", ",".join(str(c) for c in opts.affinity)]
    if opts.fifo is not None:
        flags += ["--fifo", str(opts.fifo)]
    if opts.inject_stall:
        flags += ["--inject-stall", opts.inject_stall]
    if opts.torque_limit is not None:
        flags += ["--torque-limit", f"{opts.torque_limit!r}"]
    if opts.hardware is not None:
        flags += ["--hardware", opts.hardware]
    return flags


def run_jitter(opts: JitterOptions, argv: list[str] | None = None) -> tuple[int, dict[str, Any]]:
    """Run the timed dry run; write jitter.json and jitter.png; return (code, report).

    The exit code is the dry run's (0 when the controller completed its cycles), or
    1 when no timing records were written.
    """
    from hil.launcher import RunOptions, run_hil
    from hil.outdir import new_run_dir

    out = Path(opts.out) if opts.out else new_run_dir(default_out(opts))
    out.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    load_before = _loadavg()
    flags = _controller_flags(opts)
    emu_timing = out / "emulator_timing.npz"
    ropts = RunOptions(
        mode=opts.mode,
        seconds=opts.seconds,
        seed=opts.seed,
        scenario=opts.scenario,
        clock="realtime",
        period=opts.period,
        interface=opts.interface,
        channel=opts.channel,
        out=str(out),
        faults=opts.faults,
        config=opts.config,
        progress=opts.progress,
        extra_controller=tuple(flags),
        extra_emulator=(
            "--timing-out",
            str(emu_timing),
            "--timing-seconds",
            f"{opts.seconds + 60:g}",
            *(("--hardware", opts.hardware) if opts.hardware is not None else ()),
        ),
    )
    ct_run, ct_status = _start_cyclictest(opts, notes)
    ct: CyclictestResult | None = None
    try:
        code, summary = run_hil(ropts)
    finally:
        if ct_run is not None:
            ct = ct_run.stop()
    load_after = _loadavg()
    if ct is not None:  # the raw samples, untrimmed, for a second look
        np.savez(out / "cyclictest.npz", lateness_ns=ct.lateness_ns, period_ns=ct.period_ns,
                 cycle_index=ct.cycle_index if ct.cycle_index is not None else np.zeros(0),
                 started_ns=ct.started_ns or 0, stopped_ns=ct.stopped_ns or 0,
                 cycles=ct.cycles or 0)  # fmt: skip
    report = build_report(
        opts,
        out,
        summary,
        ct,
        ct_status,
        notes=notes,
        argv=argv,
        host_extra={"loadavg_before": load_before, "loadavg_after": load_after},
    )
    if report.get("error"):
        code = code or 1
    _write(report, out, opts.plot)
    return code, report


def _write(report: dict[str, Any], out: Path, plot: bool) -> None:
    if plot and report.get("_samples") is not None:
        report["files"]["png"] = str(plot_report(report, out / "jitter.png"))
    (out / "jitter.json").write_text(json.dumps(to_json(report), indent=2) + "\n")


def reanalyse(out: str | Path, plot: bool = True) -> dict[str, Any]:
    """Rebuild jitter.json (and the PNG) of an earlier run from the records in ``out``.

    Uses the run's summary.json, timing.npz, emulator_timing.npz, cyclictest.npz and
    the options of its jitter.json; nothing is run again.
    """
    out = Path(out)
    old = json.loads((out / "jitter.json").read_text())
    o = dict(old["options"])
    if o.get("affinity") is not None:
        o["affinity"] = tuple(o["affinity"])
    opts = JitterOptions(**{k: v for k, v in o.items() if k in JitterOptions.__dataclass_fields__})
    summary = json.loads((out / "summary.json").read_text())
    ct_old = old.get("cyclictest") or {}
    ct: CyclictestResult | None = None
    raw = _load_npz(out / "cyclictest.npz")
    if raw is not None:
        ct = CyclictestResult(
            period_ns=int(raw["period_ns"]),
            lateness_ns=raw["lateness_ns"].astype(np.int64),
            cycles=int(raw["cycles"]) or None,
            cycle_index=raw["cycle_index"].astype(np.int64) if raw["cycle_index"].size else None,
            started_ns=int(raw["started_ns"]) or None,
            stopped_ns=int(raw["stopped_ns"]) or None,
            priority=ct_old.get("priority"),
            command=tuple(str(ct_old.get("command", "")).split()),
            returncode=ct_old.get("returncode"),
            notes=tuple(n for n in ct_old.get("notes", []) if not n.startswith("trimmed")),
        )
    status = "running" if ct is not None else ct_old.get("status", "missing")
    notes = [n for n in old.get("notes") or [] if "cyclictest" in n and ct is None]
    if ct is None and ct_old.get("present"):
        status = "not saved"
        notes.append("this run's cyclictest samples were not saved (cyclictest.npz): no comparison")
    report = build_report(opts, out, summary, ct, status, notes=notes, argv=old.get("command"),
                          host_extra={k: v for k, v in (old.get("host") or {}).items()
                                      if k.startswith("loadavg")})  # fmt: skip
    report["created"] = old.get("created", report["created"])
    report["notes"].append("re-analysed from the run's records (dualcan jitter --reanalyse)")
    _write(report, out, plot)
    return report


def to_json(report: dict[str, Any]) -> dict[str, Any]:
    """The report without its in-memory parts (keys starting with ``_``)."""
    return timing.to_json({k: v for k, v in report.items() if not k.startswith("_")})


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover
        return None


# -- analysis -----------------------------------------------------------------------------


def _load_npz(path: Path) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError):
        return None


def match_estimates(
    rx_side: npt.ArrayLike,
    rx_data: npt.ArrayLike,
    est_side: npt.ArrayLike,
    est_data: npt.ArrayLike,
    est_applied: npt.ArrayLike,
    window: int = 256,
) -> I64:
    """For each received estimate, the emulator's applied-torque count (-1: unmatched).

    Per axis, received and sent estimates are in the same order (one bus, FIFO); a
    received one is matched to the next sent one with the same payload, looking at
    most ``window`` ahead (a dropped or foreign frame does not derail the rest).
    """
    rs, rd = np.asarray(rx_side), np.asarray(rx_data, np.uint64)
    es, ed = np.asarray(est_side), np.asarray(est_data, np.uint64)
    ea = np.asarray(est_applied, np.int64)
    out = np.full(rs.size, -1, np.int64)
    for side in (0, 1):
        r_idx = np.flatnonzero(rs == side)
        e_idx = np.flatnonzero(es == side)
        e_data = ed[e_idx].tolist()
        e_app = ea[e_idx].tolist()
        j = 0
        n = len(e_data)
        for i, d in zip(r_idx.tolist(), rd[r_idx].tolist(), strict=True):
            stop = min(n, j + window)
            k = j
            while k < stop and e_data[k] != d:
                k += 1
            if k < stop:
                out[i] = e_app[k]
                j = k + 1
    return out


def reflecting_latency(
    tx_wall_ns: npt.ArrayLike,
    tx_count: npt.ArrayLike,
    rx_side: npt.ArrayLike,
    rx_time_ns: npt.ArrayLike,
    rx_applied: npt.ArrayLike,
) -> tuple[I64, npt.NDArray[np.bool_]]:
    """Per cycle: time from the torque send to the first estimates of *both* axes that
    reflect it (``rx_applied >= tx_count``), in the time base of ``rx_time_ns``.

    Returns ``(latency_ns, found)``; ``found`` is False where an axis never reported
    a reflecting estimate (the run's last cycles), and the latency there is 0.
    """
    tx = np.asarray(tx_wall_ns, np.int64)
    cnt = np.asarray(tx_count, np.int64)
    side = np.asarray(rx_side)
    t = np.asarray(rx_time_ns, np.int64)
    app = np.asarray(rx_applied, np.int64)
    latest = np.zeros(tx.size, np.int64)
    found = np.ones(tx.size, bool)
    for s in (0, 1):
        sel = side == s
        if not sel.any():
            return np.zeros(tx.size, np.int64), np.zeros(tx.size, bool)
        ts = t[sel]
        reflected = np.maximum.accumulate(app[sel])  # non-decreasing: searchable
        idx = np.searchsorted(reflected, cnt, side="left")  # first with applied >= count
        ok = idx < ts.size
        found &= ok
        latest = np.maximum(latest, ts[np.minimum(idx, ts.size - 1)])
    return np.where(found, latest - tx, 0), found


def miss_runs_ours(missed: np.ndarray, skipped: np.ndarray, trailing: int = 0) -> int:
    """Runs of consecutive missed deadlines (executed misses and skips) in grid order."""
    seq: list[bool] = []
    for m, s in zip(missed.tolist(), skipped.tolist(), strict=True):
        seq.extend([True] * int(s))
        seq.append(bool(m))
    seq.extend([True] * int(trailing))
    a = np.asarray(seq, np.int8)
    if not a.size:
        return 0
    return int(((a[1:] == 1) & (a[:-1] == 0)).sum() + (a[0] == 1))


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


def analyse_loop(
    z: dict[str, np.ndarray], loop: dict[str, Any], planned: int | None = None
) -> dict[str, Any]:
    """Accounting and drift from the loop's records and counters.

    ``planned``: the deadlines the run was to cover (``seconds / T``), when it ran to
    its end; then every one of them must have been run or skipped: the last executed
    cycle is the planned last, or a stall skipped past the end (the loop then counts
    the skipped deadlines from there on, ``trailing_skipped``).
    """
    T = int(loop["period_ns"])
    t0 = int(loop["t0_ns"])
    k = z["loop_k"].astype(np.int64)
    deadline = z["loop_deadline_ns"].astype(np.int64)
    wake = z["loop_wake_ns"].astype(np.int64)
    lat = z["loop_lateness_ns"].astype(np.int64)
    skipped = z["loop_skipped"].astype(np.int64)
    missed = z["loop_missed"].astype(bool)
    cycles, skipped_total = int(loop["cycles"]), int(loop["skipped"])
    recorded = int(loop["recorded"])
    trailing = skipped_total - int(skipped.sum()) if recorded == cycles else None
    last_k = int(k[-1]) if k.size else -1
    acc: dict[str, Any] = {
        "deadlines_elapsed": cycles + skipped_total,
        "cycles": cycles,
        "skipped": skipped_total,
        "recorded": recorded,
        "misses": int(loop["misses"]),
        "missed_cycles": int(loop["missed_cycles"]),
        "stalls": int(loop["stalls"]),
        "longest_miss_run": int(loop["longest_miss_run"]),
        "last_k": last_k,
        "trailing_skipped": trailing,
    }
    checks = {
        # the loop's counters against its own records
        "misses == missed_cycles + skipped": acc["misses"] == acc["missed_cycles"] + acc["skipped"],
        "records: rows + sum(skipped) == last k + 1": bool(
            recorded == 0 or len(k) + int(skipped.sum()) == last_k + 1
        ),
        "counters: cycles == rows, skipped >= recorded skips": bool(
            recorded != cycles or (len(k) == cycles and (trailing or 0) >= 0)
        ),
        "records: missed cycles == missed rows": bool(
            recorded != cycles or int(missed.sum()) == acc["missed_cycles"]
        ),
        # against the clock: each executed cycle woke inside its own period
        "clock: (wake - t0) // T == k": bool(np.array_equal((wake - t0) // T, k)),
        "lateness >= 0": bool((lat >= 0).all()),
    }
    acc["deadlines_planned"] = planned
    if planned is not None and trailing is not None:
        # every planned deadline run or skipped: cycles + skipped == planned, or more
        # when the last stall skipped past the end (then the last cycle ran before it)
        checks["cycles + skipped == deadlines planned (or a stall past the end)"] = bool(
            (trailing == 0 and cycles + skipped_total == planned == last_k + 1)
            or (trailing > 0 and last_k + 1 < planned <= cycles + skipped_total)
        )
    acc["checks"] = checks
    acc["ok"] = all(checks.values())
    grid_err = deadline - (t0 + k * T)
    drift: dict[str, Any] = {
        "on_grid": bool(k.size == 0 or not grid_err.any()),
        "grid_error_max_ns": int(np.abs(grid_err).max()) if k.size else 0,
        "k_strictly_increasing": bool(np.all(np.diff(k) >= 1)),
    }
    if k.size >= 2 and k[-1] > k[0]:
        # wake - (t0 + k*T) is the lateness: the period error accumulates iff it grows.
        # Medians of the first and last tenth (a single late wake does not move them).
        tenth = max(1, k.size // 10)
        first, last = float(np.median(lat[:tenth])), float(np.median(lat[-tenth:]))
        span_s = float((wake[-1] - wake[0]) / 1e9)
        drift["span_s"] = span_s
        drift["lateness_p50_first_tenth_us"] = first / 1e3
        drift["lateness_p50_last_tenth_us"] = last / 1e3
        drift["lateness_drift_ns_per_s"] = (last - first) / span_s if span_s > 0 else 0.0
        drift["period_error_ppm"] = drift["lateness_drift_ns_per_s"] / 1e3  # ns/s -> ppm
        drift["last_wake_minus_grid_ns"] = int(wake[-1] - (t0 + k[-1] * T))
    drift["accumulates"] = not (drift["on_grid"] and drift.get("last_wake_minus_grid_ns", 0) < T)
    return {
        "accounting": acc,
        "drift": drift,
        "miss_runs": miss_runs_ours(missed, skipped, trailing or 0),
    }


def _injected(z: dict[str, np.ndarray], cfg: dict[str, Any]) -> dict[str, Any] | None:
    at = cfg.get("inject_stall_at")
    if at is None:
        return None
    i = int(at)
    core, work = z["core_ns"], z["loop_compute_ns"]
    if i >= core.size:
        return {"cycle": i, "seconds": cfg.get("inject_stall_s"), "recorded": False}
    nxt = i + 1 < z["loop_skipped"].size
    return {
        "cycle": i,
        "seconds": cfg.get("inject_stall_s"),
        "recorded": True,
        "k": int(z["loop_k"][i]),
        "core_compute_us": float(core[i]) / 1e3,
        "cycle_work_us": float(work[i]) / 1e3,
        "missed": bool(z["loop_missed"][i]),
        "skipped_after": int(z["loop_skipped"][i + 1]) if nxt else None,
        "core_compute_p50_us": float(np.median(core)) / 1e3,
    }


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
    """The report of one run from the dry run's summary and records (see module doc)."""
    notes = list(notes or [])
    ctl = summary.get("controller") or {}
    loop = ctl.get("loop")
    report: dict[str, Any] = {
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
            if opts.interface in (None, "dualcan") and opts.channel is None
            else "embedded python-can-remote on 127.0.0.1"
            if opts.interface == "remote" and opts.channel is None
            else f"{opts.interface or 'auto'}:{opts.channel or ''}",
        },
        "files": {
            "json": str(out / "jitter.json"),
            "timing": str(out / "timing.npz"),
            "emulator_timing": str(out / "emulator_timing.npz"),
            "summary": str(out / "summary.json"),
            "cyclictest": str(out / "cyclictest.npz") if ct is not None else None,
            "png": None,
        },
    }
    z = _load_npz(out / "timing.npz")
    if z is None or loop is None or "loop_k" not in z:
        report["error"] = "no timing records: the controller did not run its realtime loop"
        for key in REPORT_KEYS:
            report.setdefault(key, None)
        report["cyclictest"] = _cyclictest_section(ct, ct_status, None)
        report["notes"] = [*notes, report["error"]]
        return report
    T = int(loop["period_ns"])
    rt = loop.get("realtime")
    report["realtime"] = {
        "requested": {"affinity": opts.affinity, "fifo_priority": opts.fifo},
        "report": rt,
        "applied": None
        if rt is None
        else {
            "affinity": _cpu_list(rt.get("applied_affinity")),
            "policy": rt.get("applied_policy"),
            "priority": rt.get("applied_priority"),
        },
        "errors": []
        if rt is None
        else [e for e in (rt["affinity_error"], rt["priority_error"]) if e],
        "spin_margin_ns": loop.get("spin_margin_ns"),
        "gc_policy": loop.get("gc_policy"),
    }
    if rt is None:
        notes.append("no realtime option requested: SCHED_OTHER, no affinity change")
    for e in report["realtime"]["errors"]:
        notes.append(f"realtime option not applied: {e}")
    report["loop"] = {k: v for k, v in loop.items() if k != "realtime"}
    completed = ctl.get("fault") is None and summary.get("interrupted") is None
    la = analyse_loop(z, loop, round(opts.seconds / opts.period) if completed else None)
    report["accounting"] = la["accounting"]
    report["drift"] = la["drift"]
    # -- per-cycle metrics ------------------------------------------------------------
    wake_lat = z["wake_lateness_ns"].astype(np.int64)
    sample = z["sample_ns"].astype(np.int64)
    e2e_loose = z["e2e_ns"].astype(np.int64)
    emu = _load_npz(out / "emulator_timing.npz")
    e2e = e2e_read = None
    matching: dict[str, Any] = {"available": False}
    if emu is not None and "rx_side" in z and "est_side" in emu:
        applied = match_estimates(
            z["rx_side"], z["rx_data"], emu["est_side"], emu["est_data"], emu["est_applied"]
        )
        e2e_all, found = reflecting_latency(
            z["tx_wall_ns"], z["tx_count"], z["rx_side"], z["rx_bus_ns"], applied
        )
        read_all, _ = reflecting_latency(
            z["tx_wall_ns"], z["tx_count"], z["rx_side"], z["rx_read_ns"], applied
        )
        e2e, e2e_read = e2e_all[found], read_all[found]
        matching = {
            "available": True,
            "received": int(applied.size),
            "matched": int((applied >= 0).sum()),
            "emulator_sent": int(emu["est_side"].size),
            "cycles_unreflected": int((~found).sum()),
            "negative": int((e2e < 0).sum()),
        }
        if matching["negative"]:
            notes.append(
                f"{matching['negative']} e2e values < 0: the bus timestamps and our wall "
                "clock disagree (another machine's clock?)"
            )
        if matching["matched"] < matching["received"]:
            notes.append(
                f"{matching['received'] - matching['matched']} received estimates not matched "
                "to the emulator's records (dropped/foreign frames or a full record)"
            )
    else:
        notes.append("no emulator estimate records: strict e2e not computed")
    report["e2e_matching"] = matching
    cycles_n = z["core_ns"].size

    def valid(a: np.ndarray | None) -> np.ndarray:
        return np.zeros(0, np.int64) if a is None else a[a >= 0]

    series: dict[str, np.ndarray] = {
        "lateness": wake_lat,
        "lateness_cycles": z["loop_lateness_ns"].astype(np.int64),
        "core_compute": z["core_ns"].astype(np.int64),
        "cycle_work": z["loop_compute_ns"][:cycles_n].astype(np.int64),
        "send": z["send_ns"].astype(np.int64),
        "feedback_age": z["feedback_age_ns"].astype(np.int64),
        "sample_rtt": valid(sample),
        "e2e": np.zeros(0, np.int64) if e2e is None else e2e,
        "e2e_read": np.zeros(0, np.int64) if e2e_read is None else e2e_read,
        "e2e_first_after_send": valid(e2e_loose),
    }
    report["metrics"] = {name: summarize_ns(v) for name, v in series.items()}
    report["late_samples"] = {
        "count": int(ctl.get("late_samples", 0)),
        "of": cycles_n,
        "sample_timeout_s": (ctl.get("config") or {}).get("sample_timeout")
        or min(opts.period / 4, 5e-3),
    }
    report["injected_stall"] = _injected(z, ctl.get("config") or {})
    # -- cyclictest ---------------------------------------------------------------------
    ct_window = None
    if ct is not None:
        acc = la["accounting"]
        start = int(loop["t0_ns"])
        end = start + int(acc["deadlines_elapsed"]) * T
        ct, ct_window = timing.trim_cyclictest(ct, start, end)
    report["cyclictest"] = _cyclictest_section(ct, ct_status, ct_window)
    if ct_status == "missing":
        notes.append("cyclictest is absent: no comparison, our side only")
    cmp = timing.compare(
        wake_lat,
        ct,
        period_ns=T,
        ours_misses=int(loop["misses"]),
        ours_compute_ns=series["cycle_work"],
        meta={"seconds": opts.seconds, "spin_margin_ns": loop.get("spin_margin_ns"),
              "gc_policy": loop.get("gc_policy"), "sched": _sched(rt)},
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
    report["acceptance"] = _acceptance(report, cmp, ct_runs, ct_work, la)
    report["notes"] = notes
    report["_samples"] = {
        **series,
        "cyclictest_lateness": None if ct is None else ct.lateness_ns,
    }
    return report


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
            "missing": timing.CYCLICTEST_MISSING,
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


def _acceptance(
    report: dict[str, Any],
    cmp: dict[str, Any],
    ct_runs: int | None,
    ct_work: int | None,
    la: dict[str, Any],
) -> dict[str, Any]:
    ours = cmp["missed_deadlines"]["ours"]
    late_ct = cmp["late_wakeups"]["cyclictest"]
    miss_ct = cmp["missed_deadlines"]["cyclictest"]

    def rule(text: str, value: int | None, bound: int | None) -> dict[str, Any]:
        holds = None if value is None or bound is None else value <= bound
        return {"rule": text, "ours": value, "bound": bound, "holds": holds}

    ratio = cmp["ratio"]
    p99 = ratio.get("p99")
    return {
        "issue_rule": rule(
            "our misses <= cyclictest wake-ups >= 1 period late + 1",
            ours,
            None if late_ct is None else late_ct + 1,
        ),
        "like_for_like": rule(
            "our misses <= cyclictest missed-deadline equivalent (sum floor(L/T)+1) + 1",
            ours,
            None if miss_ct is None else miss_ct + 1,
        ),
        "events": rule(
            "our runs of consecutive missed deadlines <= cyclictest's + 1",
            la["miss_runs"],
            None if ct_runs is None else ct_runs + 1,
        ),
        "work_adjusted": rule(
            "our misses <= what cyclictest's wake-ups would cost a loop doing our median "
            "cycle work, + 1",
            ours,
            None if ct_work is None else ct_work + 1,
        ),
        "preferred": PREFERRED_RULE,
        "why": WHY_PREFERRED,
        "no_drift": bool(report["drift"]["on_grid"] and not report["drift"]["accumulates"]),
        "accounting_ok": bool(report["accounting"]["ok"]),
        "p99_ratio": p99,
        "p50_ratio": ratio.get("p50"),
        "p99_ratio_target": 2.0,
        "p99_ratio_holds": None if p99 is None else p99 <= 2.0,
    }


# -- presentation -----------------------------------------------------------------------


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
    rt = report["realtime"]
    applied = rt["applied"]
    lines.append(
        f"loop: spin margin {rt['spin_margin_ns'] / 1e3:g} us, gc {rt['gc_policy']}, "
        + (
            "SCHED_OTHER (no realtime option requested)"
            if applied is None
            else f"{applied['policy']} {applied['priority']}, CPUs {applied['affinity']}"
        )
        + "".join(f"; NOT APPLIED: {e}" for e in rt["errors"])
    )
    lines.append("")
    lines.append(timing.format_table(report["_compare"]))
    lines.append("")
    cols = ("count", *timing.PERCENTILES, "max", "mean")
    lines.append(f"{'per cycle [us]':<32}" + "".join(f"{c:>10}" for c in cols))
    for name, label in METRICS.items():
        s = report["metrics"][name]
        cells = [str(int(s["count"]))] + [_cell(s[c]) for c in cols[1:]]
        lines.append(f"{label:<32}" + "".join(f"{c:>10}" for c in cells))
    ls = report["late_samples"]
    lines.append(
        f"late samples (replies after {ls['sample_timeout_s'] * 1e3:g} ms): "
        f"{ls['count']} of {ls['of']} cycles"
    )
    lines.append("")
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
    for key in ("issue_rule", "like_for_like", "events", "work_adjusted"):
        r = acc[key]
        verdict = {True: "PASS", False: "FAIL", None: "n/a"}[r["holds"]]
        pref = "  (preferred)" if key == acc["preferred"] else ""
        lines.append(f"  {key:<14} {r['rule']}: {r['ours']} <= {r['bound']}: {verdict}{pref}")
    lines.append(
        f"  no drift: {'PASS' if acc['no_drift'] else 'FAIL'}; accounting: "
        f"{'PASS' if acc['accounting_ok'] else 'FAIL'}; p99 ratio {_ratio(acc['p99_ratio'])} "
        f"(target <= 2: {({True: 'PASS', False: 'FAIL', None: 'n/a'})[acc['p99_ratio_holds']]})"
        f", p50 ratio {_ratio(acc['p50_ratio'])}"
    )
    ct = report["cyclictest"]
    if not ct["present"]:
        lines.append(f"cyclictest: {ct['message']}")
    lines.extend(f"note: {n}" for n in report.get("notes") or [])
    return "\n".join(lines)


def plot_report(report: dict[str, Any], path: str | Path) -> Path:
    """PNG: lateness ours vs cyclictest; compute-time distributions; latencies."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    smp = report["_samples"]
    T_us = report["loop"]["period_ns"] / 1e3
    fig = Figure(figsize=(15, 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    ax1, ax2, ax3 = fig.subplots(1, 3)

    def logbins(arrays: list[np.ndarray], lo_floor: float = 1e-3) -> np.ndarray:
        vals = [a for a in arrays if a.size]
        lo = max(lo_floor, min(float(a.min()) for a in vals)) if vals else lo_floor
        hi = max([float(a.max()) for a in vals] + [T_us * 1.5])
        return np.logspace(math.log10(lo), math.log10(hi) + 0.05, 90)

    ours = np.maximum(np.asarray(smp["lateness"]) / 1e3, 1e-3)
    ctl = smp.get("cyclictest_lateness")
    series = [("ours", ours)]
    if ctl is not None:
        series.append(("cyclictest", np.maximum(np.asarray(ctl) / 1e3, 1e-3)))
    bins = logbins([s for _, s in series])
    for name, v in series:
        ax1.hist(v, bins=bins, histtype="step", label=f"{name} (n={v.size})")
    if ctl is None:
        ax1.text(0.5, 0.9, report["cyclictest"].get("message", ""), ha="center",
                 transform=ax1.transAxes, fontsize=8)  # fmt: skip
    ax1.axvline(T_us, color="k", ls="--", lw=0.8, label="one period")
    ax1.set(xscale="log", yscale="log", xlabel="wake-up lateness [µs] (< 1 ns shown at 1 ns)",
            ylabel="wake-ups", title="wake-up lateness")  # fmt: skip
    ax1.legend(fontsize=8)
    comp = [
        ("core step", np.asarray(smp["core_compute"]) / 1e3),
        ("cycle work", np.asarray(smp["cycle_work"]) / 1e3),
        ("bus send", np.asarray(smp["send"]) / 1e3),
    ]
    bins2 = logbins([np.maximum(v, 1e-3) for _, v in comp], lo_floor=0.1)
    for name, v in comp:
        if v.size:
            ax2.hist(np.maximum(v, 1e-3), bins=bins2, histtype="step", label=name)
    ax2.axvline(T_us, color="k", ls="--", lw=0.8, label="one period")
    ax2.set(xscale="log", yscale="log", xlabel="time per cycle [µs]", ylabel="cycles",
            title="compute time (ours)")  # fmt: skip
    ax2.legend(fontsize=8)
    lats = [
        ("sample RTT", np.asarray(smp["sample_rtt"]) / 1e3),
        ("feedback age", np.asarray(smp["feedback_age"]) / 1e3),
        ("e2e (reflecting, bus)", np.asarray(smp["e2e"]) / 1e3),
        ("e2e (read)", np.asarray(smp["e2e_read"]) / 1e3),
    ]
    bins3 = logbins([np.maximum(v, 1e-3) for _, v in lats], lo_floor=1.0)
    for name, v in lats:
        if v.size:
            ax3.hist(np.maximum(v, 1.0), bins=bins3, histtype="step", label=name)
    ax3.axvline(T_us, color="k", ls="--", lw=0.8, label="one period")
    ax3.set(xscale="log", yscale="log", xlabel="latency [µs]", ylabel="cycles",
            title="feedback and end-to-end latency")  # fmt: skip
    ax3.legend(fontsize=8)
    opts = report["options"]
    fig.suptitle(
        f"dualcan jitter: T = {opts['period'] * 1e3:g} ms, {opts['seconds']:g} s, "
        f"mode {opts['mode']}; misses {report['accounting']['misses']} of "
        f"{report['accounting']['deadlines_elapsed']} deadlines"
    )
    out = Path(path)
    fig.savefig(out, dpi=100)
    return out
