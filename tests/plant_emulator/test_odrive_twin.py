"""The emulated axis speaks what an ODrive 0.5.x with the profile's configuration speaks:
every Get_ request of ODrive's DBC answered (decoded with ODrive's own DBC, cantools),
Set_Limits applied, motor-shaft units through the gearbox."""

from __future__ import annotations

import math
import threading
import time
import uuid
from pathlib import Path

import cantools
import pytest
from support import msg, vbus

from hil.scenario import get_scenario, plant_config, with_fields
from plant_emulator.config import EmulatorNodeConfig
from plant_emulator.gearbox import Gearbox, battery
from plant_emulator.node import EmulatorNode
from plant_emulator.physics.plant import Plant
from protocol import codec, frametable
from protocol.hardware import HardwareProfile, load_profile

#: ODrive's own CANSimple DBC (firmware 0.5.x), copied from odriverobotics/ODrive
ODRIVE_DBC = Path(__file__).resolve().parents[1] / "reference" / "odrive-cansimple-v0.5.dbc"


def odrive_db() -> cantools.database.Database:
    db = cantools.database.load_file(ODRIVE_DBC)
    assert isinstance(db, cantools.database.Database)
    return db


def _wait(pred, timeout: float = 5.0) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return bool(pred())


def _start(hw: HardwareProfile | None, ch: str) -> tuple[EmulatorNode, threading.Thread]:
    plant = Plant(plant_config(get_scenario("paper"), 0))
    node = EmulatorNode(vbus(ch), plant, EmulatorNodeConfig(clock="realtime", idle_exit=None,
                        watchdog_timeout=1.0), log=lambda s: None, hardware=hw)  # fmt: skip
    t = threading.Thread(target=node.run, daemon=True)
    t.start()
    return node, t


def _reply(host, arb: int, timeout: float = 3.0):  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = host.recv(0.1)
        if m is not None and m.arbitration_id == arb and not m.is_remote_frame:
            return m
    raise AssertionError(f"no reply {arb:#x}")


def _ask(host, node_id: int, cmd: int):  # type: ignore[no-untyped-def]
    while host.recv(0) is not None:
        pass
    host.send(codec_rtr(node_id << 5 | cmd))
    return _reply(host, node_id << 5 | cmd)


def codec_rtr(arb: int):  # type: ignore[no-untyped-def]
    import can

    return can.Message(arbitration_id=arb, is_extended_id=False, is_remote_frame=True, dlc=8)


def _arm(host, node: EmulatorNode) -> None:  # type: ignore[no-untyped-def]
    for nid in (0, 1):
        host.send(msg(nid << 5 | 0x0B, codec.encode_set_controller_mode(bytearray(8), 1, 1)))
        host.send(msg(nid << 5 | 0x07, codec.encode_set_axis_state(bytearray(8), 8)))
    assert _wait(lambda: node.armed)


def test_every_get_request_of_odrives_dbc_is_answered_and_decodes_with_it() -> None:
    db = odrive_db()
    gets = [m for m in db.messages if m.name.startswith("Get_")]
    assert {m.frame_id for m in gets} == {0x03, 0x04, 0x05, 0x09, 0x0A, 0x14, 0x15, 0x17}
    hw = load_profile()
    ch = f"twin-{uuid.uuid4()}"
    node, t = _start(hw, ch)
    host = vbus(ch)
    try:
        # idle: everything answers, errors 0, the battery at its open-circuit voltage
        for m in gets:
            for nid in (0, 1):
                d = db.decode_message(m.frame_id, bytes(_ask(host, nid, m.frame_id).data))
                assert all(math.isfinite(v) for v in d.values()), (m.name, d)
        assert db.decode_message(0x03, bytes(_ask(host, 0, 0x03).data))["Motor_Error"] == 0
        assert db.decode_message(0x04, bytes(_ask(host, 1, 0x04).data))["Encoder_Error"] == 0
        v = db.decode_message(0x17, bytes(_ask(host, 0, 0x17).data))["Vbus_Voltage"]
        assert v == pytest.approx(hw.vbus_ocv)
        # armed, a torque held: Iq = τ/Kt, the bus sags under the draw, counts from CPR
        _arm(host, node)
        tau = 1.0  # N·m at the motor
        for _ in range(40):
            host.send(msg(0x00E, codec.encode_input_torque(bytearray(8), tau)))
            host.send(msg(0x02E, codec.encode_input_torque(bytearray(8), tau)))
            time.sleep(0.01)
        iq = db.decode_message(0x14, bytes(_ask(host, 0, 0x14).data))
        assert iq["Iq_Setpoint"] == pytest.approx(node.axes[0].applied / hw.torque_constant)
        assert iq["Iq_Setpoint"] == pytest.approx(tau / hw.torque_constant, rel=0.2)
        bus = codec.decode_two_f32(_ask(host, 0, 0x17).data)
        assert bus is not None and bus[0] < hw.vbus_ocv and bus[1] > 0.0
        assert bus[0] == pytest.approx(hw.vbus_ocv - hw.vbus_resistance * bus[1])
        cnt = db.decode_message(0x0A, bytes(_ask(host, 0, 0x0A).data))
        pos, vel = codec.decode_encoder_estimates(_ask(host, 0, 0x09).data)  # type: ignore[misc]
        assert vel > 0.5  # turns/s at the motor: it is spinning up
        assert abs(cnt["Shadow_Count"] / hw.encoder_cpr - pos) < 0.2
        assert cnt["Count_in_CPR"] == cnt["Shadow_Count"] % hw.encoder_cpr
        s = node.summary()
        assert set(s["answered"]) >= {"Get_Motor_Error", "Get_Encoder_Error", "Get_IQ",
                                      "Get_Bus_Voltage_Current", "Get_Encoder_Count",
                                      "Get_Sensorless_Estimates", "Get_Sensorless_Error",
                                      "Get_Encoder_Estimates"}  # fmt: skip
        # Get_Controller_Error (0x1D, not in the 0.5 DBC) answers too; DLC-0 requests too
        host.send(msg(0x01D, b""))
        assert codec.decode_u32_reply(_reply(host, 0x01D).data) == 0
    finally:
        node.stop()
        t.join(5)
        host.shutdown()


def test_set_limits_changes_the_axis_limits_as_odrive_does() -> None:
    db = odrive_db()
    hw = load_profile()
    ch = f"twin-{uuid.uuid4()}"
    node, t = _start(hw, ch)
    host = vbus(ch)
    try:
        data = codec.encode_set_limits(bytearray(8), 10.0, 20.0)
        assert db.decode_message(0x0F, bytes(data)) == {"Velocity_Limit": 10.0,
                                                       "Current_Limit": 20.0}  # fmt: skip
        host.send(msg(0x00F, data))
        ax = node.axes[0]
        assert _wait(lambda: ax.vel_limit == 10.0 and ax.current_lim == 20.0)
        assert node.axes[1].vel_limit == 40.0  # only the axis addressed
        # the torque limit is now min(current_lim·Kt, torque_lim) = 20 A · Kt < torque_lim
        assert ax.max_torque == pytest.approx(20.0 * hw.torque_constant)
        assert ax.max_torque < hw.torque_lim
        _arm(host, node)
        host.send(msg(0x00E, codec.encode_input_torque(bytearray(8), 1.3)))
        assert _wait(lambda: ax.torque_commands == 1)
        assert ax.applied_torque(0.0) == pytest.approx(20.0 * hw.torque_constant)
        assert ax.clamped_commands == 1
        # the velocity limiter and the overspeed trip follow the new vel_limit
        assert ax.applied_torque(10.0) == 0.0
        assert ax.check_overspeed(12.5) and ax.state == frametable.IDLE
        # a non-finite Set_Limits is refused, counted
        host.send(msg(0x02F, codec.encode_set_limits(bytearray(8), math.nan, 5.0)))
        assert _wait(lambda: node.axes[1].refused_limits == 1)
        assert node.axes[1].current_lim == 50.0
    finally:
        node.stop()
        t.join(5)
        host.shutdown()


def test_the_wire_is_the_motor_shaft_through_the_gearbox() -> None:
    hw = load_profile()
    gear = Gearbox(hw)
    exact = with_fields(get_scenario("paper"), encoder={"vel_noise": 0.0})
    plant = Plant(plant_config(exact, 0))
    plant.state = (0.0, 0.0, 0.0, 1.0, -2.0, 3.0, -1.5)  # type: ignore[assignment]
    pr, _pl, vr, vl = gear.encoders(plant)
    # positions in motor turns quantised by encoder_cpr at the motor, speeds in turns/s
    assert pr == pytest.approx(10 * 1.0 / (2 * math.pi), abs=1 / 8192)
    assert pr * 8192 == round(pr * 8192)
    assert vr == pytest.approx(10 * 3.0 / (2 * math.pi), rel=1e-6)
    assert vl == pytest.approx(10 * -1.5 / (2 * math.pi), rel=1e-6)
    assert gear.wheel_torque(1.0) == pytest.approx(9.0)  # η·N
    assert gear.motor_rate(2 * math.pi) == 10.0
    # the identity without a profile: the wheel encoder, exactly as the paper's sim
    plant2 = Plant(plant_config(get_scenario("paper"), 0))
    plant2.state = plant.state
    assert Gearbox(None).encoders(plant2) == plant2.encoders()


def test_the_battery_sags_with_the_power_drawn() -> None:
    hw = load_profile()
    assert battery(hw, 0.0) == (hw.vbus_ocv, 0.0)
    v, i = battery(hw, 240.0)
    assert v * i == pytest.approx(240.0) and v == pytest.approx(hw.vbus_ocv - 0.05 * i)
    v, i = battery(hw, -100.0)  # regenerating: the bus rises
    assert v > hw.vbus_ocv and i < 0
    v, i = battery(hw, 1e9)  # beyond the pack's maximum power: held at V0/2R
    assert i == pytest.approx(hw.vbus_ocv / (2 * hw.vbus_resistance))
