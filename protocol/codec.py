"""Hot-path frame codec for the dualcan wire protocol (``protocol/wmr.dbc``).

The DBC is the single source of truth; this module is a hand-written, fast mirror of
it, checked against the DBC by ``tests/protocol/test_codec.py`` through cantools.

Conventions
-----------
* Standard 11-bit IDs, ``arbitration_id(node, cmd) = node << 5 | cmd``, little-endian,
  float32 IEEE-754 (ODrive CANSimple for the axis frames).
* **Encoders** ``encode_*(buf, ...)`` write a whole payload into a caller-owned,
  preallocated ``bytearray(8)`` with a precompiled :class:`struct.Struct` and return
  ``buf``. Unused bytes are written as zero, so a reused buffer never leaks old data.
  Empty frames (Estop, Clear_Errors) use :data:`EMPTY`. Floats that overflow float32
  are written as ``±inf`` (IEEE round-to-nearest), never raise. Saturating fields are
  said so per encoder. Integers outside their field are a caller bug and raise
  :class:`struct.error`, except the wrapping counters (``Cycle``, ``Step``).
* **Decoders** ``decode_*(data)`` take ``bytes``/``bytearray``/``memoryview`` and return
  a tuple (or one scalar for one-signal frames). **A payload whose length is not the
  frame's DBC length returns ``None``** (never raises). ``decode_*_checked`` variants
  of the float frames also return ``None`` for a non-finite value; :func:`is_finite`
  and :func:`all_finite` are the checks they use.
* :func:`f32` is the float32-rounded value of a Python float: what the wire carries.
* :class:`FrameClassifier` maps ``(arb_id, dlc)`` to a small-int kind with one table
  index, so a node's receive path is one classify + one decode.

Kinds of axis frames come in pairs ``X_RIGHT = 2n, X_LEFT = 2n + 1``: for an axis kind
``k`` (``AXIS_KIND_FIRST <= k <= AXIS_KIND_LAST``), ``k & 1`` is the side (0 right,
1 left) and ``k & ~1`` the right-wheel kind of the same command.
"""

from __future__ import annotations

import binascii
import functools
import math
import struct
from pathlib import Path
from typing import TYPE_CHECKING, Final

if TYPE_CHECKING:  # pragma: no cover
    import can
    import cantools.database

Buffer = bytes | bytearray | memoryview

DBC_PATH: Final = Path(__file__).with_name("wmr.dbc")

# --------------------------------------------------------------------------- node ids
AXIS_RIGHT: Final = 0  #: ODrive node id of the right wheel
AXIS_LEFT: Final = 1  #: ODrive node id of the left wheel
FIRMWARE_NODE: Final = 0x10  #: the dualcan firmware's project frames
SIM_NODE: Final = 0x11  #: the plant emulator's truth frames ("sim" node)
MAX_NODE: Final = 0x3F  #: 6-bit node id

# ------------------------------------------------------------------ axis command ids
CMD_HEARTBEAT: Final = 0x01
CMD_ESTOP: Final = 0x02
CMD_SET_AXIS_STATE: Final = 0x07
CMD_GET_ENCODER_ESTIMATES: Final = 0x09
CMD_SET_CONTROLLER_MODE: Final = 0x0B
CMD_SET_INPUT_TORQUE: Final = 0x0E
CMD_CLEAR_ERRORS: Final = 0x18
CMD_GET_MOTOR_ERROR: Final = 0x03
CMD_GET_ENCODER_ERROR: Final = 0x04
CMD_GET_SENSORLESS_ERROR: Final = 0x05
CMD_GET_ENCODER_COUNT: Final = 0x0A
CMD_SET_LIMITS: Final = 0x0F
CMD_GET_IQ: Final = 0x14
CMD_GET_SENSORLESS_ESTIMATES: Final = 0x15
CMD_GET_BUS_VOLTAGE_CURRENT: Final = 0x17
CMD_GET_CONTROLLER_ERROR: Final = 0x1D
#: the Get_ requests an ODrive 0.5.x answers (RTR or DLC 0) with a frame of the same id
GET_COMMANDS: Final = (CMD_GET_MOTOR_ERROR, CMD_GET_ENCODER_ERROR, CMD_GET_SENSORLESS_ERROR,
                       CMD_GET_ENCODER_ESTIMATES, CMD_GET_ENCODER_COUNT, CMD_GET_IQ,
                       CMD_GET_SENSORLESS_ESTIMATES, CMD_GET_BUS_VOLTAGE_CURRENT,
                       CMD_GET_CONTROLLER_ERROR)  # fmt: skip
# -------------------------------------------------------------- firmware command ids
CMD_CONTROLLER_STATUS: Final = 0x01
CMD_TRACKING_ERROR: Final = 0x02
CMD_ESTIMATOR_HEALTH: Final = 0x03
CMD_CONTROLLER_TIMING: Final = 0x04
CMD_CONTROLLER_INSTANT: Final = 0x05
# ------------------------------------------------------------------- sim command ids
CMD_SIM_POSE_XY: Final = 0x01
CMD_SIM_POSE_PHI: Final = 0x02

# ------------------------------------------------------------- ODrive enumerations
AXIS_STATE_UNDEFINED: Final = 0
IDLE: Final = 1
CLOSED_LOOP_CONTROL: Final = 8
TORQUE_CONTROL: Final = 1  #: Control_Mode
INPUT_MODE_PASSTHROUGH: Final = 1  #: Input_Mode
# ODrive 0.5 axis error bits (Heartbeat Axis_Error)
AXIS_ERROR_NONE: Final = 0
AXIS_ERROR_INVALID_STATE: Final = 0x1
AXIS_ERROR_WATCHDOG_TIMER_EXPIRED: Final = 0x800
AXIS_ERROR_ESTOP_REQUESTED: Final = 0x4000

# ------------------------------------------------------- Controller_Status enumerations
STATE_INIT: Final = 0
STATE_STARTUP: Final = 1
STATE_RUNNING: Final = 2
STATE_FAULT: Final = 3
STATE_STOPPED: Final = 4
MODE_HCE: Final = 0
MODE_CAUTIOUS: Final = 1
MODE_DUAL: Final = 2
MODE_TNA: Final = 3
MODE_NAMES: Final = ("hce", "cautious", "dual", "tna")  #: index = Mode signal value
STATE_NAMES: Final = ("INIT", "STARTUP", "RUNNING", "FAULT", "STOPPED")

# ------------------------------------------------------------ Controller_Instant flags
INSTANT_LAW_RAN: Final = 0x1  #: the law (14)/(7) ran on the sample (clear: coasted)
INSTANT_LEARNT: Final = 0x2  #: the estimator (12) was updated at this instant
INSTANT_SATURATED_RIGHT: Final = 0x4  #: the right torque was clipped at the limit
INSTANT_SATURATED_LEFT: Final = 0x8  #: the left torque was clipped at the limit
INSTANT_FLAGS: Final = 0xF  #: every defined flag bit; others are zero on the wire
DEADLINE_WRAP: Final = 1 << 16  #: Controller_Instant's Deadline is k mod this

EMPTY: Final = b""  #: payload of Estop and Clear_Errors
FRAME_LEN: Final = 8  #: DLC of every non-empty frame


def arbitration_id(node: int, cmd: int) -> int:
    """11-bit CAN id of command ``cmd`` (5 bits) of node ``node`` (6 bits)."""
    if not (0 <= node <= MAX_NODE and 0 <= cmd <= 0x1F):
        raise ValueError(f"node must be 0..63 and cmd 0..31, got node={node} cmd={cmd}")
    return node << 5 | cmd


def split_id(arb_id: int) -> tuple[int, int]:
    """Inverse of :func:`arbitration_id`: ``(node, cmd)`` of an 11-bit id."""
    if not 0 <= arb_id <= 0x7FF:
        raise ValueError(f"not an 11-bit CAN id: {arb_id:#x}")
    return arb_id >> 5, arb_id & 0x1F


# ------------------------------------------------------------------------ structs
_U32_PAD: Final = struct.Struct("<I4x")  # Set_Axis_State
_HEARTBEAT: Final = struct.Struct("<IB3x")
_2F32: Final = struct.Struct("<ff")  # encoder estimates, estimator health, pose xy
_2U32: Final = struct.Struct("<II")  # Set_Controller_Mode
_F32_PAD: Final = struct.Struct("<f4x")  # Set_Input_Torque
_STATUS: Final = struct.Struct("<BBHI")
_TRACKING: Final = struct.Struct("<hhhH")
_TIMING: Final = struct.Struct("<HHI")
_POSE_PHI: Final = struct.Struct("<fI")
_INSTANT: Final = struct.Struct("<HBBHH")
_F32: Final = struct.Struct("<f")
_U64: Final = struct.Struct("<Q")  # Get_Motor_Error (ODrive 0.5.x writes 64 bits)
_U32_PAD8: Final = struct.Struct("<I4x")  # Get_Encoder_Error, Get_Controller_Error, ...
_2I32: Final = struct.Struct("<ii")  # Get_Encoder_Count

_U32_MAX: Final = 0xFFFFFFFF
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


def encode_controller_status(
    buf: bytearray, state: int, mode: int, fault_bits: int, cycle: int
) -> bytearray:
    """Controller_Status: State u8, Mode u8, Fault_Bits u16, Cycle u32 (wraps at 2**32)."""
    _STATUS.pack_into(buf, 0, state, mode, fault_bits, cycle & _U32_MAX)
    return buf


def _sat_i16(x: float, inv_scale: float) -> int:
    v = x * inv_scale
    if v >= 32767.0:
        return 32767
    if v <= -32768.0:
        return -32768
    if v != v:  # NaN: no honest value; 0 would read "on track", so the positive limit
        return 32767
    return round(v)


def encode_tracking_error(
    buf: bytearray, e1_m: float, e2_m: float, e3_rad: float, norm: float
) -> bytearray:
    """Tracking_Error: E1, E2 int16 × 0.001 m; E3 int16 × 0.0001 rad; Error_Norm
    uint16 × 0.001. Values are rounded to the nearest step and **saturated** to the
    signal range (NaN and +inf encode as the positive limit, -inf as the negative)."""
    e1 = _sat_i16(e1_m, 1000.0)
    e2 = _sat_i16(e2_m, 1000.0)
    e3 = _sat_i16(e3_rad, 10000.0)
    n_scaled = norm * 1000.0
    if n_scaled >= 65535.0 or n_scaled != n_scaled:
        n = 65535
    elif n_scaled <= 0.0:
        n = 0
    else:
        n = round(n_scaled)
    _TRACKING.pack_into(buf, 0, e1, e2, e3, n)
    return buf


def encode_estimator_health(buf: bytearray, trace_p: float, innovation_norm: float) -> bytearray:
    """Estimator_Health: Trace_P f32 @0, Innovation_Norm f32 @32."""
    try:
        _2F32.pack_into(buf, 0, trace_p, innovation_norm)
    except OverflowError:
        _2F32.pack_into(buf, 0, f32(trace_p), f32(innovation_norm))
    return buf


def _sat_u16(x: float) -> int:
    if x >= 65535 or x != x:
        return 65535
    if x <= 0:
        return 0
    return int(x)


def encode_controller_timing(
    buf: bytearray, compute_time_us: float, wake_lateness_us: float, deadline_misses: int
) -> bytearray:
    """Controller_Timing: Compute_Time, Wake_Lateness uint16 µs (truncated, **saturating**
    to 0..65535; early wake-ups read 0), Deadline_Misses uint32 (saturating)."""
    misses = deadline_misses if deadline_misses < _U32_MAX else _U32_MAX
    _TIMING.pack_into(buf, 0, _sat_u16(compute_time_us), _sat_u16(wake_lateness_us), misses)
    return buf


def encode_controller_instant(
    buf: bytearray, deadline: int, reason: int, flags: int, sample_right: int, sample_left: int
) -> bytearray:
    """Controller_Instant: Deadline u16 @0 (k, wraps at 2**16), Reason u8 @16, Flags u8
    @24, Sample_Right u16 @32, Sample_Left u16 @48 (:func:`sample_digest` of the
    estimates the core ran on)."""
    _INSTANT.pack_into(buf, 0, deadline & 0xFFFF, reason, flags, sample_right, sample_left)
    return buf


def sample_digest(data: Buffer) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) of a frame payload: which
    ``Get_Encoder_Estimates`` frame a Controller_Instant names, without its 8 bytes."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_sim_pose_xy(buf: bytearray, x_m: float, y_m: float) -> bytearray:
    """Sim_Pose_XY: X f32 @0 [m], Y f32 @32 [m]."""
    try:
        _2F32.pack_into(buf, 0, x_m, y_m)
    except OverflowError:
        _2F32.pack_into(buf, 0, f32(x_m), f32(y_m))
    return buf


def encode_sim_pose_phi(buf: bytearray, phi_rad: float, step: int) -> bytearray:
    """Sim_Pose_Phi: Phi f32 @0 [rad], Step u32 @32 (wraps at 2**32; sim time = Step·T)."""
    try:
        _POSE_PHI.pack_into(buf, 0, phi_rad, step & _U32_MAX)
    except OverflowError:
        _POSE_PHI.pack_into(buf, 0, f32(phi_rad), step & _U32_MAX)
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
_unpack_status = _STATUS.unpack_from
_unpack_tracking = _TRACKING.unpack_from
_unpack_timing = _TIMING.unpack_from
_unpack_pose_phi = _POSE_PHI.unpack_from
_unpack_instant = _INSTANT.unpack_from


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


def decode_controller_status(data: Buffer) -> tuple[int, int, int, int] | None:
    """``(state, mode, fault_bits, cycle)``."""
    if len(data) != 8:
        return None
    return _unpack_status(data)


def decode_tracking_error(data: Buffer) -> tuple[float, float, float, float] | None:
    """``(e1_m, e2_m, e3_rad, norm)``, scaled to physical units."""
    if len(data) != 8:
        return None
    e1, e2, e3, n = _unpack_tracking(data)
    return e1 * 0.001, e2 * 0.001, e3 * 0.0001, n * 0.001


def decode_estimator_health(data: Buffer) -> tuple[float, float] | None:
    """``(trace_p, innovation_norm)``; may be non-finite (that is what it reports)."""
    if len(data) != 8:
        return None
    return _unpack_2f32(data)


def decode_controller_timing(data: Buffer) -> tuple[int, int, int] | None:
    """``(compute_time_us, wake_lateness_us, deadline_misses)``."""
    if len(data) != 8:
        return None
    return _unpack_timing(data)


def decode_controller_instant(data: Buffer) -> tuple[int, int, int, int, int] | None:
    """``(deadline mod 2**16, reason, flags, sample_right, sample_left)``."""
    if len(data) != 8:
        return None
    return _unpack_instant(data)


def decode_sim_pose_xy(data: Buffer) -> tuple[float, float] | None:
    """``(x_m, y_m)``."""
    if len(data) != 8:
        return None
    return _unpack_2f32(data)


def decode_sim_pose_phi(data: Buffer) -> tuple[float, int] | None:
    """``(phi_rad, step)``."""
    if len(data) != 8:
        return None
    return _unpack_pose_phi(data)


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


# ====================================================================== classifier
UNKNOWN: Final = 0  #: not a dualcan frame (or extended / remote / error frame)
BAD_LENGTH: Final = 1  #: a dualcan id with the wrong DLC: count and drop
HEARTBEAT_RIGHT: Final = 2
HEARTBEAT_LEFT: Final = 3
ESTOP_RIGHT: Final = 4
ESTOP_LEFT: Final = 5
SET_AXIS_STATE_RIGHT: Final = 6
SET_AXIS_STATE_LEFT: Final = 7
ENCODER_RIGHT: Final = 8
ENCODER_LEFT: Final = 9
SET_CONTROLLER_MODE_RIGHT: Final = 10
SET_CONTROLLER_MODE_LEFT: Final = 11
TORQUE_RIGHT: Final = 12
TORQUE_LEFT: Final = 13
CLEAR_ERRORS_RIGHT: Final = 14
CLEAR_ERRORS_LEFT: Final = 15
SET_LIMITS_RIGHT: Final = 16
SET_LIMITS_LEFT: Final = 17
MOTOR_ERROR_RIGHT: Final = 18  #: Get_Motor_Error replies (requests are RTR)
MOTOR_ERROR_LEFT: Final = 19
ENCODER_ERROR_RIGHT: Final = 20
ENCODER_ERROR_LEFT: Final = 21
SENSORLESS_ERROR_RIGHT: Final = 22
SENSORLESS_ERROR_LEFT: Final = 23
ENCODER_COUNT_RIGHT: Final = 24
ENCODER_COUNT_LEFT: Final = 25
IQ_RIGHT: Final = 26
IQ_LEFT: Final = 27
SENSORLESS_ESTIMATES_RIGHT: Final = 28
SENSORLESS_ESTIMATES_LEFT: Final = 29
BUS_VOLTAGE_CURRENT_RIGHT: Final = 30
BUS_VOLTAGE_CURRENT_LEFT: Final = 31
CONTROLLER_ERROR_RIGHT: Final = 32
CONTROLLER_ERROR_LEFT: Final = 33
CONTROLLER_STATUS: Final = 34
TRACKING_ERROR: Final = 35
ESTIMATOR_HEALTH: Final = 36
CONTROLLER_TIMING: Final = 37
SIM_POSE_XY: Final = 38
SIM_POSE_PHI: Final = 39
CONTROLLER_INSTANT: Final = 40
N_KINDS: Final = 41
AXIS_KIND_FIRST: Final = HEARTBEAT_RIGHT
AXIS_KIND_LAST: Final = CONTROLLER_ERROR_LEFT

KIND_NAMES: Final = (
    "UNKNOWN",
    "BAD_LENGTH",
    "HEARTBEAT_RIGHT",
    "HEARTBEAT_LEFT",
    "ESTOP_RIGHT",
    "ESTOP_LEFT",
    "SET_AXIS_STATE_RIGHT",
    "SET_AXIS_STATE_LEFT",
    "ENCODER_RIGHT",
    "ENCODER_LEFT",
    "SET_CONTROLLER_MODE_RIGHT",
    "SET_CONTROLLER_MODE_LEFT",
    "TORQUE_RIGHT",
    "TORQUE_LEFT",
    "CLEAR_ERRORS_RIGHT",
    "CLEAR_ERRORS_LEFT",
    "SET_LIMITS_RIGHT",
    "SET_LIMITS_LEFT",
    "MOTOR_ERROR_RIGHT",
    "MOTOR_ERROR_LEFT",
    "ENCODER_ERROR_RIGHT",
    "ENCODER_ERROR_LEFT",
    "SENSORLESS_ERROR_RIGHT",
    "SENSORLESS_ERROR_LEFT",
    "ENCODER_COUNT_RIGHT",
    "ENCODER_COUNT_LEFT",
    "IQ_RIGHT",
    "IQ_LEFT",
    "SENSORLESS_ESTIMATES_RIGHT",
    "SENSORLESS_ESTIMATES_LEFT",
    "BUS_VOLTAGE_CURRENT_RIGHT",
    "BUS_VOLTAGE_CURRENT_LEFT",
    "CONTROLLER_ERROR_RIGHT",
    "CONTROLLER_ERROR_LEFT",
    "CONTROLLER_STATUS",
    "TRACKING_ERROR",
    "ESTIMATOR_HEALTH",
    "CONTROLLER_TIMING",
    "SIM_POSE_XY",
    "SIM_POSE_PHI",
    "CONTROLLER_INSTANT",
)

ANY_LENGTH: Final = -1  #: expected DLC of frames whose payload is ignored

#: axis command -> (right-wheel kind, expected DLC). Estop and Clear_Errors accept any
#: DLC: a safety command is honoured whatever its payload (ODrive 0.6 adds an optional
#: byte to Clear_Errors; some hosts send Estop with DLC 8).
_AXIS_FRAMES: Final = (
    (CMD_HEARTBEAT, HEARTBEAT_RIGHT, 8),
    (CMD_ESTOP, ESTOP_RIGHT, ANY_LENGTH),
    (CMD_SET_AXIS_STATE, SET_AXIS_STATE_RIGHT, 8),
    (CMD_GET_ENCODER_ESTIMATES, ENCODER_RIGHT, 8),
    (CMD_SET_CONTROLLER_MODE, SET_CONTROLLER_MODE_RIGHT, 8),
    (CMD_SET_INPUT_TORQUE, TORQUE_RIGHT, 8),
    (CMD_CLEAR_ERRORS, CLEAR_ERRORS_RIGHT, ANY_LENGTH),
    (CMD_SET_LIMITS, SET_LIMITS_RIGHT, 8),
    (CMD_GET_MOTOR_ERROR, MOTOR_ERROR_RIGHT, 8),
    (CMD_GET_ENCODER_ERROR, ENCODER_ERROR_RIGHT, 8),
    (CMD_GET_SENSORLESS_ERROR, SENSORLESS_ERROR_RIGHT, 8),
    (CMD_GET_ENCODER_COUNT, ENCODER_COUNT_RIGHT, 8),
    (CMD_GET_IQ, IQ_RIGHT, 8),
    (CMD_GET_SENSORLESS_ESTIMATES, SENSORLESS_ESTIMATES_RIGHT, 8),
    (CMD_GET_BUS_VOLTAGE_CURRENT, BUS_VOLTAGE_CURRENT_RIGHT, 8),
    (CMD_GET_CONTROLLER_ERROR, CONTROLLER_ERROR_RIGHT, 8),
)
_FIRMWARE_FRAMES: Final = (
    (CMD_CONTROLLER_STATUS, CONTROLLER_STATUS, 8),
    (CMD_TRACKING_ERROR, TRACKING_ERROR, 8),
    (CMD_ESTIMATOR_HEALTH, ESTIMATOR_HEALTH, 8),
    (CMD_CONTROLLER_TIMING, CONTROLLER_TIMING, 8),
    (CMD_CONTROLLER_INSTANT, CONTROLLER_INSTANT, 8),
)
_SIM_FRAMES: Final = (
    (CMD_SIM_POSE_XY, SIM_POSE_XY, 8),
    (CMD_SIM_POSE_PHI, SIM_POSE_PHI, 8),
)


class FrameClassifier:
    """Maps an incoming frame to a kind (``ENCODER_RIGHT``, ``TORQUE_LEFT``, ...) with a
    preallocated 2048-entry table, so a receive path is one index and one unpack::

        kind = classify(msg.arbitration_id, len(msg.data))
        if kind == ENCODER_RIGHT:
            v = decode_encoder_estimates_checked(msg.data)

    Unknown ids give :data:`UNKNOWN`; a known id with the wrong DLC gives
    :data:`BAD_LENGTH`. Node ids are configurable (``right``/``left``); the DBC names
    nodes 0 and 1. The caller filters extended/remote/error frames, or uses
    :meth:`classify_message`, which does.
    """

    __slots__ = ("_dlc", "_kind", "ids", "left", "right")

    def __init__(
        self,
        right: int = AXIS_RIGHT,
        left: int = AXIS_LEFT,
        firmware: int = FIRMWARE_NODE,
        sim: int = SIM_NODE,
    ) -> None:
        nodes = (right, left, firmware, sim)
        if len(set(nodes)) != 4:
            raise ValueError(f"node ids must be distinct, got {nodes}")
        self.right = right
        self.left = left
        self._kind: list[int] = [UNKNOWN] * 2048
        self._dlc: list[int] = [ANY_LENGTH] * 2048
        #: kind -> arbitration id (0 for UNKNOWN / BAD_LENGTH)
        self.ids: list[int] = [0] * N_KINDS
        for cmd, kind, dlc in _AXIS_FRAMES:
            self._add(arbitration_id(right, cmd), kind, dlc)
            self._add(arbitration_id(left, cmd), kind + 1, dlc)
        for cmd, kind, dlc in _FIRMWARE_FRAMES:
            self._add(arbitration_id(firmware, cmd), kind, dlc)
        for cmd, kind, dlc in _SIM_FRAMES:
            self._add(arbitration_id(sim, cmd), kind, dlc)

    def _add(self, arb_id: int, kind: int, dlc: int) -> None:
        self._kind[arb_id] = kind
        self._dlc[arb_id] = dlc
        self.ids[kind] = arb_id

    def classify(self, arb_id: int, dlc: int) -> int:
        """Kind of a standard data frame with id ``arb_id`` and ``dlc`` payload bytes."""
        if 0 <= arb_id < 2048:
            exp = self._dlc[arb_id]
            if exp == dlc or exp < 0:
                return self._kind[arb_id]
            return BAD_LENGTH
        return UNKNOWN

    def classify_message(self, msg: can.Message) -> int:
        """Kind of a :class:`can.Message`: extended, remote and error frames are UNKNOWN."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return UNKNOWN
        return self.classify(msg.arbitration_id, len(msg.data))

    def axis_id(self, side: int, cmd: int) -> int:
        """Arbitration id of axis command ``cmd`` for side 0 (right) or 1 (left)."""
        return arbitration_id(self.left if side else self.right, cmd)


def acceptance_filters(ids: list[int] | tuple[int, ...]) -> list[dict[str, int | bool]]:
    """python-can ``can_filters`` accepting exactly these standard ids (mask 0x7FF).

    Like a CAN controller's hardware acceptance filters: a node opens its bus with the
    ids it consumes, and the interface (the kernel for SocketCAN, the server for the
    embedded bus) drops the rest before the node sees them.
    """
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(set(ids))]


def firmware_rx_ids(cls: FrameClassifier) -> list[int]:
    """Ids the firmware consumes: both axes' heartbeats and encoder estimates, and the
    replies its pre-flight asks for (motor and encoder errors, bus voltage)."""
    kinds = (HEARTBEAT_RIGHT, ENCODER_RIGHT, MOTOR_ERROR_RIGHT, ENCODER_ERROR_RIGHT,
             BUS_VOLTAGE_CURRENT_RIGHT)  # fmt: skip
    return [cls.ids[k + side] for k in kinds for side in (0, 1)]


def emulator_rx_ids(cls: FrameClassifier) -> list[int]:
    """Ids the emulated axes consume: their commands, and (RTR) Get_ requests."""
    kinds = (ESTOP_RIGHT, SET_AXIS_STATE_RIGHT, SET_CONTROLLER_MODE_RIGHT, TORQUE_RIGHT,
             CLEAR_ERRORS_RIGHT, SET_LIMITS_RIGHT, ENCODER_RIGHT, MOTOR_ERROR_RIGHT,
             ENCODER_ERROR_RIGHT, SENSORLESS_ERROR_RIGHT, ENCODER_COUNT_RIGHT, IQ_RIGHT,
             SENSORLESS_ESTIMATES_RIGHT, BUS_VOLTAGE_CURRENT_RIGHT,
             CONTROLLER_ERROR_RIGHT)  # fmt: skip
    return [cls.ids[k + side] for k in kinds for side in (0, 1)]


#: the default classifier (nodes 0/1/0x10/0x11) and its bound method
DEFAULT_CLASSIFIER: Final = FrameClassifier()
classify = DEFAULT_CLASSIFIER.classify
classify_message = DEFAULT_CLASSIFIER.classify_message


def kind_name(kind: int) -> str:
    """Name of a kind, e.g. ``'ENCODER_LEFT'`` (``'?<n>'`` if out of range)."""
    return KIND_NAMES[kind] if 0 <= kind < N_KINDS else f"?{kind}"


# ---------------------------------------------------------------- default-node ids
ID_HEARTBEAT_RIGHT: Final = arbitration_id(AXIS_RIGHT, CMD_HEARTBEAT)
ID_HEARTBEAT_LEFT: Final = arbitration_id(AXIS_LEFT, CMD_HEARTBEAT)
ID_ESTOP_RIGHT: Final = arbitration_id(AXIS_RIGHT, CMD_ESTOP)
ID_ESTOP_LEFT: Final = arbitration_id(AXIS_LEFT, CMD_ESTOP)
ID_SET_AXIS_STATE_RIGHT: Final = arbitration_id(AXIS_RIGHT, CMD_SET_AXIS_STATE)
ID_SET_AXIS_STATE_LEFT: Final = arbitration_id(AXIS_LEFT, CMD_SET_AXIS_STATE)
ID_ENCODER_RIGHT: Final = arbitration_id(AXIS_RIGHT, CMD_GET_ENCODER_ESTIMATES)
ID_ENCODER_LEFT: Final = arbitration_id(AXIS_LEFT, CMD_GET_ENCODER_ESTIMATES)
ID_SET_CONTROLLER_MODE_RIGHT: Final = arbitration_id(AXIS_RIGHT, CMD_SET_CONTROLLER_MODE)
ID_SET_CONTROLLER_MODE_LEFT: Final = arbitration_id(AXIS_LEFT, CMD_SET_CONTROLLER_MODE)
ID_TORQUE_RIGHT: Final = arbitration_id(AXIS_RIGHT, CMD_SET_INPUT_TORQUE)
ID_TORQUE_LEFT: Final = arbitration_id(AXIS_LEFT, CMD_SET_INPUT_TORQUE)
ID_CLEAR_ERRORS_RIGHT: Final = arbitration_id(AXIS_RIGHT, CMD_CLEAR_ERRORS)
ID_CLEAR_ERRORS_LEFT: Final = arbitration_id(AXIS_LEFT, CMD_CLEAR_ERRORS)
ID_CONTROLLER_STATUS: Final = arbitration_id(FIRMWARE_NODE, CMD_CONTROLLER_STATUS)
ID_TRACKING_ERROR: Final = arbitration_id(FIRMWARE_NODE, CMD_TRACKING_ERROR)
ID_ESTIMATOR_HEALTH: Final = arbitration_id(FIRMWARE_NODE, CMD_ESTIMATOR_HEALTH)
ID_CONTROLLER_TIMING: Final = arbitration_id(FIRMWARE_NODE, CMD_CONTROLLER_TIMING)
ID_CONTROLLER_INSTANT: Final = arbitration_id(FIRMWARE_NODE, CMD_CONTROLLER_INSTANT)
ID_SIM_POSE_XY: Final = arbitration_id(SIM_NODE, CMD_SIM_POSE_XY)
ID_SIM_POSE_PHI: Final = arbitration_id(SIM_NODE, CMD_SIM_POSE_PHI)


@functools.cache
def load_dbc() -> cantools.database.Database:
    """The parsed ``protocol/wmr.dbc`` (strict), cached: treat it as read-only."""
    import cantools  # not needed on the hot path; keeps `import protocol.codec` light

    db = cantools.database.load_file(DBC_PATH, strict=True)
    assert isinstance(db, cantools.database.Database)
    return db
