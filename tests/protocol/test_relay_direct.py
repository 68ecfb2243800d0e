"""Direct delivery on the relay bus: clients send to each other over links the relay set
up, every frame still in the relay's can.log in the bus's order; clients without links,
joins, leaves, filter changes, overruns and hostile peers (docs/protocol.md, "Direct
delivery")."""

from __future__ import annotations

import contextlib
import itertools
import os
import select
import socket
import struct
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest
from busclients import wait_for

from protocol.arbitration import ArbitratedRelay
from protocol.relay import Relay
from protocol.relaybus import RelayBus, RelayOverrunWarning
from protocol.relaypeers import Peers
from protocol.relayrecord import (
    KIND_LOG,
    KIND_OVERRUN,
    KIND_PEER,
    MAX_RECORD,
    OVERRUN,
    pack_frame,
    pack_hello,
    pack_peer,
    unpack_peer,
)


def frame(arb: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=arb, data=data, is_extended_id=False)


def log_lines(sockdir: Path) -> list[tuple[float, int, bytes]]:
    """can.log of a stopped relay as (timestamp, id, data), in file order."""
    out = []
    for m in can.LogReader(str(sockdir / "can.log")):
        out.append((m.timestamp, m.arbitration_id, bytes(m.data)))
    return out


Join = Callable[..., RelayBus]


@pytest.fixture
def bus(sockdir: Path) -> Iterator[tuple[Relay, Join]]:
    """A relay writing ``sockdir/can.log`` and ``join(**kw)``, a RelayBus on it; every bus
    opened is shut down and the relay stopped afterwards (a test may stop it first, to
    read the log)."""
    relay = Relay(sockdir / "bus.sock", log_path=sockdir / "can.log").start()
    opened: list[RelayBus] = []

    def join(**kw: object) -> RelayBus:
        opened.append(RelayBus(str(relay.path), **kw))
        return opened[-1]

    try:
        yield relay, join
    finally:
        for b in opened:
            b.shutdown()
        relay.stop()


@contextlib.contextmanager
def raw_direct(relay: Relay) -> Iterator[tuple[int, dict[int, socket.socket]]]:
    """A hand-made direct client: the log pipe's write end and its links by peer number,
    all closed afterwards, with its relay socket."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    s.connect(str(relay.path))
    s.send(pack_hello(None, False, direct=True))
    log_fd, links = -1, {}
    s.settimeout(5)
    try:
        while True:
            data, fds, _f, _a = socket.recv_fds(s, MAX_RECORD, 4)
            if data[0] == KIND_LOG:
                log_fd = fds[0]
            elif data[0] == KIND_PEER:
                number, _filters, link = unpack_peer(data, len(data))
                if link:
                    links[number] = socket.socket(fileno=fds[0])
            else:
                break
        yield log_fd, links
    finally:
        s.close()
        if log_fd >= 0:
            os.close(log_fd)
        for link in links.values():
            link.close()


def test_direct_clients_reach_each_other_and_the_relay_forwards_nothing(
    bus: tuple[Relay, Join], sockdir: Path
) -> None:
    relay, join = bus
    a, b = join(), join()
    assert a.direct and b.direct
    got = []
    for i in range(50):
        a.send(frame(0x10, bytes([i])))
        m = b.recv(5)
        assert m is not None
        got.append((m.timestamp, m.arbitration_id, bytes(m.data)))
        b.send(frame(0x20, bytes([i])))
        assert a.recv(5) is not None
    assert relay.forwarded == 0  # no frame went through the relay
    relay.stop()
    lines = log_lines(sockdir)
    assert relay.frames == 100 and len(lines) == 100
    # the log holds each frame once, in the order of the exchange, stamped as received
    assert [arb for _t, arb, _d in lines] == [0x10, 0x20] * 50
    assert [line for line in lines if line[1] == 0x10] == [(round(t, 6), i, d) for t, i, d in got]
    assert all(t1 <= t2 for (t1, _, _), (t2, _, _) in itertools.pairwise(lines))


def test_a_client_without_links_is_reached_through_the_relay_in_the_bus_order(
    bus: tuple[Relay, Join], sockdir: Path
) -> None:
    relay, join = bus
    a = join()
    c = join(direct=False)  # every frame of it through the relay
    b = join()
    assert a.direct and b.direct and not c.direct
    for i in range(20):
        a.send(frame(0x10, bytes([i])))  # to b over the link, to c through the relay
        assert (m := c.recv(5)) is not None and bytes(m.data) == bytes([i])
        assert (m := b.recv(5)) is not None and bytes(m.data) == bytes([i])
        c.send(frame(0x30, bytes([i])))  # the answer, through the relay to a and b
        assert (m := a.recv(5)) is not None and m.arbitration_id == 0x30
        assert (m := b.recv(5)) is not None and m.arbitration_id == 0x30
    assert a.recv(0.05) is None and c.recv(0.05) is None  # each frame came once
    assert relay.forwarded == 40  # a's twenty for c, c's twenty to a and b
    relay.stop()
    assert [(arb, d) for _t, arb, d in log_lines(sockdir)] == [
        x for i in range(20) for x in ((0x10, bytes([i])), (0x30, bytes([i])))
    ]


def test_a_client_that_joins_gets_every_frame_sent_after_its_bus_opened(
    bus: tuple[Relay, Join], sockdir: Path
) -> None:
    """The relay tells the direct clients of a new one before acknowledging its hello, and
    a direct client reads what the relay told it before each send: so a frame sent once the
    newcomer's bus is open reaches it, though the sender has not received anything since."""
    relay, join = bus
    a = join()
    a.send(frame(0x10, b"\x00"))  # nobody to take it
    for i in range(1, 6):
        late = join()
        a.send(frame(0x10, bytes([i])))
        m = late.recv(5)
        assert m is not None and bytes(m.data) == bytes([i])
        late.shutdown()
    relay.stop()
    assert len(log_lines(sockdir)) == 6


def test_a_peer_that_leaves_is_forgotten_and_costs_its_sender_nothing(
    bus: tuple[Relay, Join],
) -> None:
    relay, join = bus
    a, b = join(), join()
    a.send(frame(0x10))
    assert b.recv(5) is not None
    assert a._peers is not None and len(a._peers.links) == 1
    b.shutdown()
    assert wait_for(lambda: relay.clients == 1)
    a.send(frame(0x10))  # reads the relay's gone record first, sends to nobody
    assert a._peers.by_number == {} and a._peers.links == {}


def test_what_a_peer_sent_before_it_left_is_received_though_the_relay_said_it_left(
    bus: tuple[Relay, Join],
) -> None:
    """The gone record reaches b on the relay socket while a's last frames still wait on
    the link: b reads the link to its end before closing it."""
    relay, join = bus
    a, b = join(), join()
    for i in range(3):
        a.send(frame(0x10, bytes([i])))
    a.shutdown()
    assert wait_for(lambda: relay.clients == 1)
    b.send(frame(0x20))  # b takes the gone record first, before reading anything
    assert b._peers is not None and b._peers.by_number == {}
    got = [b.recv(1) for _ in range(4)]
    assert [bytes(m.data) for m in got[:3] if m is not None] == [b"\x00", b"\x01", b"\x02"]
    assert got[3] is None and b._peers.links == {}  # then the link was closed


def test_one_thread_receives_while_another_sends_and_peers_come_and_go(
    bus: tuple[Relay, Join],
) -> None:
    """A Notifier's thread reads b's links and relay records while b's owner sends (which
    reads the relay's records too) and clients join and leave: every frame arrives, in
    order, and nothing raises."""
    _relay, join = bus
    a, b = join(), join()
    reader = can.BufferedReader()
    notifier = can.Notifier(b, [reader], timeout=0.05)
    try:
        for i in range(300):
            a.send(frame(0x10, i.to_bytes(2, "little")))
            b.send(frame(0x20, i.to_bytes(2, "little")))
            if i % 50 == 0:
                join().shutdown()  # a peer comes and goes
        got = []
        while len(got) < 300 and (m := reader.get_message(5)) is not None:
            got.append(int.from_bytes(m.data, "little"))
        assert got == list(range(300))
        n = 0
        while a.recv(0.5) is not None:
            n += 1
        assert n == 300
    finally:
        notifier.stop()


def test_a_filter_change_is_followed_by_the_peers_at_once(bus: tuple[Relay, Join]) -> None:
    _relay, join = bus
    a, b = join(), join()
    b.set_filters([{"can_id": 0x10, "can_mask": 0x7FF}])
    a.send(frame(0x20))
    a.send(frame(0x10))
    m = b.recv(5)
    assert m is not None and m.arbitration_id == 0x10
    assert b.recv(0.05) is None
    b.set_filters(None)
    a.send(frame(0x20))
    assert (m := b.recv(5)) is not None and m.arbitration_id == 0x20


def test_a_reader_too_slow_for_its_link_loses_frames_counted_and_warned(
    bus: tuple[Relay, Join],
) -> None:
    _relay, join = bus
    a, sleeper = join(), join()
    t0 = time.monotonic()
    sent = 0
    assert a._peers is not None
    while sent < 200_000:
        for _ in range(500):
            a.send(frame(0x10, b"12345678"))  # never blocks on the full link
        sent += 500
        if next(iter(a._peers.by_number.values())).dropped:
            break
    assert time.monotonic() - t0 < 60
    peer = next(iter(a._peers.by_number.values()))
    assert peer.dropped > 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        n = 0
        while sleeper.recv(0.2) is not None:
            n += 1
        a.send(frame(0x10))  # the overrun record goes first, then this frame
        while sleeper.recv(0.2) is not None:
            n += 1
    assert sleeper.frames_lost == peer.dropped
    assert n + sleeper.frames_lost == sent + 1
    assert any(issubclass(w.category, RelayOverrunWarning) for w in caught)


def test_a_peer_that_sends_garbage_on_its_link_is_cut_off_the_others_go_on(
    bus: tuple[Relay, Join],
) -> None:
    relay, join = bus
    a, b = join(), join()
    with raw_direct(relay) as (log_fd, links):
        assert len(links) == 2 and log_fd >= 0
        to_b = links[max(links)]  # b joined after a: the relay numbers in that order
        to_b.send(b"\x01\x80" + bytes(78))  # an unknown flag: not a frame
        a.send(frame(0x10))
        assert (m := b.recv(5)) is not None and m.arbitration_id == 0x10
        assert b.recv(0.1) is None
        assert b._peers is not None and b._peers.refused == 1
        assert len(b._peers.links) == 1  # a's link; the bad one is closed
        with pytest.raises(OSError):
            for _ in range(3):
                to_b.send(pack_frame(frame(0x10)))  # b has closed its end
                time.sleep(0.05)


def test_a_peer_that_ignores_our_filters_does_not_get_through_them(
    bus: tuple[Relay, Join],
) -> None:
    relay, join = bus
    b = join(can_filters=[{"can_id": 0x10, "can_mask": 0x7FF}])
    with raw_direct(relay) as (_log_fd, links):
        link = links[max(links)]
        link.send(pack_frame(frame(0x20)))  # b's filters do not take it
        link.send(pack_frame(frame(0x10)))
        m = b.recv(5)
        assert m is not None and m.arbitration_id == 0x10
        assert b.recv(0.1) is None


def test_a_malformed_log_record_is_counted_and_the_log_goes_on(
    bus: tuple[Relay, Join], sockdir: Path
) -> None:
    relay, join = bus
    a, b = join(), join()
    with raw_direct(relay) as (log_fd, _links):
        os.write(log_fd, b"\x09" + bytes(79))  # no record kind 9
        assert wait_for(lambda: relay.log_corrupt == 1)
        os.write(log_fd, OVERRUN.pack(KIND_OVERRUN, 7))  # 7 lines a writer could not write
        a.send(frame(0x10))
        assert b.recv(5) is not None
        assert wait_for(lambda: relay.log_lost == 7 and relay.frames == 1)
    relay.stop()
    assert [arb for _t, arb, _d in log_lines(sockdir)] == [0x10]


def test_a_full_log_pipe_loses_lines_counted_never_the_frame() -> None:
    r, w = os.pipe2(os.O_NONBLOCK)
    ep = select.epoll()
    peers = Peers(ep, w)
    rec = pack_frame(frame(0x10))
    try:
        while True:  # fill the pipe
            try:
                os.write(w, bytes(4096))
            except BlockingIOError:
                break
        peers.log(rec)
        peers.log(rec)
        assert peers.log_owed == 2 and peers.log_lost == 2
        while True:
            try:
                os.read(r, 1 << 16)
            except BlockingIOError:
                break
        peers.log(rec)
        assert peers.log_owed == 0
        assert os.read(r, 1 << 10) == OVERRUN.pack(KIND_OVERRUN, 2) + rec
    finally:
        peers.close()
        os.close(r)
        ep.close()


def test_a_relay_with_a_wire_and_an_echoing_client_stay_with_relaying(sockdir: Path) -> None:
    wired = ArbitratedRelay(sockdir / "wire.sock", 1_000_000).start()
    plain = Relay(sockdir / "bus.sock").start()
    try:
        on_wire = RelayBus(str(wired.path))
        echoing = RelayBus(str(plain.path), receive_own_messages=True)
        assert not on_wire.direct and not echoing.direct
        echoing.send(frame(0x10))
        m = echoing.recv(5)
        assert m is not None and not m.is_rx  # its own frame, echoed by the relay
        on_wire.shutdown()
        echoing.shutdown()
    finally:
        wired.stop()
        plain.stop()


def test_the_relay_is_still_the_bus_a_direct_client_loses_it_with_the_relay(
    bus: tuple[Relay, Join],
) -> None:
    relay, join = bus
    a, _b = join(), join()
    relay.stop()
    with pytest.raises(can.CanOperationError, match="closed the connection"):
        a.recv(5)


def test_peer_records_round_trip() -> None:
    fs = [(0x10, 0x7FF, 0), (0x100, 0x700, -1)]
    rec = pack_peer(42, fs, link=True)
    assert unpack_peer(rec, len(rec)) == (42, fs, True)
    with pytest.raises(ValueError):
        unpack_peer(rec + b"x", len(rec) + 1)
    assert struct.calcsize("<BBHI") + 64 * 12 == MAX_RECORD


def test_a_server_that_answers_the_hello_with_an_unknown_record_is_no_relay(
    sockdir: Path,
) -> None:
    """Before its acknowledgement a relay sends only frames, overruns and (to a direct
    client) the log pipe and peers: anything else fails the open, as python-can's contract
    has it (a CanInitializationError), and names the socket."""
    path = sockdir / "fake.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    srv.bind(str(path))
    srv.listen(1)

    def answer() -> None:
        conn, _ = srv.accept()
        conn.recv(MAX_RECORD)
        conn.send(b"\x09\x00\x00")  # no record kind 9
        conn.recv(1)  # until the client closes

    t = threading.Thread(target=answer, daemon=True)
    t.start()
    try:
        with pytest.raises(can.CanInitializationError, match="not a relay"):
            RelayBus(str(path), connect_timeout=5)
    finally:
        t.join(5)
        srv.close()
