"""Hostile input: the fuzzer (hil.faults.fuzz, ``dualcan fuzz``) and both nodes' receive paths.

* 10^5 seeded hostile frames into ``FirmwareNode.handle`` and ``EmulatorNode.handle``
  (in process, a stub bus): no exception escapes, every frame is counted once by kind
  and once as dropped/consumed/foreign; hypothesis adds arbitrary frames;
* the fuzzer itself: seeded, counts per kind, rate, stop conditions, the CLI;
* a flood at full rate during a realtime run over the default (remote) bus: the
  firmware keeps its period or reports its misses, and still goes safe in time when
  the emulator is killed in the middle of the flood.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support import Nodes, child_env

from firmware.core.controller import Controller
from firmware.faults import Fault
from firmware.node import FirmwareNode, NodeConfig
from hil.faults.fuzz import GROUPS, KINDS, FrameFuzzer, parse_kinds, parse_rate, run_fuzzer
from hil.scenario import controller_config, get_scenario, plant_config
from plant_emulator.axis import AXIS_ERROR_MOTOR_FAILED
from plant_emulator.node import EmulatorNode, EmulatorNodeConfig
from plant_emulator.physics.plant import Plant
from protocol import codec
from protocol.bus import EmbeddedBusServer
from protocol.configtools import ConfigError

ROOT = Path(__file__).resolve().parents[3]
N_FUZZ = 100_000


class StubBus(can.BusABC):
    """Receives nothing; keeps what is sent."""

    def __init__(self) -> None:
        super().__init__(channel="stub")
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False


def firmware_node() -> FirmwareNode:
    sc = get_scenario("paper")
    ctrl = Controller(controller_config(sc, "dual", 0))
    return FirmwareNode(StubBus(), ctrl, NodeConfig(), log=lambda s: None)


def emulator_node(clock: str = "lockstep") -> EmulatorNode:
    plant = Plant(plant_config(get_scenario("paper"), 0))
    return EmulatorNode(StubBus(), plant, EmulatorNodeConfig(clock=clock), log=lambda s: None)


def assert_firmware_accounts(node: FirmwareNode, n: int) -> None:
    assert node.rx_total == n
    assert int(node.counts.sum()) == n  # one kind per frame
    assert int(node.dropped.sum()) + node.consumed + node.foreign == n
    s = node.summary()
    assert sum(s["rx_by_kind"].values()) == n
    assert sum(s["dropped"].values()) + s["consumed"] + s["foreign"] == n


def assert_emulator_accounts(node: EmulatorNode, n: int) -> None:
    assert node.rx_total == n
    assert int(node.counts.sum()) + sum(node.not_emulated.values()) == n  # one kind per frame
    assert int(node.dropped.sum()) + node.consumed + node.foreign == n
    s = node.summary()
    assert sum(s["rx_by_kind"].values()) == n
    assert sum(s["dropped"].values()) + s["consumed"] + s["foreign"] == n


# ------------------------------------------------------------ 2: receive paths


def test_firmware_receive_path_survives_1e5_hostile_frames() -> None:
    node = firmware_node()
    fz = FrameFuzzer("all", seed=11, error_frames=True, fd=True)
    sent = dict.fromkeys(fz.kinds, 0)
    t0 = time.perf_counter()
    for _ in range(N_FUZZ):
        kind, msg = fz.next()
        sent[kind] += 1
        node.handle(msg)  # must never raise
    dt = time.perf_counter() - t0
    assert_firmware_accounts(node, N_FUZZ)
    assert sum(sent.values()) == N_FUZZ and all(sent.values())
    # no hostile encoder estimate was ever stored (all are NaN/inf/absurd), and what the
    # firmware holds is finite
    assert node.enc_count == [0, 0]
    assert all(map(math.isfinite, node.enc_pos + node.enc_vel))
    d = node.summary()["dropped"]
    assert d["non-finite"] > 0 and d["out-of-range"] > 0 and d["bad-length"] > 0
    assert d["unknown-id"] > 0
    assert node.summary()["dropped"]["non-finite"] + d["out-of-range"] == sent["encoder"]
    assert node.hb_count[0] + node.hb_count[1] == sent["heartbeat"]  # forged, but well-formed
    assert not node.bus.sent  # receiving never sends
    print(f"firmware handle: {dt / N_FUZZ * 1e6:.1f} us/frame")


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_emulator_receive_path_survives_1e5_hostile_frames(clock: str) -> None:
    node = emulator_node(clock)
    fz = FrameFuzzer("all", seed=12, error_frames=True, fd=True)
    sent = dict.fromkeys(fz.kinds, 0)
    for i in range(N_FUZZ):
        kind, msg = fz.next()
        sent[kind] += 1
        node.handle(msg)
        if i % 1000 == 0:  # the node's own periodic work between frames
            node._check_watchdogs(node.now())
    assert_emulator_accounts(node, N_FUZZ)
    for ax in node.axes:
        assert math.isfinite(ax.input_torque) and math.isfinite(ax.applied_torque())
    # NaN torques disarmed the axes as on ODrive (MODULATION_IS_NAN: MOTOR_FAILED)
    assert all(ax.error & AXIS_ERROR_MOTOR_FAILED for ax in node.axes)
    # RTR requests for the estimates: answered (realtime) or counted as ignored (lockstep)
    rtr = node.rtr_replies + node.rtr_ignored
    assert 0 < rtr <= sent["rtr"]
    assert all(math.isfinite(v) for v in node.plant.nu)


def _message(draw_id: int, ext: bool, rtr: bool, err: bool, fd: bool, data: bytes) -> can.Message:
    return can.Message(
        arbitration_id=draw_id if ext else draw_id & 0x7FF,
        is_extended_id=ext,
        is_remote_frame=rtr and not fd,
        is_error_frame=err,
        is_fd=fd,
        dlc=len(data) if not rtr else min(len(data), 8),
        data=None if rtr and not fd else data,
    )


frames = st.lists(
    st.builds(
        _message,
        st.integers(0, 0x1FFFFFFF) | st.sampled_from(sorted(set(codec.DEFAULT_CLASSIFIER.ids))),
        st.booleans(),
        st.booleans(),
        st.booleans(),
        st.booleans(),
        st.binary(max_size=64),
    ),
    max_size=60,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frames)
def test_any_frame_sequence_is_counted_exactly_once(batch: list[can.Message]) -> None:
    fw, emu = firmware_node(), emulator_node("realtime")
    for msg in batch:
        fw.handle(msg)
        emu.handle(msg)
    assert_firmware_accounts(fw, len(batch))
    assert_emulator_accounts(emu, len(batch))


def test_firmware_rejects_bad_estimates_at_decode() -> None:
    node = firmware_node()
    enc = codec.ID_ENCODER_RIGHT
    for pos, vel, reason in [
        (math.nan, 0.0, "non-finite"),
        (0.0, math.inf, "non-finite"),
        (0.0, -math.inf, "non-finite"),
        (0.0, 1e4, "out-of-range"),  # > max_speed turns/s
        (2e7, 0.0, "out-of-range"),  # > max_position turns
    ]:
        before = dict(node.summary()["dropped"])
        data = codec.encode_encoder_estimates(bytearray(8), pos, vel)
        node.handle(can.Message(arbitration_id=enc, is_extended_id=False, data=data))
        after = node.summary()["dropped"]
        assert after[reason] == before[reason] + 1
    assert node.enc_count == [0, 0]
    data = codec.encode_encoder_estimates(bytearray(8), 1.5, -2.0)
    node.handle(can.Message(arbitration_id=enc, is_extended_id=False, data=data))
    assert node.enc_count == [1, 0] and node.enc_pos[0] == 1.5 and node.enc_vel[0] == -2.0


def test_emulator_nan_torque_latches_motor_failed_and_idle() -> None:
    node = emulator_node()
    for side in (0, 1):
        node.axes[side].set_controller_mode(codec.TORQUE_CONTROL, codec.INPUT_MODE_PASSTHROUGH)
        node.axes[side].set_axis_state(codec.CLOSED_LOOP_CONTROL, node.now())
    tq = codec.ID_TORQUE_LEFT
    node.handle(can.Message(arbitration_id=tq, is_extended_id=False,
                            data=codec.encode_input_torque(bytearray(8), 2.0)))  # fmt: skip
    assert node.axes[1].applied_torque() == 2.0
    nan = bytearray(b"\x00\x00\xc0\x7f") + bytearray(4)
    node.handle(can.Message(arbitration_id=tq, is_extended_id=False, data=nan))
    left, right = node.axes[1], node.axes[0]
    assert left.error & AXIS_ERROR_MOTOR_FAILED and left.state == codec.IDLE
    assert left.applied_torque() == 0.0
    assert right.state == codec.CLOSED_LOOP_CONTROL and right.error == 0  # only that axis
    # the latched error refuses closed loop until cleared (by a person)
    node.axes[1].set_axis_state(codec.CLOSED_LOOP_CONTROL, node.now())
    assert left.state == codec.IDLE


def test_emulator_ignores_frames_for_other_nodes() -> None:
    node = emulator_node()
    for side in (0, 1):
        node.axes[side].set_controller_mode(codec.TORQUE_CONTROL, codec.INPUT_MODE_PASSTHROUGH)
        node.axes[side].set_axis_state(codec.CLOSED_LOOP_CONTROL, node.now())
    n = 0
    for other in (2, 5, 0x0F, 0x20, 0x3F):
        for cmd, data in [
            (codec.CMD_ESTOP, b""),
            (codec.CMD_SET_AXIS_STATE, codec.encode_set_axis_state(bytearray(8), codec.IDLE)),
            (codec.CMD_SET_INPUT_TORQUE, b"\x00\x00\xc0\x7f" + bytes(4)),
        ]:
            node.handle(can.Message(arbitration_id=codec.arbitration_id(other, cmd),
                                    is_extended_id=False, data=data))  # fmt: skip
            n += 1
    assert all(ax.state == codec.CLOSED_LOOP_CONTROL and ax.error == 0 for ax in node.axes)
    assert node.summary()["dropped"]["unknown-id"] == n and node.consumed == 0


def test_emulator_watchdog_zeroes_torque() -> None:
    t = [100.0]
    plant = Plant(plant_config(get_scenario("paper"), 0))
    node = EmulatorNode(StubBus(), plant, EmulatorNodeConfig(watchdog_timeout=0.2),
                        log=lambda s: None, clock=lambda: t[0])  # fmt: skip
    for ax in node.axes:
        ax.set_controller_mode(codec.TORQUE_CONTROL, codec.INPUT_MODE_PASSTHROUGH)
        ax.set_axis_state(codec.CLOSED_LOOP_CONTROL, t[0])
        ax.set_input_torque(3.0, t[0])
    t[0] += 0.19
    node._check_watchdogs(t[0])
    assert all(ax.applied_torque() == 3.0 for ax in node.axes)
    t[0] += 0.02
    node._check_watchdogs(t[0])
    for ax in node.axes:
        assert ax.state == codec.IDLE and ax.applied_torque() == 0.0
        assert ax.error & codec.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED
    assert node.summary()["watchdog_trips"] == [t[0], t[0]]
    # the error went out at once in a heartbeat
    hb = [m for m in node.bus.sent if m.arbitration_id == codec.ID_HEARTBEAT_RIGHT]
    assert codec.decode_heartbeat(hb[-1].data) == (codec.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED, 1)


# ------------------------------------------------------------------ the fuzzer


def test_same_seed_same_frames_other_seed_other_frames() -> None:
    def sig(seed: int) -> list[tuple[str, int, bool, bytes]]:
        fz = FrameFuzzer("all", seed)
        return [(k, m.arbitration_id, m.is_remote_frame, bytes(m.data)) for k, m in fz.frames(3000)]

    assert sig(5) == sig(5)
    assert sig(5) != sig(6)


def test_kinds_make_what_they_say() -> None:
    cls = codec.DEFAULT_CLASSIFIER
    for kind in KINDS:
        fz = FrameFuzzer(kind, seed=1)
        for _, m in fz.frames(2000):
            k = cls.classify_message(m)
            if kind == "random":  # never a well-formed axis frame
                assert not codec.AXIS_KIND_FIRST <= k <= codec.AXIS_KIND_LAST
            elif kind == "badlen":
                assert k == codec.BAD_LENGTH
            elif kind == "flood":
                assert m.arbitration_id == 0 and k == codec.UNKNOWN
            elif kind == "encoder":
                assert k in (codec.ENCODER_RIGHT, codec.ENCODER_LEFT)
                pos, vel = codec.decode_encoder_estimates(m.data)
                assert not (math.isfinite(pos) and math.isfinite(vel)) or (
                    abs(pos) >= 1e8 or abs(vel) >= 1e3
                )
            elif kind == "torque":
                assert k in (codec.TORQUE_RIGHT, codec.TORQUE_LEFT)
                t = codec.decode_input_torque(m.data)
                assert t is not None and (not math.isfinite(t) or abs(t) >= 1e6)
            elif kind == "heartbeat":
                assert k in (codec.HEARTBEAT_RIGHT, codec.HEARTBEAT_LEFT)
            elif kind == "estop":
                assert k in (codec.ESTOP_RIGHT, codec.ESTOP_LEFT)
            elif kind == "state":
                assert k in range(codec.AXIS_KIND_FIRST, codec.AXIS_KIND_LAST + 1)
            elif kind == "foreign":
                assert k == codec.UNKNOWN or k >= codec.CONTROLLER_STATUS
            elif kind == "rtr":
                assert m.is_remote_frame


def test_kinds_and_rate_parsing() -> None:
    assert parse_kinds("nan") == ("encoder", "torque")
    assert parse_kinds("random,nan,random") == ("random", "encoder", "torque")
    assert parse_kinds("all") == KINDS
    assert set(GROUPS["absorb"]) | set(GROUPS["disrupt"]) == set(KINDS)
    with pytest.raises(ConfigError, match="unknown kind 'bogus'"):
        parse_kinds("random,bogus")
    assert parse_rate("max") is None and parse_rate("250") == 250.0
    for bad in ("0", "-1", "fast", "nan"):
        with pytest.raises(ConfigError, match="rate"):
            parse_rate(bad)


def test_run_fuzzer_counts_per_kind_and_stops_on_count_seconds_or_event() -> None:
    ch = f"fz-{uuid.uuid4()}"
    tx, rx = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    try:
        rep = run_fuzzer(tx, FrameFuzzer("all", 3), count=5000)
        assert rep.total == 5000 and rep.reason == "5000 frames sent" and rep.ok
        got = 0
        while rx.recv(0) is not None:
            got += 1
        assert got == 5000
        assert sum(rep.to_dict()["sent"].values()) == 5000
        # rate: an absolute schedule; median of three short runs within 15 %
        rates = [
            run_fuzzer(tx, FrameFuzzer("flood", i), rate=2000, seconds=0.5).total / 0.5
            for i in range(3)
        ]
        assert 0.85 * 2000 <= sorted(rates)[1] <= 1.02 * 2000
        ev = threading.Event()
        threading.Timer(0.2, ev.set).start()
        t0 = time.monotonic()
        rep = run_fuzzer(tx, FrameFuzzer("random", 4), rate=10, stop=ev)
        assert rep.reason == "stop requested" and time.monotonic() - t0 < 1.0
    finally:
        tx.shutdown()
        rx.shutdown()


def test_cli_reports_what_it_sent_per_kind(tmp_path: Path) -> None:
    summary = tmp_path / "fuzz.json"
    out = subprocess.run(
        [sys.executable, "-m", "hil", "fuzz", "--interface", "virtual", "--channel", "cli",
         "--kinds", "random,nan,flood,heartbeat", "--count", "3000", "--seed", "9", "--json",
         "--summary", str(summary)],
        capture_output=True, text=True, env=child_env(), timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    assert rep == json.loads(summary.read_text())
    assert rep["total"] == 3000 and sum(rep["sent"].values()) == 3000
    assert set(rep["sent"]) == {"random", "encoder", "torque", "flood", "heartbeat"}
    assert rep["seed"] == 9 and rep["reason"] == "3000 frames sent"
    lines = out.stderr.strip().splitlines()
    assert "Traceback" not in out.stderr
    assert lines[-1].startswith("dualcan fuzz: sent 3000 frames") and "flood" in lines[-1]


def test_cli_stops_on_sigterm_and_still_reports(tmp_path: Path) -> None:
    p = subprocess.Popen(
        [sys.executable, "-m", "hil", "fuzz", "--interface", "virtual", "--channel", "sig",
         "--rate", "500", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env(),
    )  # fmt: skip
    try:
        # the start line is printed once the stop handlers are in place (start-up takes
        # seconds on a loaded machine: a fixed sleep would signal a process still importing)
        assert p.stderr is not None
        assert "kinds" in p.stderr.readline()
        time.sleep(1.0)
        p.send_signal(signal.SIGTERM)
        stdout, stderr = p.communicate(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, stderr
    rep = json.loads(stdout)
    assert rep["reason"] == "SIGTERM" and rep["total"] > 100
    assert "stopped: SIGTERM" in stderr


# ---------------------------------------------------------------- 3: the flood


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
