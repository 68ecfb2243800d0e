"""Hot-path codec of ODrive's CANSimple frames (the axis frames of ``protocol/wmr.dbc``).

The DBC is the single source of truth; this module is a hand-written, fast mirror of
its ODrive CANSimple frames, checked against the DBC by ``tests/protocol/test_codec.py``
through cantools. The project's own frames (status, tracking, timing, instant, the
emulator's pose) are packed by :mod:`protocol.telemetry`; their identifiers live in
:mod:`protocol.frametable`, the kinds a received frame is classified into in
:mod:`protocol.framekinds`. It is its own room because it is the per-step path of both nodes
(one ``pack_into`` or ``unpack_from`` per frame, nothing else) and changes only when
ODrive's payload layout does.

Conventions
-----------
* Little-endian, float32 IEEE-754, as ODrive CANSimple.
* **Encoders** ``encode_*(buf, ...)`` write a whole payload into a caller-owned,
  preallocated ``bytearray(8)`` with a precompiled :class:`struct.Struct` and return
  ``buf``. Unused bytes are written as zero, so a reused buffer never leaks old data.
  Empty frames (Estop, Clear_Errors) use :data:`protocol.frametable.EMPTY`. Floats that
  overflow float32 are written as ``±inf`` (IEEE round-to-nearest), never raise.
  Integers outside their field are a caller bug and raise :class:`struct.error`.
* **Decoders** ``decode_*(data)`` take ``bytes``/``bytearray``/``memoryview`` and return
  a tuple (or one scalar for one-signal frames). **A payload whose length is not the
  frame's DBC length returns ``None``** (never raises). ``decode_*_checked`` variants
  of the float frames also return ``None`` for a non-finite value; :func:`is_finite`
  and :func:`all_finite` are the checks they use.
* :func:`f32` is the float32-rounded value of a Python float: what the wire carries.
"""

from __future__ import annotations

import math
import struct
from typing import Final

Buffer = bytes | bytearray | memoryview

# ------------------------------------------------------------------------ structs
_U32_PAD: Final = struct.Struct("<I4x")  # Set_Axis_State
_HEARTBEAT: Final = struct.Struct("<IB3x")
_2F32: Final = struct.Struct("<ff")  # encoder estimates, Set_Limits, Get_IQ, ...
_2U32: Final = struct.Struct("<II")  # Set_Controller_Mode
_F32_PAD: Final = struct.Struct("<f4x")  # Set_Input_Torque
_F32: Final = struct.Struct("<f")
_U64: Final = struct.Struct("<Q")  # Get_Motor_Error (ODrive 0.5.x writes 64 bits)
_U32_PAD8: Final = struct.Struct("<I4x")  # Get_Encoder_Error, Get_Controller_Error, ...
_2I32: Final = struct.Struct("<ii")  # Get_Encoder_Count

_INF: Final = math.inf
_isfinite = math.isfinite


def f32(x: float) -> float:
    """``x`` rounded to the nearest float32, as a Python float (what the wire carries).

    Values beyond the float32 range become ``±inf``; NaN stays NaN.
    """
    try:
        return _F32.unpack(_F32.pack(x))[0]  # type: ignore[no-any-return]
    except OverflowError:
        return math.copysign(_INF, x)


def _f32_sat(x: float) -> float:
    # only called after OverflowError: x is finite and beyond float32's range
    return math.copysign(_INF, x)


def is_finite(x: float) -> bool:
    """True unless ``x`` is NaN or ±inf."""
    return _isfinite(x)


def all_finite(values: tuple[float, ...]) -> bool:
    """True if every element of a decoded tuple is finite."""
    return all(map(_isfinite, values))


# ======================================================================== encoders
def encode_heartbeat(buf: bytearray, axis_error: int, axis_state: int) -> bytearray:
    """Heartbeat: Axis_Error u32 @0, Axis_State u8 @32, bytes 5..7 zero."""
    _HEARTBEAT.pack_into(buf, 0, axis_error, axis_state)
    return buf


def encode_set_axis_state(buf: bytearray, requested_state: int) -> bytearray:
    """Set_Axis_State: Axis_Requested_State u32 @0, bytes 4..7 zero."""
    _U32_PAD.pack_into(buf, 0, requested_state)
    return buf


def encode_encoder_estimates(buf: bytearray, pos_turns: float, vel_turns_s: float) -> bytearray:
    """Get_Encoder_Estimates: Pos_Estimate f32 @0 [turns], Vel_Estimate f32 @32 [turns/s]."""
    try:
        _2F32.pack_into(buf, 0, pos_turns, vel_turns_s)
    except OverflowError:
        _2F32.pack_into(buf, 0, f32(pos_turns), f32(vel_turns_s))
    return buf


def encode_set_controller_mode(buf: bytearray, control_mode: int, input_mode: int) -> bytearray:
    """Set_Controller_Mode: Control_Mode u32 @0, Input_Mode u32 @32."""
    _2U32.pack_into(buf, 0, control_mode, input_mode)
    return buf


def encode_input_torque(buf: bytearray, torque_nm: float) -> bytearray:
    """Set_Input_Torque: Input_Torque f32 @0 [N·m], bytes 4..7 zero (DLC 8)."""
    try:
        _F32_PAD.pack_into(buf, 0, torque_nm)
    except OverflowError:
        _F32_PAD.pack_into(buf, 0, _f32_sat(torque_nm))
    return buf


def encode_set_limits(buf: bytearray, vel_limit: float, current_limit: float) -> bytearray:
    """Set_Limits: Velocity_Limit f32 @0 [turns/s at the motor], Current_Limit f32 @32 [A]."""
    try:
        _2F32.pack_into(buf, 0, vel_limit, current_limit)
    except OverflowError:
        _2F32.pack_into(buf, 0, f32(vel_limit), f32(current_limit))
    return buf


def encode_motor_error(buf: bytearray, motor_error: int) -> bytearray:
    """Get_Motor_Error reply: Motor_Error u64 @0 (ODrive 0.5.x; the DBC's u32 is its low half)."""
    _U64.pack_into(buf, 0, motor_error)
    return buf


def encode_u32_reply(buf: bytearray, value: int) -> bytearray:
    """Get_Encoder_Error, Get_Sensorless_Error, Get_Controller_Error reply: u32 @0."""
    _U32_PAD8.pack_into(buf, 0, value)
    return buf


def encode_encoder_count(buf: bytearray, shadow_count: int, count_in_cpr: int) -> bytearray:
    """Get_Encoder_Count reply: Shadow_Count i32 @0, Count_in_CPR i32 @32 [counts at the
    motor]; the shadow count wraps as ODrive's int32 does."""
    _2I32.pack_into(buf, 0, _wrap_i32(shadow_count), _wrap_i32(count_in_cpr))
    return buf


def _wrap_i32(n: int) -> int:
    return (n + 0x80000000) % 0x100000000 - 0x80000000


def encode_two_f32(buf: bytearray, a: float, b: float) -> bytearray:
    """Two f32 signals @0 and @32: Get_IQ (Iq_Setpoint, Iq_Measured [A]),
    Get_Sensorless_Estimates (pos [rad, electrical], vel [turns/s at the motor]),
    Get_Bus_Voltage_Current (Bus_Voltage [V], Bus_Current [A])."""
    try:
        _2F32.pack_into(buf, 0, a, b)
    except OverflowError:
        _2F32.pack_into(buf, 0, f32(a), f32(b))
    return buf


encode_iq = encode_two_f32
encode_sensorless_estimates = encode_two_f32
encode_bus_voltage_current = encode_two_f32

# ======================================================================== decoders
# Every decoder returns None when len(data) is not the frame's DBC length.
_unpack_heartbeat = _HEARTBEAT.unpack_from
_unpack_u32 = _U32_PAD.unpack_from
_unpack_2f32 = _2F32.unpack_from
_unpack_2u32 = _2U32.unpack_from
_unpack_f32 = _F32_PAD.unpack_from


def decode_heartbeat(data: Buffer) -> tuple[int, int] | None:
    """``(axis_error, axis_state)``; bytes 5..7 are ignored (ODrive 0.6 uses them)."""
    if len(data) != 8:
        return None
    return _unpack_heartbeat(data)


def decode_set_axis_state(data: Buffer) -> int | None:
    """``requested_state``."""
    if len(data) != 8:
        return None
    return _unpack_u32(data)[0]  # type: ignore[no-any-return]


def decode_encoder_estimates(data: Buffer) -> tuple[float, float] | None:
    """``(pos_turns, vel_turns_s)``; may be non-finite (see the ``_checked`` variant)."""
    if len(data) != 8:
        return None
    return _unpack_2f32(data)


def decode_encoder_estimates_checked(data: Buffer) -> tuple[float, float] | None:
    """As :func:`decode_encoder_estimates`, and ``None`` if either value is NaN/±inf."""
    if len(data) != 8:
        return None
    v = _unpack_2f32(data)
    if _isfinite(v[0]) and _isfinite(v[1]):
        return v
    return None


def decode_set_controller_mode(data: Buffer) -> tuple[int, int] | None:
    """``(control_mode, input_mode)``."""
    if len(data) != 8:
        return None
    return _unpack_2u32(data)


def decode_input_torque(data: Buffer) -> float | None:
    """``torque_nm``; may be non-finite (see the ``_checked`` variant)."""
    if len(data) != 8:
        return None
    return _unpack_f32(data)[0]  # type: ignore[no-any-return]


def decode_input_torque_checked(data: Buffer) -> float | None:
    """As :func:`decode_input_torque`, and ``None`` if the torque is NaN/±inf."""
    if len(data) != 8:
        return None
    t: float = _unpack_f32(data)[0]
    return t if _isfinite(t) else None


def decode_set_limits(data: Buffer) -> tuple[float, float] | None:
    """``(vel_limit, current_limit)``; may be non-finite."""
    if len(data) != 8:
        return None
    return _unpack_2f32(data)


def decode_motor_error(data: Buffer) -> int | None:
    """``motor_error`` (u64)."""
    if len(data) != 8:
        return None
    return _U64.unpack_from(data)[0]  # type: ignore[no-any-return]


def decode_u32_reply(data: Buffer) -> int | None:
    """The u32 @0 of Get_Encoder_Error / Get_Sensorless_Error / Get_Controller_Error."""
    if len(data) != 8:
        return None
    return _U32_PAD8.unpack_from(data)[0]  # type: ignore[no-any-return]


def decode_encoder_count(data: Buffer) -> tuple[int, int] | None:
    """``(shadow_count, count_in_cpr)``."""
    if len(data) != 8:
        return None
    return _2I32.unpack_from(data)


def decode_two_f32(data: Buffer) -> tuple[float, float] | None:
    """Get_IQ, Get_Sensorless_Estimates, Get_Bus_Voltage_Current: two f32."""
    if len(data) != 8:
        return None
    return _unpack_2f32(data)
