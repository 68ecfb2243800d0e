"""What a finished run leaves: ``summary.json`` (the cost from the truth on the
firmware's grid, frames, processes, safety), ``run.mcap``, ``path.png``, and the exit
code of the orchestrating commands."""

from __future__ import annotations

import math
import subprocess
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from firmware.faults import Fault
from hil.bitrate import bus_load_section
from hil.grid import evaluate_truth, reference_path
from hil.launcher.canlog import describe_torque_verdict, log_frames, torque_verdict
from hil.launcher.options import RunOptions
from hil.launcher.processes import describe, read_json, recorder_result, tail
from hil.launcher.supervise import Outcome
from protocol import strictjson

#: exit code of a run stopped by SIGINT/SIGTERM (128 + SIGINT, as a shell reports it)
INTERRUPTED_EXIT = 130


@dataclass
class ProcessResult:
    name: str
    pid: int | None = None
    returncode: int | None = None
    signal: str | None = None
    reason: str | None = None
    summary: dict[str, Any] | None = None
    stderr_tail: list[str] = field(default_factory=list)


def process_results(
    out: Path, ctl: subprocess.Popen[bytes], emu: subprocess.Popen[bytes]
) -> dict[str, ProcessResult]:
    """How each node ended: exit code, signal, reason (its own summary's, or the signal's)."""
    procs = {}
    for name, p in (("controller", ctl), ("emulator", emu)):
        rc, sig = describe(p)
        summ = read_json(out / f"{name}.json")
        reason = (summ or {}).get("reason") or (summ or {}).get("exit_reason")
        if sig:
            reason = f"killed by {sig}" + (f" (after: {reason})" if reason else "")
        procs[name] = ProcessResult(name, p.pid, rc, sig, reason, summ, tail(out / f"{name}.out"))
    return procs


def saturation_summary(ctl: dict[str, Any] | None, emu: dict[str, Any] | None) -> dict[str, Any]:
    """The firmware's saturation and the drives' clamping, from the nodes' summaries."""
    c, e = ctl or {}, emu or {}
    return {
        "torque_limit": c.get("torque_limit"),
        "saturated_steps": c.get("saturated_steps"),
        "max_abs_law_torque": c.get("max_abs_law_torque"),
        "drive_limits": e.get("drive_limits"),
        "clamped_commands": e.get("clamped_commands"),
        "vel_limited_steps": e.get("vel_limited_steps"),
    }


def write_outputs(
    opts: RunOptions,
    out: Path,
    sc: Any,
    n_steps: int,
    nodes: tuple[subprocess.Popen[bytes], subprocess.Popen[bytes]],
    wall: float,
    found: Outcome,
    recorder: subprocess.Popen[bytes] | None = None,
) -> tuple[int, dict[str, Any]]:
    """``summary.json``, ``run.mcap`` and ``path.png`` of a finished run; its exit code.
    ``recorder``: the process finishing run.mcap meanwhile (asked to already)."""
    procs = process_results(out, *nodes)
    c, e = procs["controller"], procs["emulator"]
    truth = evaluate_truth(out / "truth.npz", sc, n_steps, c.summary)
    frames = log_frames(out / "can.log")
    torque = torque_verdict(frames["setpoints"], _torque_limit(c.summary, e.summary))
    bus_fault = bus_verdict(e.summary, torque)
    ok = (
        c.returncode == 0
        and found.interrupted is None
        and found.died_first is None
        and bus_fault is None
    )
    summary = _summary(opts, out, sc, n_steps, procs, wall, found, truth, ok, frames)
    _add_bus_verdict(summary, torque, bus_fault)
    try:
        if truth is not None and len(truth["pose"]):  # while the recorder finishes
            fault = (c.summary or {}).get("fault") or f"controller exit {c.returncode}"
            died = found.died_first and f"{found.died_first} died"
            why = None if ok else (found.interrupted or died or fault)
            _plot_path(opts, out, sc, n_steps, truth, summary["cost"], why)
    finally:
        summary["recording"] = _recording(opts, out, sc, n_steps, recorder)
        (out / "summary.json").write_text(strictjson.dumps(summary) + "\n")
    return run_exit_code(ok, found.interrupted), summary


def _recording(
    opts: RunOptions,
    out: Path,
    sc: Any,
    n_steps: int,
    recorder: subprocess.Popen[bytes] | None,
) -> dict[str, Any]:
    """run.mcap as the recorder finished it (lockstep), else rewritten from the run's
    files (:mod:`hil.recording.writer`); what was written, or why not."""
    if not opts.recording:
        return {"written": False, "reason": "--no-mcap"}
    done = recorder_result(recorder, out)
    if done is not None and done.get("written"):
        return done
    from hil.recording.writer import write_run_recording

    return write_run_recording(out, sc, opts.clock, n_steps)


def _torque_limit(ctl: dict[str, Any] | None, emu: dict[str, Any] | None) -> float | None:
    """The limit the bus's torque frames are held to, in the wire's units (N·m at the
    motor with a hardware profile): the firmware's saturation as it sends it, else the
    drives' max_available_torque (a run without limits: None)."""
    c = ctl or {}
    lim = c.get("wire_torque_limit", c.get("torque_limit"))
    if lim is None:
        d = (emu or {}).get("drive_limits") or {}
        tl, cl, kt = d.get("torque_lim"), d.get("current_lim"), d.get("torque_constant")
        if (
            isinstance(tl, int | float)
            and isinstance(cl, int | float)
            and isinstance(kt, int | float)
        ):
            lim = min(max(cl * kt, 0.0), tl)
    return float(lim) if isinstance(lim, int | float) else None


def bus_verdict(emu: dict[str, Any] | None, torque: dict[str, Any]) -> tuple[str, str] | None:
    """What the bus itself says of a run, beyond the controller's exit: the emulated
    drives saw a second sender of their ids, or can.log holds torque frames our
    firmware never sends. ``(fault, reason)`` or None."""
    e = emu or {}
    if e.get("fault") == "second-sender":
        first = (e.get("second_sender") or {}).get("first") or {}
        return "second-sender", (
            f"the emulated drives saw a frame with their id {first.get('id', '?')} that they "
            "did not send: another master is on the bus"
        )
    why = describe_torque_verdict(torque)
    return None if why is None else ("unsafe-torque-frames", why)


def _add_bus_verdict(
    summary: dict[str, Any], torque: dict[str, Any], bus_fault: tuple[str, str] | None
) -> None:
    """``max_torque`` (the largest finite |τ| of every torque frame a drive takes),
    ``torque_frames`` and ``bus_fault``; the bus's fault names the run's when the
    controller did not name one of its own, or only saw its consequence (the drives
    stopped: axis-error)."""
    summary["max_torque"] = torque["max_abs"]
    summary["torque_frames"] = torque
    summary["bus_fault"] = None if bus_fault is None else dict(zip(("fault", "reason"), bus_fault))
    own = (summary.get("controller") or {}).get("fault")
    if bus_fault is not None and own in (None, "axis-error"):
        summary["fault"], summary["fault_reason"] = bus_fault


def sampling_summary(clock: str, ctl: dict[str, Any] | None) -> dict[str, Any] | None:
    """The share of instants on which the law ran on a regular sample: the controller's
    count in realtime (firmware/sampling.py); in lockstep every step is one interval of
    exactly T on the simulated clock, so every executed step is regular."""
    if not ctl:
        return None
    if clock == "lockstep":
        n = int(ctl.get("cycles") or 0)
        return {"instants": n, "regular": n, "regular_share": 1.0 if n else None,
                "coasted": 0, "by": "lockstep: every step is one interval of T"}  # fmt: skip
    iv = ctl.get("intervals") or {}
    if not iv:
        return None
    return {"instants": iv.get("instants"), "regular": iv.get("learnt"),
            "regular_share": iv.get("regular_share"), "coasted": iv.get("coasted"),
            "by_reason": iv.get("by_reason"),
            "by": "realtime: the controller's classification of each interval"}  # fmt: skip


def _summary(
    opts: RunOptions,
    out: Path,
    sc: Any,
    n_steps: int,
    procs: dict[str, ProcessResult],
    wall: float,
    found: Outcome,
    truth: dict[str, Any] | None,
    ok: bool,
    frames: dict[str, Any],
) -> dict[str, Any]:
    """summary.json's document (without ``recording``), keys in their documented order."""
    c = procs["controller"]
    cycles = (c.summary or {}).get("cycles", 0)
    loop_s = (c.summary or {}).get("loop_s")
    fault = None if ok else (c.summary or {}).get("fault") or c.reason or found.interrupted
    tr, tl = frames["torques"]
    return {
        "ok": ok,
        "fault": fault,  #: the controller's fault class, else what ended the run
        "fault_reason": None if ok else (c.reason or found.interrupted),
        "options": asdict(opts),
        "out": str(out),
        "scenario": sc.name,
        "steps": n_steps,
        "cycles": cycles,
        "wall_time_s": wall,
        "steps_per_second": (cycles / loop_s) if loop_s else None,
        "sampling": sampling_summary(opts.clock, c.summary),
        "cost": truth["cost"] if truth else None,
        "cost_source": f"truth.npz (float64 true pose) on {truth['grid']}" if truth else None,
        "evaluation": {k: v for k, v in truth.items() if k != "pose"} if truth else None,
        "final_error": truth["final_error"] if truth else None,
        # the largest Set_Input_Torque frame, in wire units (at the motor with a profile)
        "max_torque": max((abs(t) for t in tr + tl if math.isfinite(t)), default=0.0),
        "torque_frames": None,  #: torque_verdict of every torque frame on the bus
        "bus_fault": None,  #: what the bus says, beyond the controller's exit
        "saturation": saturation_summary(c.summary, procs["emulator"].summary),
        "interrupted": found.interrupted,
        "died_first": found.died_first,
        "safety": found.safety or {},
        "frames": {"total": frames["total"], "by_kind": frames["by_kind"]},
        "bus_load": bus_load_section(  #: the wire's (hil/bitrate.py)
            out, opts.bitrate, cycles * sc.T if opts.clock == "lockstep" else None
        ),
        "processes": {
            k: {
                "pid": v.pid,
                "returncode": v.returncode,
                "signal": v.signal,
                "reason": v.reason,
                "output_tail": v.stderr_tail,
            }
            for k, v in procs.items()
        },
        "controller": c.summary,
        "emulator": procs["emulator"].summary,
    }


def _plot_path(
    opts: RunOptions,
    out: Path,
    sc: Any,
    n_steps: int,
    truth: dict[str, Any],
    cost: Any,
    why: str | None,
) -> None:
    """path.png: the reference vs the robot's true path, ``FAILED (why)`` if it failed."""
    from hil.plots import path_title, plot_path

    plot_path(
        reference_path(sc, n_steps),
        {f"robot ({opts.mode}, over CAN)": truth["pose"][:, :2]},
        out / "path.png",
        title=path_title(f"run {opts.clock}", sc.name, opts.mode, opts.seed,
                         cost, why, (truth["steps_evaluated"], n_steps), sc.T),
        failed=why is not None,
        T=sc.T,
    )  # fmt: skip


def run_exit_code(ok: bool, interrupted: str | None) -> int:
    """The one contract of the orchestrating commands: 0 ok, 130 stopped by SIGINT or
    SIGTERM, 1 any other failed run (its fault class is in the message and in
    ``summary.json``'s ``fault``; the controller's own exit code is under ``processes``)."""
    if ok:
        return 0
    return INTERRUPTED_EXIT if interrupted in ("SIGINT", "SIGTERM") else int(Fault.RUN_FAILED)
