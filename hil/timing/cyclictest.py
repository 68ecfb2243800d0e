"""cyclictest (Debian rt-tests) beside our loop: running it and parsing its output.

- :class:`CyclictestRun`: ``cyclictest`` as a subprocess beside our run, same period,
  one thread, per-wake-up samples (``-v -N``); non-blocking
  :meth:`~CyclictestRun.start` / :meth:`~CyclictestRun.stop`. :func:`run_cyclictest`
  is the blocking form. Both return ``None`` when cyclictest is not installed.
- :func:`parse_cyclictest`: its verbose samples, histogram and summary line.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.lifeline import preexec
from hil.timing.summary import I64

CYCLICTEST_MISSING = "cyclictest not found: install Debian rt-tests"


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


@dataclass
class _Lines:
    """What the lines of cyclictest's output held for one thread (see :func:`parse_cyclictest`)."""

    thread: int
    verbose: list[int] = field(default_factory=list)
    verbose_cycle: list[int] = field(default_factory=list)
    hist_values: list[int] = field(default_factory=list)
    hist_counts: list[int] = field(default_factory=list)
    summary: dict[str, int] = field(default_factory=dict)
    hist_summary: dict[str, int] = field(default_factory=dict)
    overflows: int = 0
    in_hist: bool = False

    def read(self, line: str) -> None:
        """Take one line: a ``#`` line, a verbose sample, the ``T:`` line or a bucket."""
        thread = self.thread
        stripped = line.strip()
        if stripped.startswith("#"):
            self._comment(stripped)
            return
        m = _VERBOSE.match(line)
        if m:
            if int(m.group(1)) == thread:
                self.verbose.append(int(m.group(3)))
                self.verbose_cycle.append(int(m.group(2)))
            return
        if stripped.startswith("T:"):
            fields = dict(_FIELDS.findall(stripped))
            if int(fields.get("T", "-1")) == thread:
                self.summary = {k: int(v) for k, v in fields.items()}
            return
        if self.in_hist:
            mh = _HIST.match(line)
            if mh:
                cols = mh.group(2).split()
                if len(cols) > thread and int(cols[thread]):
                    self.hist_values.append(int(mh.group(1)))
                    self.hist_counts.append(int(cols[thread]))

    def _comment(self, stripped: str) -> None:
        """A ``#`` line: the histogram's start, its overflows or its summary lines."""
        thread = self.thread
        if stripped.startswith("# Histogram Overflows"):
            nums = re.findall(r"\d+", stripped.split(":", 1)[-1])
            if len(nums) > thread:
                self.overflows = int(nums[thread])
            self.in_hist = False
            return
        if stripped.rstrip(":") == "# Histogram":
            self.in_hist = True
            return
        key = _HIST_SUMMARY.get(stripped[1:].split(":", 1)[0].strip())
        if key is not None:
            self.in_hist = False
            nums = re.findall(r"-?\d+", stripped.split(":", 1)[-1])
            if len(nums) > thread:
                self.hist_summary[key] = int(nums[thread])

    def samples(self, unit_ns: int, notes: list[str]) -> I64:
        """The verbose samples if any, else the histogram expanded (ns); notes what it used."""
        if self.verbose:
            samples = np.asarray(self.verbose, dtype=np.int64) * unit_ns
            if self.hist_values:
                notes.append("both verbose samples and a histogram found: used the samples")
            return samples
        if self.hist_values:
            if self.overflows:
                notes.append(f"{self.overflows} samples above the histogram range are not included")
            return np.repeat(np.asarray(self.hist_values, np.int64) * unit_ns, self.hist_counts)
        notes.append("no samples in the cyclictest output")
        return np.zeros(0, np.int64)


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
    lines = _Lines(thread)
    for line in text.splitlines():
        lines.read(line)
    notes: list[str] = []
    samples = lines.samples(unit_ns, notes)
    verbose, summary = lines.verbose, lines.summary
    for key, value in lines.hist_summary.items():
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
        overflows=lines.overflows,
        notes=tuple(notes),
        cycle_index=np.asarray(lines.verbose_cycle, dtype=np.int64) if verbose else None,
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
