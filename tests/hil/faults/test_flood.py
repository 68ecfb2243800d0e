"""A flood at full rate during a realtime run over the default (remote) bus: the
firmware keeps its period or reports its misses, and still goes safe in time when
the emulator is killed in the middle of the flood."""

from __future__ import annotations

import json
import os
import signal
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import Nodes

from firmware.faults import Fault
from protocol.bus import EmbeddedBusServer


def realtime_run(nodes: Nodes, url: str, tag: str, rate: str | None) -> dict[str, Any]:
    """Emulator + controller (realtime, T = 50 ms); with ``rate``, the fuzzer floods
    (kinds ``absorb``) from the moment the axes are in closed loop; the emulator is
    killed -9 after ``FLOOD_S`` (in the flood, if the firmware is still running)."""
    tmp = nodes.tmp
    bus = ["--channel", url]
    emu = nodes.spawn(f"{tag}-emu", "emulator", *bus, "--clock", "realtime")
    ctl = nodes.spawn(
        f"{tag}-ctl", "controller", *bus, "--clock", "realtime", "--seconds", "60",
        "--summary", str(tmp / f"{tag}-ctl.json"), "--timing-out", str(tmp / f"{tag}.npz"),
    )  # fmt: skip
    assert nodes.wait_text(f"{tag}-ctl", "closed loop", 30), nodes.text(f"{tag}-ctl")
    fz = None
    if rate is not None:
        fz = nodes.spawn(
            f"{tag}-fuzz", "fuzz", *bus, "--kinds", "absorb", "--rate", rate, "--seed", "1",
            "--json", "--summary", str(tmp / f"{tag}-fuzz.json"),
        )  # fmt: skip
        assert nodes.wait_text(f"{tag}-fuzz", "dualcan fuzz: on", 20)
    time.sleep(FLOOD_S)
    alive = ctl.poll() is None
    t_kill = time.time()
    emu.kill()
    emu.wait(5)
    ctl.wait(15)
    if fz is not None:
        fz.send_signal(signal.SIGTERM)
        fz.wait(15)
    s = json.loads((tmp / f"{tag}-ctl.json").read_text())
    with np.load(tmp / f"{tag}.npz") as z:
        timing = {k: z[k] for k in z.files}
    rep = json.loads((tmp / f"{tag}-fuzz.json").read_text()) if fz is not None else None
    return {"summary": s, "timing": timing, "fuzz": rep, "alive_at_kill": alive,
            "t_kill": t_kill, "rc": ctl.returncode, "out": nodes.text(f"{tag}-ctl")}  # fmt: skip


FLOOD_S = 3.0  # seconds of flood before the emulator is killed
#: a 1 Mbit/s CAN bus saturated with 8-byte frames carries ~8 700 frames/s
BUS_RATE = "8000"
STALE_LIMIT, T, ALLOWANCE = 0.5, 0.05, 0.3  # max(5·T, stale_floor); a VM stall


def check_loop_honest(run: dict[str, Any]) -> dict[str, float]:
    s = run["summary"]
    z = run["timing"]
    loop = s["loop"]
    T_ns = loop["period_ns"]
    k = z["loop_k"]
    # every deadline of the grid up to the last cycle was run or skipped (counted)
    assert loop["cycles"] + loop["skipped"] == int(k[-1]) + 1
    # the reported misses are the recorded ones: late wake + compute past the next deadline
    missed = int(np.sum(z["loop_lateness_ns"] + z["loop_compute_ns"] > T_ns))
    assert missed == loop["missed_cycles"] == int(np.sum(z["loop_missed"]))
    assert s["misses"] == loop["misses"] == loop["missed_cycles"] + loop["skipped"]
    late = z["loop_lateness_ns"] / 1e6
    return {"p50_ms": float(np.percentile(late, 50)), "p99_ms": float(np.percentile(late, 99)),
            "max_ms": float(late.max()), "misses": float(s["misses"])}  # fmt: skip


@pytest.mark.slow
def test_flood_during_a_realtime_run(nodes: Nodes, tmp_path: Path) -> None:
    """No flood, a flood at the rate of a saturated 1 Mbit/s bus, a flood at full rate."""
    with EmbeddedBusServer(port=0, channel=f"flood-{uuid.uuid4()}") as srv:
        plan = (("base", None), ("bus_rate", BUS_RATE), ("full", "max"))
        runs = {name: realtime_run(nodes, srv.url, name, rate) for name, rate in plan}
    figures: dict[str, Any] = {}
    for name, run in runs.items():
        s, out = run["summary"], run["out"]
        # whatever the flood did: the firmware ended in the safe state through a safety
        # fault (never an internal error), said why in one line, counted every frame
        assert run["rc"] in (Fault.STALE_FEEDBACK, Fault.PEER_LOST, Fault.AXIS_ERROR), out
        assert "Traceback" not in out and out.count("FAULT") == 1, out
        assert sum(s["dropped"].values()) + s["consumed"] + s["foreign"] == s["rx_total"]
        if run["alive_at_kill"]:  # the kill (in the flood): still safe in time
            assert run["rc"] in (Fault.STALE_FEEDBACK, Fault.PEER_LOST), out
            assert s["reaction_s"] <= STALE_LIMIT + T + ALLOWANCE
            assert s["t_safe_wall"] - run["t_kill"] <= STALE_LIMIT + T + ALLOWANCE
        rep = run["fuzz"]
        if rep is not None:  # the flood happened, counted per kind
            assert sum(rep["sent"].values()) == rep["total"] > 5_000
            assert s["rx_total"] > 5_000
        figures[name] = {**check_loop_honest(run), "alive_at_kill": run["alive_at_kill"],
                         "exit": run["rc"], "reason": s["reason"], "cycles": s["cycles"],
                         "reaction_s": s["reaction_s"], "rx_total": s["rx_total"],
                         "rx_budget_hits": s["rx_budget_hits"],
                         "flood_rate": rep["achieved_rate"] if rep else 0.0}  # fmt: skip
    # without a flood and at bus rate, the kill is what ends the run
    assert runs["base"]["alive_at_kill"] and runs["bus_rate"]["alive_at_kill"]
    assert figures["full"]["flood_rate"] > 2 * float(BUS_RATE)
    print("FLOOD", json.dumps(figures))
    if out := os.environ.get("DUALCAN_FIGURES"):  # a folder to keep the measured figures
        Path(out, "flood.json").write_text(json.dumps(figures, indent=1))
