"""One master per identifier: a second sender of a node's own ids is a named fault.

* the watch itself (protocol.onemaster): data frames of our ids count, whatever their
  DLC; remote requests, CANSimple's DLC-0 requests, extended ids do not;
* a dry run (real processes, the relay bus) with another client sending
  Set_Input_Torque (±1e6, ±inf, 4 and 8 bytes) once the loop runs, in realtime and in
  lockstep: the firmware stops with ``second-sender`` (exit 11), the run fails naming
  it, the torque frames are counted against the limit, the last torques are zero and
  the drives are left IDLE and Estopped; summary.json is strict JSON;
* a forged heartbeat during a run: the emulated drives stop (``second-sender`` in the
  emulator's summary, exit 1), the run fails naming it;
* the emulator in process: a forged heartbeat or estimate stops its drives; the
  firmware's RTR requests and DLC-0 requests with the drives' ids do not.

No false positive in normal runs: tests/hil/test_launcher.py asserts that a clean run
saw no second sender and no unsafe torque frame.
"""

from __future__ import annotations

import math
import struct
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import can
import pytest
from support import msg, vbus

from firmware.faults import Fault
from hil.launcher import RunOptions, run_hil
from hil.launcher.canlog import log_frames
from hil.scenario import get_scenario, plant_config
from plant_emulator.config import EmulatorNodeConfig
from plant_emulator.node import EmulatorNode
from plant_emulator.physics.plant import Plant
from protocol import codec, framekinds, frametable, telemetry
from protocol.bus import open_bus
from protocol.hardware import WireUnits, load_profile
from protocol.onemaster import (
    SecondSenderWatch,
    emulator_own_ids,
    emulator_request_ids,
    firmware_own_ids,
)
from protocol.relay import Relay
from protocol.strictjson import dumps, loads_strict

CLS = framekinds.DEFAULT_CLASSIFIER


# ------------------------------------------------------------------------ the watch


def test_the_watch_counts_data_frames_of_our_ids_and_nothing_else() -> None:
    fw = SecondSenderWatch(firmware_own_ids(CLS), names=firmware_own_ids(CLS))
    emu = SecondSenderWatch(emulator_own_ids(CLS), request_ids=emulator_request_ids(CLS))
    rtr = can.Message(arbitration_id=frametable.ID_ENCODER_RIGHT, is_extended_id=False,
                      is_remote_frame=True, dlc=8)  # fmt: skip
    not_ours = [
        rtr,  # the firmware's request for an estimate: the drive's id, but a request
        msg(frametable.ID_ENCODER_LEFT),  # CANSimple's DLC-0 request, answered like an RTR
        can.Message(arbitration_id=frametable.ID_TORQUE_RIGHT, is_extended_id=True, data=bytes(8)),
        msg(frametable.ID_ESTOP_RIGHT),  # anyone may Estop the drives
        msg(0x00D, bytes(8)),  # Set_Input_Vel to axis 0: the firmware never sends it
    ]
    for m in not_ours:
        assert not fw.check(m) and not emu.check(m), m
    assert fw.count == emu.count == 0 and fw.first is None
    # a torque frame of any DLC, a telemetry frame: the firmware's own ids
    assert fw.check(msg(frametable.ID_TORQUE_LEFT, struct.pack("<f", math.inf)))
    assert fw.check(msg(frametable.ID_TORQUE_LEFT, bytes(8)))
    assert fw.check(msg(frametable.ID_CONTROLLER_STATUS, bytes(8)))
    assert fw.count == 3 and fw.by_id == {
        frametable.ID_TORQUE_LEFT: 2,
        frametable.ID_CONTROLLER_STATUS: 1,
    }
    assert fw.first is not None and fw.first["dlc"] == 4
    assert "0x02e (TORQUE_LEFT, DLC 4)" in fw.describe() and "3 such frames" in fw.describe()
    # a heartbeat, an estimate (with data), a truth frame: the emulator's own ids
    for arb in (
        frametable.ID_HEARTBEAT_RIGHT,
        frametable.ID_ENCODER_LEFT,
        frametable.ID_SIM_POSE_XY,
    ):
        assert emu.check(msg(arb, bytes(8)))
    assert not fw.check(msg(frametable.ID_HEARTBEAT_RIGHT, bytes(8)))  # the drives', not ours
    loads_strict(dumps(fw.summary()))


# ------------------------------------------------------------------ the dry runs


def _forged_torques() -> list[can.Message]:
    """Set_Input_Torque to both axes: ±1e6 and ±inf, as 4-byte (ODrive's examples) and
    8-byte (the DBC's) frames."""
    out = []
    for arb in (frametable.ID_TORQUE_RIGHT, frametable.ID_TORQUE_LEFT):
        for v in (1e6, -1e6, math.inf, -math.inf):
            out.append(msg(arb, struct.pack("<f", v)))
            out.append(msg(arb, struct.pack("<f", v) + bytes(4)))
    return out


def _forged_heartbeat() -> list[can.Message]:
    """A heartbeat of axis 0 saying all is well (closed loop, no error)."""
    return [msg(frametable.ID_HEARTBEAT_RIGHT, codec.encode_heartbeat(bytearray(8), 0, 8))]


class Rogue(threading.Thread):
    """Another client of the run's bus: once the controller's status frames report the
    loop running (cycle >= 10), it sends ``frames`` once."""

    def __init__(self, channel: str, frames: list[can.Message]) -> None:
        super().__init__(daemon=True)
        filters = framekinds.acceptance_filters([frametable.ID_CONTROLLER_STATUS])
        self.bus = open_bus("dualcan", channel, can_filters=filters)
        self.frames = frames
        self.sent_at: float | None = None
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            m = self.bus.recv(0.1)
            st = None if m is None else telemetry.decode_controller_status(m.data)
            if st is not None and st[0] == frametable.STATE_RUNNING and st[3] >= 10:
                for f in self.frames:
                    self.bus.send(f)
                self.sent_at = time.time()
                return

    def close(self) -> None:
        self.done.set()
        self.join(5)
        self.bus.shutdown()


def _run_with_rogue(tmp: Path, clock: str, frames: list[can.Message]) -> tuple[int, Any, Path]:
    relay = Relay(Path(tempfile.mkdtemp(prefix="dc-ss-")) / "bus.sock").start()
    rogue = Rogue(str(relay.path), frames)
    rogue.start()
    out = tmp / "run"
    try:
        code, s = run_hil(
            RunOptions(mode="dual", seconds=8, clock=clock, out=str(out), progress=False,
                       recording=False, interface="dualcan", channel=str(relay.path))
        )  # fmt: skip
    finally:
        rogue.close()
        relay.stop()
        relay.path.parent.rmdir()
    assert rogue.sent_at is not None, "the rogue never saw the loop running"
    return code, s, out


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_a_second_sender_of_torques_stops_the_run_naming_it(tmp_path: Path, clock: str) -> None:
    code, s, out = _run_with_rogue(tmp_path, clock, _forged_torques())
    ctl = s["processes"]["controller"]
    assert code == 1 and s["ok"] is False
    assert s["fault"] == "second-sender" == s["controller"]["fault"]
    assert ctl["returncode"] == Fault.SECOND_SENDER == 11
    assert "another master is on the bus" in s["fault_reason"]
    assert s["controller"]["second_sender"]["frames"] >= 1
    assert s["cycles"] < s["steps"]  # stopped, not completed
    # the bus's own verdict on the torque frames: counted and named, never Infinity
    tf = s["torque_frames"]
    # the limit as the frames carry it: the firmware's 12 N·m at the wheel, at the motor
    hw = load_profile()
    assert tf["non_finite"] == 8 and tf["over_limit"] == 8
    assert tf["limit"] == WireUnits(hw).motor_torque(hw.torque_limit) == pytest.approx(12 / 9, 1e-3)
    assert s["max_torque"] == 1e6 and s["bus_fault"]["fault"] == "unsafe-torque-frames"
    text = (out / "summary.json").read_text()
    assert loads_strict(text) and "Infinity" not in text and "NaN" not in text
    for node in ("controller", "emulator"):
        loads_strict((out / f"{node}.json").read_text())
    # the safe stop: the firmware's last torque to each axis is zero (its frames are the
    # finite ones within the limit: the rogue's are ±1e6 and ±inf, and may still arrive
    # after it), the drives are left IDLE with the Estop latched (a second master must
    # not re-arm them)
    tr, tl = log_frames(out / "can.log")["torques"]
    ours = [[t for t in side if math.isfinite(t) and abs(t) <= 12.0] for side in (tr, tl)]
    assert ours[0][-1] == 0.0 and ours[1][-1] == 0.0
    assert s["controller"]["estop_sent"] is True
    e = s["emulator"]
    assert e["axis_states"] == [frametable.IDLE, frametable.IDLE]
    assert all(err & frametable.AXIS_ERROR_ESTOP_REQUESTED for err in e["axis_errors"])
    assert e["fault"] is None  # the drives' own ids were not forged


def test_a_forged_heartbeat_stops_the_drives_and_the_run(tmp_path: Path) -> None:
    code, s, out = _run_with_rogue(tmp_path, "lockstep", _forged_heartbeat())
    e = s["emulator"]
    assert code == 1 and s["fault"] == "second-sender"
    assert e["fault"] == "second-sender" and e["can_error"] == 1
    assert e["second_sender"]["first"]["id"] == "0x001"
    assert s["processes"]["emulator"]["returncode"] == 1
    assert s["processes"]["controller"]["returncode"] != 0  # it saw its drives stop
    assert "emulated drives saw a frame with their id 0x001" in s["fault_reason"]
    tr, tl = log_frames(out / "can.log")["torques"]
    assert tr[-1] == 0.0 and tl[-1] == 0.0
    loads_strict((out / "summary.json").read_text())


# ------------------------------------------------------------- the emulator alone


def _emulator(ch: str, code: list[int]) -> tuple[EmulatorNode, threading.Thread]:
    node = EmulatorNode(vbus(ch), Plant(plant_config(get_scenario("paper"), 0)),
                        EmulatorNodeConfig(clock="realtime"), log=lambda s: None)  # fmt: skip
    t = threading.Thread(target=lambda: code.append(node.run()), daemon=True)
    t.start()
    return node, t


def _arm(host: can.BusABC, node: EmulatorNode) -> None:
    for n in (0, 1):
        host.send(msg(n << 5 | 0x0B, codec.encode_set_controller_mode(bytearray(8), 1, 1)))
        host.send(msg(n << 5 | 0x07, codec.encode_set_axis_state(bytearray(8), 8)))
    end = time.monotonic() + 5
    while not node.closed_loop and time.monotonic() < end:
        time.sleep(0.01)
    assert node.closed_loop


@pytest.mark.parametrize(
    "forged",
    [
        msg(frametable.ID_HEARTBEAT_LEFT, codec.encode_heartbeat(bytearray(8), 0, 8)),
        msg(frametable.ID_ENCODER_RIGHT, codec.encode_encoder_estimates(bytearray(8), 1.0, 0.0)),
        msg(frametable.ID_ENCODER_RIGHT, bytes(3)),  # any DLC but 0: still our id
    ],
    ids=["heartbeat", "estimate", "short-estimate"],
)
def test_the_emulated_drives_stop_on_a_forged_frame_of_their_ids(forged: can.Message) -> None:
    ch = f"ss-{uuid.uuid4()}"
    code: list[int] = []
    node, t = _emulator(ch, code)
    host = vbus(ch)
    try:
        _arm(host, node)
        # the firmware's ways of asking for an estimate are not a second sender
        for side in (0, 1):
            arb = CLS.ids[framekinds.ENCODER_RIGHT + side]
            host.send(can.Message(arbitration_id=arb, is_extended_id=False,
                                  is_remote_frame=True, dlc=8))  # fmt: skip
            host.send(msg(arb))  # DLC 0
        time.sleep(0.3)
        assert node.closed_loop and node.one_master.count == 0 and node.rtr_replies >= 4
        host.send(forged)
        end = time.monotonic() + 3
        while node.closed_loop and time.monotonic() < end:
            time.sleep(0.01)
        assert all(ax.state == frametable.IDLE for ax in node.axes)
        assert all(ax.error & frametable.AXIS_ERROR_ESTOP_REQUESTED for ax in node.axes)
        assert all(ax.applied_torque() == 0.0 for ax in node.axes)
        s = node.summary()
        assert s["fault"] == "second-sender" and s["second_sender"]["frames"] == 1
    finally:
        node.stop()
        t.join(5)
        host.shutdown()
    assert code == [1]  # stopped on request, but never a clean end after a second sender
