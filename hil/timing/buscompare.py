"""The bus variants compared in one run: ``python -m hil.timing.buslatency compare``.

The tuned python-can-remote server vs the library's own, client TCP_NODELAY on vs
off, the relay bus and python-can's in-process ``virtual`` bus, measured in
interleaved slices of the same run so that their ratios are fair.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import threading

import can

from hil.timing.buslatency import LatencyStats, _reap, _spawn, echo_loop, ping_loop
from protocol.bus import open_bus


@dataclasses.dataclass
class _Variant:
    label: str
    plain_server: bool | None  # None: in-process virtual bus
    nodelay: bool = True
    relay: bool = False  #: the relay bus (Unix socket) instead of python-can-remote
    server: subprocess.Popen[str] | None = None
    echo: subprocess.Popen[str] | None = None
    bus: can.BusABC | None = None
    samples: list[int] = dataclasses.field(default_factory=list)
    lost: int = 0
    seq: int = 0


def compare(seconds: float, burst: int = 1, slice_s: float = 2.0) -> list[LatencyStats]:
    """Every variant for ``seconds`` in total, interleaved in ``slice_s`` slices (the
    order reversed every other round), so that load from elsewhere hits all alike."""
    variants = [
        _Variant("relay bus, Unix socket (dualcan default)", False, relay=True),
        _Variant("python-can-remote: tuned server, client NODELAY", False, True),
        _Variant("library server, client NODELAY", True, True),
        _Variant("tuned server, client Nagle (NODELAY off)", False, False),
        _Variant("library server, client Nagle (NODELAY off)", True, False),
        _Variant("python-can virtual, in-process", None),
    ]
    stop = threading.Event()
    vbus_echo: can.BusABC | None = None
    echo_thread = None
    try:
        for i, v in enumerate(variants):
            if v.plain_server is None:
                ch = f"dualcan-latency-{os.getpid()}"
                v.bus = can.Bus(interface="virtual", channel=ch, ignore_config=True)
                vbus_echo = can.Bus(interface="virtual", channel=ch, ignore_config=True)
                echo_thread = threading.Thread(target=echo_loop, args=(vbus_echo, stop))
                echo_thread.start()
                continue
            args = ["serve", "--channel", f"latency-{i}"] + (["--plain"] if v.plain_server else [])
            args += ["--relay"] if v.relay else []
            v.server, url = _spawn(args)
            v.echo, _ = _spawn(["echo", url] + ([] if v.nodelay else ["--no-nodelay"]))
            v.bus = open_bus(channel=url, nodelay=v.nodelay)
        for v in variants:  # warm-up
            assert v.bus is not None
            _, _, v.seq = ping_loop(v.bus, 0.2, burst, warmup=0)
        rounds = max(1, round(seconds / slice_s))
        for r in range(rounds):  # alternate the order: no variant always follows another
            for v in variants if r % 2 == 0 else variants[::-1]:
                assert v.bus is not None
                _, lost, v.seq = ping_loop(
                    v.bus, seconds / rounds, burst, warmup=0, samples=v.samples, seq0=v.seq
                )
                v.lost += lost
    finally:
        stop.set()
        if echo_thread is not None:
            echo_thread.join()
        for v in variants:
            if v.bus is not None:
                v.bus.shutdown()
            for p in (v.echo, v.server):
                if p is not None:
                    _reap(p)
        if vbus_echo is not None:
            vbus_echo.shutdown()
    return [LatencyStats.from_samples(v.label, v.samples, v.lost) for v in variants]


def format_compare(stats: list[LatencyStats]) -> str:
    base = stats[0]
    rows = [
        "| variant | n | median µs | p99 µs | max µs | median ratio | p99 ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in stats:
        rows.append(
            f"| {s.label} | {s.n} | {s.median_us:.0f} | {s.p99_us:.0f} | {s.max_us:.0f} "
            f"| {s.median_us / base.median_us:.2f} | {s.p99_us / base.p99_us:.2f} |"
        )
    return "\n".join(rows)
