"""The text output of ``dualcan replay``: the header naming what ran, and the verdict lines."""

from __future__ import annotations

import numpy as np

from hil.replay.engine import Replayed
from hil.replay.verdict import by_reason, reason_name, to_json


def fmt_torque(x: float) -> str:
    """A float32 torque, shortest form that reads back as the same float32."""
    return str(np.float32(x))


def origin(sources: dict[str, str]) -> str:
    """'from summary.json' or 'mode from command line, seed from default, ...'."""
    names = ("mode", "seed", "scenario", "period")
    where = {sources.get(n, "default") for n in names}
    if len(where) == 1:
        return f"from {where.pop()}"
    return ", ".join(f"{n} from {sources.get(n, 'default')}" for n in names)


def header(run: Replayed, log: str) -> str:
    """One line: the log, the clock, the settings and where each came from."""
    st, src = run.settings, run.settings.sources
    return (
        f"replay {log}: {run.clock} ({src.get('clock', 'default')}), mode {st.mode}, "
        f"seed {st.seed}, scenario {st.scenario}, T = {run.cfg.T * 1e3:g} ms "
        f"({origin(src)}); firmware config: {st.config or 'defaults'}"
        + (f" ({src['config']})" if st.config else "")
        + (
            f"; torque limit {st.torque_limit:g} N·m ({src['torque_limit']})"
            if st.torque_limit is not None
            else ""
        )
    )


def verdict_lines(run: Replayed, strict: bool) -> list[str]:
    """The verdict: the realtime comparison, the match, or the first mismatch."""
    res, clock = run.result, run.clock
    summary = to_json(res)
    mm = res.mismatches
    n = len(res.steps)
    lines: list[str] = []
    if clock == "realtime" and res.exact:
        counts = ", ".join(f"{v} {k}" for k, v in by_reason(res).items())
        lines.append(
            f"realtime log: {n} steps replayed on the firmware's Controller_Instant frames "
            f"(deadline, sampling decision, the estimates it ran on): {counts}; "
            f"{res.skipped_deadlines} deadline(s) skipped"
        )
        if not mm:
            lines.append(f"match: {n} steps, torques and decisions bit-identical")
    elif clock == "realtime":
        ident = f" ({res.identified} with the node's input identified from the log)"
        lines.append(
            f"realtime log: {n} steps; bit-identity is not expected (the core ran on the "
            "newest estimates the node had read at each deadline, which the log does not "
            f"record): |Δτ| max {summary['max_abs_diff']:.4g} N·m, median "
            f"{summary['median_abs_diff']:.4g} N·m; {n - len(mm)} of {n} steps bit-identical"
            + (ident if res.identified else "")
            + (f", the first difference at step {mm[0].k}" if mm else "")
        )
    if not mm:
        if clock == "lockstep":
            lines.append(f"match: {n} steps, torques bit-identical")
    elif clock == "lockstep" or res.exact or strict:
        s = mm[0]
        exp = tuple(fmt_torque(v) for v in summary["first_mismatch"]["expected"])
        got = tuple(fmt_torque(v) for v in summary["first_mismatch"]["got"])
        lines.append(
            f"mismatch at step {s.k}: expected (τr, τl) = ({exp[0]}, {exp[1]}), "
            f"got ({got[0]}, {got[1]})"
            + (f" at deadline {s.deadline} ({reason_name(s)})" if res.exact else "")
            + (f" [replayed core fault: {s.fault}]" if s.fault else "")
        )
        if s.why:
            lines.append(f"why: {s.why}")
        lines.append(
            f"{len(mm)} of {n} steps differ; max |Δτ| {summary['max_abs_diff']:.4g} N·m "
            "(expected: the torques in the log; got: this firmware's)"
        )
    return lines
