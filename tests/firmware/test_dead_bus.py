"""A dead bus under a running pair of nodes: each says what happened.

The bus server is killed (SIGKILL) while the emulator and the controller run a
realtime loop over it. The emulator must exit 1 with one line saying the bus
connection was lost and whether its last (IDLE) heartbeats could be sent; the
controller must exit with its bus-error class (9), saying the connection was lost
and that its safe-state frames could not be sent, never "Estop sent" (nothing can be
sent on a bus that is gone). Both summaries count what failed.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

from firmware.faults import Fault
from tests.support import Nodes


def test_killing_the_bus_under_both_nodes(nodes: Nodes, tmp_path: Path) -> None:
    bus = nodes.spawn("bus", "bus", "--port", "0")
    url = nodes.remote_url()
    common = ("--interface", "remote", "--channel", url, "--clock", "realtime")
    emu = nodes.spawn("emulator", "emulator", *common, "--summary", str(tmp_path / "emu.json"))
    ctl = nodes.spawn("controller", "controller", *common, "--seconds", "600",
                      "--summary", str(tmp_path / "ctl.json"))  # fmt: skip
    assert nodes.wait_text("controller", "realtime loop", 60.0), nodes.text("controller")
    time.sleep(0.5)
    bus.send_signal(signal.SIGKILL)
    assert emu.wait(60) == 1, nodes.text("emulator")
    assert ctl.wait(60) == Fault.BUS_ERROR, nodes.text("controller")

    # (a "send failed" line may come first, if a send noticed before a receive did)
    emu_lines = nodes.text("emulator").splitlines()
    lost = [ln for ln in emu_lines if "the bus connection was lost" in ln]
    assert len(lost) == 1 and lost[0] == emu_lines[-1], nodes.text("emulator")
    assert "axes IDLE, torque 0" in lost[0]
    assert "heartbeats could not be sent" in lost[0]
    e = json.loads((tmp_path / "emu.json").read_text())
    assert e["exit_reason"].startswith("bus error") and e["tx_errors"] >= 2
    assert e["axis_states"] == [1, 1]  # IDLE

    fault = [ln for ln in nodes.text("controller").splitlines() if "FAULT" in ln]
    assert len(fault) == 1, nodes.text("controller")
    assert "FAULT bus-error" in fault[0] and "the bus connection was lost" in fault[0]
    assert "could not be sent" in fault[0] and "Estop sent" not in fault[0]
    c = json.loads((tmp_path / "ctl.json").read_text())
    assert c["safe_frames_failed"] == 4 and c["estop_failed"] and not c["estop_sent"]
    assert c["fault"] == "bus-error" and c["exit_code"] == Fault.BUS_ERROR
