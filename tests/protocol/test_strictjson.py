"""Summaries are strict JSON: no NaN/Infinity; a non-finite value is named, not dropped."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from protocol.strictjson import dumps, loads_strict

ROOT = Path(__file__).resolve().parents[2]


def test_non_finite_values_are_null_and_named() -> None:
    doc = {"max": math.inf, "a": [1.0, math.nan, np.float32(-np.inf)], "ok": np.float64(2.5),
           "n": np.int64(3), "flag": np.bool_(True), "nested": {"cost": float("nan")}}  # fmt: skip
    text = dumps(doc)
    out = loads_strict(text)  # a parser that refuses NaN/Infinity accepts it
    assert out["max"] is None and out["a"] == [1.0, None, None] and out["ok"] == 2.5
    assert out["n"] == 3 and out["flag"] is True
    assert out["non_finite"] == {
        "count": 4,
        "fields": {"max": "inf", "a[1]": "nan", "a[2]": "-inf", "nested.cost": "nan"},
    }
    assert "non_finite" not in loads_strict(dumps({"x": 1.0}))  # only when there is one
    with pytest.raises(ValueError, match="not JSON"):
        loads_strict(json.dumps({"x": math.inf}))  # what json.dumps writes by default


# what may call json.dumps directly: not a summary, or a round trip of finite config
ALLOWED = {
    "protocol/strictjson.py": "the strict encoder itself (allow_nan=False)",
    "hil/montecarlo/campaign.py": "deep copies of finite configuration (json round trips)",
    "hil/recording/channels.py": "an MCAP channel's JSON schema (no numbers)",
    "hil/timing/vizbench.py": "a WebSocket subscribe message (no numbers)",
}


def test_every_json_writer_goes_through_the_strict_encoder() -> None:
    found = {}
    for pkg in ("firmware", "plant_emulator", "protocol", "hil"):
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).as_posix()
            n = len(re.findall(r"(?<![\w.])json\.dumps?\(", path.read_text()))
            if n:
                found[rel] = n
    assert set(found) <= set(ALLOWED), {k: v for k, v in found.items() if k not in ALLOWED}
