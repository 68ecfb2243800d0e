"""cyclictest's samples on our monotonic clock, and trimmed to our loop's window.

cyclictest runs from before our processes start to after they end; to compare the
same window its deadline grid is rebuilt from its own skip rule and placed on our clock.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.timing.cyclictest import CyclictestResult
from hil.timing.summary import I64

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
    out: np.ndarray = int(cyc[0]) + np.concatenate(
        [[0], np.cumsum(steps[:-1] + np.maximum(gaps, 0))]
    )
    return out.astype(np.int64, copy=False)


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
