"""Reading a recorded log for replay: the frames that matter as events, and the run in it.

:func:`load_log` reads any log :class:`can.LogReader` reads, or a ``run.mcap``;
:func:`segment` cuts the events to the first run (start-up handshake to safe stop).

The log is cut to one run: from the firmware's ``Set_Axis_State`` CLOSED_LOOP request
(the start-up handshake; the ``Set_Input_Torque`` 0 before it is not a step) to its
first ``Set_Axis_State`` IDLE request (the safe stop; the zero torques right before
it are not a step). A log without the handshake is replayed from its first frame,
with a note: the firmware's state there is unknown.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from hil.samplegate import ClosedLoopGate
from protocol import codec, framekinds, frametable, telemetry

#: event codes of :class:`ReplayInput` ``events``
ENC, TORQUE, AXIS_STATE, RTR, INSTANT, BAD_INSTANT, HEARTBEAT = 0, 1, 2, 3, 4, 5, 6
_F32 = struct.Struct("<f")
_U32 = struct.Struct("<I")


class ReplayError(Exception):
    """The log cannot be replayed (missing, unreadable, nothing to compare)."""


def f32_bits(x: float) -> int:
    """IEEE-754 binary32 bit pattern of ``x`` (what ``Set_Input_Torque`` carries)."""
    try:
        return int(_U32.unpack(_F32.pack(x))[0])
    except OverflowError:
        return int(_U32.unpack(_F32.pack(math.copysign(math.inf, x)))[0])


def bits_f32(bits: int) -> float:
    return float(_F32.unpack(_U32.pack(bits))[0])


@dataclass
class ReplayInput:
    """The frames of a log that matter, in log order.

    ``events``: ``(ENC, side, pos, vel, t, valid, digest)`` (``digest``:
    :func:`protocol.telemetry.sample_digest` of the payload), ``(TORQUE, side, bits, value,
    t)``, ``(AXIS_STATE, side, requested_state, 0, t)``, ``(HEARTBEAT, side, state,
    error, t)``, ``(RTR, side, 0, 0, t)`` (a remote request for the axis' encoder
    estimates), ``(INSTANT, deadline mod 2**16, reason, flags, t, sample_right,
    sample_left)`` (the firmware's Controller_Instant), ``(BAD_INSTANT, dlc, 0, 0, t)``
    (one with the wrong length); side 0 right, 1 left.
    """

    events: list[tuple[Any, ...]] = field(default_factory=list)
    frames: int = 0
    encoder_frames: int = 0
    torque_frames: int = 0
    instant_frames: int = 0  #: Controller_Instant frames (well-formed or not)
    invalid_estimates: int = 0
    status_modes: Counter[str] = field(default_factory=Counter)
    read_error: str | None = None  #: why reading stopped early (a truncated file)


def load_log(
    path: str | Path,
    right_node: int = frametable.AXIS_RIGHT,
    left_node: int = frametable.AXIS_LEFT,
    max_speed: float = math.inf,
    max_position: float = math.inf,
) -> ReplayInput:
    """Read the frames of ``path`` that replay needs. Raises :class:`ReplayError`.

    A read error after some frames (a file cut mid-line) ends the log there and is
    kept in ``read_error``; one before any frame is a :class:`ReplayError`. Estimates
    the firmware node would drop (non-finite, ``|vel| > max_speed``, ``|pos| >
    max_position``) are kept with ``valid = False``.
    """
    p = Path(path)
    if not p.exists():
        raise ReplayError(f"{p}: no such file")
    if not p.is_file():
        raise ReplayError(f"{p}: not a file")
    cls = framekinds.FrameClassifier(right=right_node, left=left_node)
    frames = _Frames(cls, max_speed, max_position)
    out = frames.out
    reader = _open(p)
    try:
        it = iter(reader)
        while True:
            try:
                msg = next(it)
            except StopIteration:
                break
            except Exception as exc:
                if out.frames == 0:
                    raise ReplayError(
                        f"{p}: not a CAN log python-can can read ({type(exc).__name__}: {exc})"
                    ) from None
                out.read_error = f"unreadable after frame {out.frames}: {type(exc).__name__}: {exc}"
                break
            frames.add(msg)
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()
    if out.frames == 0:
        raise ReplayError(f"{p}: empty log (no frames)")
    if out.encoder_frames == 0:
        raise ReplayError(
            f"{p}: no Get_Encoder_Estimates frames from axes {right_node} and {left_node} "
            f"in {out.frames} frames: nothing to replay (wrong node ids? set them in [node])"
        )
    return out


def _open(p: Path) -> Any:
    """The reader of ``p``; a :class:`ReplayError` if there is none or it fails at once."""
    try:
        return _reader(p)
    except ValueError as exc:  # unknown suffix
        raise ReplayError(f"{p}: cannot read: {exc}") from None
    except Exception as exc:  # a reader that fails on its header
        raise ReplayError(f"{p}: cannot read: {type(exc).__name__}: {exc}") from None


def _reader(p: Path) -> Any:
    """python-can's LogReader, or the raw-frame channel of a ``.mcap`` recording."""
    if p.suffix.lower() == ".mcap":
        from hil.recording.reader import McapFrameReader

        return McapFrameReader(p)
    return can.LogReader(str(p))


class _Frames:
    """A :class:`ReplayInput` filled one logged frame at a time."""

    def __init__(self, cls: framekinds.FrameClassifier, max_speed: float, max_position: float):
        self.cls = cls
        self.max_speed = max_speed
        self.max_position = max_position
        self.rtr_ids = {cls.ids[framekinds.ENCODER_RIGHT]: 0, cls.ids[framekinds.ENCODER_LEFT]: 1}
        self.instant_id = cls.ids[framekinds.CONTROLLER_INSTANT]
        self.out = ReplayInput()

    def add(self, msg: can.Message) -> None:
        out, ev = self.out, self.out.events
        out.frames += 1
        t = float(msg.timestamp)
        if msg.is_remote_frame and not msg.is_extended_id:
            side = self.rtr_ids.get(msg.arbitration_id)
            if side is not None:
                ev.append((RTR, side, 0, 0, t))
            return
        kind = self.cls.classify_message(msg)
        if kind == framekinds.ENCODER_RIGHT or kind == framekinds.ENCODER_LEFT:
            v = codec.decode_encoder_estimates(msg.data)
            if v is None:  # pragma: no cover - classify checked the length
                return
            pos, vel = v
            valid = (
                math.isfinite(pos)
                and math.isfinite(vel)
                and abs(vel) <= self.max_speed
                and abs(pos) <= self.max_position
            )
            out.encoder_frames += 1
            out.invalid_estimates += not valid
            ev.append((ENC, kind & 1, pos, vel, t, valid, telemetry.sample_digest(msg.data)))
        elif kind == framekinds.TORQUE_RIGHT or kind == framekinds.TORQUE_LEFT:
            bits = _U32.unpack_from(bytes(msg.data), 0)[0]
            out.torque_frames += 1
            ev.append((TORQUE, kind & 1, bits, bits_f32(bits), t))
        elif kind == framekinds.HEARTBEAT_RIGHT or kind == framekinds.HEARTBEAT_LEFT:
            hb = codec.decode_heartbeat(msg.data)
            if hb is not None:
                ev.append((HEARTBEAT, kind & 1, hb[1], hb[0], t))
        elif kind == framekinds.SET_AXIS_STATE_RIGHT or kind == framekinds.SET_AXIS_STATE_LEFT:
            state = codec.decode_set_axis_state(msg.data)
            if state is not None:
                ev.append((AXIS_STATE, kind & 1, state, 0, t))
        elif kind == framekinds.CONTROLLER_INSTANT:
            ins = telemetry.decode_controller_instant(msg.data)
            if ins is not None:  # pragma: no branch - classify checked the length
                out.instant_frames += 1
                ev.append((INSTANT, ins[0], ins[1], ins[2], t, ins[3], ins[4]))
        elif kind == framekinds.BAD_LENGTH and msg.arbitration_id == self.instant_id:
            out.instant_frames += 1
            ev.append((BAD_INSTANT, len(msg.data), 0, 0, t))
        elif kind == framekinds.CONTROLLER_STATUS:
            st = telemetry.decode_controller_status(msg.data)
            if st is not None and 0 <= st[1] < len(frametable.MODE_NAMES):
                out.status_modes[frametable.MODE_NAMES[st[1]]] += 1


def confirmed_at(events: list[tuple[Any, ...]], start: int, end: int) -> int:
    """The index of the heartbeat with which both axes had reported CLOSED_LOOP after
    the request at ``start`` (``start`` if the log holds no heartbeats, e.g. filtered
    to the exchange): as the firmware, estimates before it are the drives' cyclic
    stream while IDLE, no step's sample."""
    gate = ClosedLoopGate()
    for i in range(start + 1, end):
        e = events[i]
        if e[0] == HEARTBEAT and gate.heartbeat(e[1], e[2]):
            return i
    return end if gate.heartbeats else start


def segment(events: list[tuple[Any, ...]], notes: list[str]) -> tuple[int, int, set[int]]:
    """(start, end, stop-torque indices) of the first run in the log."""
    start = next(
        (
            i
            for i, e in enumerate(events)
            if e[0] == AXIS_STATE and e[2] == frametable.CLOSED_LOOP_CONTROL
        ),
        None,
    )
    if start is None:
        notes.append(
            "no start-up handshake (Set_Axis_State CLOSED_LOOP) in the log: replaying from "
            "the first frame; the firmware's state there is unknown, so mismatches are likely"
        )
        start = 0
    end = next(
        (
            i
            for i in range(start, len(events))
            if events[i][0] == AXIS_STATE and events[i][2] == frametable.IDLE
        ),
        len(events),
    )
    stop: set[int] = set()
    if end < len(events):
        # safe_stop: Set_Input_Torque 0 to both axes, then IDLE: not a step
        for side in (0, 1):
            for i in range(end - 1, start - 1, -1):
                e = events[i]
                if e[0] == TORQUE and e[1] == side:
                    if e[2] == 0:
                        stop.add(i)
                    break
        later = sum(
            1 for e in events[end:] if e[0] == AXIS_STATE and e[2] == frametable.CLOSED_LOOP_CONTROL
        )
        if later:
            notes.append("the log holds more than one run: replayed the first one only")
    return start, end, stop
