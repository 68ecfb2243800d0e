"""Durations as typed on a command line: ``1ms``, ``500us``, ``0.01`` (seconds)."""

from __future__ import annotations

import argparse
import re

_DURATION = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?\d+)?)\s*(s|ms|us|µs|ns)?\s*$")


def parse_duration(text: str) -> float:
    """``"1ms"``, ``"500us"``, ``"0.01"`` (seconds), ``"2s"`` -> seconds."""
    m = _DURATION.match(text)
    if not m:
        raise ValueError(f"not a duration: {text!r} (e.g. 1ms, 500us, 0.01)")
    scale = {None: 1.0, "s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9}[m.group(2)]
    return float(m.group(1)) * scale


def duration_arg(text: str) -> float:
    try:
        return parse_duration(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
