"""Codec benchmarks and the firmware node's steady-state allocation check.

The benchmarks (pytest-benchmark) are disabled in the default run, where each body
still runs once; figures with ``python -m pytest tests/firmware/test_bench_timing.py
--benchmark-enable``. tests/hil/timing/test_bench.py covers the core step and the physics.

The allocation check runs the firmware node's realtime loop (``FirmwareNode.run``,
T = 1 ms, in a fresh interpreter) against python-can's ``virtual`` bus and a fake
drive that answers the RTR requests, and measures the traced memory (tracemalloc)
between executed cycle 1 000 and cycle 11 000: the per-cycle path (drain, RTR
sample, checks, core step, torque send, telemetry, records, and the skip path after
stalls) must not grow. Nothing here asserts a speed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import tracemalloc
import uuid
from pathlib import Path
from typing import Any

import can
import pytest
from can.interfaces.virtual import VirtualBus

from firmware.faults import Fault
from firmware.node import FirmwareNode
from protocol import codec, framekinds, frametable, telemetry
from tests.support import answer_preflight

ROOT = Path(__file__).resolve().parents[2]

# -- codec ---------------------------------------------------------------------------


@pytest.mark.benchmark(group="codec encode")
def test_bench_encode_input_torque(benchmark) -> None:  # type: ignore[no-untyped-def]
    buf = bytearray(8)
    benchmark(codec.encode_input_torque, buf, 1.25)
    assert codec.decode_input_torque(buf) == 1.25


@pytest.mark.benchmark(group="codec encode")
def test_bench_encode_encoder_estimates(benchmark) -> None:  # type: ignore[no-untyped-def]
    buf = bytearray(8)
    benchmark(codec.encode_encoder_estimates, buf, 12.5, -0.75)
    assert codec.decode_encoder_estimates(buf) == (12.5, -0.75)


@pytest.mark.benchmark(group="codec encode")
def test_bench_encode_controller_timing(benchmark) -> None:  # type: ignore[no-untyped-def]
    buf = bytearray(8)
    benchmark(telemetry.encode_controller_timing, buf, 420.0, 3.5, 7)
    assert telemetry.decode_controller_timing(buf) is not None


@pytest.mark.benchmark(group="codec decode")
def test_bench_decode_encoder_estimates(benchmark) -> None:  # type: ignore[no-untyped-def]
    data = codec.encode_encoder_estimates(bytearray(8), 3.0, 0.5)
    assert benchmark(codec.decode_encoder_estimates, data) == (3.0, 0.5)


@pytest.mark.benchmark(group="codec decode")
def test_bench_decode_input_torque(benchmark) -> None:  # type: ignore[no-untyped-def]
    data = codec.encode_input_torque(bytearray(8), -2.0)
    assert benchmark(codec.decode_input_torque, data) == -2.0


@pytest.mark.benchmark(group="codec decode")
def test_bench_decode_heartbeat(benchmark) -> None:  # type: ignore[no-untyped-def]
    data = codec.encode_heartbeat(bytearray(8), 0, frametable.CLOSED_LOOP_CONTROL)
    assert benchmark(codec.decode_heartbeat, data) == (0, frametable.CLOSED_LOOP_CONTROL)


@pytest.mark.benchmark(group="codec classify")
def test_bench_classify_id_and_dlc(benchmark) -> None:  # type: ignore[no-untyped-def]
    cls = framekinds.FrameClassifier()
    arb = cls.ids[framekinds.ENCODER_LEFT]
    assert benchmark(cls.classify, arb, 8) == framekinds.ENCODER_LEFT


@pytest.mark.benchmark(group="codec classify")
def test_bench_classify_message(benchmark) -> None:  # type: ignore[no-untyped-def]
    cls = framekinds.FrameClassifier()
    msg = can.Message(arbitration_id=cls.ids[framekinds.HEARTBEAT_RIGHT], is_extended_id=False,
                      data=bytearray(8))  # fmt: skip
    assert benchmark(cls.classify_message, msg) == framekinds.HEARTBEAT_RIGHT


@pytest.mark.benchmark(group="codec classify")
def test_bench_receive_path_encoder(benchmark) -> None:  # type: ignore[no-untyped-def]
    """The node's receive path for one estimate: classify, then decode."""
    cls = framekinds.FrameClassifier()
    msg = can.Message(arbitration_id=cls.ids[framekinds.ENCODER_RIGHT], is_extended_id=False,
                      data=codec.encode_encoder_estimates(bytearray(8), 1.0, 2.0))  # fmt: skip

    def rx() -> tuple[float, float] | None:
        if cls.classify_message(msg) == framekinds.ENCODER_RIGHT:
            return codec.decode_encoder_estimates(msg.data)
        return None

    assert benchmark(rx) == (1.0, 2.0)


# -- steady-state allocation of the node's per-cycle path ---------------------------------


class FakeDrive:
    """Two ODrive-like axes on python-can's ``virtual`` bus, just enough for the node:
    heartbeats every 50 ms, Set_Axis_State obeyed, encoder estimates every 10 ms in
    closed loop (from the moment it is entered) and RTR requests answered at once.

    It runs in the node's thread: :class:`DriveBus` (the node's end of the bus)
    pumps it after every send and before every receive, so a requested estimate is
    on the bus when the node looks for it, and no thread switch (GIL) sits in the
    measured path."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.state = [frametable.IDLE, frametable.IDLE]
        self.pos = [0.0, 0.0]
        cls = framekinds.FrameClassifier()
        self.cls = cls
        self.rtr = {cls.ids[framekinds.ENCODER_RIGHT]: 0, cls.ids[framekinds.ENCODER_LEFT]: 1}
        self.enc = [cls.ids[framekinds.ENCODER_RIGHT], cls.ids[framekinds.ENCODER_LEFT]]
        self.hb = [cls.ids[framekinds.HEARTBEAT_RIGHT], cls.ids[framekinds.HEARTBEAT_LEFT]]
        self.m_enc = [can.Message(arbitration_id=a, is_extended_id=False, data=bytearray(8))
                      for a in self.enc]  # fmt: skip
        self.m_hb = [can.Message(arbitration_id=a, is_extended_id=False, data=bytearray(8))
                     for a in self.hb]  # fmt: skip
        self.next_hb = self.next_enc = 0.0
        self.replies = 0

    def _estimate(self, s: int) -> None:
        self.pos[s] += 0.001
        codec.encode_encoder_estimates(self.m_enc[s].data, self.pos[s], 0.1)
        self.bus.send(self.m_enc[s])

    def pump(self) -> None:
        now = time.monotonic()
        if now >= self.next_hb:
            for s in (0, 1):
                codec.encode_heartbeat(self.m_hb[s].data, 0, self.state[s])
                self.bus.send(self.m_hb[s])
            self.next_hb = now + 0.05
        while (msg := self.bus.recv(0.0)) is not None:
            if msg.is_remote_frame:
                s = self.rtr.get(msg.arbitration_id, -1)
                if s >= 0:
                    self._estimate(s)
                    self.replies += 1
                else:
                    answer_preflight(self.bus, msg)  # the firmware's pre-flight
                continue
            kind = self.cls.classify_message(msg)
            if kind in (framekinds.SET_AXIS_STATE_RIGHT, framekinds.SET_AXIS_STATE_LEFT):
                st = codec.decode_set_axis_state(msg.data)
                if st is not None:
                    self.state[kind & 1] = st
                    self.next_enc = now
        if now >= self.next_enc and self.state == [frametable.CLOSED_LOOP_CONTROL] * 2:
            self._estimate(0)
            self._estimate(1)
            self.next_enc = now + 0.01


class DriveBus(VirtualBus):
    """The node's end of the virtual bus; runs the drive on every send and receive."""

    def __init__(self, channel: str, drive: FakeDrive) -> None:
        super().__init__(channel=channel)
        self.drive = drive

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        super().send(msg, timeout)
        self.drive.pump()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        self.drive.pump()
        msg = super().recv(0.0)
        if msg is None and timeout:
            time.sleep(min(timeout, 0.001))
            self.drive.pump()
            msg = super().recv(0.0)
        return msg


FIRST, MEASURED = 1_000, 10_000


class ProbedNode(FirmwareNode):
    """The firmware node, reading the traced memory after two chosen executed cycles."""

    traced: dict[int, int]
    snaps: dict[int, tracemalloc.Snapshot]

    def _cycle(self, lateness_ns: int, reason: int = 0) -> None:
        super()._cycle(lateness_ns, reason)
        n = self.cycles
        if n == FIRST:
            self.snaps[n] = tracemalloc.take_snapshot()
            self.traced[n] = tracemalloc.get_traced_memory()[0]  # after: in both readings
        elif n == FIRST + MEASURED:
            self.traced[n] = tracemalloc.get_traced_memory()[0]
            self.snaps[n] = tracemalloc.take_snapshot()
            self.stop("measured")


def measure_allocations() -> dict[str, Any]:
    """Run the node's realtime loop at T = 1 ms; traced memory after cycle 1000 and 11000."""
    from firmware.core.controller import Controller
    from firmware.nodeconfig import NodeConfig
    from hil.scenario import controller_config, get_scenario

    ch = f"alloc-{uuid.uuid4()}"
    sc = get_scenario("paper", T=0.001)
    cfg = NodeConfig(clock="realtime", record_capacity=FIRST + MEASURED + 100,
                     stale_floor=2.0, heartbeat_timeout=2.0)  # fmt: skip
    drive = FakeDrive(ch)
    bus = DriveBus(ch, drive)
    node = ProbedNode(bus, Controller(controller_config(sc, "dual", 0)), cfg,
                      log=lambda s: None)  # fmt: skip
    node.traced, node.snaps = {}, {}
    tracemalloc.start(1)
    try:
        fault = node.run()
    finally:
        tracemalloc.stop()
        bus.shutdown()
        drive.bus.shutdown()
    out: dict[str, Any] = {
        "fault": int(fault), "why": node.why, "cycles": node.cycles, "misses": node.misses,
        "replies": drive.replies, "rx_rows": node.rx_rows,
        "records_written": bool((node.rec_core_ns[: node.cycles] > 0).all()),
    }  # fmt: skip
    if len(node.traced) == 2:
        out["growth"] = node.traced[FIRST + MEASURED] - node.traced[FIRST]
        diff = node.snaps[FIRST + MEASURED].compare_to(node.snaps[FIRST], "lineno")
        out["top"] = [str(d) for d in diff[:8]]
    return out


@pytest.mark.timeout(240)
def test_node_per_cycle_path_does_not_allocate_in_steady_state() -> None:
    # In a fresh interpreter: pytest's own allocations stay out of the trace, and BLAS
    # is single-threaded as in the node processes (hil/__init__.py; with threads the
    # Kalman update is ~10x slower on this machine and the loop cannot run at 1 ms).
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1",
           "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}  # fmt: skip
    r = subprocess.run([sys.executable, __file__], capture_output=True, text=True, env=env,
                       timeout=230, cwd=str(ROOT))  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["fault"] == int(Fault.INTERRUPTED) and res["why"] == "measured", res
    assert res["cycles"] == FIRST + MEASURED
    assert res["replies"] >= res["cycles"]  # every cycle sampled the drive by RTR
    assert res["rx_rows"] >= res["cycles"] and res["records_written"]
    # Keeping one small object per cycle would grow >= 10^4 x 16 B = 160 kB. What is
    # seen is 5-15 kB, and it is bounded (not proportional to the number of cycles or
    # of telemetry frames): free lists and caches of ints and numpy scalars, queue
    # blocks, frames in flight.
    detail = "\n".join(res["top"])
    assert res["growth"] < 48_000, f"grew {res['growth']} B over {MEASURED} cycles:\n{detail}"


if __name__ == "__main__":
    print(json.dumps(measure_allocations()))
