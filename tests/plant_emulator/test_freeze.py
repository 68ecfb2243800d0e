"""A frozen twin comes back as a drive whose watchdog expired.

A real emulator process (realtime) is frozen with SIGSTOP for longer than its torque
watchdog while a client keeps commanding torque, then resumed with SIGCONT. A drive's
watchdog runs on the drive: on resume the emulator trips its watchdogs before it
integrates any step or takes any command queued behind the freeze, so not one physics
step after the freeze carries the pre-freeze torque (the burst of steps it catches up
on is integrated with the axes IDLE, torque 0; the queued commands act from then)."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import can
import numpy as np

from protocol import codec, frametable
from protocol.bus import open_bus
from tests.support import Nodes


def _send(bus: can.BusABC, arb: int, data: bytes | bytearray) -> None:
    bus.send(can.Message(arbitration_id=arb, is_extended_id=False, data=data))


def test_sigstop_longer_than_the_watchdog_applies_no_torque_after_resume(
    nodes: Nodes, tmp_path: Path
) -> None:
    nodes.spawn("bus", "bus", "--port", "0")
    url = nodes.remote_url()
    emu = nodes.spawn("emulator", "emulator", "--interface", "remote", "--channel", url,
                      "--clock", "realtime", "--watchdog", "0.3", "--idle-exit", "30s",
                      "--summary", str(tmp_path / "emu.json"),
                      "--truth-out", str(tmp_path / "truth.npz"))  # fmt: skip
    host = open_bus("remote", url)  # with the bus token, as every dualcan node
    stop = threading.Event()
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # the emulator is up: its heartbeats arrive
            m = host.recv(0.5)
            if m is not None and m.arbitration_id == frametable.ID_HEARTBEAT_RIGHT:
                break
        for nid in (0, 1):
            _send(host, nid << 5 | 0x0B, codec.encode_set_controller_mode(bytearray(8), 1, 1))
            _send(host, nid << 5 | 0x07, codec.encode_set_axis_state(bytearray(8), 8))
        tq = codec.encode_input_torque(bytearray(8), 0.5)  # N·m at the motor

        def command() -> None:  # the controller: a torque every 10 ms, freeze or not
            while not stop.is_set():
                _send(host, frametable.ID_TORQUE_RIGHT, tq)
                _send(host, frametable.ID_TORQUE_LEFT, tq)
                time.sleep(0.01)

        t = threading.Thread(target=command, daemon=True)
        t.start()
        assert nodes.wait_text("emulator", "realtime starts", 30.0), nodes.text("emulator")
        time.sleep(0.5)  # running, torque applied
        t_stop = time.monotonic()
        os.kill(emu.pid, signal.SIGSTOP)
        time.sleep(1.0)  # > the 0.3-s watchdog
        os.kill(emu.pid, signal.SIGCONT)
        time.sleep(0.5)
    finally:
        stop.set()
        time.sleep(0.05)
        emu.send_signal(signal.SIGTERM)
        emu.wait(30)
        host.shutdown()
    s = json.loads((tmp_path / "emu.json").read_text())
    assert all(e & frametable.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED for e in s["axis_errors"]), s
    assert s["axis_states"] == [frametable.IDLE, frametable.IDLE]
    truth = np.load(tmp_path / "truth.npz")
    tt, tau = truth["t"], truth["tau"]
    before = tt < t_stop - 0.05
    assert np.all(tau[before & (tt > t_stop - 0.4)] != 0.0)  # it was driving
    after = tt > t_stop + 0.01  # every step integrated after the process resumed
    assert after.sum() > 100  # the burst caught up on the freeze, and the run went on
    assert np.all(tau[after] == 0.0), tau[after][tau[after] != 0.0][:5]
