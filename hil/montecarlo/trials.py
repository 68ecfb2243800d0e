"""One trial where it runs (any executor's worker): one BLAS thread, the worker's
lifeline to its parent, and the trial run into its ``results.csv`` row."""

from __future__ import annotations

import ctypes
import math
import time
from typing import Any

from hil.montecarlo.campaign import TrialSpec
from hil.montecarlo.results import format_row
from hil.trial import run_trial

_blas_limited = False


def limit_blas_threads(n: int = 1) -> bool:
    """Limit OpenBLAS to ``n`` threads in this process (ctypes; False if not found).

    One trial per core is the parallelism: a BLAS thread pool on top of it only
    oversubscribes the cores. It also makes results independent of where a trial
    runs: OpenBLAS's threaded and single-threaded paths round differently (the
    same trial's cost differs in the 9th digit), so every executor runs trials
    single-threaded.
    """
    found = False
    try:
        with open("/proc/self/maps", encoding="utf-8") as fh:
            libs = {line.split()[-1] for line in fh if "openblas" in line.lower()}
    except OSError:
        libs = set()
    for path in sorted(libs):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in (
            "scipy_openblas_set_num_threads64_",
            "scipy_openblas_set_num_threads",
            "openblas_set_num_threads64_",
            "openblas_set_num_threads",
        ):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn(ctypes.c_int(n))
                found = True
                break
    return found


def worker_init(parent: int | None = None) -> None:
    """Process-pool initializer: Ctrl-C is the parent's business; one BLAS thread; the
    worker dies with its parent ``parent`` (SIGKILL, whatever killed the parent)."""
    import signal

    from hil.lifeline import die_with_parent

    die_with_parent(signal.SIGKILL, parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    global _blas_limited
    limit_blas_threads(1)
    _blas_limited = True


def _row(spec: TrialSpec, outcome: dict[str, Any]) -> dict[str, str]:
    """The ``results.csv`` row of ``spec``'s trial: which trial it is, then its outcome."""
    return format_row(
        {
            "trial": spec.trial,
            "seed": spec.seed,
            "mode": spec.mode,
            "sweep_param": spec.sweep_param,
            "sweep_value": spec.sweep_value,
            **outcome,
        }
    )


def run_one(spec: TrialSpec) -> dict[str, str]:
    """Run one trial and return its ``results.csv`` row (strings, exactly as written).

    Never raises for a trial's own failure: an exception becomes a row with cost
    NaN and ``fault = "exception: …"``, counted as an error in the summary.
    """
    global _blas_limited
    if not _blas_limited:
        limit_blas_threads(1)
        _blas_limited = True
    t0, c0 = time.perf_counter(), time.thread_time()
    try:
        res = run_trial(
            spec.mode,  # type: ignore[arg-type]
            spec.seed,
            scenario=spec.scenario,
            controller_overrides=spec.overrides,
            hardware=spec.hardware,
        )
    except Exception as exc:  # a bug, not a divergence: keep it visible
        return _row(
            spec,
            {
                "cost": math.nan,
                "capped": False,
                "diverged": False,
                "diverged_at": None,
                "final_error": math.nan,
                "max_torque": math.nan,
                "wall_time": time.perf_counter() - t0,
                "cpu_time": time.thread_time() - c0,
                "fault": f"exception: {type(exc).__name__}: {exc}".replace("\n", " "),
            },
        )
    return _row(
        spec,
        {
            "cost": res.cost,
            "capped": res.diverged,  # hil.trial caps every diverged trial
            "diverged": res.diverged,
            "diverged_at": res.diverged_at,
            "final_error": res.final_error,
            "max_torque": res.max_torque,
            "wall_time": res.wall_time,
            "cpu_time": time.thread_time() - c0,
            "fault": res.fault,
        },
    )
