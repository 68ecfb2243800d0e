"""Codec of the dualcan project's own frames: the firmware's telemetry and the emulator's truth.

Controller_Status, Tracking_Error, Estimator_Health, Controller_Timing and
Controller_Instant (node ``FIRMWARE_NODE``), Sim_Pose_XY and Sim_Pose_Phi (node
``SIM_NODE``), with :func:`sample_digest`, the digest by which a Controller_Instant
names the estimate it ran on. Same conventions as :mod:`protocol.codec` (precompiled
structs, caller-owned buffers, ``None`` for a wrong length); in addition, saturating
fields are said so per encoder, and the wrapping counters (``Cycle``, ``Step``,
``Deadline``) wrap. It is its own room because these frames are ours, not ODrive's:
they change when what the firmware reports changes, and are checked against
``protocol/wmr.dbc`` by ``tests/protocol/test_codec.py`` as the axis frames are.
"""

from __future__ import annotations

import binascii
import struct
from typing import Final

from protocol.codec import Buffer, f32

# ------------------------------------------------------------------------ structs
_2F32: Final = struct.Struct("<ff")  # estimator health, pose xy
_STATUS: Final = struct.Struct("<BBHI")
_TRACKING: Final = struct.Struct("<hhhH")
_TIMING: Final = struct.Struct("<HHI")
_POSE_PHI: Final = struct.Struct("<fI")
_INSTANT: Final = struct.Struct("<HBBHH")

_U32_MAX: Final = 0xFFFFFFFF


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


# ======================================================================== decoders
# Every decoder returns None when len(data) is not the frame's DBC length.
_unpack_2f32 = _2F32.unpack_from
_unpack_status = _STATUS.unpack_from
_unpack_tracking = _TRACKING.unpack_from
_unpack_timing = _TIMING.unpack_from
_unpack_pose_phi = _POSE_PHI.unpack_from
_unpack_instant = _INSTANT.unpack_from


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
