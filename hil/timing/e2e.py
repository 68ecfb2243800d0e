"""End-to-end latency: from a torque send to the first estimates that reflect it.

The emulator records, for every estimate it sends, how many torque commands of that
axis its state has integrated (``emulator_timing.npz``); the firmware records every
estimate it receives (``timing.npz``). Matched per axis by payload in bus order,
they give the strict ``e2e`` (at the bus) and ``e2e_read`` (read by the firmware).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from hil.timing.summary import I64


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


def strict_e2e(
    z: dict[str, np.ndarray], emu: dict[str, np.ndarray] | None, notes: list[str]
) -> tuple[I64 | None, I64 | None, dict[str, Any]]:
    """``(e2e, e2e_read, e2e_matching)`` of a run's records (None without the emulator's).

    What is worth saying (clock disagreement, unmatched estimates, no records) joins
    ``notes``.
    """
    if emu is None or "rx_side" not in z or "est_side" not in emu:
        notes.append("no emulator estimate records: strict e2e not computed")
        return None, None, {"available": False}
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
    return e2e, e2e_read, matching
