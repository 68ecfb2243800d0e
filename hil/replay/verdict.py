"""The verdict of a replay in machine-readable (JSON) form."""

from __future__ import annotations

import statistics
from typing import Any

from hil.replay.log import bits_f32
from hil.replay.steps import ReplayResult


def to_json(res: ReplayResult, limit: int = 100) -> dict[str, Any]:
    """Machine-readable summary of a :class:`ReplayResult`."""
    mm = res.mismatches
    d = res.diffs()
    first = mm[0] if mm else None

    def pair(bits: Any) -> list[float]:
        return [bits_f32(b) for b in bits]

    return {
        "clock": res.clock,
        "steps": len(res.steps),
        "bit_identical": not mm and bool(res.steps),
        "mismatching_steps": len(mm),
        "first_mismatch": None
        if first is None
        else {
            "step": first.k,
            "expected": pair(first.expected),
            "got": pair(first.got),
            "expected_bits": [f"{b:08x}" for b in first.expected if b is not None],
            "got_bits": [f"{b:08x}" for b in first.got],
            "inputs": list(first.inputs),
            "core_fault": first.fault,
        },
        "mismatch_steps": [s.k for s in mm[:limit]],
        "max_abs_diff": max(d) if d else 0.0,
        "median_abs_diff": statistics.median(d) if d else 0.0,
        "skipped_deadlines": res.skipped_deadlines,
        "identified_steps": res.identified,
        "notes": res.notes,
    }
