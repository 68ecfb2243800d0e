"""What a run's ``can.log`` holds: frame counts by kind, the torque sequence per axis, and
every torque setpoint a drive would take (for the run's verdict: :func:`torque_verdict`)."""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import can

from hil.framenames import RTR_NAMES, frame_name
from protocol import codec, framekinds, frametable


def log_frames(path: Path) -> dict[str, Any]:
    """Frame counts by kind (:func:`hil.framenames.frame_name`) and the torque sequence
    per axis, from a candump log.

    The lines python-can's ``CanutilsLogWriter`` and the relay write are read directly
    (a 180-s run has ~26 000: ``can.LogReader`` takes most of a second for them); any
    other line makes the whole file be read again by ``can.LogReader``, the reference."""
    try:
        return _tally(_kind_of_line(line) for line in _lines(path))
    except (ValueError, IndexError):
        return _tally(
            (framekinds.classify_message(m), frame_name(m), bytes(m.data), _data_id(m))
            for m in can.LogReader(str(path))
        )


def _data_id(m: can.Message) -> int:
    """The 11-bit id of a standard data frame, else -1."""
    return -1 if m.is_extended_id or m.is_remote_frame or m.is_error_frame else m.arbitration_id


def _lines(path: Path) -> Iterator[str]:
    with open(path, encoding="ascii") as f:
        for line in f:
            if line.strip():
                yield line


def _kind_of_line(line: str) -> tuple[int, str, bytes, int]:
    """``(kind, name, payload, id)`` of one candump line, as ``framekinds.classify_message``
    and ``frame_name`` say of the message ``can.LogReader`` makes of it (id: that of a
    standard data frame, else -1)."""
    ident, _, data = line.split()[2].partition("#")
    if data[:1] == "#":  # CAN FD: flags digit, then the payload
        data = data[2:]
    classify = framekinds.DEFAULT_CLASSIFIER.classify
    if len(ident) > 3:  # extended or error frame
        return framekinds.UNKNOWN, framekinds.kind_name(framekinds.UNKNOWN), b"", -1
    if data[:1] in ("R", "r"):
        rtr = RTR_NAMES.get(classify(int(ident, 16), frametable.FRAME_LEN))
        return framekinds.UNKNOWN, rtr or framekinds.kind_name(framekinds.UNKNOWN), b"", -1
    payload = bytes.fromhex(data)
    arb = int(ident, 16)
    kind = classify(arb, len(payload))
    return kind, framekinds.kind_name(kind), payload, arb


#: Set_Input_Torque of the default axes; a drive takes any DLC from 4 (ODrive reads the
#: float at bytes 0..3 whatever the DLC: plant_emulator/cansimple.py)
_TORQUE_IDS = (frametable.ID_TORQUE_RIGHT, frametable.ID_TORQUE_LEFT)
_TORQUE_MIN_DLC = 4
_F32 = struct.Struct("<f")


def _tally(frames: Iterable[tuple[int, str, bytes, int]]) -> dict[str, Any]:
    """Counts by name; ``torques``: the DBC's torque frames (DLC 8) per axis;
    ``setpoints``: every torque frame a drive takes (DLC 4..8), either axis, in order."""
    counts: dict[str, int] = {}
    torques: tuple[list[float], list[float]] = ([], [])
    setpoints: list[float] = []
    n = 0
    for kind, name, data, arb in frames:
        n += 1
        counts[name] = counts.get(name, 0) + 1
        if kind in (framekinds.TORQUE_RIGHT, framekinds.TORQUE_LEFT):
            t = codec.decode_input_torque(data)
            if t is not None:
                torques[kind & 1].append(t)
        if arb in _TORQUE_IDS and len(data) >= _TORQUE_MIN_DLC:
            setpoints.append(_F32.unpack_from(data)[0])
    return {"total": n, "by_kind": counts, "torques": torques, "setpoints": setpoints}


def torque_verdict(setpoints: list[float], limit: float | None) -> dict[str, Any]:
    """What the torque frames on the bus asked of the drives, against ``limit`` [N·m]
    (the firmware's saturation; None: no limit to hold them to).

    ``max_abs``: the largest finite |τ|; ``non_finite``: NaN/±inf setpoints, counted
    (never part of ``max_abs``, never written as Infinity); ``over_limit``: finite
    setpoints beyond ``limit`` as float32 carries it. Our firmware sends neither: any
    is another sender's, and fails the run (``unsafe-torque-frames``)."""
    lim32 = None if limit is None else codec.f32(limit)
    finite = [abs(t) for t in setpoints if math.isfinite(t)]
    over = 0 if lim32 is None else sum(1 for a in finite if a > lim32)
    return {
        "frames": len(setpoints),
        "max_abs": max(finite, default=0.0),
        "non_finite": len(setpoints) - len(finite),
        "over_limit": over,
        "limit": limit,
    }


def describe_torque_verdict(v: dict[str, Any]) -> str | None:
    """One line naming what is wrong with the torque frames, or None if nothing."""
    parts = []
    if v["non_finite"]:
        parts.append(f"{v['non_finite']} non-finite")
    if v["over_limit"]:
        parts.append(f"{v['over_limit']} beyond ±{v['limit']:g} N·m (max {v['max_abs']:.4g})")
    if not parts:
        return None
    return (
        f"can.log: {' and '.join(parts)} of {v['frames']} torque frames: not our firmware's "
        "(it saturates and never sends a non-finite torque): another sender"
    )
