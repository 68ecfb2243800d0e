"""``run.mcap``: the recording of a run, written after it from its files.

While the run goes, :mod:`hil.recording.stream` writes the frames to ``run.mcap`` as
they are logged (a ``kill -9`` leaves a readable file). In lockstep that process
finishes the file itself when the run ends (:func:`append_run_records`: the frames
are already on the grid); in realtime, or when it could not, this module replaces
that file by the full recording (:func:`write_run_recording`).

Nothing here touches the control loop: :func:`write_run_recording` reads what a
``dualcan run`` left (``can.log`` through python-can's ``LogReader``, whoever wrote
it; ``truth.npz``; the firmware's per-step record ``steps.npz``; ``controller.json``)
and writes the channels of :mod:`hil.recording.channels` on the firmware's grid.
:func:`write_sim_recording` does the same for ``dualcan sim --out`` (no CAN).

Placing a frame on the grid (:func:`frame_steps`): in lockstep a step starts with
the right axis' encoder estimate (the emulator sends one pair per step), so a frame
belongs to the step of the last such estimate; in realtime its capture time (wall)
is moved onto the monotonic clock with the offset the firmware measured and belongs
to the deadline k before it, k = ⌊(t − t0)/T⌋.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np

from firmware.core.reference import Reference
from hil.recording import channels as vc
from hil.recording import viz_available
from hil.recording.stream import FramePlacer
from hil.trial import pose_error_norm

RECORDING = "run.mcap"


def frame_steps(
    frames: Iterator[can.Message], clock: str, grid: dict[str, Any] | None
) -> Iterator[tuple[can.Message, int]]:
    """Each frame with the instant k it belongs to (non-decreasing; see the module doc).

    ``grid``: ``t0_ns``, ``T`` and ``clock_offset_ns`` (wall − monotonic) of the
    firmware; realtime without it falls back on the lockstep rule.
    """
    lockstep = FramePlacer()
    k = 0
    realtime = clock == "realtime" and grid is not None and grid.get("clock_offset_ns")
    for msg in frames:
        if realtime:
            assert grid is not None
            mono = round(msg.timestamp * 1e9) - int(grid["clock_offset_ns"])
            k = max(k, math.floor((mono - int(grid["t0_ns"])) / (float(grid["T"]) * 1e9)))
        else:
            k = lockstep.place(msg.arbitration_id, msg.is_remote_frame, msg.data)
        yield msg, k


def _load_npz(path: Path) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path) as z:
            return {name: z[name] for name in z.files}
    except (OSError, ValueError):
        return None


def _step_message(s: dict[str, np.ndarray], i: int, T: float) -> dict[str, Any]:
    e = [float(v) for v in s["e"][i]]
    inn = [float(v) for v in s["innovation"][i]]
    return {
        "k": int(s["k"][i]),
        "t": int(s["k"][i]) * T,
        "e": e,
        "error_norm": math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2),
        "nu": [float(v) for v in s["nu"][i]],
        "nu_c": [float(v) for v in s["nu_c"][i]],
        "tau": [float(v) for v in s["tau"][i]],
        "G_hat": [float(v) for v in s["G_hat"][i]],
        "trace_P": float(s["trace_P"][i]),
        "innovation": inn,
        "innovation_norm": math.hypot(inn[0], inn[1]),
        "lateness_us": float(s["lateness_ns"][i]) / 1e3,
        "misses": int(s["misses"][i]),
        "saturated": bool(s["saturated"][i]),
    }


class _Streams:
    """Per-step rows (truth, controller steps) logged in grid order beside the frames."""

    def __init__(self, ch: vc.VizChannels, sc: Any, t0: int, T: float) -> None:
        self.ch, self.sc, self.t0, self.T = ch, sc, t0, T
        self.ref = Reference(sc.reference)
        self.rk = np.zeros(5)
        self.truth: dict[str, np.ndarray] | None = None
        self.steps: dict[str, np.ndarray] | None = None
        self.i_truth = self.i_step = 0
        self.cost = 0.0

    def until(self, k: int) -> None:
        """Log every row of instant ≤ k not logged yet."""
        z, s = self.truth, self.steps
        while z is not None and self.i_truth < len(z["step"]) and z["step"][self.i_truth] <= k:
            self._truth_row(self.i_truth)
            self.i_truth += 1
        while s is not None and self.i_step < len(s["k"]) and s["k"][self.i_step] <= k:
            i = self.i_step
            t = vc.grid_time_ns(int(s["k"][i]), self.t0, self.T)
            self.ch.step.log(_step_message(s, i, self.T), log_time=t)
            self.ch.log_pose(vc.T_ODOM, s["odom"][i], t)
            self.i_step += 1

    def _truth_row(self, i: int) -> None:
        assert self.truth is not None
        k = int(self.truth["step"][i])
        pose = [float(v) for v in self.truth["pose"][i]]
        t = vc.grid_time_ns(k, self.t0, self.T)
        self.ref.sample(k * self.sc.T, self.rk)
        err = pose_error_norm(self.rk, (pose[0], pose[1], pose[2]))
        self.cost += err
        self.ch.log_pose(vc.T_TRUE, pose, t)
        self.ch.log_pose(vc.T_REF, self.rk[:3], t)
        self.ch.truth.log({"k": k, "pose": pose, "error_norm": err, "cost": self.cost}, log_time=t)


def _open(path: Path) -> tuple[Any, Any, vc.VizChannels]:
    import foxglove

    ctx = foxglove.Context()
    writer = foxglove.open_mcap(str(path), allow_overwrite=True, context=ctx)
    return ctx, writer, vc.VizChannels(ctx)


def _guarded(out: Path, write: Any, *args: Any) -> dict[str, Any]:
    """Run a writer; a failure is reported (one line), never raised: the run's
    verdict does not depend on its recording."""
    why = viz_available()
    if why is not None:
        return {"written": False, "reason": why}
    try:
        result: dict[str, Any] = write(out, *args)
        return result
    except Exception as exc:
        (out / (RECORDING + ".part")).unlink(missing_ok=True)
        return {"written": False, "reason": f"{type(exc).__name__}: {exc}"}


def write_run_recording(out: Path, sc: Any, clock: str, n_steps: int) -> dict[str, Any]:
    """Write ``out/run.mcap`` from the run's files; returns what was written (or why not)."""
    return _guarded(out, _write_run, sc, clock, n_steps)


def write_sim_recording(out: Path, series: dict[str, np.ndarray], T: float) -> dict[str, Any]:
    """``out/run.mcap`` of ``dualcan sim``: poses, paths, τ, ν, error per step (no CAN)."""
    return _guarded(out, _write_sim, series, T)


def _truth_on_grid(
    out: Path, sc: Any, n_steps: int, ctl: dict[str, Any]
) -> dict[str, np.ndarray] | None:
    """The true pose at the firmware's instants k (hil.grid: by time in realtime)."""
    from hil.grid import evaluate_truth

    ev = evaluate_truth(out / "truth.npz", sc, n_steps, ctl)
    if ev is None:
        return None
    return {"step": np.arange(len(ev["pose"])), "pose": ev["pose"]}


def _run_records(out: Path, sc: Any, clock: str, n_steps: int) -> dict[str, Any]:
    """What the run's files say beside its frames: the firmware's grid (``t0_ns``,
    ``T``, ``clock_offset_ns``), the log times' origin, its per-step record and the
    truth on its grid (None where a file is missing)."""
    ctl = (
        json.loads((out / "controller.json").read_text())
        if (out / "controller.json").is_file()
        else {}
    )
    steps = _load_npz(out / "steps.npz")
    T = float(steps["T"]) if steps is not None else float(ctl.get("T") or sc.T)
    loop = ctl.get("loop") or {}
    t0 = int(loop.get("t0_ns") or (steps["t0_ns"] if steps is not None else 0))
    offset = int(steps["clock_offset_ns"]) if steps is not None else 0
    return {"grid": {"t0_ns": t0, "T": T, "clock_offset_ns": offset},
            "t_log0": vc.log_origin_ns(clock, t0, offset), "steps": steps,
            "truth": _truth_on_grid(out, sc, n_steps, ctl)}  # fmt: skip


def _streams(ch: vc.VizChannels, sc: Any, rec: dict[str, Any], n_steps: int) -> _Streams:
    """The per-step rows of ``rec``, and the paths logged at the origin."""
    from hil.grid import reference_path

    st = _Streams(ch, sc, rec["t_log0"], rec["grid"]["T"])
    st.truth, st.steps = rec["truth"], rec["steps"]
    driven = st.truth["pose"][:, :2] if st.truth is not None else np.zeros((0, 2))
    ch.log_paths({"reference": reference_path(sc, n_steps), "driven": driven}, rec["t_log0"])
    return st


def append_run_records(
    ch: vc.VizChannels, out: Path, sc: Any, n_steps: int
) -> dict[str, Any] | None:
    """Finish a lockstep recording that already holds every frame (placed on k·T by
    :class:`hil.recording.stream.FramePlacer`, decoded as they came): append the
    paths, the truth and the firmware's per-step record, each channel in log-time
    order in chunks of its own (MCAP's chunk index orders them against the frames).
    None if the run's grid does not start at 0 (the frames would not be on it)."""
    rec = _run_records(out, sc, "lockstep", n_steps)
    if rec["t_log0"] != 0:
        return None
    st = _streams(ch, sc, rec, n_steps)
    st.until(2**62)
    return {"steps": 0 if rec["steps"] is None else len(rec["steps"]["k"])}


def _write_run(out: Path, sc: Any, clock: str, n_steps: int) -> dict[str, Any]:
    t_start = time.perf_counter()
    rec = _run_records(out, sc, clock, n_steps)
    steps, t_log0, T = rec["steps"], rec["t_log0"], rec["grid"]["T"]
    path, part = out / RECORDING, out / (RECORDING + ".part")
    _, writer, ch = _open(part)
    st = _streams(ch, sc, rec, n_steps)
    n_frames, read_error = 0, None
    reader = can.LogReader(str(out / "can.log"))
    try:
        for msg, k in frame_steps(iter(reader), clock, rec["grid"]):
            st.until(k)
            ch.log_frame(msg, k, vc.grid_time_ns(k, t_log0, T))
            n_frames += 1
    except Exception as exc:  # a log cut mid-line (a killed run): it ends there
        read_error = f"{type(exc).__name__}: {exc}"
    finally:
        getattr(reader, "stop", lambda: None)()
    st.until(2**62)
    writer.close()
    os.replace(part, path)
    return {"written": True, "path": str(path), "frames": n_frames, "bytes": path.stat().st_size,
            "steps": 0 if steps is None else len(steps["k"]), "read_error": read_error,
            "write_s": time.perf_counter() - t_start,
            "by": "rewritten from the run's files"}  # fmt: skip


def _write_sim(out: Path, series: dict[str, np.ndarray], T: float) -> dict[str, Any]:
    path, part = out / RECORDING, out / (RECORDING + ".part")
    _, writer, ch = _open(part)
    ch.log_paths({"reference": series["ref"][:, :2], "driven": series["pose"][:, :2]}, 0)
    cost = 0.0
    for k in range(len(series["t"])):
        t = vc.grid_time_ns(k, 0, T)
        ch.log_pose(vc.T_TRUE, series["pose"][k], t)
        ch.log_pose(vc.T_REF, series["ref"][k], t)
        ch.log_pose(vc.T_ODOM, series["odom"][k], t)
        err = float(series["err"][k])
        cost += err
        pose = [float(v) for v in series["pose"][k]]
        ch.truth.log({"k": k, "pose": pose, "error_norm": err, "cost": cost}, log_time=t)
        ch.step.log({"k": k, "t": k * T, "tau": [float(v) for v in series["tau"][k]],
                     "nu": [float(v) for v in series["nu"][k]]}, log_time=t)  # fmt: skip
    writer.close()
    os.replace(part, path)
    return {"written": True, "path": str(path), "bytes": path.stat().st_size}
