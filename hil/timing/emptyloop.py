"""The empty-loop measurement: an empty :class:`FixedRateLoop` beside cyclictest.

``python -m hil.timing.emptyloop --period 1ms --seconds 30`` (the measurement of
``docs/timing.md``): wake-up lateness percentiles (µs), ratios ours/cyclictest and
miss counts, as a table, and optionally a PNG and a JSON report.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from firmware.looprecords import LoopStats
from firmware.scheduler import FixedRateLoop, GcPolicy
from hil.timing.compare import compare, to_json
from hil.timing.cyclictest import (
    CYCLICTEST_MISSING,
    CyclictestResult,
    CyclictestRun,
)
from hil.timing.duration import duration_arg
from hil.timing.plot import plot_jitter
from hil.timing.table import format_table
from protocol import strictjson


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


def _start_cyclictest(
    period_s: float, opt: EmptyLoopOptions, notes: list[str]
) -> CyclictestRun | None:
    if not opt.cyclictest:
        return None
    ct_run = CyclictestRun.start(period_s, priority=opt.sched_fifo_priority, cpu=opt.cyclictest_cpu)
    if ct_run is None:
        notes.append(CYCLICTEST_MISSING)
    else:
        time.sleep(0.2)  # let it reach its loop
    return ct_run


def _meta(seconds: float, stats: LoopStats, notes: list[str]) -> dict[str, Any]:
    """The loop's stats and scheduling for the report's ``meta``; its errors join ``notes``."""
    rt = stats.realtime
    if rt is not None:
        sched = f"{rt.applied_policy} {rt.applied_priority}"
        notes += [e for e in (rt.affinity_error, rt.priority_error) if e]
    else:
        sched = "SCHED_OTHER"
    stats_d = asdict(stats)
    return {
        "seconds": seconds,
        "spin_margin_ns": stats.spin_margin_ns,
        "gc_policy": stats.gc_policy,
        "sched": sched,
        "loop": stats_d,
        "notes": notes,
    }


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
    ct_run = _start_cyclictest(period_s, opt, notes)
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
    return compare(
        rec.wake_lateness_ns(),
        ct,
        period_ns=loop.period_ns,
        ours_misses=stats.misses,
        ours_compute_ns=rec.compute_ns,
        meta=_meta(seconds, stats, notes),
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.timing.emptyloop --period 1ms --seconds 30``: empty loop beside
    cyclictest."""
    p = argparse.ArgumentParser(
        prog="python -m hil.timing.emptyloop",
        description="Empty FixedRateLoop beside cyclictest at the same period; prints "
        "wake-up lateness percentiles (µs), ratios ours/cyclictest and miss counts.",
    )
    p.add_argument("--period", type=duration_arg, default=0.001, help="e.g. 1ms (default)")
    p.add_argument("--seconds", type=float, default=30.0, help="run length (default 30)")
    p.add_argument("--spin-margin", type=duration_arg, default=200e-6, help="default 200us")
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
        args.json.write_text(strictjson.dumps(to_json(report)) + "\n")
        print(f"json: {args.json}")
    if opt.cyclictest and report["cyclictest"] is None:
        print(CYCLICTEST_MISSING, file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
