"""HdrHistogram summaries of nanosecond samples, printed in microseconds.

Units: every function takes nanoseconds (integers, as recorded by
:class:`firmware.scheduler.FixedRateLoop`); summaries print **microseconds** (floats).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from hdrh.histogram import HdrHistogram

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
