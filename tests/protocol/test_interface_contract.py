"""The ``dualcan`` interface keeps python-can's ``BusABC`` contract, point by point.

Each test runs twice: on the relay (``interface="dualcan"``) and on python-can's own
``virtual`` bus (one process), which shows that what is asserted is python-can's
behaviour and not ours. Where socketcan and ``virtual`` differ (an invalid frame:
socketcan's kernel refuses it, ``virtual`` delivers it), the relay does what socketcan
does and the test says which part ``virtual`` shows (docs/protocol.md, "The dualcan
interface and python-can's contract").
"""

from __future__ import annotations

import itertools
import shutil
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from protocol.relay import Relay
from protocol.relaybus import InvalidFrameError, RelayOverrunWarning

Opener = Callable[..., can.BusABC]
_virtual_ids = itertools.count()


@pytest.fixture(params=["dualcan", "virtual"])
def kind(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture
def bus_on(kind: str) -> Iterator[Opener]:
    """Opens buses on one channel of ``kind``; all are shut down at the end."""
    opened: list[can.BusABC] = []
    relay: Relay | None = None
    sockdir: Path | None = None
    if kind == "dualcan":  # a run bus' directory name: detect_available_configs looks there
        sockdir = Path(tempfile.mkdtemp(prefix="dualcan-run-"))
        relay = Relay(sockdir / "bus.sock").start()
        channel: Any = str(relay.path)
    else:
        channel = f"contract-{next(_virtual_ids)}-{time.monotonic_ns()}"

    def open_bus(**kw: Any) -> can.BusABC:
        if kind == "virtual" and kw.pop("fd", False):
            kw["protocol"] = can.CanProtocol.CAN_FD  # virtual's way of saying it
        bus = can.Bus(interface=kind, channel=channel, **kw)
        opened.append(bus)
        return bus

    try:
        yield open_bus
    finally:
        for b in opened:
            b.shutdown()
        if relay is not None:
            relay.stop()
        if sockdir is not None:
            shutil.rmtree(sockdir, ignore_errors=True)


def ping(a: can.BusABC, b: can.BusABC, arb: int = 0x123) -> None:
    """``a`` sends, ``b`` receives it: the bus works."""
    a.send(can.Message(arbitration_id=arb, data=b"ok", is_extended_id=False))
    m = b.recv(5.0)
    assert m is not None and m.arbitration_id == arb and bytes(m.data) == b"ok"


def drain(bus: can.BusABC, quiet: float = 0.3) -> list[can.Message]:
    got = []
    while (m := bus.recv(quiet)) is not None:
        got.append(m)
    return got


INVALID = {
    "standard id 0x800": can.Message(arbitration_id=0x800, is_extended_id=False, data=b"x"),
    "12-byte classic": can.Message(arbitration_id=0x10, is_extended_id=False, data=bytes(12)),
    "id over 29 bits": can.Message(arbitration_id=1 << 29, is_extended_id=True, data=b"x"),
    "negative id": can.Message(arbitration_id=-1, is_extended_id=False, data=b"x"),
    "65-byte FD": can.Message(arbitration_id=0x10, is_fd=True, data=bytes(65), check=False),
    "FD remote": can.Message(arbitration_id=0x10, is_fd=True, is_remote_frame=True, check=False),
}


@pytest.mark.parametrize("name", list(INVALID))
def test_an_invalid_frame_raises_on_its_send_and_the_bus_goes_on(
    bus_on: Opener, kind: str, name: str
) -> None:
    a, b = bus_on(), bus_on()
    if kind == "dualcan":  # as socketcan's kernel: EINVAL on that send
        with pytest.raises(InvalidFrameError) as err:
            a.send(INVALID[name])
        assert isinstance(err.value, ValueError) and isinstance(err.value, can.CanOperationError)
        assert "not sent" in str(err.value)
    else:  # python-can's virtual bus delivers anything; what it shows: the bus goes on
        a.send(INVALID[name])
        assert b.recv(5.0) is not None
    ping(a, b)  # the bus keeps working for both
    ping(b, a)


def _exact(ids: range) -> list[dict[str, Any]]:
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]


def test_more_filters_than_the_relay_holds_are_python_cans_software_filters(
    bus_on: Opener,
) -> None:
    a, b = bus_on(), bus_on(can_filters=_exact(range(0x100, 0x100 + 65)))
    for arb in (0x100, 0x7AA, 0x140, 0x200):
        a.send(can.Message(arbitration_id=arb, is_extended_id=False, data=b"f"))
    assert [m.arbitration_id for m in drain(b)] == [0x100, 0x140]  # never all-pass
    b.set_filters(_exact(range(0x300, 0x300 + 70)))  # set later: the same
    for arb in (0x100, 0x345):
        a.send(can.Message(arbitration_id=arb, is_extended_id=False, data=b"f"))
    assert [m.arbitration_id for m in drain(b)] == [0x345]
    b.set_filters(_exact(range(0x500, 0x501)))  # back to filters the relay holds
    for arb in (0x100, 0x500):
        a.send(can.Message(arbitration_id=arb, is_extended_id=False, data=b"f"))
    assert [m.arbitration_id for m in drain(b)] == [0x500]


def test_a_filter_without_can_mask_is_not_all_pass(bus_on: Opener) -> None:
    """python-can's software filter needs ``can_mask``: its recv raises KeyError on the
    first frame (virtual, and socketcan at set_filters); it never passes everything."""
    a, b = bus_on(), bus_on(can_filters=[{"can_id": 0x10}])  # type: ignore[list-item]
    a.send(can.Message(arbitration_id=0x7AA, is_extended_id=False, data=b"f"))
    with pytest.raises(KeyError, match="can_mask"):
        b.recv(5.0)


def test_a_slow_reader_is_told_how_many_frames_it_lost(bus_on: Opener, kind: str) -> None:
    """The relay never waits for a slow reader; it counts what the reader lost and the
    reader's next recv warns. python-can's virtual bus (unbounded queue) loses none:
    received + told-lost == sent holds for both."""
    slow = bus_on()
    a = bus_on()
    n = 5000
    for i in range(n):
        seq = i.to_bytes(4, "little")
        a.send(can.Message(arbitration_id=0x200, data=seq, is_extended_id=False))
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        got = drain(slow, 0.5)
        a.send(can.Message(arbitration_id=0x201, is_extended_id=False, data=b"end"))  # next frame
        end = slow.recv(5.0)
    assert end is not None and end.arbitration_id == 0x201
    lost = getattr(slow, "frames_lost", 0)
    assert len(got) + lost == n
    told = [str(w.message) for w in seen if issubclass(w.category, RelayOverrunWarning)]
    if kind == "dualcan":
        assert lost > 0, "the reader's buffer never filled: the test sent too little"
        assert sum(int(t.split(": ", 1)[1].split()[0]) for t in told) == lost
        assert f"{lost} lost so far" in told[-1]
        seq = [int.from_bytes(m.data, "little") for m in got]
        assert seq == sorted(seq)  # what arrives arrives in order
    else:
        assert lost == 0 and not told


@pytest.mark.parametrize("fd", [False, True])
def test_protocol_says_fd_when_opened_for_fd(bus_on: Opener, fd: bool) -> None:
    a, b = bus_on(fd=fd), bus_on(fd=fd)
    assert a.protocol == (can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20)
    if fd:
        a.send(can.Message(arbitration_id=0x10, is_fd=True, bitrate_switch=True, data=bytes(64)))
        m = b.recv(5.0)
        assert m is not None and m.is_fd and m.bitrate_switch and len(m.data) == 64


def test_own_echo_is_not_rx_and_others_are(bus_on: Opener) -> None:
    a, b = bus_on(receive_own_messages=True), bus_on()
    a.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=b"e"))
    own, other = a.recv(5.0), b.recv(5.0)
    assert own is not None and own.is_rx is False
    assert other is not None and other.is_rx is True
    b.send(can.Message(arbitration_id=0x11, is_extended_id=False, data=b"e"))
    m = a.recv(5.0)
    assert m is not None and m.arbitration_id == 0x11 and m.is_rx is True


def test_a_closed_bus_raises_can_operation_error_naming_it(bus_on: Opener) -> None:
    a, b = bus_on(), bus_on()
    a.shutdown()
    for call in (lambda: a.send(can.Message(arbitration_id=1, data=b"")), lambda: a.recv(0.1)):
        with pytest.raises(can.CanOperationError, match="closed bus"):
            call()
    a.shutdown()  # twice is allowed
    ping(bus_on(), b)  # the others go on


def test_running_buses_are_found_by_detect_available_configs(bus_on: Opener, kind: str) -> None:
    a = bus_on()
    channel = a.channel if kind == "dualcan" else a.channel_id  # type: ignore[attr-defined]
    found = can.detect_available_configs(interfaces=[kind])
    assert {"interface": kind, "channel": channel} in found
    cfg = next(c for c in found if c["channel"] == channel)
    b = bus_on(**{k: v for k, v in cfg.items() if k not in ("interface", "channel")})
    ping(a, b)
