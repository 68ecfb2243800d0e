"""The relay's wire: arbitration by identifier, frames spaced by their stuffed length,
one sender's frames in order, the load equal to the frames' durations."""

from __future__ import annotations

import itertools
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from protocol.arbitration import QUEUE_MAX, ArbitratedRelay, Wire
from protocol.canwire import frame_bits
from protocol.relay import Relay
from protocol.relayrecord import pack_frame

RATE = 500_000


def rec(arb: int, data: bytes = bytes(8), remote: bool = False) -> bytes:
    msg = can.Message(arbitration_id=arb, data=data, is_extended_id=False,
                      is_remote_frame=remote, dlc=8 if remote else len(data))  # fmt: skip
    return pack_frame(msg)


def ident(f: object) -> int:
    return int.from_bytes(f.rec[4:8], "little")  # type: ignore[attr-defined]


def dur(arb: int, data: bytes = bytes(8), remote: bool = False) -> float:
    return frame_bits(arb, b"" if remote else data, remote=remote, dlc=8) / RATE


def test_frames_queued_at_once_go_lowest_id_first_back_to_back() -> None:
    w, a, b, c = Wire(RATE), object(), object(), object()
    for sender, arb in ((a, 0x300), (b, 0x009), (c, 0x100)):
        w.offer(rec(arb), sender, now=1.0)
    done = w.due(10.0)
    assert [ident(f) for f in done] == [0x009, 0x100, 0x300]
    assert done[0].start == 1.0
    for prev, f in itertools.pairwise(done):
        assert f.start == prev.end  # the bus falls free and the next one begins
        assert (f.end - f.start) / dur(ident(f)) == pytest.approx(1.0, rel=1e-12)


def test_a_data_frame_beats_the_remote_frame_of_its_id() -> None:
    w, a, b = Wire(RATE), object(), object()
    w.offer(rec(0x009, remote=True), a, now=0.0)
    w.offer(rec(0x009), b, now=0.0)
    assert [f.rec[1] & 2 for f in w.due(1.0)] == [0, 2]


def test_one_senders_frames_keep_their_order() -> None:
    """Each node is a FIFO transmit queue: its later frame of a lower id waits its turn
    (heartbeat then estimate of one drive stay in that order), others' frames compete."""
    w, drive, other = Wire(RATE), object(), object()
    w.offer(rec(0x021), drive, now=0.0)
    w.offer(rec(0x009), drive, now=0.0)
    w.offer(rec(0x010), other, now=0.0)
    assert [ident(f) for f in w.due(1.0)] == [0x010, 0x021, 0x009]


def test_a_frame_on_the_wire_is_not_preempted_and_latecomers_compete_at_its_end() -> None:
    w, a, b, c = Wire(RATE), object(), object(), object()
    w.offer(rec(0x300), a, now=0.0)
    assert w.due(0.0) == []  # it is on the wire, its last bit still to come
    end = w.next_end()
    assert end == pytest.approx(dur(0x300))
    w.offer(rec(0x200), b, now=end / 3)  # both arrive while it is on the wire
    w.offer(rec(0x100), c, now=end / 2)
    done = w.due(1.0)
    assert [ident(f) for f in done] == [0x300, 0x100, 0x200]
    assert done[1].start == done[0].end
    assert done[1].start - done[1].arrived == pytest.approx(end / 2)  # it waited


def test_a_frame_that_arrives_to_a_free_bus_starts_at_once() -> None:
    w, a, b = Wire(RATE), object(), object()
    w.offer(rec(0x300), a, now=0.0)
    w.offer(rec(0x001), b, now=1.0)  # long after the first one ended
    done = w.due(2.0)
    assert [ident(f) for f in done] == [0x300, 0x001]
    assert done[1].start == 1.0 and w.waits.max == 0.0


def test_the_load_is_the_sum_of_the_durations() -> None:
    w, senders = Wire(RATE), [object() for _ in range(4)]
    frames = [(0x009 + 32 * (i % 4), bytes([i, 255 - i] * 4)) for i in range(40)]
    for i, (arb, data) in enumerate(frames):
        w.offer(rec(arb, data), senders[i % 4], now=i * 1e-4)
    done = w.due(1.0)
    total = sum(frame_bits(arb, data) for arb, data in frames) / RATE
    rep = w.report()
    assert rep["busy_s"] == pytest.approx(total, rel=1e-12)
    assert rep["busy_s"] == pytest.approx(sum(f.end - f.start for f in done), rel=1e-9)
    assert sum(r["bits"] for r in rep["by_id"].values()) == rep["bits"]
    assert sum(r["frames"] for r in rep["by_id"].values()) == len(frames) == rep["frames"]
    window = done[-1].end - done[0].start
    assert rep["load"] == pytest.approx(total / window)


def test_a_sender_that_floods_an_overloaded_bus_loses_its_newest() -> None:
    w, flooder, other = Wire(RATE), object(), object()
    for _ in range(QUEUE_MAX + 5):
        w.offer(rec(0x100), flooder, now=0.0)
    assert w.overflow == 5 and w.pending == QUEUE_MAX
    assert w.offer(rec(0x001), other, now=0.0)  # the others are not refused
    done = w.due(1.0)
    assert ident(done[0]) == 0x001 and len(done) == QUEUE_MAX + 1


# ---------------------------------------------------------------- through the relay


@pytest.fixture
def sockdir() -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="dc-"))
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def test_the_relay_delivers_in_arbitration_order_spaced_by_durations(sockdir: Path) -> None:
    """At 125 kbit/s an 8-byte frame is ~1 ms: four from one node keep the wire busy for
    ~4 ms while one frame each from two other nodes arrives; those follow lowest id
    first, each frame stamped (by the relay, at its last bit) one duration after the one
    before it."""
    rate = 125_000
    relay = ArbitratedRelay(sockdir / "bus.sock", rate, log_path=sockdir / "can.log").start()
    buses = [can.Bus(interface="dualcan", channel=str(relay.path)) for _ in range(4)]
    try:
        reader, a, b, c = buses
        time.sleep(0.05)
        sent = [(a, 0x001, bytes([i] * 8)) for i in range(4)]
        sent += [(b, 0x300, bytes([0x30] * 8)), (c, 0x100, bytes([0x10] * 8))]
        for bus, arb, data in sent:
            bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        got = [reader.recv(2.0) for _ in sent]
    finally:
        for bus in buses:
            bus.shutdown()
        relay.stop()
    assert all(m is not None for m in got)
    ids = [m.arbitration_id for m in got]  # type: ignore[union-attr]
    assert ids == [0x001] * 4 + [0x100, 0x300]
    for prev, m in itertools.pairwise(got):
        wire_s = frame_bits(m.arbitration_id, bytes(m.data)) / rate  # type: ignore[union-attr]
        # Unix seconds in a float64 hold ~0.2 µs: the ratio to a microsecond in a millisecond
        spacing = m.timestamp - prev.timestamp  # type: ignore[union-attr]
        assert spacing / wire_s == pytest.approx(1.0, abs=1e-3)
    rep = relay.wire.report()
    assert rep["frames"] == len(sent)
    assert rep["busy_s"] == pytest.approx(sum(frame_bits(a, d) for _, a, d in sent) / rate)
    assert (sockdir / "can.log").read_text().count("#") == len(sent)  # logged when delivered


def test_without_a_bit_rate_the_relay_has_no_wire(sockdir: Path) -> None:
    """Off by default: the plain relay forwards at once, nothing is queued or counted."""
    relay = Relay(sockdir / "bus.sock")
    try:
        assert not hasattr(relay, "wire")
        assert type(relay)._forward is Relay._forward
    finally:
        relay.stop()
        relay._close()
