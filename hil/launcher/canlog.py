"""What a run's ``can.log`` holds: frame counts by kind and the torque sequence per axis."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import can

from hil.framenames import RTR_NAMES, frame_name
from protocol import codec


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
            (codec.classify_message(m), frame_name(m), bytes(m.data))
            for m in can.LogReader(str(path))
        )


def _lines(path: Path) -> Iterator[str]:
    with open(path, encoding="ascii") as f:
        for line in f:
            if line.strip():
                yield line


def _kind_of_line(line: str) -> tuple[int, str, bytes]:
    """``(kind, name, payload)`` of one candump line, as ``codec.classify_message`` and
    ``frame_name`` say of the message ``can.LogReader`` makes of it."""
    ident, _, data = line.split()[2].partition("#")
    if data[:1] == "#":  # CAN FD: flags digit, then the payload
        data = data[2:]
    classify = codec.DEFAULT_CLASSIFIER.classify
    if len(ident) > 3:  # extended or error frame
        return codec.UNKNOWN, codec.kind_name(codec.UNKNOWN), b""
    if data[:1] in ("R", "r"):
        rtr = RTR_NAMES.get(classify(int(ident, 16), codec.FRAME_LEN))
        return codec.UNKNOWN, rtr or codec.kind_name(codec.UNKNOWN), b""
    payload = bytes.fromhex(data)
    kind = classify(int(ident, 16), len(payload))
    return kind, codec.kind_name(kind), payload


def _tally(frames: Iterable[tuple[int, str, bytes]]) -> dict[str, Any]:
    counts: dict[str, int] = {}
    torques: tuple[list[float], list[float]] = ([], [])
    n = 0
    for kind, name, data in frames:
        n += 1
        counts[name] = counts.get(name, 0) + 1
        if kind in (codec.TORQUE_RIGHT, codec.TORQUE_LEFT):
            t = codec.decode_input_torque(data)
            if t is not None:
                torques[kind & 1].append(t)
    return {"total": n, "by_kind": counts, "torques": torques}
