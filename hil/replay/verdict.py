"""The verdict of a replay: its exit code and its machine-readable (JSON) form."""

from __future__ import annotations

import statistics
from typing import Any

from firmware.sampling import INTERVAL_REASONS
from hil.replay.engine import Replayed
from hil.replay.log import bits_f32
from hil.replay.steps import ReplayResult, Step


def exit_code(res: ReplayResult, clock: str, strict: bool) -> int:
    """1 if the torques differ and that is a regression, else 0."""
    # lockstep, and realtime on Controller_Instant frames: any difference is a
    # regression; realtime inferred from the frames alone: only with --strict
    return 1 if res.mismatches and (clock == "lockstep" or res.exact or strict) else 0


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
            "deadline": first.deadline,
            "reason": reason_name(first),
            "why": first.why,
        },
        "mismatch_steps": [s.k for s in mm[:limit]],
        "max_abs_diff": max(d) if d else 0.0,
        "median_abs_diff": statistics.median(d) if d else 0.0,
        # realtime: on Controller_Instant frames (exact) or inferred (a comparison);
        # a lockstep replay is always exact
        **(
            {"exact": res.exact, "by_reason": by_reason(res) if res.exact else None}
            if res.clock == "realtime"
            else {}
        ),
        "skipped_deadlines": res.skipped_deadlines,
        "identified_steps": res.identified,
        "notes": res.notes,
    }


def reason_name(step: Step) -> str | None:
    """The sampling decision a realtime step was replayed with, by name."""
    return INTERVAL_REASONS[step.reason] if 0 <= step.reason < len(INTERVAL_REASONS) else None


def by_reason(res: ReplayResult) -> dict[str, int]:
    """Steps per sampling decision (realtime on Controller_Instant frames)."""
    out: dict[str, int] = {}
    for s in res.steps:
        name = reason_name(s) or "unknown"
        out[name] = out.get(name, 0) + 1
    return out


def json_document(run: Replayed, log: str, code: int) -> dict[str, Any]:
    """What ``dualcan replay --json`` prints: the verdict, the settings and every note."""
    st = run.settings
    settings = {
        "mode": st.mode,
        "seed": st.seed,
        "scenario": st.scenario,
        "T": run.cfg.T,
        "clock": run.clock,
        "config": st.config,
        "torque_limit": st.torque_limit,
        "sources": st.sources,
    }
    return {
        "ok": code == 0,
        "exit_code": code,
        "log": log,
        "settings": settings,
        **to_json(run.result),
        "notes": run.notes,
        "frames": run.log.frames,
    }
