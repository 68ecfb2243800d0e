"""The hot-path codec against protocol/wmr.dbc (through cantools), ODrive's own DBC, and
explicit byte strings."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import codec, framekinds, frametable, telemetry

REPO = Path(__file__).resolve().parents[2]
#: ODrive's own CANSimple DBC (firmware 0.5.x), a copy kept with the tests
REFERENCE_DBC = Path(__file__).resolve().parents[1] / "reference" / "odrive-cansimple-v0.5.dbc"

DB = frametable.load_dbc()

F32_MAX = float(np.finfo(np.float32).max)
f32s = st.floats(width=32, allow_nan=False)  # exactly representable in float32
any_floats = st.floats(allow_nan=True, allow_infinity=True)
u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)

# name (without Axis<n>_) -> (encoder, decoder, signal names in codec order, strategies,
# right-wheel kind). Empty frames have no codec functions.
AXIS = {
    "Heartbeat": (codec.encode_heartbeat, codec.decode_heartbeat, ("Axis_Error", "Axis_State"),
                  (u32, u8), framekinds.HEARTBEAT_RIGHT),
    "Estop": (None, None, (), (), framekinds.ESTOP_RIGHT),
    "Set_Axis_State": (codec.encode_set_axis_state, codec.decode_set_axis_state,
                       ("Axis_Requested_State",), (u32,), framekinds.SET_AXIS_STATE_RIGHT),
    "Get_Encoder_Estimates": (codec.encode_encoder_estimates, codec.decode_encoder_estimates,
                              ("Pos_Estimate", "Vel_Estimate"), (f32s, f32s),
                                  framekinds.ENCODER_RIGHT),
    "Set_Controller_Mode": (codec.encode_set_controller_mode, codec.decode_set_controller_mode,
                            ("Control_Mode", "Input_Mode"), (u32, u32),
                            framekinds.SET_CONTROLLER_MODE_RIGHT),
    "Set_Input_Torque": (codec.encode_input_torque, codec.decode_input_torque, ("Input_Torque",),
                         (f32s,), framekinds.TORQUE_RIGHT),
    "Clear_Errors": (None, None, (), (), framekinds.CLEAR_ERRORS_RIGHT),
    "Set_Limits": (codec.encode_set_limits, codec.decode_set_limits,
                   ("Velocity_Limit", "Current_Limit"), (f32s, f32s), framekinds.SET_LIMITS_RIGHT),
    "Get_Motor_Error": (codec.encode_motor_error, codec.decode_motor_error, ("Motor_Error",),
                        (u32,), framekinds.MOTOR_ERROR_RIGHT),
    "Get_Encoder_Error": (codec.encode_u32_reply, codec.decode_u32_reply, ("Encoder_Error",),
                          (u32,), framekinds.ENCODER_ERROR_RIGHT),
    "Get_Sensorless_Error": (codec.encode_u32_reply, codec.decode_u32_reply, ("Sensorless_Error",),
                             (u32,), framekinds.SENSORLESS_ERROR_RIGHT),
    "Get_Controller_Error": (codec.encode_u32_reply, codec.decode_u32_reply, ("Controller_Error",),
                             (u32,), framekinds.CONTROLLER_ERROR_RIGHT),
    "Get_Encoder_Count": (codec.encode_encoder_count, codec.decode_encoder_count,
                          ("Shadow_Count", "Count_in_CPR"),
                          (st.integers(0, 2**31 - 1), st.integers(0, 2**31 - 1)),
                          framekinds.ENCODER_COUNT_RIGHT),
    "Get_Iq": (codec.encode_iq, codec.decode_two_f32, ("Iq_Setpoint", "Iq_Measured"), (f32s, f32s),
               framekinds.IQ_RIGHT),
    "Get_Sensorless_Estimates": (codec.encode_sensorless_estimates, codec.decode_two_f32,
                                 ("Sensorless_Pos_Estimate", "Sensorless_Vel_Estimate"),
                                 (f32s, f32s), framekinds.SENSORLESS_ESTIMATES_RIGHT),
    "Get_Bus_Voltage_Current": (codec.encode_bus_voltage_current, codec.decode_two_f32,
                                ("Vbus_Voltage", "Bus_Current"), (f32s, f32s),
                                framekinds.BUS_VOLTAGE_CURRENT_RIGHT),
}  # fmt: skip
PROJECT = {
    "Controller_Status": (telemetry.encode_controller_status, telemetry.decode_controller_status,
                          ("State", "Mode", "Fault_Bits", "Cycle"), (u8, u8, u16, u32),
                          framekinds.CONTROLLER_STATUS),
    "Tracking_Error": (telemetry.encode_tracking_error, telemetry.decode_tracking_error,
                       ("E1", "E2", "E3", "Error_Norm"),
                       (st.integers(-32768, 32767).map(lambda r: r * 0.001),
                        st.integers(-32768, 32767).map(lambda r: r * 0.001),
                        st.integers(-32768, 32767).map(lambda r: r * 0.0001),
                        st.integers(0, 65535).map(lambda r: r * 0.001)), framekinds.TRACKING_ERROR),
    "Estimator_Health": (telemetry.encode_estimator_health, telemetry.decode_estimator_health,
                         ("Trace_P", "Innovation_Norm"), (f32s, f32s), framekinds.ESTIMATOR_HEALTH),
    "Controller_Timing": (telemetry.encode_controller_timing, telemetry.decode_controller_timing,
                          ("Compute_Time", "Wake_Lateness", "Deadline_Misses"), (u16, u16, u32),
                          framekinds.CONTROLLER_TIMING),
    "Controller_Instant": (telemetry.encode_controller_instant, telemetry.decode_controller_instant,
                           ("Deadline", "Reason", "Flags", "Sample_Right", "Sample_Left"),
                           (u16, u8, u8, u16, u16), framekinds.CONTROLLER_INSTANT),
    "Sim_Pose_XY": (telemetry.encode_sim_pose_xy, telemetry.decode_sim_pose_xy, ("X", "Y"),
                    (f32s, f32s), framekinds.SIM_POSE_XY),
    "Sim_Pose_Phi": (telemetry.encode_sim_pose_phi, telemetry.decode_sim_pose_phi,
                     ("Phi", "Step"), (f32s, u32), framekinds.SIM_POSE_PHI),
}  # fmt: skip
EXPECTED_IDS = {
    **{f"Axis{n}_{name}": (n << 5) | cmd for n in (0, 1) for name, cmd in (
        ("Heartbeat", 0x01), ("Estop", 0x02), ("Set_Axis_State", 0x07),
        ("Get_Encoder_Estimates", 0x09), ("Set_Controller_Mode", 0x0B),
        ("Set_Input_Torque", 0x0E), ("Clear_Errors", 0x18), ("Set_Limits", 0x0F),
        ("Get_Motor_Error", 0x03), ("Get_Encoder_Error", 0x04), ("Get_Sensorless_Error", 0x05),
        ("Get_Encoder_Count", 0x0A), ("Get_Iq", 0x14), ("Get_Sensorless_Estimates", 0x15),
        ("Get_Bus_Voltage_Current", 0x17), ("Get_Controller_Error", 0x1D))},
    "Controller_Status": 0x201, "Tracking_Error": 0x202, "Estimator_Health": 0x203,
    "Controller_Timing": 0x204, "Controller_Instant": 0x205, "Sim_Pose_XY": 0x221,
    "Sim_Pose_Phi": 0x222,
}  # fmt: skip


def spec(name: str) -> tuple:
    """(encoder, decoder, signals, strategies, kind) of a DBC message name."""
    if name.startswith(("Axis0_", "Axis1_")):
        enc, dec, sigs, strats, kind = AXIS[name[6:]]
        return enc, dec, sigs, strats, kind + int(name[4])
    return PROJECT[name]


def as_tuple(v: object) -> tuple:
    return v if isinstance(v, tuple) else (v,)


def same(a: float, b: float) -> bool:
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b and math.copysign(1, a) == math.copysign(1, b)


def frame_values(name: str) -> st.SearchStrategy[tuple]:
    return st.tuples(*spec(name)[3])


# ---------------------------------------------------------------- the DBC itself
def test_dbc_has_exactly_the_designed_frames_and_ids() -> None:
    assert {m.name: m.frame_id for m in DB.messages} == EXPECTED_IDS
    for m in DB.messages:
        assert not m.is_extended_frame
        assert all(s.byte_order == "little_endian" for s in m.signals)
        node, cmd = frametable.split_id(m.frame_id)
        assert frametable.arbitration_id(node, cmd) == m.frame_id
        assert m.length == (0 if m.name.endswith(("_Estop", "_Clear_Errors")) else 8)
        assert m.comment, f"{m.name} has no CM_ comment"
        for s in m.signals:
            assert s.comment, f"{m.name}.{s.name} has no CM_ comment"


def test_codec_constants_match_the_dbc() -> None:
    ids = {
        "Axis0_Heartbeat": frametable.ID_HEARTBEAT_RIGHT,
        "Axis1_Heartbeat": frametable.ID_HEARTBEAT_LEFT,
        "Axis0_Estop": frametable.ID_ESTOP_RIGHT, "Axis1_Estop": frametable.ID_ESTOP_LEFT,
        "Axis0_Set_Axis_State": frametable.ID_SET_AXIS_STATE_RIGHT,
        "Axis1_Set_Axis_State": frametable.ID_SET_AXIS_STATE_LEFT,
        "Axis0_Get_Encoder_Estimates": frametable.ID_ENCODER_RIGHT,
        "Axis1_Get_Encoder_Estimates": frametable.ID_ENCODER_LEFT,
        "Axis0_Set_Controller_Mode": frametable.ID_SET_CONTROLLER_MODE_RIGHT,
        "Axis1_Set_Controller_Mode": frametable.ID_SET_CONTROLLER_MODE_LEFT,
        "Axis0_Set_Input_Torque": frametable.ID_TORQUE_RIGHT,
        "Axis1_Set_Input_Torque": frametable.ID_TORQUE_LEFT,
        "Axis0_Clear_Errors": frametable.ID_CLEAR_ERRORS_RIGHT,
        "Axis1_Clear_Errors": frametable.ID_CLEAR_ERRORS_LEFT,
        "Controller_Status": frametable.ID_CONTROLLER_STATUS,
        "Tracking_Error": frametable.ID_TRACKING_ERROR,
        "Estimator_Health": frametable.ID_ESTIMATOR_HEALTH,
        "Controller_Timing": frametable.ID_CONTROLLER_TIMING,
        "Controller_Instant": frametable.ID_CONTROLLER_INSTANT,
        "Sim_Pose_XY": frametable.ID_SIM_POSE_XY,
        "Sim_Pose_Phi": frametable.ID_SIM_POSE_PHI,
    }  # fmt: skip
    for n in (0, 1):
        for name, cmd in (("Set_Limits", frametable.CMD_SET_LIMITS),
                          ("Get_Motor_Error", frametable.CMD_GET_MOTOR_ERROR),
                          ("Get_Encoder_Error", frametable.CMD_GET_ENCODER_ERROR),
                          ("Get_Sensorless_Error", frametable.CMD_GET_SENSORLESS_ERROR),
                          ("Get_Encoder_Count", frametable.CMD_GET_ENCODER_COUNT), ("Get_Iq",
                                                                                    frametable.CMD_GET_IQ),
                          ("Get_Sensorless_Estimates", frametable.CMD_GET_SENSORLESS_ESTIMATES),
                          ("Get_Bus_Voltage_Current", frametable.CMD_GET_BUS_VOLTAGE_CURRENT),
                          ("Get_Controller_Error",
                           frametable.CMD_GET_CONTROLLER_ERROR)):  # fmt: skip
            ids[f"Axis{n}_{name}"] = frametable.arbitration_id(n, cmd)
    assert ids == EXPECTED_IDS
    assert (
        frametable.AXIS_RIGHT,
        frametable.AXIS_LEFT,
        frametable.FIRMWARE_NODE,
        frametable.SIM_NODE,
    ) == (0, 1, 0x10, 0x11)
    hb = DB.get_message_by_name("Axis0_Heartbeat").get_signal_by_name("Axis_State").choices
    assert (
        hb[frametable.IDLE] == "IDLE"
        and hb[frametable.CLOSED_LOOP_CONTROL] == "CLOSED_LOOP_CONTROL"
    )
    mode = DB.get_message_by_name("Axis1_Set_Controller_Mode")
    assert (
        mode.get_signal_by_name("Control_Mode").choices[frametable.TORQUE_CONTROL]
        == "TORQUE_CONTROL"
    )
    assert (
        mode.get_signal_by_name("Input_Mode").choices[frametable.INPUT_MODE_PASSTHROUGH]
        == "PASSTHROUGH"
    )
    status = DB.get_message_by_name("Controller_Status")
    states = status.get_signal_by_name("State").choices
    assert [states[i] for i in range(len(frametable.STATE_NAMES))] == list(frametable.STATE_NAMES)
    modes = status.get_signal_by_name("Mode").choices
    assert [modes[i] for i in range(len(frametable.MODE_NAMES))] == list(frametable.MODE_NAMES)
    assert (
        frametable.MODE_HCE,
        frametable.MODE_CAUTIOUS,
        frametable.MODE_DUAL,
        frametable.MODE_TNA,
    ) == (0, 1, 2, 3)
    assert (
        states[frametable.STATE_RUNNING] == "RUNNING" and states[frametable.STATE_FAULT] == "FAULT"
    )


def test_float_signals_are_float32_and_units_are_set() -> None:
    floats = {(m.name, s.name) for m in DB.messages for s in m.signals if s.is_float}
    want = {(f"Axis{n}_{msg}", s) for n in (0, 1) for msg, s in (
        ("Get_Encoder_Estimates", "Pos_Estimate"), ("Get_Encoder_Estimates", "Vel_Estimate"),
        ("Set_Input_Torque", "Input_Torque"), ("Set_Limits", "Velocity_Limit"),
        ("Set_Limits", "Current_Limit"), ("Get_Iq", "Iq_Setpoint"), ("Get_Iq", "Iq_Measured"),
        ("Get_Sensorless_Estimates", "Sensorless_Pos_Estimate"),
        ("Get_Sensorless_Estimates", "Sensorless_Vel_Estimate"),
        ("Get_Bus_Voltage_Current", "Vbus_Voltage"),
        ("Get_Bus_Voltage_Current", "Bus_Current"))} | {
        ("Estimator_Health", "Trace_P"), ("Estimator_Health", "Innovation_Norm"),
        ("Sim_Pose_XY", "X"), ("Sim_Pose_XY", "Y"), ("Sim_Pose_Phi", "Phi")}  # fmt: skip
    assert floats == want
    units = {(m.name, s.name): s.unit for m in DB.messages for s in m.signals}
    assert units["Axis0_Get_Encoder_Estimates", "Vel_Estimate"] == "turns/s"
    assert units["Axis1_Set_Input_Torque", "Input_Torque"] == "Nm"
    assert units["Tracking_Error", "E3"] == "rad"
    assert units["Controller_Timing", "Wake_Lateness"] == "us"


# ------------------------------------------------------- explicit byte strings
def enc(fn, *args) -> bytes:  # type: ignore[no-untyped-def]
    buf = bytearray(b"\xaa" * 8)  # dirty buffer: encoders must write every byte
    assert fn(buf, *args) is buf
    return bytes(buf)


@pytest.mark.parametrize(
    ("fn", "args", "hexbytes"),
    [
        (codec.encode_heartbeat, (0x800, 8), "0008000008000000"),
        (codec.encode_heartbeat, (0x04030201, 1), "0102030401000000"),
        (codec.encode_set_axis_state, (8,), "0800000000000000"),
        (codec.encode_encoder_estimates, (1.0, -2.0), "0000803f000000c0"),
        (codec.encode_set_controller_mode, (1, 1), "0100000001000000"),
        (codec.encode_input_torque, (0.5,), "0000003f00000000"),
        (codec.encode_input_torque, (-1.5,), "0000c0bf00000000"),
        (telemetry.encode_controller_status, (2, 2, 0x0104, 0x01020304), "0202040104030201"),
        (telemetry.encode_tracking_error, (0.001, -0.002, 0.0003, 1.0), "0100feff0300e803"),
        (telemetry.encode_estimator_health, (1.0, 0.5), "0000803f0000003f"),
        (telemetry.encode_controller_timing, (100, 65536, 7), "6400ffff07000000"),
        (
            telemetry.encode_controller_instant,
            (0x10203, 5, 0x0B, 0xBEEF, 0x1234),
            "0302050befbe3412",
        ),
        (telemetry.encode_sim_pose_xy, (1.5, -1.0), "0000c03f000080bf"),
        (telemetry.encode_sim_pose_phi, (3.0, 20), "0000404014000000"),
    ],
)
def test_field_positions_and_endianness(fn, args, hexbytes) -> None:  # type: ignore[no-untyped-def]
    assert enc(fn, *args).hex() == hexbytes


def test_empty_frames() -> None:
    assert frametable.EMPTY == b""
    for name in ("Axis0_Estop", "Axis1_Clear_Errors"):
        assert DB.encode_message(name, {}) == b""


# --------------------------------------------------------- codec <-> cantools
ENCODABLE = sorted(m.name for m in DB.messages if m.length)


@pytest.mark.parametrize("name", ENCODABLE)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_codec_encode_cantools_decode(name: str, data: st.DataObject) -> None:
    enc_fn, _, sigs, _, _ = spec(name)
    values = data.draw(frame_values(name))
    payload = enc(enc_fn, *values)
    decoded = DB.decode_message(name, payload, decode_choices=False, scaling=True)
    assert set(decoded) == set(sigs)
    for s, v in zip(sigs, values, strict=True):
        assert math.isclose(decoded[s], v, rel_tol=1e-9, abs_tol=1e-12), (s, decoded[s], v)


@pytest.mark.parametrize("name", ENCODABLE)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_cantools_encode_codec_decode(name: str, data: st.DataObject) -> None:
    _, dec_fn, sigs, _, _ = spec(name)
    values = data.draw(frame_values(name))
    payload = DB.encode_message(name, dict(zip(sigs, values, strict=True)), strict=True)
    assert len(payload) == 8
    got = as_tuple(dec_fn(payload))
    assert len(got) == len(sigs)
    for g, v in zip(got, values, strict=True):
        assert math.isclose(g, v, rel_tol=1e-9, abs_tol=1e-12), (g, v)
    assert enc(spec(name)[0], *values) == payload  # and the same bytes both ways


# ---------------------------------------------------------- ODrive's reference
@pytest.fixture(scope="module")
def reference() -> cantools.database.Database:
    if not REFERENCE_DBC.is_file():
        pytest.skip(f"ODrive reference DBC absent ({REFERENCE_DBC}); it is in ../shared in CI")
    return cantools.database.load_file(REFERENCE_DBC)


AXIS_MESSAGES = sorted(m.name for m in DB.messages if m.name.startswith("Axis"))


@pytest.mark.parametrize("name", AXIS_MESSAGES)
def test_axis_layout_matches_odrive_reference(name: str, reference) -> None:  # type: ignore[no-untyped-def]
    ours = DB.get_message_by_name(name)
    cmd = ours.frame_id & 0x1F
    if cmd in (
        frametable.CMD_ESTOP,
        frametable.CMD_CLEAR_ERRORS,
    ):  # not in ODrive's 0.5 DBC: empty payloads
        assert cmd not in {m.frame_id for m in reference.messages}
        assert ours.length == 0 and not ours.signals
        return
    if (
        cmd == frametable.CMD_GET_CONTROLLER_ERROR
    ):  # ODrive 0.5.x firmware answers it; its DBC lacks it
        assert cmd not in {m.frame_id for m in reference.messages}
        return
    ref = reference.get_message_by_frame_id(cmd)
    extra = set()
    if cmd == frametable.CMD_GET_BUS_VOLTAGE_CURRENT:  # 0.5.x firmware adds the current at byte 4
        assert ref.name == "Get_Vbus_Voltage"
        extra = {"Bus_Current"}
    else:
        assert name.split("_", 1)[1] == ref.name
    assert ours.length == ref.length == 8
    assert {s.name for s in ours.signals} == {s.name for s in ref.signals} | extra
    for rs in ref.signals:
        s = ours.get_signal_by_name(rs.name)
        assert (s.start, s.byte_order, s.is_signed) == (rs.start, rs.byte_order, rs.is_signed)
        assert s.is_float == rs.is_float, rs.name
        # ODrive 0.6 narrows Heartbeat's Axis_State to one byte; bytes 5..7 are zero here
        assert s.length == (8 if rs.name == "Axis_State" else rs.length)


@pytest.mark.parametrize("name", [n for n in AXIS_MESSAGES if not n.endswith(("Estop", "Errors"))])
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_axis_frames_decode_identically_with_odrive_reference(
    name: str, reference, data: st.DataObject
) -> None:  # type: ignore[no-untyped-def]
    enc_fn, dec_fn, sigs, _, _ = spec(name)
    values = data.draw(frame_values(name))
    payload = enc(enc_fn, *values)
    cmd = DB.get_message_by_name(name).frame_id & 0x1F
    if (
        cmd == frametable.CMD_GET_CONTROLLER_ERROR
    ):  # not in ODrive's 0.5 DBC (its firmware sends it)
        return
    ref_msg = reference.get_message_by_frame_id(cmd)
    theirs = ref_msg.decode(payload, decode_choices=False)
    ours = DB.decode_message(name, payload, decode_choices=False)
    if cmd == frametable.CMD_GET_BUS_VOLTAGE_CURRENT:  # ODrive's DBC knows the voltage only
        assert theirs == {"Vbus_Voltage": ours["Vbus_Voltage"]}
        return
    assert theirs == ours
    # and what ODrive's DBC encodes, our codec decodes
    back = ref_msg.encode(dict(zip(sigs, values, strict=True)))
    assert back == payload
    assert as_tuple(dec_fn(back)) == tuple(values)


# ----------------------------------------------------------- float32 semantics
@settings(max_examples=300, deadline=None)
@given(x=any_floats)
def test_f32_is_numpy_float32_rounding(x: float) -> None:
    with np.errstate(over="ignore"):
        want = float(np.float32(x))
    got = codec.f32(x)
    assert same(got, want)
    assert same(codec.f32(got), got)  # idempotent


@settings(max_examples=300, deadline=None)
@given(t=any_floats)
def test_torque_round_trip_is_f32_rounding(t: float) -> None:
    buf = bytearray(8)
    assert same(codec.decode_input_torque(codec.encode_input_torque(buf, t)), codec.f32(t))
    assert buf[4:] == b"\0\0\0\0"
    checked = codec.decode_input_torque_checked(buf)
    assert checked is None if not math.isfinite(codec.f32(t)) else same(checked, codec.f32(t))


@settings(max_examples=300, deadline=None)
@given(p=any_floats, v=any_floats)
def test_encoder_round_trip_and_finiteness(p: float, v: float) -> None:
    payload = enc(codec.encode_encoder_estimates, p, v)
    got = codec.decode_encoder_estimates(payload)
    assert got is not None and same(got[0], codec.f32(p)) and same(got[1], codec.f32(v))
    finite = math.isfinite(codec.f32(p)) and math.isfinite(codec.f32(v))
    assert codec.all_finite(got) is finite
    assert (codec.decode_encoder_estimates_checked(payload) is not None) is finite


@settings(max_examples=200, deadline=None)
@given(a=any_floats, b=any_floats, step=st.integers(0, 2**40))
def test_other_float_frames_round_trip(a: float, b: float, step: int) -> None:
    for fn, dec in (
        (telemetry.encode_estimator_health, telemetry.decode_estimator_health),
        (telemetry.encode_sim_pose_xy, telemetry.decode_sim_pose_xy),
    ):
        x, y = dec(enc(fn, a, b))
        assert same(x, codec.f32(a)) and same(y, codec.f32(b))
    phi, s = telemetry.decode_sim_pose_phi(enc(telemetry.encode_sim_pose_phi, a, step))
    assert same(phi, codec.f32(a)) and s == step % 2**32  # Step wraps


def test_f32_known_values() -> None:
    assert codec.f32(0.1) == 0.10000000149011612
    assert codec.f32(1e39) == math.inf and codec.f32(-1e39) == -math.inf
    assert codec.f32(F32_MAX) == F32_MAX
    assert math.isnan(codec.f32(math.nan))
    assert codec.is_finite(1.0) and not codec.is_finite(math.inf) and not codec.is_finite(math.nan)


# ------------------------------------------------------------ Controller_Instant
@settings(max_examples=200, deadline=None)
@given(k=st.integers(0, 2**40), reason=u8, flags=u8, sr=u16, sl=u16)
def test_controller_instant_round_trip_deadline_wraps(
    k: int, reason: int, flags: int, sr: int, sl: int
) -> None:
    payload = enc(telemetry.encode_controller_instant, k, reason, flags, sr, sl)
    assert telemetry.decode_controller_instant(payload) == (
        k % frametable.DEADLINE_WRAP,
        reason,
        flags,
        sr,
        sl,
    )


def test_controller_instant_reasons_and_flags_match_the_firmware() -> None:
    from firmware.sampling import INTERVAL_REASONS

    sig = DB.get_message_by_name("Controller_Instant").get_signal_by_name("Reason")
    assert sig.choices is not None
    assert {int(v): str(n) for v, n in sig.choices.items()} == dict(enumerate(INTERVAL_REASONS))
    bits = (frametable.INSTANT_LAW_RAN, frametable.INSTANT_LEARNT,
            frametable.INSTANT_SATURATED_RIGHT,
            frametable.INSTANT_SATURATED_LEFT)  # fmt: skip
    assert sum(bits) == frametable.INSTANT_FLAGS and len(set(bits)) == 4


def test_sample_digest_is_crc16_ccitt_false() -> None:
    # the standard check value of CRC-16/CCITT-FALSE, and one bit changes it
    assert telemetry.sample_digest(b"123456789") == 0x29B1
    a = enc(codec.encode_encoder_estimates, 1.0, 2.0)
    b = bytearray(a)
    b[7] ^= 1
    assert telemetry.sample_digest(a) != telemetry.sample_digest(b)
    assert telemetry.sample_digest(memoryview(a)) == telemetry.sample_digest(bytes(a))


# -------------------------------------------------------------- integer frames
@settings(max_examples=200, deadline=None)
@given(err=u32, state=u8, tail=st.binary(min_size=3, max_size=3))
def test_heartbeat_round_trip_ignores_odrive06_tail(err: int, state: int, tail: bytes) -> None:
    payload = enc(codec.encode_heartbeat, err, state)
    assert payload[5:] == b"\0\0\0"
    assert codec.decode_heartbeat(payload) == (err, state)
    assert codec.decode_heartbeat(payload[:5] + tail) == (err, state)  # ODrive 0.6 bytes 5..7


@settings(max_examples=200, deadline=None)
@given(s=u8, m=u8, f=u16, cycle=st.integers(0, 2**40), cm=u32, im=u32, rq=u32)
def test_int_frames_round_trip(s: int, m: int, f: int, cycle: int, cm: int, im: int, rq: int):  # type: ignore[no-untyped-def]
    assert telemetry.decode_controller_status(enc(telemetry.encode_controller_status, s, m, f,
                                                  cycle)) == (
        s, m, f, cycle & 0xFFFFFFFF)  # fmt: skip
    assert codec.decode_set_controller_mode(enc(codec.encode_set_controller_mode, cm, im)) == (
        cm,
        im,
    )
    assert codec.decode_set_axis_state(enc(codec.encode_set_axis_state, rq)) == rq


def _sat_ref(x: float, scale: float, lo: int, hi: int) -> int:
    if math.isnan(x):
        return hi
    if x / scale >= hi:
        return hi
    if x / scale <= lo:
        return lo
    return round(x / scale)


@settings(max_examples=300, deadline=None)
@given(e1=any_floats, e2=any_floats, e3=any_floats, n=any_floats)
def test_tracking_error_saturates(e1: float, e2: float, e3: float, n: float) -> None:
    payload = enc(telemetry.encode_tracking_error, e1, e2, e3, n)
    raw = struct.unpack("<hhhH", payload)
    want = (
        _sat_ref(e1, 0.001, -32768, 32767),
        _sat_ref(e2, 0.001, -32768, 32767),
        _sat_ref(e3, 0.0001, -32768, 32767),
        _sat_ref(n, 0.001, 0, 65535),
    )
    for r, w in zip(raw, want, strict=True):
        assert abs(r - w) <= 1  # x/scale vs x*(1/scale) may round differently by one step
    got = telemetry.decode_tracking_error(payload)
    assert got == (raw[0] * 0.001, raw[1] * 0.001, raw[2] * 0.0001, raw[3] * 0.001)


def test_tracking_error_limits() -> None:
    assert telemetry.decode_tracking_error(enc(telemetry.encode_tracking_error, 100, -100, 4,
                                               1e9)) == (
        32.767, -32.768, 3.2767, 65.535)  # fmt: skip
    assert telemetry.decode_tracking_error(enc(telemetry.encode_tracking_error, math.nan,
                                               -math.inf, -4, -1)) == (
        32.767, -32.768, -3.2768, 0.0)  # fmt: skip


@settings(max_examples=200, deadline=None)
@given(ct=st.floats(-1e9, 1e9) | st.sampled_from([math.nan, math.inf, -math.inf]),
       wl=st.floats(-1e9, 1e9), misses=st.integers(0, 2**40))  # fmt: skip
def test_timing_saturates(ct: float, wl: float, misses: int) -> None:
    got = telemetry.decode_controller_timing(
        enc(telemetry.encode_controller_timing, ct, wl, misses)
    )

    def sat(x: float) -> int:
        return 65535 if (math.isnan(x) or x >= 65535) else 0 if x <= 0 else int(x)

    assert got == (sat(ct), sat(wl), min(misses, 0xFFFFFFFF))


# ------------------------------------------------------------- wrong lengths
DECODERS = [
    codec.decode_heartbeat, codec.decode_set_axis_state, codec.decode_encoder_estimates,
    codec.decode_encoder_estimates_checked, codec.decode_set_controller_mode,
        codec.decode_input_torque,
    codec.decode_input_torque_checked, telemetry.decode_controller_status,
        telemetry.decode_tracking_error,
    telemetry.decode_estimator_health, telemetry.decode_controller_timing,
        telemetry.decode_controller_instant,
    telemetry.decode_sim_pose_xy,
    telemetry.decode_sim_pose_phi,
]  # fmt: skip


@pytest.mark.parametrize("dec", DECODERS, ids=lambda f: f.__name__)
def test_wrong_length_is_none_not_exception(dec) -> None:  # type: ignore[no-untyped-def]
    for n in (*range(8), 9, 12, 64):
        assert dec(bytes(n)) is None
        assert dec(bytearray(n)) is None
        assert dec(memoryview(bytes(n))) is None
    assert dec(bytes(8)) is not None
    assert dec(memoryview(bytearray(8))) is not None


def test_non_finite_detected() -> None:
    nan_pos = struct.pack("<ff", math.nan, 1.0)
    assert codec.decode_encoder_estimates_checked(nan_pos) is None
    assert codec.decode_encoder_estimates_checked(struct.pack("<ff", 1.0, -math.inf)) is None
    assert codec.decode_encoder_estimates_checked(struct.pack("<ff", 1.0, 2.0)) == (1.0, 2.0)
    assert not codec.all_finite(codec.decode_encoder_estimates(nan_pos))
    assert codec.decode_input_torque_checked(struct.pack("<f4x", math.inf)) is None
    assert codec.decode_input_torque_checked(struct.pack("<f4x", 2.5)) == 2.5
    assert math.isnan(codec.decode_input_torque(struct.pack("<f4x", math.nan)))
    bad_nan = b"\x01\x00\xc0\x7f" + bytes(4)  # a signalling-NaN pattern: still rejected
    assert codec.decode_input_torque_checked(bad_nan) is None


# ------------------------------------------------------------------ classifier
def _expected_kind(arb_id: int, dlc: int) -> int:
    by_id = {m.frame_id: m for m in DB.messages}
    m = by_id.get(arb_id)
    if m is None:
        return framekinds.UNKNOWN
    kind = spec(m.name)[4]
    if m.length == 0:  # Estop / Clear_Errors: honoured whatever the payload
        return kind
    return kind if dlc == m.length else framekinds.BAD_LENGTH


def test_classify_every_id_and_dlc() -> None:
    for arb_id in range(2048):
        for dlc in range(9):
            assert framekinds.classify(arb_id, dlc) == _expected_kind(arb_id, dlc), (
                hex(arb_id),
                dlc,
            )
    for arb_id in (2048, 0x1FFFFFFF, -1):
        assert framekinds.classify(arb_id, 8) == framekinds.UNKNOWN


def test_kind_names_and_pairs() -> None:
    assert len(framekinds.KIND_NAMES) == framekinds.N_KINDS
    for k, name in enumerate(framekinds.KIND_NAMES):
        assert getattr(framekinds, name) == k and framekinds.kind_name(k) == name
    for k in range(framekinds.AXIS_KIND_FIRST, framekinds.AXIS_KIND_LAST + 1):
        assert framekinds.KIND_NAMES[k].endswith("_LEFT" if k & 1 else "_RIGHT")
        assert framekinds.KIND_NAMES[k & ~1] == framekinds.KIND_NAMES[k].replace("_LEFT", "_RIGHT")
    assert framekinds.kind_name(99) == "?99"


def test_classify_message_filters_frame_types() -> None:
    def msg(**kw) -> can.Message:  # type: ignore[no-untyped-def]
        return can.Message(**{"arbitration_id": 0x09, "data": bytes(8), "is_extended_id": False,
                              **kw})  # fmt: skip

    assert framekinds.classify_message(msg()) == framekinds.ENCODER_RIGHT
    assert framekinds.classify_message(msg(data=bytes(4))) == framekinds.BAD_LENGTH
    assert framekinds.classify_message(msg(is_extended_id=True)) == framekinds.UNKNOWN
    assert (
        framekinds.classify_message(msg(is_remote_frame=True, data=None, dlc=8))
        == framekinds.UNKNOWN
    )
    assert framekinds.classify_message(msg(is_error_frame=True)) == framekinds.UNKNOWN
    assert framekinds.classify_message(msg(arbitration_id=0x2E)) == framekinds.TORQUE_LEFT


def test_configurable_node_ids() -> None:
    fc = framekinds.FrameClassifier(right=3, left=4, firmware=0x20, sim=0x21)
    assert fc.classify(3 << 5 | 0x09, 8) == framekinds.ENCODER_RIGHT
    assert fc.classify(4 << 5 | 0x0E, 8) == framekinds.TORQUE_LEFT
    assert fc.classify(0x20 << 5 | 0x01, 8) == framekinds.CONTROLLER_STATUS
    assert fc.classify(0x21 << 5 | 0x02, 8) == framekinds.SIM_POSE_PHI
    assert fc.classify(0x09, 8) == framekinds.UNKNOWN  # node 0 is nobody now
    assert fc.ids[framekinds.ENCODER_LEFT] == 4 << 5 | 0x09
    assert fc.axis_id(1, frametable.CMD_SET_INPUT_TORQUE) == 4 << 5 | 0x0E
    assert framekinds.DEFAULT_CLASSIFIER.ids[framekinds.SIM_POSE_XY] == frametable.ID_SIM_POSE_XY
    with pytest.raises(ValueError, match="distinct"):
        framekinds.FrameClassifier(right=1, left=1)


def test_arbitration_id_and_split_id() -> None:
    for node in range(64):
        for cmd in range(32):
            arb = frametable.arbitration_id(node, cmd)
            assert arb == node << 5 | cmd and frametable.split_id(arb) == (node, cmd)
    for bad in ((64, 0), (0, 32), (-1, 0)):
        with pytest.raises(ValueError):
            frametable.arbitration_id(*bad)
    with pytest.raises(ValueError):
        frametable.split_id(0x800)


# ------------------------------------------------------------ hostile payloads
@settings(max_examples=500, deadline=None)
@given(arb_id=st.integers(0, 2047) | st.integers(-(2**31), 2**31), payload=st.binary(max_size=8))
def test_any_payload_on_any_id_never_raises(arb_id: int, payload: bytes) -> None:
    kind = framekinds.classify(arb_id, len(payload))
    assert 0 <= kind < framekinds.N_KINDS
    for dec in DECODERS:
        r = dec(payload)
        assert r is None or isinstance(r, tuple | int | float)
        assert (r is None) == (len(payload) != 8) or dec.__name__.endswith("_checked")
    if len(payload) == 8 and kind not in (framekinds.UNKNOWN, framekinds.BAD_LENGTH):
        name = next(m.name for m in DB.messages if spec(m.name)[4] == kind)
        DB.decode_message(name, payload)  # and cantools agrees it is a frame of that kind


# ------------------------------------------------------------------ the docs
def test_every_dbc_message_is_documented() -> None:
    doc = (REPO / "docs" / "protocol.md").read_text()
    for m in DB.messages:
        assert f"`{m.name}`" in doc, f"{m.name} missing from docs/protocol.md"
        assert f"0x{m.frame_id:03X}" in doc, f"id of {m.name} missing from docs/protocol.md"
