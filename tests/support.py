"""Helpers shared by the tests that drive nodes: buses, a sniffer, child processes."""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import can

from protocol import codec, frametable, telemetry

ROOT = Path(__file__).resolve().parents[1]


def child_env() -> dict[str, str]:
    """Environment for ``python -m hil ...`` children: this checkout, unbuffered output."""
    return {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}


def vbus(channel: str) -> can.BusABC:
    """A python-can in-process ``virtual`` bus on ``channel``."""
    return can.Bus(interface="virtual", channel=channel)


def msg(arb: int, data: bytes | bytearray = b"") -> can.Message:
    """A standard-id data frame."""
    return can.Message(arbitration_id=arb, is_extended_id=False, data=data)


def answer_preflight(bus: can.BusABC, m: can.Message, volts: float = 24.0) -> bool:
    """What a healthy ODrive answers to the firmware's pre-flight requests (RTR
    Get_Motor_Error, Get_Encoder_Error: 0; Get_Bus_Voltage_Current: ``volts``, 0 A):
    for the fake drives of tests. True if ``m`` was one of them (and answered)."""
    if not m.is_remote_frame or m.arbitration_id >> 5 not in (0, 1):
        return False
    cmd = m.arbitration_id & 0x1F
    if cmd == frametable.CMD_GET_MOTOR_ERROR:
        data = codec.encode_motor_error(bytearray(8), 0)
    elif cmd == frametable.CMD_GET_ENCODER_ERROR:
        data = codec.encode_u32_reply(bytearray(8), 0)
    elif cmd == frametable.CMD_GET_BUS_VOLTAGE_CURRENT:
        data = codec.encode_bus_voltage_current(bytearray(8), volts, 0.0)
    else:
        return False
    bus.send(can.Message(arbitration_id=m.arbitration_id, is_extended_id=False, data=data))
    return True


class Sniffer:
    """A third node that records every frame on the bus."""

    def __init__(self, channel: str) -> None:
        self.bus = vbus(channel)
        self.frames: list[can.Message] = []
        self.notifier = can.Notifier(self.bus, [self.frames.append], timeout=0.05)

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()

    def of(self, arb: int) -> list[can.Message]:
        return [m for m in list(self.frames) if m.arbitration_id == arb]

    def torques(self) -> list[float | None]:
        """Every Set_Input_Torque value seen (both axes, in order)."""
        ids = (frametable.ID_TORQUE_RIGHT, frametable.ID_TORQUE_LEFT)
        return [codec.decode_input_torque(m.data) for m in list(self.frames)
                if m.arbitration_id in ids]  # fmt: skip

    def await_status(self, state: int, timeout: float = 5.0) -> tuple[int, int, int, int]:
        """The last Controller_Status once it reports ``state`` (this sniffer's thread may
        lag the node that sent it), or the last one after ``timeout`` seconds."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.of(frametable.ID_CONTROLLER_STATUS) and self.last_status()[0] == state:
                break
            time.sleep(0.01)
        return self.last_status()

    def last_status(self) -> tuple[int, int, int, int]:
        """The last Controller_Status frame: (state, mode, fault bits, cycle)."""
        st = telemetry.decode_controller_status(self.of(frametable.ID_CONTROLLER_STATUS)[-1].data)
        assert st is not None
        return st


class Nodes:
    """Child processes (``python -m hil ...``) of one test, killed at the end whatever
    happens; each one's output goes to ``<tmp>/<name>.out``."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[subprocess.Popen[bytes]] = []

    def spawn(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        fh = open(self.tmp / f"{name}.out", "wb")  # noqa: SIM115 - the child holds it
        p = subprocess.Popen([sys.executable, "-m", "hil", *args], stdout=fh,
                             stderr=subprocess.STDOUT, env=child_env())  # fmt: skip
        fh.close()
        self.procs.append(p)
        return p

    def text(self, name: str) -> str:
        return (self.tmp / f"{name}.out").read_text(errors="replace")

    def wait_text(self, name: str, text: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if text in self.text(name):
                return True
            time.sleep(0.02)
        return False

    def remote_url(self, name: str = "bus", timeout: float = 60.0) -> str:
        """The ws:// URL a ``dualcan bus --interface remote`` child printed."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = re.search(r"ws://127\.0\.0\.1:\d+/", self.text(name))
            if m:
                return m.group(0)
            time.sleep(0.05)
        raise AssertionError(f"the bus did not start: {self.text(name)}")

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(5)


class FakeClock:
    """Monotonic clock that advances only when read (a tick) or slept/advanced."""

    def __init__(self, tick_ns: int = 100) -> None:
        self.now = 10**12
        self.tick = tick_ns
        self.overshoots: list[int] = []  # extra ns added to the next sleeps, one each

    def monotonic_ns(self) -> int:
        self.now += self.tick
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += max(0, round(seconds * 1e9))
        if self.overshoots:
            self.now += self.overshoots.pop(0)

    def advance(self, ns: int) -> None:
        self.now += ns
