"""hil.timing.summary: HdrHistogram summaries of nanosecond samples, in µs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.timing.summary import PERCENTILES, summarize_ns


def test_summarize_matches_numpy_within_hdr_precision() -> None:
    rng = np.random.default_rng(7)
    v = np.concatenate([rng.integers(0, 1000, 5000), rng.lognormal(11, 2, 20_000).astype(np.int64)])
    v = np.clip(v, 0, 5 * 10**9)
    s = summarize_ns(v)
    assert s["count"] == v.size
    for key, p in PERCENTILES.items():
        exact = float(np.percentile(v, p, method="inverted_cdf"))
        assert s[key] * 1e3 == pytest.approx(exact, rel=1e-3, abs=1.0), key
    assert s["max"] * 1e3 == v.max() and s["min"] * 1e3 == v.min()
    assert s["mean"] * 1e3 == pytest.approx(v.mean())
    assert s["negative"] == s["over_range"] == 0


def test_summarize_units_are_microseconds_and_clamping_is_counted() -> None:
    s = summarize_ns([1_000, 1_000, 1_000, -5, 20 * 10**9])
    assert s["p50"] == pytest.approx(1.0, rel=1e-3)
    assert s["negative"] == 1 and s["over_range"] == 1
    assert s["min"] == -0.005 and s["max"] == 20e6


def test_summarize_empty() -> None:
    s = summarize_ns([])
    assert s["count"] == 0 and math.isnan(s["p50"]) and math.isnan(s["max"])
