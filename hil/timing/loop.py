"""The loop analysis of a run's records: accounting, drift, miss runs, the injected stall.

From the firmware's per-cycle records (``timing.npz``) and the loop's counters
(``LoopStats`` in ``controller.json``): every grid deadline was run or skipped
(``cycles + skipped == deadlines_elapsed``, ``misses = missed_cycles + skipped``),
and every deadline is on ``t0 + k·T`` (no drift).
"""

from __future__ import annotations

from typing import Any

import numpy as np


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


def analyse_loop(
    z: dict[str, np.ndarray], loop: dict[str, Any], planned: int | None = None
) -> dict[str, Any]:
    """Accounting and drift from the loop's records and counters.

    ``planned``: the deadlines the run was to cover (``seconds / T``), when it ran to
    its end; then every one of them must have been run or skipped: the last executed
    cycle is the planned last, or a stall skipped past the end (the loop then counts
    the skipped deadlines from there on, ``trailing_skipped``).
    """
    acc = _accounting(z, loop, planned)
    missed = z["loop_missed"].astype(bool)
    skipped = z["loop_skipped"].astype(np.int64)
    return {
        "accounting": acc,
        "drift": _drift(z, loop),
        "miss_runs": miss_runs_ours(missed, skipped, acc["trailing_skipped"] or 0),
    }


def _accounting(
    z: dict[str, np.ndarray], loop: dict[str, Any], planned: int | None
) -> dict[str, Any]:
    """The loop's counters, checked against its own records and the clock."""
    T = int(loop["period_ns"])
    t0 = int(loop["t0_ns"])
    k = z["loop_k"].astype(np.int64)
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
    return acc


def _drift(z: dict[str, np.ndarray], loop: dict[str, Any]) -> dict[str, Any]:
    """Every deadline on ``t0 + k·T``, and whether the lateness grows over the run."""
    T = int(loop["period_ns"])
    t0 = int(loop["t0_ns"])
    k = z["loop_k"].astype(np.int64)
    deadline = z["loop_deadline_ns"].astype(np.int64)
    wake = z["loop_wake_ns"].astype(np.int64)
    lat = z["loop_lateness_ns"].astype(np.int64)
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
    return drift


def injected_stall(z: dict[str, np.ndarray], cfg: dict[str, Any]) -> dict[str, Any] | None:
    """The cycle the controller's ``--inject-stall`` hook stalled, as recorded (None: none)."""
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
