"""Timing analysis: wake-up lateness and compute time, next to cyclictest.

Units: every function takes nanoseconds (integers, as recorded by
:class:`firmware.scheduler.FixedRateLoop`); summaries and tables print
**microseconds** (floats). See ``docs/timing.md`` for the policies and how to read
the figures.

- :func:`summarize_ns`: count, min, p50, p90, p99, p99.9, max, mean (µs) from an
  HdrHistogram (3 significant digits).
- :class:`CyclictestRun`: ``cyclictest`` (Debian rt-tests) as a subprocess beside
  our run, same period, one thread, per-wake-up samples (``-v -N``); non-blocking
  :meth:`~CyclictestRun.start` / :meth:`~CyclictestRun.stop`. :func:`run_cyclictest`
  is the blocking form. Both return ``None`` when cyclictest is not installed.
- :func:`compare`: ours vs cyclictest at each percentile, wake-ups later than one
  period, missed deadlines, the acceptance rule.
- :func:`format_table`, :func:`plot_jitter`: stdout table, PNG.
- :func:`measure_empty_loop` and ``python -m hil.timing.analysis --period 1ms --seconds 30``:
  the empty-loop measurement of ``docs/timing.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from hdrh.histogram import HdrHistogram

from firmware.scheduler import FixedRateLoop, GcPolicy
from hil.lifeline import preexec

I64 = npt.NDArray[np.int64]

#: HdrHistogram range, ns. The spec asks for 1 µs .. 10 s at 3 significant
#: digits; the lower end is extended to 1 ns because a spinning loop's lateness is
#: sub-microsecond and would otherwise all fall in one bucket. Values outside are
#: clamped (and counted).
HDR_LOWEST_NS = 1
HDR_HIGHEST_NS = 10_000_000_000
HDR_DIGITS = 3

#: The percentiles reported everywhere (key -> percentile).
PERCENTILES: dict[str, float] = {"p50": 50.0, "p90": 90.0, "p99": 99.0, "p99.9": 99.9}
COMPARED = (*PERCENTILES, "max")

CYCLICTEST_MISSING = "cyclictest not found: install Debian rt-tests"


# -- summaries ---------------------------------------------------------------------------


def histogram_ns(values_ns: npt.ArrayLike) -> HdrHistogram:
    """An HdrHistogram (ns, 1 ns .. 10 s, 3 digits) of the values, clamped to range."""
    v = np.clip(np.asarray(values_ns, dtype=np.int64).ravel(), 0, HDR_HIGHEST_NS)
    h = HdrHistogram(HDR_LOWEST_NS, HDR_HIGHEST_NS, HDR_DIGITS)
    uniq, counts = np.unique(v, return_counts=True)
    for value, count in zip(uniq.tolist(), counts.tolist(), strict=True):
        h.record_value(value, count)
    return h


def summarize_ns(values_ns: npt.ArrayLike) -> dict[str, float]:
    """Summary in **µs** of values in ns: count, min, p50, p90, p99, p99.9, max, mean.

    Percentiles come from an HdrHistogram (3 significant digits: within 0.1 % of
    the exact order statistic, plus 1 ns); ``min``, ``max`` and ``mean`` are exact.
    ``negative`` and ``over_range`` count the values clamped to 0 and to 10 s. An
    empty input gives ``count = 0`` and NaN elsewhere.
    """
    v = np.asarray(values_ns, dtype=np.int64).ravel()
    out: dict[str, float] = {"count": int(v.size)}
    if v.size == 0:
        for key in ("min", *PERCENTILES, "max", "mean"):
            out[key] = math.nan
        out["negative"] = 0
        out["over_range"] = 0
        return out
    h = histogram_ns(v)
    out["min"] = float(v.min()) / 1e3
    for key, p in PERCENTILES.items():
        out[key] = h.get_value_at_percentile(p) / 1e3
    out["max"] = float(v.max()) / 1e3
    out["mean"] = float(v.mean()) / 1e3
    out["negative"] = int((v < 0).sum())
    out["over_range"] = int((v > HDR_HIGHEST_NS).sum())
    return out


# -- cyclictest ---------------------------------------------------------------------------


@dataclass(frozen=True)
class CyclictestResult:
    """One cyclictest run: per-wake-up lateness samples (ns) and its own summary.

    ``lateness_ns`` holds the samples parsed from the verbose output (or expanded
    from a histogram, at its 1-unit resolution). ``cycles``/``min_ns``/``avg_ns``/
    ``max_ns`` come from cyclictest's final ``T:`` line when present (``cycles`` can
    exceed the sample count: the last few samples of a run stopped by SIGINT are
    not printed). ``overflows`` counts histogram overflows (histogram input only).
    ``cycle_index`` is cyclictest's own cycle number of each verbose sample (gaps:
    samples it did not print), ``None`` for histogram input. ``started_ns`` and
    ``stopped_ns`` are our monotonic clock just before the process was started and
    when it was asked to stop (:class:`CyclictestRun`), to place its samples in time
    (:func:`cyclictest_deadlines`).
    """

    period_ns: int
    lateness_ns: I64
    cycles: int | None = None
    min_ns: int | None = None
    avg_ns: int | None = None
    max_ns: int | None = None
    priority: int | None = None
    overflows: int = 0
    command: tuple[str, ...] = ()
    returncode: int | None = None
    notes: tuple[str, ...] = ()
    cycle_index: I64 | None = None
    started_ns: int | None = None
    stopped_ns: int | None = None

    @property
    def samples(self) -> int:
        return int(self.lateness_ns.size)


_VERBOSE = re.compile(r"^\s*(\d+):\s*(\d+):\s*(-?\d+)\s*$")
_HIST = re.compile(r"^\s*(\d+)((?:\s+\d+)+)\s*$")
_FIELDS = re.compile(r"([A-Za-z]+):\s*(-?\d+)")
_HIST_SUMMARY = {
    "Total": "C",
    "Min Latencies": "Min",
    "Avg Latencies": "Avg",
    "Max Latencies": "Max",
}


def parse_cyclictest(
    text: str, period_ns: int | None = None, *, unit_ns: int = 1, thread: int = 0
) -> CyclictestResult:
    """Parse cyclictest output: verbose ``-v`` samples and/or a ``-h`` histogram.

    ``unit_ns``: 1 if run with ``-N`` (values in ns), 1000 otherwise (µs).
    ``period_ns`` defaults to the ``I:`` interval of the summary line. Lines that
    match nothing (banners, warnings) are ignored. Verbose lines are
    ``thread:cycle:value``; histogram lines are ``bucket count [count...]`` (one
    count column per thread) after ``# Histogram``; the summary line is
    ``T: 0 ( tid) P: prio I: interval C: cycles Min: .. Act: .. Avg: .. Max: ..``
    (in histogram mode the ``# Total/Min/Avg/Max Latencies`` lines stand in for it).
    """
    verbose: list[int] = []
    verbose_cycle: list[int] = []
    hist_values: list[int] = []
    hist_counts: list[int] = []
    summary: dict[str, int] = {}
    hist_summary: dict[str, int] = {}
    overflows = 0
    in_hist = False
    notes: list[str] = []
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("# Histogram Overflows"):
            nums = re.findall(r"\d+", stripped.split(":", 1)[-1])
            if len(nums) > thread:
                overflows = int(nums[thread])
            in_hist = False
            continue
        if stripped.rstrip(":") == "# Histogram":
            in_hist = True
            continue
        if stripped.startswith("#"):
            key = _HIST_SUMMARY.get(stripped[1:].split(":", 1)[0].strip())
            if key is not None:
                in_hist = False
                nums = re.findall(r"-?\d+", stripped.split(":", 1)[-1])
                if len(nums) > thread:
                    hist_summary[key] = int(nums[thread])
            continue
        m = _VERBOSE.match(line)
        if m:
            if int(m.group(1)) == thread:
                verbose.append(int(m.group(3)))
                verbose_cycle.append(int(m.group(2)))
            continue
        if stripped.startswith("T:"):
            fields = dict(_FIELDS.findall(stripped))
            if int(fields.get("T", "-1")) == thread:
                summary = {k: int(v) for k, v in fields.items()}
            continue
        if in_hist:
            mh = _HIST.match(line)
            if mh:
                cols = mh.group(2).split()
                if len(cols) > thread and int(cols[thread]):
                    hist_values.append(int(mh.group(1)))
                    hist_counts.append(int(cols[thread]))
    if verbose:
        samples = np.asarray(verbose, dtype=np.int64) * unit_ns
        if hist_values:
            notes.append("both verbose samples and a histogram found: used the samples")
    elif hist_values:
        samples = np.repeat(np.asarray(hist_values, np.int64) * unit_ns, hist_counts)
        if overflows:
            notes.append(f"{overflows} samples above the histogram range are not included")
    else:
        samples = np.zeros(0, np.int64)
        notes.append("no samples in the cyclictest output")
    for key, value in hist_summary.items():
        summary.setdefault(key, value)
    if period_ns is None:
        period_ns = summary["I"] * 1000 if "I" in summary else 0

    def scaled(key: str) -> int | None:
        return summary[key] * unit_ns if key in summary else None

    cycles = summary.get("C")
    if cycles is not None and verbose and cycles > len(verbose):
        notes.append(f"{cycles - len(verbose)} of {cycles} wake-ups not printed (run stopped)")
    return CyclictestResult(
        period_ns=int(period_ns),
        lateness_ns=samples,
        cycles=cycles,
        min_ns=scaled("Min"),
        avg_ns=scaled("Avg"),
        max_ns=scaled("Max"),
        priority=summary.get("P"),
        overflows=overflows,
        notes=tuple(notes),
        cycle_index=np.asarray(verbose_cycle, dtype=np.int64) if verbose else None,
    )


def find_cyclictest() -> str | None:
    """Path of the cyclictest binary, or None (then see :data:`CYCLICTEST_MISSING`)."""
    return shutil.which("cyclictest") or (
        "/usr/bin/cyclictest" if os.access("/usr/bin/cyclictest", os.X_OK) else None
    )


def _priority_permitted(binary: str, priority: int) -> str | None:
    """Probe ``cyclictest -p`` with one loop; None if permitted, else the reason."""
    try:
        proc = subprocess.run(
            [binary, "-p", str(priority), "-l", "1", "-i", "1000", "-q"],
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"{type(exc).__name__}: {exc}"
    if proc.returncode != 0:
        return (proc.stderr.strip() or proc.stdout.strip() or f"exit {proc.returncode}")[:200]
    return None


class CyclictestRun:
    """A cyclictest process running beside ours. Use :meth:`start`, then :meth:`stop`.

    Command: ``cyclictest -t 1 -i <period µs> -d 0 -v -q -N [-p prio] [-a cpu]``
    (one thread, absolute timer on CLOCK_MONOTONIC, per-wake-up samples in ns). No
    root-only option is required: ``-p`` is used only when asked for and a one-loop
    probe shows it is permitted; otherwise the run falls back to SCHED_OTHER and
    says so in ``notes``. Output goes to a temporary file (not a pipe, which would
    block cyclictest once full).
    """

    def __init__(
        self,
        proc: subprocess.Popen[bytes],
        period_ns: int,
        command: list[str],
        out_path: Path,
        err_path: Path,
        notes: list[str],
    ) -> None:
        self._proc = proc
        self.period_ns = period_ns
        self.command = tuple(command)
        self._out = out_path
        self._err = err_path
        self.notes = notes
        self._result: CyclictestResult | None = None
        self.started_ns: int | None = None  #: monotonic, just before the process started
        self.stopped_ns: int | None = None  #: monotonic, when it was asked to stop

    @classmethod
    def start(
        cls,
        period_s: float,
        *,
        priority: int | None = None,
        cpu: int | None = None,
        binary: str | None = None,
    ) -> CyclictestRun | None:
        """Start cyclictest at ``period_s`` (whole µs); None if it is not installed."""
        exe = binary or find_cyclictest()
        if exe is None:
            return None
        interval_us = round(period_s * 1e6)
        if interval_us < 1:
            raise ValueError(f"period_s too small for cyclictest: {period_s!r}")
        notes: list[str] = []
        cmd = [exe, "-t", "1", "-i", str(interval_us), "-d", "0", "-v", "-q", "-N"]
        if priority is not None:
            why = _priority_permitted(exe, priority)
            if why is None:
                cmd += ["-p", str(priority)]
            else:
                notes.append(f"cyclictest -p {priority} not permitted ({why}): SCHED_OTHER")
        if cpu is not None:
            cmd += ["-a", str(cpu)]
        fd_out, out_name = tempfile.mkstemp(prefix="cyclictest-", suffix=".out")
        started_ns = time.monotonic_ns()
        fd_err, err_name = tempfile.mkstemp(prefix="cyclictest-", suffix=".err")
        try:
            proc = subprocess.Popen(
                cmd, stdin=subprocess.DEVNULL, stdout=fd_out, stderr=fd_err,
                preexec_fn=preexec(),  # dies with us (hil.lifeline)
            )  # fmt: skip
        except OSError:
            Path(out_name).unlink(missing_ok=True)
            Path(err_name).unlink(missing_ok=True)
            raise
        finally:
            os.close(fd_out)
            os.close(fd_err)
        run = cls(proc, interval_us * 1000, cmd, Path(out_name), Path(err_name), notes)
        run.started_ns = started_ns
        return run

    @property
    def running(self) -> bool:
        return self._proc.poll() is None

    def stop(self, timeout_s: float = 5.0) -> CyclictestResult:
        """Stop it (SIGINT: it prints its summary), parse the output. Idempotent."""
        if self._result is not None:
            return self._result
        if self._proc.poll() is None:
            self.stopped_ns = time.monotonic_ns()
            self._proc.send_signal(signal.SIGINT)
            try:
                self._proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
                self.notes.append("cyclictest did not exit on SIGINT: killed")
        try:
            text = self._out.read_text(errors="replace")
            err = self._err.read_text(errors="replace").strip()
        finally:
            self._out.unlink(missing_ok=True)
            self._err.unlink(missing_ok=True)
        rc = self._proc.returncode
        parsed = parse_cyclictest(text, self.period_ns)
        notes = [*self.notes, *parsed.notes]
        if rc not in (0, -signal.SIGINT) and err:
            notes.append(f"cyclictest exit {rc}: {err[:300]}")
        self._result = CyclictestResult(
            **{
                **{f: getattr(parsed, f) for f in parsed.__dataclass_fields__},
                "command": self.command,
                "returncode": rc,
                "notes": tuple(notes),
                "started_ns": self.started_ns,
                "stopped_ns": self.stopped_ns,
            }
        )
        return self._result

    def __del__(self) -> None:  # never leave a cyclictest behind
        proc = getattr(self, "_proc", None)
        if proc is not None and proc.poll() is None:
            proc.kill()


def run_cyclictest(period_s: float, seconds: float, **kwargs: Any) -> CyclictestResult | None:
    """Blocking: run cyclictest for ``seconds`` at ``period_s``. None if not installed.

    ``kwargs`` go to :meth:`CyclictestRun.start` (``priority``, ``cpu``, ``binary``).
    """
    run = CyclictestRun.start(period_s, **kwargs)
    if run is None:
        return None
    try:
        time.sleep(seconds)
    finally:
        result = run.stop()
    return result


# -- cyclictest on our clock ---------------------------------------------------------------


#: Typical time from starting cyclictest to its thread's first clock reading here
#: (measured at I = 1 ms, where the stop bounds it to within 1 ms: 0.7-1.7 ms).
CYCLICTEST_STARTUP_NS = 2_000_000


def cyclictest_grid(result: CyclictestResult) -> I64:
    """Grid index of each verbose sample's deadline, counted from its first deadline.

    cyclictest (absolute ``clock_nanosleep``) sets the next deadline to ``next + I``
    and, after a wake-up ``L`` late, advances it until it is not in the past: the
    sample after one ``L`` late is ``max(1, ceil(L / I))`` deadlines on. Cycles it
    did not print (gaps in ``cycle_index``) are taken as on time (one deadline each).
    """
    L = np.maximum(np.asarray(result.lateness_ns, np.int64), 0)
    if L.size == 0:
        return np.zeros(0, np.int64)
    cyc = result.cycle_index
    if cyc is None or cyc.size != L.size:
        cyc = np.arange(L.size, dtype=np.int64)
    interval = max(1, int(result.period_ns))
    steps = np.maximum(1, -(-L // interval))  # ceil, at least one
    gaps = np.diff(cyc) - 1
    return int(cyc[0]) + np.concatenate([[0], np.cumsum(steps[:-1] + np.maximum(gaps, 0))])


def cyclictest_deadlines(result: CyclictestResult) -> tuple[I64, dict[str, Any]] | None:
    """Each verbose sample's deadline on our monotonic clock (ns), and how well it is known.

    The first deadline is one interval after cyclictest's thread read the clock,
    i.e. ``started_ns + I + delta`` with ``delta`` the (unknown, small) start-up
    time of the process. The end of the run bounds it: the last wake-up cyclictest
    counted has its deadline within one interval of ``stopped_ns`` (before it, or
    the one it was sleeping toward when asked to stop). Returns the deadlines, with
    ``delta`` = :data:`CYCLICTEST_STARTUP_NS` clipped into those bounds, and
    ``info``: ``anchor_ns``, ``delta_ns``, its bounds ``delta_min_ns``/
    ``delta_max_ns``, ``residual_ns`` (stop minus the last deadline at
    ``delta = 0``). None without samples or timestamps (parsed text).
    """
    if result.started_ns is None or result.lateness_ns.size == 0:
        return None
    interval = int(result.period_ns)
    grid = cyclictest_grid(result)
    anchor = int(result.started_ns) + interval
    info: dict[str, Any] = {"anchor_ns": anchor, "interval_ns": interval}
    delta = 0
    if result.stopped_ns is not None:
        last_c = int(result.cycle_index[-1]) if result.cycle_index is not None else grid.size - 1
        unprinted = max(0, (result.cycles or 0) - 1 - last_c)
        L_last = max(0, int(result.lateness_ns[-1]))
        final = int(grid[-1]) + (max(1, -(-L_last // interval)) + unprinted - 1 if unprinted else 0)
        residual = int(result.stopped_ns) - (anchor + final * interval)
        lo, hi = max(0, residual - interval), max(0, residual + interval)
        delta = min(max(CYCLICTEST_STARTUP_NS, lo), hi)
        info.update(residual_ns=residual, delta_min_ns=lo, delta_max_ns=hi, unprinted=unprinted)
        if residual + interval < 0:
            info["warning"] = "cyclictest's samples end after it was stopped: timeline unsure"
            delta = 0
    info["delta_ns"] = delta
    return anchor + delta + grid * interval, info


def trim_cyclictest(
    result: CyclictestResult, start_ns: int, end_ns: int
) -> tuple[CyclictestResult, dict[str, Any]]:
    """The samples whose deadline is in ``[start_ns, end_ns)`` (our monotonic clock).

    Used to compare cyclictest with our loop over the same window: cyclictest runs
    from before our processes start to after they end. Without a timeline (see
    :func:`cyclictest_deadlines`) the result is returned whole, with a note.
    """
    placed = cyclictest_deadlines(result)
    if placed is None:
        return result, {"trimmed": False, "why": "no timeline for the samples"}
    deadlines, info = placed
    keep = (deadlines >= start_ns) & (deadlines < end_ns)
    info.update(
        trimmed=True,
        samples_total=int(result.lateness_ns.size),
        samples_kept=int(keep.sum()),
        before=int((deadlines < start_ns).sum()),
        after=int((deadlines >= end_ns).sum()),
        window_ns=[int(start_ns), int(end_ns)],
    )
    cyc = result.cycle_index[keep] if result.cycle_index is not None else None
    notes = (
        *result.notes,
        f"trimmed to our loop's window: {info['samples_kept']} of {info['samples_total']} "
        f"samples (start-up offset {info['delta_ns'] / 1e6:.1f} ms, "
        f"±{(info.get('delta_max_ns', 0) - info.get('delta_min_ns', 0)) / 2e6:.1f} ms)",
    )
    trimmed = CyclictestResult(
        **{
            **{f: getattr(result, f) for f in result.__dataclass_fields__},
            "lateness_ns": result.lateness_ns[keep],
            "cycle_index": cyc,
            "notes": notes,
        }
    )
    return trimmed, info


# -- comparison ---------------------------------------------------------------------------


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
    (cyclictest's via :func:`missed_deadlines_equiv`); ``acceptance``: the issue's
    rule ``ours misses <= cyclictest late wake-ups + 1`` and the like-for-like rule
    ``ours misses <= cyclictest missed-deadline equivalent + 1``; ``samples``: the
    arrays (for :func:`plot_jitter`; dropped by :func:`to_json`); ``meta``.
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
    ratio: dict[str, float | None] = {}
    for key in COMPARED:
        den = s_ct[key] if s_ct is not None else math.nan
        ratio[key] = s_ours[key] / den if s_ct is not None and den > 0 else None
    late = {
        "ours": late_wakeups(ours, T),
        "cyclictest": None if ct is None else late_wakeups(ct, T),
    }
    missed = {
        "ours": ours_misses,
        "cyclictest": None if ct is None else missed_deadlines_equiv(ct, T),
    }
    acceptance: dict[str, bool | None] = {"issue_rule": None, "like_for_like": None}
    if ours_misses is not None and ct is not None:
        acceptance["issue_rule"] = ours_misses <= int(late["cyclictest"] or 0) + 1
        acceptance["like_for_like"] = ours_misses <= int(missed["cyclictest"] or 0) + 1
    compute = None if ours_compute_ns is None else np.asarray(ours_compute_ns, np.int64)
    return {
        "period_ns": T,
        "ours": s_ours,
        "cyclictest": s_ct,
        "compute": None if compute is None else summarize_ns(compute),
        "ratio": ratio,
        "late_wakeups": late,
        "missed_deadlines": missed,
        "acceptance": acceptance,
        "cyclictest_info": None
        if cyclictest is None
        else {
            "command": " ".join(cyclictest.command),
            "priority": cyclictest.priority,
            "cycles": cyclictest.cycles,
            "samples": cyclictest.samples,
            "notes": list(cyclictest.notes),
        },
        "meta": dict(meta or {}),
        "samples": {"ours_lateness_ns": ours, "cyclictest_lateness_ns": ct, "compute_ns": compute},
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


# -- presentation -----------------------------------------------------------------------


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
    if acc["issue_rule"] is not None:
        lines.append(
            f"acceptance: misses {missed['ours']} <= cyclictest late wake-ups "
            f"{late['cyclictest']} + 1: {'PASS' if acc['issue_rule'] else 'FAIL'}; "
            f"like-for-like <= {missed['cyclictest']} + 1: "
            f"{'PASS' if acc['like_for_like'] else 'FAIL'}"
        )
    info = report.get("cyclictest_info")
    if info is not None:
        lines.append(f"cyclictest: {info['command']}")
        lines.extend(f"  note: {n}" for n in info["notes"])
    lines.extend(f"note: {n}" for n in meta.get("notes", []))
    return "\n".join(lines)


def plot_jitter(report: dict[str, Any], path: str | Path) -> Path:
    """PNG: lateness histogram ours vs cyclictest (log x), and compute-time histogram."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    samples = report["samples"]
    T_us = report["period_ns"] / 1e3
    fig = Figure(figsize=(10, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    series = [
        ("ours", samples["ours_lateness_ns"]),
        ("cyclictest", samples["cyclictest_lateness_ns"]),
    ]
    present = [(n, np.maximum(np.asarray(v) / 1e3, 1e-3)) for n, v in series if v is not None]
    hi = max([float(v.max()) for _, v in present if v.size] + [T_us * 2])
    bins = np.logspace(-3, math.log10(hi) + 0.05, 90)
    for name, v in present:
        ax1.hist(v, bins=bins, histtype="step", label=f"{name} (n={v.size})")
    ax1.axvline(T_us, color="k", ls="--", lw=0.8, label="one period")
    ax1.set_xscale("log")
    ax1.set_yscale("log")
    ax1.set_xlabel("wake-up lateness [µs] (values < 1 ns shown at 1 ns)")
    ax1.set_ylabel("wake-ups")
    ax1.set_title("wake-up lateness")
    ax1.legend(fontsize=8)
    compute = samples.get("compute_ns")
    if compute is not None and np.asarray(compute).size:
        c = np.maximum(np.asarray(compute) / 1e3, 1e-3)
        cb = np.logspace(math.log10(c.min()), math.log10(max(c.max(), T_us)) + 0.05, 90)
        ax2.hist(c, bins=cb, histtype="step", color="C0")
        ax2.axvline(T_us, color="k", ls="--", lw=0.8)
        ax2.set_xscale("log")
        ax2.set_yscale("log")
    else:
        ax2.text(0.5, 0.5, "no compute samples", ha="center", transform=ax2.transAxes)
    ax2.set_xlabel("compute time per cycle [µs]")
    ax2.set_ylabel("cycles")
    ax2.set_title("compute time (ours)")
    fig.suptitle(f"timing at T = {report['period_ns'] / 1e6:g} ms")
    out = Path(path)
    fig.savefig(out, dpi=110)
    return out


# -- the empty-loop measurement --------------------------------------------------------


@dataclass
class EmptyLoopOptions:
    """Options of :func:`measure_empty_loop` (defaults: the firmware's defaults)."""

    spin_margin_s: float = 200e-6
    gc_policy: GcPolicy = "freeze"
    cpu_affinity: set[int] | None = None
    sched_fifo_priority: int | None = None
    cyclictest: bool = True
    cyclictest_cpu: int | None = None
    notes: list[str] = field(default_factory=list)


def measure_empty_loop(
    period_s: float, seconds: float, options: EmptyLoopOptions | None = None
) -> dict[str, Any]:
    """Run :class:`FixedRateLoop` with an empty step for ``seconds`` beside cyclictest.

    cyclictest runs at the same period and the same scheduling class as our loop
    (``-p`` = ``sched_fifo_priority`` if given and permitted). It is started just
    before and stopped just after our loop, so its window is slightly longer.
    Returns a :func:`compare` report; ``meta`` holds the loop's stats.
    """
    opt = options or EmptyLoopOptions()
    notes = list(opt.notes)
    ct_run: CyclictestRun | None = None
    if opt.cyclictest:
        ct_run = CyclictestRun.start(
            period_s, priority=opt.sched_fifo_priority, cpu=opt.cyclictest_cpu
        )
        if ct_run is None:
            notes.append(CYCLICTEST_MISSING)
        else:
            time.sleep(0.2)  # let it reach its loop
    capacity = math.ceil(seconds / period_s) + 16
    loop = FixedRateLoop(
        period_s,
        capacity,
        spin_margin_s=opt.spin_margin_s,
        gc_policy=opt.gc_policy,
        cpu_affinity=opt.cpu_affinity,
        sched_fifo_priority=opt.sched_fifo_priority,
    )
    ct: CyclictestResult | None = None
    try:
        t_end = time.monotonic_ns() + round(seconds * 1e9) + loop.period_ns
        stats = loop.run(lambda k, deadline_ns: deadline_ns < t_end)
    finally:
        if ct_run is not None:
            ct = ct_run.stop()
    rec = loop.records()
    rt = stats.realtime
    if rt is not None:
        sched = f"{rt.applied_policy} {rt.applied_priority}"
        notes += [e for e in (rt.affinity_error, rt.priority_error) if e]
    else:
        sched = "SCHED_OTHER"
    stats_d = asdict(stats)
    meta = {
        "seconds": seconds,
        "spin_margin_ns": stats.spin_margin_ns,
        "gc_policy": stats.gc_policy,
        "sched": sched,
        "loop": stats_d,
        "notes": notes,
    }
    return compare(
        rec.wake_lateness_ns(),
        ct,
        period_ns=loop.period_ns,
        ours_misses=stats.misses,
        ours_compute_ns=rec.compute_ns,
        meta=meta,
    )


_DURATION = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?\d+)?)\s*(s|ms|us|µs|ns)?\s*$")


def parse_duration(text: str) -> float:
    """``"1ms"``, ``"500us"``, ``"0.01"`` (seconds), ``"2s"`` -> seconds."""
    m = _DURATION.match(text)
    if not m:
        raise ValueError(f"not a duration: {text!r} (e.g. 1ms, 500us, 0.01)")
    scale = {None: 1.0, "s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9}[m.group(2)]
    return float(m.group(1)) * scale


def _duration_arg(text: str) -> float:
    try:
        return parse_duration(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.timing.analysis --period 1ms --seconds 30``: empty loop beside cyclictest."""
    p = argparse.ArgumentParser(
        prog="python -m hil.timing.analysis",
        description="Empty FixedRateLoop beside cyclictest at the same period; prints "
        "wake-up lateness percentiles (µs), ratios ours/cyclictest and miss counts.",
    )
    p.add_argument("--period", type=_duration_arg, default=0.001, help="e.g. 1ms (default)")
    p.add_argument("--seconds", type=float, default=30.0, help="run length (default 30)")
    p.add_argument("--spin-margin", type=_duration_arg, default=200e-6, help="default 200us")
    p.add_argument("--gc", choices=("freeze", "disable", "off"), default="freeze")
    p.add_argument("--cpu", type=int, action="append", help="pin our loop to CPU (repeatable)")
    p.add_argument("--fifo", type=int, metavar="PRIO", help="SCHED_FIFO priority (both)")
    p.add_argument("--cyclictest-cpu", type=int, help="pin cyclictest to CPU")
    p.add_argument("--no-cyclictest", action="store_true")
    p.add_argument("--plot", type=Path, help="write the jitter PNG here")
    p.add_argument("--json", type=Path, help="write the report (without samples) here")
    args = p.parse_args(argv)
    opt = EmptyLoopOptions(
        spin_margin_s=args.spin_margin,
        gc_policy=args.gc,
        cpu_affinity=set(args.cpu) if args.cpu else None,
        sched_fifo_priority=args.fifo,
        cyclictest=not args.no_cyclictest,
        cyclictest_cpu=args.cyclictest_cpu,
    )
    report = measure_empty_loop(args.period, args.seconds, opt)
    print(format_table(report))
    if args.plot:
        print(f"plot: {plot_jitter(report, args.plot)}")
    if args.json:
        args.json.write_text(json.dumps(to_json(report), indent=2) + "\n")
        print(f"json: {args.json}")
    if opt.cyclictest and report["cyclictest"] is None:
        print(CYCLICTEST_MISSING, file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
