"""Round-trip latency of a CAN bus, measured the way the nodes use it.

Client A sends a *ping* of ``burst`` frames back to back (``burst=2`` is one lockstep
cycle: two torque commands out, two encoder estimates back), client B echoes a
*pong* of ``burst`` frames once it has the whole ping, and A times first send → last
pong with ``time.perf_counter_ns``. Each client is its own process (as the firmware
and the emulator are), so the figures include two process wake-ups and, on the
embedded default bus, two hops through the server process.

Measurement frames use node 0x3F (``PING_ID = 0x7F0``, ``PONG_ID = 0x7F1``), outside
the DBC; payload ``seq u32, index u8, burst u8, 2 zero bytes``.

Command line (``python -m hil.timing.buslatency ...``):

* ``pingpong URL --seconds S [--burst B] [--period P] [--no-nodelay] [--json]``:
  spawns the echo client, pings from this process, prints the statistics.
* ``compare --seconds S [--burst B]``: the tuned server vs the library's own server,
  client TCP_NODELAY on vs off, and python-can's in-process ``virtual`` bus, measured
  in interleaved slices of the same run so that their ratios are fair
  (:mod:`hil.timing.buscompare`).
* ``echo URL`` / ``serve [--plain]``: the helper processes (stop at stdin EOF).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO

import can
import numpy as np

from protocol import strictjson
from protocol.bus import open_bus
from protocol.remoteserver import EmbeddedBusServer

PING_ID = 0x7F0
PONG_ID = 0x7F1
_FRAME = struct.Struct("<IBB2x")
_REPO_ROOT = Path(__file__).resolve().parents[2]


@dataclasses.dataclass(frozen=True)
class LatencyStats:
    """Round-trip statistics in microseconds."""

    label: str
    n: int
    lost: int
    median_us: float
    p90_us: float
    p99_us: float
    p999_us: float
    max_us: float
    mean_us: float

    @classmethod
    def from_samples(cls, label: str, samples_ns: Sequence[int], lost: int = 0) -> LatencyStats:
        if not samples_ns:
            nan = float("nan")
            return cls(label, 0, lost, nan, nan, nan, nan, nan, nan)
        a = np.asarray(samples_ns, dtype=np.float64) / 1000.0
        p50, p90, p99, p999 = np.percentile(a, [50, 90, 99, 99.9])
        return cls(
            label, a.size, lost, float(p50), float(p90), float(p99), float(p999),
            float(a.max()), float(a.mean()),
        )  # fmt: skip

    def line(self) -> str:
        return (
            f"{self.label}: n={self.n} lost={self.lost} median={self.median_us:.0f} us "
            f"p99={self.p99_us:.0f} us max={self.max_us:.0f} us"
        )


# ------------------------------------------------------------------ the two loops
def echo_loop(bus: can.BusABC, stop: threading.Event) -> int:
    """Answer every complete ping with a pong of the same size; return pings answered."""
    pong = [can.Message(arbitration_id=PONG_ID, data=bytearray(8), is_extended_id=False)]
    answered = 0
    while not stop.is_set():
        msg = bus.recv(0.2)
        if msg is None or msg.arbitration_id != PING_ID or len(msg.data) != 8:
            continue
        seq, idx, burst = _FRAME.unpack_from(msg.data)
        if idx != burst - 1:
            continue
        while len(pong) < burst:
            pong.append(
                can.Message(arbitration_id=PONG_ID, data=bytearray(8), is_extended_id=False)
            )
        for i in range(burst):
            _FRAME.pack_into(pong[i].data, 0, seq, i, burst)
            bus.send(pong[i])
        answered += 1
    return answered


def ping_loop(
    bus: can.BusABC,
    seconds: float,
    burst: int = 1,
    *,
    warmup: int = 200,
    period: float = 0.0,
    samples: list[int] | None = None,
    seq0: int = 0,
) -> tuple[list[int], int, int]:
    """Ping for ``seconds`` (after ``warmup`` discarded round trips); return
    ``(samples_ns, lost, last_seq)``. ``period > 0`` paces pings on absolute deadlines."""
    if not 1 <= burst <= 255:
        raise ValueError("burst must be 1..255")
    out = [] if samples is None else samples
    ping = [
        can.Message(arbitration_id=PING_ID, data=bytearray(8), is_extended_id=False)
        for _ in range(burst)
    ]
    clock = time.perf_counter_ns
    send, recv = bus.send, bus.recv
    lost = 0
    seq = seq0
    end = None
    next_t = time.monotonic()
    while True:
        seq = (seq + 1) & 0xFFFFFFFF
        if seq - seq0 == warmup + 1 or (warmup == 0 and end is None):
            end = time.monotonic() + seconds
        if end is not None and time.monotonic() >= end:
            break
        if period > 0:
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        for i in range(burst):
            _FRAME.pack_into(ping[i].data, 0, seq, i, burst)
        t0 = clock()
        for m in ping:
            send(m)
        got = 0
        deadline = t0 + 1_000_000_000
        while got < burst:
            left = (deadline - clock()) / 1e9
            msg = recv(left) if left > 0 else None
            if msg is None:
                lost += 1
                break
            if msg.arbitration_id == PONG_ID and _FRAME.unpack_from(msg.data)[0] == seq:
                got += 1
        else:
            if end is not None:
                out.append(clock() - t0)
    return out, lost, seq


# ----------------------------------------------------------------- subprocesses
def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(_REPO_ROOT), env.get("PYTHONPATH", "")) if p
    )
    return env


def _spawn(args: list[str]) -> tuple[subprocess.Popen[str], str]:
    """Start ``python -m hil.timing.buslatency ARGS``; return it and its first stdout line."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.timing.buslatency", *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=_child_env(),
    )
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    if not line:
        _reap(proc)
        raise RuntimeError(f"helper {' '.join(args)} failed to start (exit {proc.returncode})")
    return proc, line


def _reap(proc: subprocess.Popen[str], timeout: float = 5.0) -> None:
    with contextlib.suppress(OSError):
        if proc.stdin:
            proc.stdin.close()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _stop_on_eof(stream: IO[str], stop: threading.Event) -> None:
    def watch() -> None:
        with contextlib.suppress(Exception):
            stream.read()
        stop.set()

    threading.Thread(target=watch, daemon=True).start()


def run_pingpong(
    url: str,
    seconds: float,
    burst: int = 1,
    *,
    nodelay: bool = True,
    period: float = 0.0,
    label: str | None = None,
) -> LatencyStats:
    """Echo client in a subprocess, pinger in this process, on the bus at ``url``."""
    echo, _ = _spawn(["echo", url] + ([] if nodelay else ["--no-nodelay"]))
    try:
        bus = open_bus(channel=url, nodelay=nodelay)
        try:
            samples, lost, _ = ping_loop(bus, seconds, burst, period=period)
        finally:
            bus.shutdown()
    finally:
        _reap(echo)
    return LatencyStats.from_samples(label or f"{url} burst={burst}", samples, lost)


def measure_detached(
    url: str,
    seconds: float,
    burst: int = 1,
    *,
    period: float = 0.0,
    stop: threading.Event | None = None,
    tick: Callable[[], object] | None = None,
) -> LatencyStats | None:
    """:func:`run_pingpong` in a child process (for a caller that hosts the server, so
    that the server does not share its process with a client). ``tick`` is called
    about twice a second; ``stop`` set ends the measurement early (returns None)."""
    args = [
        "pingpong", url, "--seconds", str(seconds), "--burst", str(burst),
        "--period", str(period), "--json",
    ]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.timing.buslatency", *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_child_env(),
    )
    try:
        while True:
            try:
                out, err = proc.communicate(timeout=0.5)
                break
            except subprocess.TimeoutExpired:
                if stop is not None and stop.is_set():
                    return None
                if tick is not None:
                    tick()
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    if proc.returncode != 0:
        raise RuntimeError(f"latency measurement failed: {err.strip()[-500:]}")
    return LatencyStats(**json.loads(out.strip().splitlines()[-1]))


def run_virtual(seconds: float, burst: int = 1, channel: str = "dualcan-latency") -> LatencyStats:
    """The same ping-pong on python-can's in-process ``virtual`` bus (echo in a thread)."""
    a = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    b = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    stop = threading.Event()
    t = threading.Thread(target=echo_loop, args=(b, stop), daemon=True)
    t.start()
    try:
        samples, lost, _ = ping_loop(a, seconds, burst)
    finally:
        stop.set()
        t.join()
        a.shutdown()
        b.shutdown()
    return LatencyStats.from_samples(f"virtual in-process burst={burst}", samples, lost)


# ---------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hil.timing.buslatency", description=__doc__.split("\n")[0]
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    pp = sub.add_parser("pingpong")
    pp.add_argument("url")
    pp.add_argument("--seconds", type=float, default=10.0)
    pp.add_argument("--burst", type=int, default=1)
    pp.add_argument("--period", type=float, default=0.0)
    pp.add_argument("--no-nodelay", action="store_true")
    pp.add_argument("--json", action="store_true")
    cp = sub.add_parser("compare")
    cp.add_argument("--seconds", type=float, default=60.0)
    cp.add_argument("--burst", type=int, default=1)
    cp.add_argument("--slice", type=float, default=2.0)
    ep = sub.add_parser("echo")
    ep.add_argument("url")
    ep.add_argument("--no-nodelay", action="store_true")
    sp = sub.add_parser("serve")
    sp.add_argument("--plain", action="store_true", help="the library's server class as is")
    sp.add_argument("--relay", action="store_true", help="the relay bus (Unix socket)")
    sp.add_argument("--channel", default="dualcan-latency")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.cmd == "pingpong":
        st = run_pingpong(
            args.url, args.seconds, args.burst, nodelay=not args.no_nodelay, period=args.period
        )
        print(
            strictjson.dumps(dataclasses.asdict(st), indent=None) if args.json else st.line(),
            flush=True,
        )
        return 0
    if args.cmd == "compare":
        from hil.timing.buscompare import compare, format_compare

        print(format_compare(compare(args.seconds, args.burst, args.slice)), flush=True)
        return 0
    stop = threading.Event()
    if args.cmd == "echo":
        bus = open_bus(channel=args.url, nodelay=not args.no_nodelay)
        try:
            print("ready", flush=True)
            _stop_on_eof(sys.stdin, stop)
            echo_loop(bus, stop)
        finally:
            bus.shutdown()
        return 0
    return _serve(args, stop)


def _serve(args: argparse.Namespace, stop: threading.Event) -> int:
    """``serve``: the embedded bus server (or the relay) until stdin closes."""
    import tempfile

    from protocol.relay import Relay

    srv: Relay | EmbeddedBusServer
    if args.relay:
        relay = Relay(Path(tempfile.mkdtemp()) / "bus.sock").start()
        print(relay.path, flush=True)
        srv = relay
    else:
        srv = EmbeddedBusServer(port=0, channel=args.channel, tuned=not args.plain)
        print(srv.start(), flush=True)
    _stop_on_eof(sys.stdin, stop)
    try:
        stop.wait()
    finally:
        srv.stop()
        if isinstance(srv, Relay):
            with contextlib.suppress(OSError):
                srv.path.parent.rmdir()
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
