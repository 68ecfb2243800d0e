"""``dualcan jitter``: the realtime dry run, timed cycle by cycle, beside cyclictest.

One run = the HIL dry run of :func:`hil.launcher.run_hil` with ``clock="realtime"``
(emulator and controller processes on the chosen bus) while ``cyclictest`` runs at
the same period (:class:`hil.timing.cyclictest.CyclictestRun`). Afterwards the firmware's
per-cycle records (``timing.npz``) and the emulator's per-estimate records
(``emulator_timing.npz``) are turned into one report (``jitter.json``, a text
table, ``jitter.png``): :mod:`hil.timing.report` (definitions there; see
``docs/timing.md``). :func:`reanalyse` rebuilds the report of an earlier run.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.timing.cyclictest import (
    CYCLICTEST_MISSING,
    CyclictestResult,
    CyclictestRun,
    find_cyclictest,
)
from hil.timing.options import JitterOptions
from hil.timing.plot import plot_report
from hil.timing.report import build_report, load_npz, to_json
from protocol import strictjson

if TYPE_CHECKING:
    from hil.launcher import RunOptions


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
        found = find_cyclictest()
    if found is None:
        notes.append(CYCLICTEST_MISSING)
        return None, "missing"
    cpu = cyclictest_cpu(opts)
    if cpu is not None and opts.cyclictest_cpu is None:
        notes.append(f"cyclictest on CPU {cpu}, the loop's (--affinity): both see its stalls")
    run = CyclictestRun.start(opts.period, priority=opts.fifo, cpu=cpu, binary=found)
    if run is None:  # pragma: no cover - found above
        notes.append(CYCLICTEST_MISSING)
        return None, "missing"
    return run, "running"


def cyclictest_cpu(opts: JitterOptions) -> int | None:
    """cyclictest's CPU: ``--cyclictest-cpu``; else the loop's, when ``--affinity`` pins
    the loop to one CPU, so that both see the stalls of one virtual CPU and the
    like-for-like rule compares them (docs/timing.md, "cyclictest beside our loop");
    else not pinned."""
    if opts.cyclictest_cpu is not None:
        return opts.cyclictest_cpu
    if opts.affinity is not None and len(opts.affinity) == 1:
        return opts.affinity[0]
    return None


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
    if opts.feedback is not None:
        flags += ["--feedback", opts.feedback]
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
    from hil.launcher import run_hil
    from hil.outdir import new_run_dir

    out = Path(opts.out) if opts.out else new_run_dir(default_out(opts))
    out.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    load_before = _loadavg()
    ropts = _run_options(opts, out)
    ct_run, ct_status = _start_cyclictest(opts, notes)
    ct: CyclictestResult | None = None
    try:
        code, summary = run_hil(ropts)
    finally:
        if ct_run is not None:
            ct = ct_run.stop()
    load_after = _loadavg()
    if ct is not None:  # the raw samples, untrimmed, for a second look
        _save_cyclictest(out / "cyclictest.npz", ct)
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


def _run_options(opts: JitterOptions, out: Path) -> RunOptions:
    """The realtime dry run of ``opts``, its emulator recording its estimates' timing."""
    from hil.launcher import RunOptions

    emu_timing = out / "emulator_timing.npz"
    return RunOptions(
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
        bitrate=opts.bitrate,
        direct=opts.direct,
        extra_controller=tuple(_controller_flags(opts)),
        extra_emulator=(
            "--timing-out",
            str(emu_timing),
            "--timing-seconds",
            f"{opts.seconds + 60:g}",
            *(("--hardware", opts.hardware) if opts.hardware is not None else ()),
            *_twin_flags(opts),
        ),
    )


def twin_priority(opts: JitterOptions) -> int | None:
    """The twin's SCHED_FIFO priority for ``--fifo PRIO``: one below the loop's (at
    least 1), so that its broadcasts keep their instants as a drive's timer does and the
    firmware under test still comes first; None without ``--fifo``, or when the config's
    ``[emulator] sched_fifo_priority`` decides (docs/timing.md, "The twin's broadcasts
    under ``--fifo``")."""
    from hil.runconfig import load_table

    if opts.fifo is None or "sched_fifo_priority" in load_table(opts.config, "emulator"):
        return None
    return max(1, opts.fifo - 1)


def _twin_flags(opts: JitterOptions) -> tuple[str, ...]:
    prio = twin_priority(opts)
    return () if prio is None else ("--fifo", str(prio))


def _save_cyclictest(path: Path, ct: CyclictestResult) -> None:
    np.savez(path, lateness_ns=ct.lateness_ns, period_ns=ct.period_ns,
             cycle_index=ct.cycle_index if ct.cycle_index is not None else np.zeros(0),
             started_ns=ct.started_ns or 0, stopped_ns=ct.stopped_ns or 0,
             cycles=ct.cycles or 0)  # fmt: skip


def _write(report: dict[str, Any], out: Path, plot: bool) -> None:
    if plot and report.get("_samples") is not None:
        report["files"]["png"] = str(plot_report(report, out / "jitter.png"))
    (out / "jitter.json").write_text(strictjson.dumps(to_json(report)) + "\n")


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
    raw = load_npz(out / "cyclictest.npz")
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


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover
        return None
