"""Over CAN: the nodes through real frames, in one process, and their acceptance filters
(the launcher's runs over CAN: test_launcher.py)."""

from __future__ import annotations

import math
import threading
import time
import uuid
from pathlib import Path

import can
import pytest
from support import Sniffer, answer_preflight, msg, vbus

from firmware.core.controller import Controller
from firmware.faults import Fault
from firmware.node import FirmwareNode
from firmware.nodeconfig import NodeConfig
from hil.scenario import controller_config, get_scenario, plant_config
from hil.trial import run_trial
from plant_emulator.config import EmulatorNodeConfig
from plant_emulator.node import EmulatorNode
from plant_emulator.physics.plant import Plant
from protocol import codec, framekinds, frametable


def _emulator(channel: str, seed: int = 0, **cfg: object) -> tuple[EmulatorNode, threading.Thread]:
    sc = get_scenario("paper")
    node = EmulatorNode(vbus(channel), Plant(plant_config(sc, seed)), EmulatorNodeConfig(**cfg),
                        log=lambda s: None)  # fmt: skip
    t = threading.Thread(target=node.run, daemon=True)
    t.start()
    return node, t


def _wait_for(pred, timeout: float = 5.0) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


# --------------------------------------------------------------------------- 4: paths


def test_startup_handshake_through_real_frames() -> None:
    ch = f"t-{uuid.uuid4()}"
    sniff = Sniffer(ch)
    emu, et = _emulator(ch)
    try:
        sc = get_scenario("paper", seconds=1.0)
        node = FirmwareNode(vbus(ch), Controller(controller_config(sc, "dual", 0)),
                            NodeConfig(seconds=1.0), log=lambda s: None)  # fmt: skip
        assert node.run() == Fault.NONE
        assert node.cycles == 20 and node.acknowledged
        # The firmware's requests, in order, for each axis: torque mode, zero torque,
        # closed loop ... then at the end zero torque and IDLE.
        for side, node_id in ((0, 0), (1, 1)):
            mode = sniff.of(frametable.arbitration_id(node_id, frametable.CMD_SET_CONTROLLER_MODE))
            states = sniff.of(frametable.arbitration_id(node_id, frametable.CMD_SET_AXIS_STATE))
            torques = sniff.of(frametable.arbitration_id(node_id, frametable.CMD_SET_INPUT_TORQUE))
            assert [codec.decode_set_controller_mode(m.data) for m in mode] == [(1, 1)]
            assert [codec.decode_set_axis_state(m.data) for m in states] == [8, 1]
            assert mode[0].timestamp <= torques[0].timestamp <= states[0].timestamp
            assert codec.decode_input_torque(torques[0].data) == 0.0
            assert codec.decode_input_torque(torques[-1].data) == 0.0
            assert len(torques) == 1 + 20 + 1
            del side
        assert emu.axes[0].state == frametable.IDLE and emu.axes[0].error == 0
    finally:
        emu.stop()
        et.join(5)
        sniff.close()


def test_watchdog_estop_and_clear_errors_through_real_frames() -> None:
    ch = f"t-{uuid.uuid4()}"
    emu, et = _emulator(ch, watchdog_timeout=0.2)
    host = vbus(ch)
    hb = frametable.arbitration_id(0, frametable.CMD_HEARTBEAT)
    try:
        buf = bytearray(8)

        def last_heartbeat() -> tuple[int, int] | None:
            got = None
            while (m := host.recv(0.0)) is not None:
                if m.arbitration_id == hb:
                    got = codec.decode_heartbeat(m.data)
            return got

        host.send(msg(0x00B, codec.encode_set_controller_mode(bytearray(8), 1, 1)))
        host.send(msg(0x007, codec.encode_set_axis_state(buf, 8)))
        assert _wait_for(lambda: emu.axes[0].state == frametable.CLOSED_LOOP_CONTROL)
        t_last = time.monotonic()
        host.send(msg(0x00E, codec.encode_input_torque(bytearray(8), 1.5)))
        assert _wait_for(lambda: emu.axes[0].applied_torque() == 1.5, 1.0)
        # no more torque commands: the watchdog trips, torque 0, error, IDLE
        assert _wait_for(
            lambda: emu.axes[0].error & frametable.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED, 3.0
        )
        assert time.monotonic() - t_last >= 0.2
        assert emu.axes[0].applied_torque() == 0.0
        assert _wait_for(lambda: last_heartbeat() == (0x800, frametable.IDLE), 2.0)
        # closed loop is refused while the error is latched ...
        host.send(msg(0x007, codec.encode_set_axis_state(buf, 8)))
        time.sleep(0.1)
        assert emu.axes[0].state == frametable.IDLE
        # ... until Clear_Errors
        host.send(msg(0x018))
        assert _wait_for(lambda: emu.axes[0].error == 0)
        host.send(msg(0x007, codec.encode_set_axis_state(buf, 8)))
        assert _wait_for(lambda: emu.axes[0].state == frametable.CLOSED_LOOP_CONTROL)
        host.send(msg(0x00E, codec.encode_input_torque(bytearray(8), 2.0)))
        host.send(msg(0x002))  # Estop
        assert _wait_for(lambda: emu.axes[0].error & frametable.AXIS_ERROR_ESTOP_REQUESTED)
        assert emu.axes[0].state == frametable.IDLE and emu.axes[0].applied_torque() == 0.0
        # a NaN torque disarms the axis as ODrive does (MODULATION_IS_NAN: MOTOR_FAILED)
        host.send(msg(0x018))
        host.send(msg(0x007, codec.encode_set_axis_state(buf, 8)))
        assert _wait_for(lambda: emu.axes[0].state == frametable.CLOSED_LOOP_CONTROL)
        host.send(msg(0x00E, codec.encode_input_torque(bytearray(8), math.nan)))
        assert _wait_for(lambda: emu.axes[0].error & 0x40)
        assert emu.axes[0].state == frametable.IDLE
        assert emu.axes[1].state == frametable.IDLE  # the other axis was never addressed
    finally:
        emu.stop()
        et.join(5)
        host.shutdown()


class FakeDrives:
    """Two drives that heartbeat and obey state requests but send encoders only
    while ``feeding`` is set: the stale-feedback path."""

    def __init__(self, channel: str) -> None:
        self.bus = vbus(channel)
        self.state = [1, 1]
        self.feeding = threading.Event()
        self.feeding.set()
        self.stop = threading.Event()
        self.torques: list[tuple[int, float]] = []
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self) -> None:
        next_hb = 0.0
        next_enc = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                for n in (0, 1):
                    self.bus.send(
                        msg(n << 5 | 1, codec.encode_heartbeat(bytearray(8), 0, self.state[n]))
                    )
                next_hb = now + 0.05
            if now >= next_enc and self.feeding.is_set():
                for n in (0, 1):
                    self.bus.send(
                        msg(n << 5 | 9, codec.encode_encoder_estimates(bytearray(8), 0.0, 0.0))
                    )
                next_enc = now + 0.05
            m = self.bus.recv(0.005)
            if m is None or answer_preflight(self.bus, m):  # the firmware's pre-flight
                continue
            if (
                m.is_remote_frame
                and m.arbitration_id & 0x1F == frametable.CMD_GET_ENCODER_ESTIMATES
            ):
                if self.feeding.is_set():
                    self.bus.send(msg(m.arbitration_id, codec.encode_encoder_estimates(
                        bytearray(8), 0.0, 0.0)))  # fmt: skip
                continue
            node, cmd = frametable.split_id(m.arbitration_id)
            if node in (0, 1) and cmd == frametable.CMD_SET_AXIS_STATE:
                self.state[node] = codec.decode_set_axis_state(m.data) or 1
            elif node in (0, 1) and cmd == frametable.CMD_SET_INPUT_TORQUE:
                self.torques.append((node, codec.decode_input_torque(m.data) or 0.0))

    def close(self) -> None:
        self.stop.set()
        self.t.join(2)
        self.bus.shutdown()


def test_stale_feedback_goes_safe_through_real_frames() -> None:
    ch = f"t-{uuid.uuid4()}"
    drives = FakeDrives(ch)
    sniff = Sniffer(ch)
    try:
        sc = get_scenario("paper")
        cfg = NodeConfig(clock="realtime", seconds=30.0, stale_periods=3, stale_floor=0.15)
        node = FirmwareNode(vbus(ch), Controller(controller_config(sc, "tna", 0)), cfg,
                            log=lambda s: None)  # fmt: skip
        threading.Timer(1.0, drives.feeding.clear).start()  # the encoders fall silent
        t0 = time.monotonic()
        assert node.run() == Fault.STALE_FEEDBACK
        assert time.monotonic() - t0 < 5.0
        assert "encoder estimate" in node.why and "old" in node.why
        assert node.acknowledged  # the fake drives went IDLE when asked
        assert drives.state == [frametable.IDLE, frametable.IDLE]
        assert [t for _, t in drives.torques[-2:]] == [0.0, 0.0]
        st = sniff.await_status(frametable.STATE_FAULT)
        assert st[0] == frametable.STATE_FAULT and st[2] & Fault.STALE_FEEDBACK.bit
        # reaction: safe within the stale limit (+ one period, + a stall allowance)
        assert node.summary()["reaction_s"] < 0.15 + 0.05 + 0.3
    finally:
        sniff.close()
        drives.close()


def test_startup_without_drives_is_a_startup_fault() -> None:
    ch = f"t-{uuid.uuid4()}"
    node = FirmwareNode(vbus(ch), Controller(controller_config(get_scenario("paper"), "dual", 0)),
                        NodeConfig(startup_timeout=0.3), log=lambda s: None)  # fmt: skip
    assert node.run() == Fault.STARTUP
    assert "no heartbeat from axis 0 (right) and 1 (left)" in node.why


# ------------------------------------------------------------- 2: lockstep equality


def test_lockstep_with_python_can_virtual_bus_in_one_process() -> None:
    """The same core and nodes on python-can's in-process virtual bus (threads)."""
    ch = f"t-{uuid.uuid4()}"
    sniff = Sniffer(ch)
    emu, et = _emulator(ch, seed=1)
    try:
        sc = get_scenario("paper", seconds=5.0)
        node = FirmwareNode(vbus(ch), Controller(controller_config(sc, "hce", 1)),
                            NodeConfig(seconds=5.0), log=lambda s: None)  # fmt: skip
        assert node.run() == Fault.NONE
        tr = [codec.decode_input_torque(m.data) for m in sniff.of(frametable.ID_TORQUE_RIGHT)]
    finally:
        emu.stop()
        et.join(5)
        sniff.close()
    trial = run_trial("hce", seed=1, seconds=5.0, record=True)
    assert trial.series is not None
    assert tr[1:-1] == list(trial.series["tau"][:, 0])


@pytest.mark.parametrize("interface", ["virtual", "dualcan"])
@pytest.mark.parametrize("no_filters", [False, True])
def test_acceptance_filters_pass_only_what_the_node_consumes(
    no_filters: bool, interface: str
) -> None:
    import argparse
    import tempfile

    from hil.nodeargs import open_node_bus
    from protocol.relay import Relay

    relay = None
    if interface == "virtual":
        ch = f"t-{uuid.uuid4()}"
    else:  # the relay bus: the filters are applied in the relay process's loop
        relay = Relay(Path(tempfile.mkdtemp(prefix="dc-")) / "bus.sock").start()
        ch = str(relay.path)
    args = argparse.Namespace(interface=interface, channel=ch, bus_config=None, faults=None,
                              config=None, no_filters=no_filters)  # fmt: skip
    cls = framekinds.FrameClassifier()
    node_bus = open_node_bus(args, accept=framekinds.firmware_rx_ids(cls))
    other = can.Bus(interface=interface, channel=ch)
    try:
        for arb in (
            frametable.ID_HEARTBEAT_LEFT,
            frametable.ID_TRACKING_ERROR,
            0x123,
            frametable.ID_ENCODER_RIGHT,
        ):
            other.send(msg(arb, bytes(8)))
        got = []
        while (m := node_bus.recv(0.2)) is not None:
            got.append(m.arbitration_id)
        if no_filters:
            assert got == [
                frametable.ID_HEARTBEAT_LEFT,
                frametable.ID_TRACKING_ERROR,
                0x123,
                frametable.ID_ENCODER_RIGHT,
            ]
        else:
            assert got == [frametable.ID_HEARTBEAT_LEFT, frametable.ID_ENCODER_RIGHT]
        assert set(framekinds.emulator_rx_ids(cls)) == {
            frametable.arbitration_id(n, c)
            for n in (0, 1)
            for c in (0x02, 0x07, 0x0B, 0x0E, 0x18, 0x0F, *frametable.GET_COMMANDS)
        }
    finally:
        node_bus.shutdown()
        other.shutdown()
        if relay is not None:
            relay.stop()
            relay.path.parent.rmdir()


# ------------------------------------------------- the cyclic feedback source


def test_rtr_feedback_source_requests_at_every_deadline() -> None:
    """The other source, same accounting: one RTR pair per executed cycle, and the
    pre-flight's one before them."""
    ch = f"t-{uuid.uuid4()}"
    emu, et = _emulator(ch, clock="realtime")
    try:
        sc = get_scenario("paper", seconds=1.0)
        cfg = NodeConfig(clock="realtime", seconds=1.0, feedback="rtr")
        node = FirmwareNode(vbus(ch), Controller(controller_config(sc, "dual", 0)), cfg,
                            log=lambda s: None)  # fmt: skip
        assert node.run() == Fault.NONE, node.why
    finally:
        emu.stop()
        et.join(5)
    assert node.summary()["feedback"] == "rtr"
    assert (
        emu.counts[framekinds.ENCODER_RIGHT]
        == emu.counts[framekinds.ENCODER_LEFT]
        == node.cycles + 1
    )
