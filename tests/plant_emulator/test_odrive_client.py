"""A client written from ODrive's CAN documentation, not from our codec, drives the emulator.

Raw python-can and ``struct``, as ODrive's CANSimple examples are: ``Set_Axis_State``
is ``struct.pack('<I', 8)`` (DLC 4), ``Set_Input_Torque`` ``struct.pack('<f', t)``
(DLC 4), the heartbeat is read with ``'<IBBB'``, estimates with ``'<ff'``.
"""

from __future__ import annotations

import struct
import threading
import time
import uuid

import can
import pytest

from hil.scenario import get_scenario, plant_config
from plant_emulator.cansimple import ODRIVE_COMMANDS, odrive_frame
from plant_emulator.config import EmulatorNodeConfig
from plant_emulator.node import EmulatorNode
from plant_emulator.physics.plant import Plant

# ODrive's CANSimple command ids, as its documentation lists them
HEARTBEAT, SET_AXIS_STATE, GET_ENCODER_ESTIMATES = 0x01, 0x07, 0x09
SET_CONTROLLER_MODE, SET_INPUT_VEL, SET_INPUT_TORQUE = 0x0B, 0x0D, 0x0E
AXIS_STATE_IDLE, AXIS_STATE_CLOSED_LOOP_CONTROL = 1, 8
CONTROL_MODE_TORQUE_CONTROL, INPUT_MODE_PASSTHROUGH = 1, 1


class Client:
    """ODrive's example client, for nodes 0 and 1."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)

    def send(self, node_id: int, cmd_id: int, data: bytes = b"", rtr: bool = False) -> None:
        self.bus.send(
            can.Message(
                arbitration_id=(node_id << 5 | cmd_id),
                data=data,
                is_extended_id=False,
                is_remote_frame=rtr,
            )
        )

    def wait_for(self, node_id: int, cmd_id: int, timeout: float = 10.0) -> can.Message:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            msg = self.bus.recv(0.1)
            if msg is not None and msg.arbitration_id == (node_id << 5 | cmd_id):
                return msg
        raise AssertionError(f"no frame {cmd_id:#x} from node {node_id}")

    def heartbeat(self, node_id: int) -> tuple[int, int]:
        msg = self.wait_for(node_id, HEARTBEAT)
        error, state, _result, _traj_done = struct.unpack("<IBBB", bytes(msg.data[:7]))
        return error, state

    def wait_state(self, node_id: int, state: int, timeout: float = 10.0) -> int:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            error, got = self.heartbeat(node_id)
            if got == state:
                return error
        raise AssertionError(f"node {node_id} never reported state {state}")

    def drain(self) -> None:
        while self.bus.recv(0) is not None:
            pass

    def estimates(self, node_id: int) -> tuple[float, float]:
        pos, vel = struct.unpack("<ff", bytes(self.wait_for(node_id, GET_ENCODER_ESTIMATES).data))
        return pos, vel


@pytest.fixture
def emulator():  # type: ignore[no-untyped-def]
    ch = f"odrive-{uuid.uuid4()}"
    plant = Plant(plant_config(get_scenario("paper"), 0))
    node = EmulatorNode(
        can.Bus(interface="virtual", channel=ch),
        plant,
        EmulatorNodeConfig(clock="realtime", watchdog_timeout=1.0, idle_exit=None),
        log=lambda s: None,
    )
    t = threading.Thread(target=node.run, daemon=True)
    t.start()
    client = Client(ch)
    try:
        yield node, client
    finally:
        node.stop()
        t.join(10)
        client.bus.shutdown()


def test_an_odrive_documentation_client_runs_both_axes(emulator) -> None:  # type: ignore[no-untyped-def]
    node, client = emulator
    for node_id in (0, 1):
        client.send(
            node_id,
            SET_CONTROLLER_MODE,
            struct.pack("<II", CONTROL_MODE_TORQUE_CONTROL, INPUT_MODE_PASSTHROUGH),
        )
        client.send(node_id, SET_AXIS_STATE, struct.pack("<I", AXIS_STATE_CLOSED_LOOP_CONTROL))
    for node_id in (0, 1):
        assert client.wait_state(node_id, AXIS_STATE_CLOSED_LOOP_CONTROL) == 0
    # torque forward on both wheels for a while, as 4-byte frames; the robot speeds up
    client.drain()
    first = client.estimates(0)
    for _ in range(40):
        for node_id in (0, 1):
            client.send(node_id, SET_INPUT_TORQUE, struct.pack("<f", 2.0))
        time.sleep(0.01)
    # a remote request, as the docs describe, is answered with the estimates
    client.drain()
    client.send(0, GET_ENCODER_ESTIMATES, rtr=True)
    pos, vel = client.estimates(0)
    assert vel > first[1] + 0.05 and pos > first[0]
    # a velocity setpoint is not emulated: counted by name, the axis carries on
    client.send(0, SET_INPUT_VEL, struct.pack("<ff", 1.0, 0.0))
    for node_id in (0, 1):
        client.send(node_id, SET_INPUT_TORQUE, struct.pack("<f", 0.0))
        client.send(node_id, SET_AXIS_STATE, struct.pack("<I", AXIS_STATE_IDLE))
    for node_id in (0, 1):
        assert client.wait_state(node_id, AXIS_STATE_IDLE) == 0
    s = node.summary()
    assert s["dropped"] == {"bad-length": 0, "unknown-id": 0}, s["rx_by_kind"]
    assert s["not_emulated"] == {"Set_Input_Vel": 1}
    assert s["rx_by_kind"]["SET_AXIS_STATE_RIGHT"] == 2 == s["rx_by_kind"]["SET_AXIS_STATE_LEFT"]
    assert s["torque_commands"][0] >= 41 and s["rtr_replies"] >= 1
    assert s["axis_errors"] == [0, 0]


def test_what_an_odrive_accepts_and_refuses() -> None:
    # setters: a DLC that covers the command's signals, up to 8
    for dlc in range(4, 9):
        assert odrive_frame(SET_AXIS_STATE, dlc) == odrive_frame(SET_INPUT_TORQUE, dlc) == 0
    for dlc in range(0, 4):
        assert odrive_frame(SET_AXIS_STATE, dlc) == odrive_frame(SET_INPUT_TORQUE, dlc) == 3
    assert odrive_frame(SET_CONTROLLER_MODE, 7) == 3
    # Get_Encoder_Estimates as a DLC-0 data frame is a request, as in can_simple.cpp
    assert odrive_frame(GET_ENCODER_ESTIMATES, 0) == 1
    assert odrive_frame(GET_ENCODER_ESTIMATES, 4) == 3
    assert odrive_frame(SET_INPUT_VEL, 8) == 2 and ODRIVE_COMMANDS[SET_INPUT_VEL] == "Set_Input_Vel"
    assert odrive_frame(0x1E, 8) == 3  # not a CANSimple command


def test_short_setters_are_refused_and_counted(emulator) -> None:  # type: ignore[no-untyped-def]
    node, client = emulator
    client.send(0, SET_AXIS_STATE, struct.pack("<H", AXIS_STATE_CLOSED_LOOP_CONTROL))  # DLC 2
    client.send(1, SET_AXIS_STATE, struct.pack("<I", AXIS_STATE_CLOSED_LOOP_CONTROL) + b"\0")
    client.send(1, GET_ENCODER_ESTIMATES)  # DLC 0: a request (lockstep would ignore it)
    assert client.wait_state(1, AXIS_STATE_CLOSED_LOOP_CONTROL) == 0
    end = time.monotonic() + 10
    while node.summary()["rtr_replies"] == 0 and time.monotonic() < end:
        time.sleep(0.01)
    _, state0 = client.heartbeat(0)
    assert state0 == AXIS_STATE_IDLE
    s = node.summary()
    assert s["dropped"]["bad-length"] == 1
    assert s["rx_by_kind"]["SET_AXIS_STATE_LEFT"] == 1
    assert s["rx_by_kind"]["ENCODER_LEFT"] == 1 and s["rtr_replies"] == 1


def test_the_emulator_subscribes_to_every_cansimple_command_of_its_nodes() -> None:
    from plant_emulator.cansimple import odrive_filters

    filters = odrive_filters(0, 1)
    passed = {
        i
        for i in range(0x800)
        if any(i & f["can_mask"] == f["can_id"] & f["can_mask"] for f in filters)  # type: ignore[operator]
    }
    assert passed == {n << 5 | c for n in (0, 1) for c in range(0x02, 0x1E)}
