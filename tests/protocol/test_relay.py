"""The relay bus: records, python-can interface, filters, permissions, hostile clients, log."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from busclients import wait_for
from support import child_env

from protocol.bus import BusOpenError, open_bus, resolve_bus
from protocol.relay import Relay, prepare_socket_dir
from protocol.relaybus import RelayBus, RelayOpenError, unpack_frame
from protocol.relayrecord import FRAME_SIZE, candump_line, pack_frame, pack_hello

REPO = Path(__file__).resolve().parents[2]


def join(relay: Relay, **kw: object) -> can.BusABC:
    bus = can.Bus(interface="dualcan", channel=str(relay.path), **kw)
    n = relay.connections_total
    assert wait_for(lambda: relay.connections_total >= n)
    return bus


def same(a: can.Message, b: can.Message) -> bool:
    return (
        a.arbitration_id == b.arbitration_id
        and a.is_extended_id == b.is_extended_id
        and a.is_remote_frame == b.is_remote_frame
        and a.is_error_frame == b.is_error_frame
        and a.is_fd == b.is_fd
        and a.bitrate_switch == b.bitrate_switch
        and a.error_state_indicator == b.error_state_indicator
        and a.dlc == b.dlc
        and bytes(a.data) == bytes(b.data)
    )


FRAMES = [
    can.Message(arbitration_id=0x001, data=b"", is_extended_id=False),
    can.Message(arbitration_id=0x7FF, data=bytes(range(8)), is_extended_id=False),
    can.Message(arbitration_id=0x1FFFFFFF, data=b"\xaa", is_extended_id=True),
    can.Message(arbitration_id=0x029, is_remote_frame=True, dlc=8, is_extended_id=False),
    can.Message(
        arbitration_id=0x123,
        data=bytes(range(64)),
        is_fd=True,
        bitrate_switch=True,
        error_state_indicator=True,
        is_extended_id=False,
    ),
]


# ------------------------------------------------------------------ records
def test_records_round_trip_every_frame_kind() -> None:
    for m in FRAMES:
        rec = pack_frame(m)
        assert len(rec) == FRAME_SIZE
        assert same(unpack_frame(rec), m)


def test_a_received_message_is_the_one_python_can_builds() -> None:
    """unpack_frame sets a Message's attributes itself: every slot python-can has, of
    the value and type its __init__ gives (own echo and channel included)."""
    import struct

    from protocol.relayrecord import F_OWN

    for m in FRAMES:
        for own in (False, True):
            rec = bytearray(pack_frame(m))
            rec[8:16] = struct.pack("<d", 1234.5)
            rec[1] |= F_OWN if own else 0
            got = unpack_frame(rec, "chan")
            want = can.Message(timestamp=1234.5, channel="chan", is_rx=not own,
                               **_fields(m), is_error_frame=m.is_error_frame)  # fmt: skip
            for k in can.Message.__slots__:
                if k != "__weakref__":
                    g, w = getattr(got, k), getattr(want, k)
                    assert (g, type(g)) == (w, type(w)), (m, k)


def test_log_lines_read_back_as_python_can_writes_them(tmp_path: Path) -> None:
    ours, theirs = tmp_path / "ours.log", tmp_path / "theirs.log"
    w = can.CanutilsLogWriter(str(theirs), channel="dualcan")
    with ours.open("w") as f:
        for i, m in enumerate(FRAMES):
            m = can.Message(**{**_fields(m), "timestamp": 1000.0 + i, "is_rx": True})
            f.write(candump_line(pack_frame(m)[:8] + _f64(m.timestamp) + pack_frame(m)[16:],
                                 "dualcan"))  # fmt: skip
            w.on_message_received(m)
    w.stop()
    assert ours.read_text() == theirs.read_text()


def _fields(m: can.Message) -> dict[str, object]:
    keys = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_fd", "bitrate_switch",
            "error_state_indicator", "dlc", "data")  # fmt: skip
    return {k: getattr(m, k) for k in keys}


def _f64(x: float) -> bytes:
    import struct

    return struct.pack("<d", x)


# ------------------------------------------------------------------ the bus
def test_entry_point_makes_it_a_python_can_interface(relay: Relay) -> None:
    assert "dualcan" in can.VALID_INTERFACES
    bus = can.Bus(interface="dualcan", channel=str(relay.path))
    try:
        assert isinstance(bus, RelayBus)
    finally:
        bus.shutdown()


def test_every_frame_kind_is_relayed_stamped_and_echoed_on_request(relay: Relay) -> None:
    a, b, own = join(relay), join(relay), join(relay, receive_own_messages=True)
    try:
        for m in FRAMES:
            a.send(m)
        for rx in (b, own):
            got = [rx.recv(5) for _ in FRAMES]
            assert all(g is not None and same(g, m) for g, m in zip(got, FRAMES))
            assert all(g is not None and g.timestamp > 0 for g in got)  # stamped on the bus
        own.send(FRAMES[1])
        echoed = own.recv(5)
        assert echoed is not None and same(echoed, FRAMES[1])
        # counted as the relay reads its log pipe (every 10 ms): direct frames too
        assert wait_for(lambda: relay.frames == len(FRAMES) + 1)
    finally:
        for bus in (a, b, own):
            bus.shutdown()


def test_acceptance_filters_are_applied_in_the_relay(relay: Relay) -> None:
    filters: can.typechecking.CanFilters = [
        {"can_id": 0x021, "can_mask": 0x7FF, "extended": False},
        {"can_id": 0x100, "can_mask": 0x700},  # any id type
        {"can_id": 0x18FF0000, "can_mask": 0x1FFF0000, "extended": True},
    ]
    a, b = join(relay), join(relay, can_filters=filters)
    # python-can's own matcher gives the verdicts
    ref = can.Bus(interface="virtual", channel=f"ref-{os.getpid()}", can_filters=filters)
    ids = [(0x021, False), (0x022, False), (0x1AB, False), (0x1AB, True), (0x021, True),
           (0x18FF1234, True), (0x18FE1234, True)]  # fmt: skip
    sent = [can.Message(arbitration_id=i, is_extended_id=e, data=b"x") for i, e in ids]
    try:
        for m in sent:
            a.send(m)
        a.send(can.Message(arbitration_id=0x7EE, is_extended_id=False))  # end marker
        want = [(m.arbitration_id, m.is_extended_id) for m in sent if ref._matches_filters(m)]
        assert want == [(0x021, False), (0x1AB, False), (0x1AB, True), (0x18FF1234, True)]
        got = []
        while (m := b.recv(1.0)) is not None:
            got.append((m.arbitration_id, m.is_extended_id))
        assert got == want  # the marker was filtered out in the relay too
        ref.shutdown()
        b.set_filters(None)  # a new hello: everything
        a.send(can.Message(arbitration_id=0x7EE, is_extended_id=False))
        m = b.recv(5)
        assert m is not None and m.arbitration_id == 0x7EE
    finally:
        a.shutdown()
        b.shutdown()


def test_the_receivers_of_an_id_follow_clients_joining_and_leaving(relay: Relay) -> None:
    """The relay remembers who takes an id; a client that joins (or leaves) after a
    frame of that id was relayed changes who gets the next one."""
    a, b = join(relay), join(relay)
    m = can.Message(arbitration_id=0x123, is_extended_id=False, data=b"x")
    try:
        a.send(m)
        assert (got := b.recv(5)) is not None and got.arbitration_id == 0x123
        c = join(relay)
        a.send(m)
        for bus in (b, c):
            assert (got := bus.recv(5)) is not None and got.arbitration_id == 0x123
        b.shutdown()
        a.send(m)
        assert (got := c.recv(5)) is not None and got.arbitration_id == 0x123
        c.shutdown()
    finally:
        a.shutdown()
        b.shutdown()


def test_notifier_selects_on_fileno(relay: Relay) -> None:
    a, b = join(relay), join(relay)
    got: list[can.Message] = []

    async def main() -> None:
        reader = can.AsyncBufferedReader()
        notifier = can.Notifier(b, [reader], loop=asyncio.get_running_loop())
        try:
            for m in FRAMES[:3]:
                a.send(m)
            for _ in FRAMES[:3]:
                got.append(await asyncio.wait_for(reader.get_message(), 5))
        finally:
            notifier.stop()

    try:
        assert b.fileno() >= 0
        asyncio.run(main())
        assert all(same(g, m) for g, m in zip(got, FRAMES[:3]))
    finally:
        a.shutdown()
        b.shutdown()


# ------------------------------------------------------------------ permissions, errors
def test_socket_is_user_only(relay: Relay) -> None:
    assert stat.S_IMODE(os.stat(relay.path).st_mode) == 0o600
    assert stat.S_IMODE(os.stat(relay.path.parent).st_mode) == 0o700
    assert stat.S_ISSOCK(os.stat(relay.path).st_mode)


def test_a_directory_others_can_enter_is_refused(sockdir: Path) -> None:
    open_dir = sockdir / "open"
    open_dir.mkdir(mode=0o755)
    open_dir.chmod(0o755)
    with pytest.raises(BusOpenError, match="mode 0700"):
        prepare_socket_dir(open_dir / "bus.sock")


def test_stale_socket_is_replaced_and_a_live_one_refused(sockdir: Path) -> None:
    path = sockdir / "bus.sock"
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    dead.bind(str(path))
    dead.close()  # a socket file nobody listens on: a relay killed by -9
    with Relay(path) as r:
        with pytest.raises(BusOpenError, match="already listens"):
            Relay(path)
        bus = join(r)
        bus.shutdown()
    (sockdir / "file.sock").write_text("")
    with pytest.raises(BusOpenError, match="not a socket"):
        Relay(sockdir / "file.sock")


def test_no_relay_is_a_one_line_user_error(sockdir: Path) -> None:
    with pytest.raises(RelayOpenError, match="no bus relay listening") as e:
        open_bus(channel=str(sockdir / "none.sock"))
    assert isinstance(e.value, can.CanInitializationError) and "\n" not in str(e.value)
    assert resolve_bus(channel=str(sockdir / "none.sock"))[0] == "dualcan"


def test_the_relay_removes_its_socket_when_it_stops(sockdir: Path) -> None:
    r = Relay(sockdir / "bus.sock").start()
    bus = join(r)
    r.stop()
    bus.shutdown()
    assert not (sockdir / "bus.sock").exists()


# ------------------------------------------------------------------ hostile clients
def raw(relay: Relay) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    s.connect(str(relay.path))
    return s


@pytest.mark.parametrize(
    "garbage",
    [
        b"\x01" + bytes(10),  # a frame record of the wrong size
        b"\x07" + bytes(79),  # an unknown kind
        pack_frame(FRAMES[1])[:1] + b"\x80" + pack_frame(FRAMES[1])[2:],  # unknown flag
        pack_frame(FRAMES[1])[:1] + b"\x40" + pack_frame(FRAMES[1])[2:],  # F_OWN: relay's only
        b"\x04" + bytes(7),  # an overrun record: the relay's to send, not a client's
        b"\x01\x00\x08\x09" + bytes(76),  # classic frame with 9 data bytes
        b"\x01\x00\x00\x00\x00\x08\x00\x00" + bytes(72),  # standard id 0x800
        pack_hello([], False) + b"x",  # hello with a trailing byte
        bytes(3000),  # longer than any record
    ],
)
def test_a_garbage_record_disconnects_its_sender_only(relay: Relay, garbage: bytes) -> None:
    a, b = join(relay), join(relay)
    bad = raw(relay)
    try:
        assert wait_for(lambda: relay.clients == 3)
        bad.send(garbage)
        assert wait_for(lambda: relay.rejected == 1 and relay.clients == 2)
        bad.settimeout(5)
        assert bad.recv(100) == b""  # the relay closed it
        a.send(FRAMES[1])
        m = b.recv(5)
        assert m is not None and same(m, FRAMES[1])
        # the relay counts frames as it reads the log pipe, where a frame it forwarded
        # comes before one sent after it: had the garbage gone on the bus, it would be
        # counted by the time a's frame is
        assert wait_for(lambda: relay.frames >= 1)
        assert relay.frames == 1  # nothing of the garbage went on the bus
    finally:
        bad.close()
        a.shutdown()
        b.shutdown()


def test_a_stream_client_cannot_connect(relay: Relay) -> None:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    with pytest.raises(OSError):
        s.connect(str(relay.path))
    s.close()


def test_a_flood_does_not_stop_the_others_and_overruns_are_counted(relay: Relay) -> None:
    sleeper = join(relay)  # never reads: its buffer fills, then it loses frames
    a, b = join(relay, can_filters=[{"can_id": 0x10, "can_mask": 0x7FF}]), join(relay)
    flood = raw(relay)
    rec = pack_frame(can.Message(arbitration_id=0x7AA, data=bytes(8), is_extended_id=False))
    try:
        assert wait_for(lambda: relay.clients == 4)
        flood.setblocking(False)
        sent = 0
        pongs = 0
        t_end = time.monotonic() + 60
        while (pongs < 20 or relay.dropped() == 0) and time.monotonic() < t_end:
            for _ in range(200):
                try:
                    flood.send(rec)
                    sent += 1
                except BlockingIOError:
                    break
            b.send(can.Message(arbitration_id=0x10, data=b"p", is_extended_id=False))
            if (m := a.recv(5)) is not None and m.arbitration_id == 0x10:
                pongs += 1
        assert pongs >= 20  # the ping got through the flood every time
        assert relay.dropped() > 0  # the sleeper overran, counted, still connected
        assert relay.clients == 4 and relay.rejected == 0
        flood.close()
        assert wait_for(lambda: relay.clients == 3)  # a client that leaves is dropped
    finally:
        flood.close()
        for bus in (sleeper, a, b):
            bus.shutdown()


def test_a_connection_flood_is_refused_beyond_the_client_limit(relay: Relay) -> None:
    from protocol.relay import MAX_CLIENTS

    a, b = join(relay), join(relay)
    socks = [raw(relay) for _ in range(MAX_CLIENTS + 10)]
    try:
        assert wait_for(lambda: relay.clients == MAX_CLIENTS and relay.refused == 12)
        a.send(FRAMES[1])  # the two first clients are still served
        m = b.recv(5)
        assert m is not None and same(m, FRAMES[1])
    finally:
        for s in socks:
            s.close()
        a.shutdown()
        b.shutdown()
    assert wait_for(lambda: relay.clients == 0)


# ------------------------------------------------------------------ the relay's CAN log
def test_log_is_flushed_periodically_and_survives_kill_9(sockdir: Path) -> None:
    path, log = sockdir / "bus.sock", sockdir / "can.log"
    p = subprocess.Popen(
        [sys.executable, "-m", "hil", "bus", "--channel", str(path), "--log", str(log)],
        stdout=subprocess.PIPE, env=child_env(), cwd=REPO,
    )  # fmt: skip
    try:
        assert p.stdout is not None and p.stdout.readline().decode().strip() == str(path)
        bus = RelayBus(str(path))
        sent = [can.Message(arbitration_id=0x100 + i, data=bytes([i] * (i % 9)),
                            is_extended_id=False) for i in range(200)]  # fmt: skip
        for m in sent:
            bus.send(m)
        # no more traffic, no exit: only the periodic flush can put these on disk
        assert wait_for(lambda: log.read_text().count("\n") == len(sent), timeout=30)
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        got = list(can.LogReader(str(log)))
        assert len(got) == len(sent) and all(same(g, m) for g, m in zip(got, sent))
        bus.shutdown()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)


def test_frames_sent_before_a_stop_are_all_logged(sockdir: Path) -> None:
    r = Relay(sockdir / "bus.sock", log_path=sockdir / "can.log").start()
    bus = join(r)
    for i in range(300):
        bus.send(can.Message(arbitration_id=i, data=bytes([i % 256]), is_extended_id=False))
    r.stop()  # at once: the relay drains what its clients sent before it closes
    assert [m.arbitration_id for m in can.LogReader(str(sockdir / "can.log"))] == list(range(300))
    bus.shutdown()


def test_a_client_that_leaves_with_frames_unread_loses_none_of_its_own(sockdir: Path) -> None:
    """Linux reports ECONNRESET to the relay, before the records the client sent last,
    when a client closes with frames unread; the relay reads on and relays them all."""
    path, log = sockdir / "bus.sock", sockdir / "can.log"
    p = subprocess.Popen(
        [sys.executable, "-m", "hil", "bus", "--channel", str(path), "--log", str(log)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=child_env(), cwd=REPO,
    )  # fmt: skip
    try:
        assert p.stdout is not None and p.stdout.readline().decode().strip() == str(path)
        a = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        a.connect(str(path))
        a.send(pack_hello(None, False))
        a.settimeout(30)
        assert a.recv(16, socket.MSG_PEEK)  # the acknowledgement: left unread
        p.send_signal(signal.SIGSTOP)  # the relay reads nothing until we are gone
        sent = [can.Message(arbitration_id=0x300 + i, data=bytes([i]), is_extended_id=False)
                for i in range(20)]  # fmt: skip
        for m in sent:
            a.send(pack_frame(m))
        a.close()
        p.send_signal(signal.SIGCONT)
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=30)
        assert [m.arbitration_id for m in can.LogReader(str(log))] == [
            m.arbitration_id for m in sent
        ]
        assert b"hung up with frames unread" in err, err
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)


def test_python_can_logger_works_on_the_relay(relay: Relay) -> None:
    import threading

    p = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "dualcan", "-c", str(relay.path)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=child_env(), cwd=REPO,
    )  # fmt: skip
    lines: list[str] = []
    assert p.stdout is not None
    reader = threading.Thread(target=lambda: lines.extend(iter(p.stdout.readline, "")))
    reader.start()
    try:
        n0 = relay.clients
        assert wait_for(lambda: relay.clients == n0 + 1, timeout=60)
        a = join(relay)
        for m in FRAMES[:3]:
            a.send(m)
        a.shutdown()
        assert wait_for(lambda: sum("ID:" in x for x in lines) == 3, timeout=30), lines
        got = [x.split("ID:")[1].split()[0] for x in lines if "ID:" in x]
        assert [int(g, 16) for g in got] == [m.arbitration_id for m in FRAMES[:3]]
    finally:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(10)
        reader.join(10)


def test_dualcan_bus_rejects_tcp_options_for_the_relay(sockdir: Path) -> None:
    for args in (["--interface", "dualcan", "--port", "5"], ["--port", "0", "--log", "x.log"]):
        r = subprocess.run([sys.executable, "-m", "hil", "bus", *args], capture_output=True,
                           text=True, env=child_env(), cwd=sockdir, timeout=60)  # fmt: skip
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr


def test_dualcan_bus_lingers_for_its_clients_on_sigterm_then_removes_its_dir(
    sockdir: Path,
) -> None:
    """--linger: after SIGTERM the relay serves (and logs) until its clients have left;
    --remove-dir: then its private directory goes too. Without clients it stops at once."""
    private = sockdir / "run"
    private.mkdir(mode=0o700)
    path, log = private / "bus.sock", sockdir / "can.log"
    p = subprocess.Popen([sys.executable, "-m", "hil", "bus", "--channel", str(path), "--log",
                          str(log), "--linger", "30", "--remove-dir"], env=child_env(),
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == str(path).encode()
        a, b = RelayBus(str(path)), RelayBus(str(path))
        p.send_signal(signal.SIGTERM)
        time.sleep(0.5)
        a.send(FRAMES[1])  # a safe-stop frame, after the stop was asked
        m = b.recv(5)
        assert m is not None and same(m, FRAMES[1]) and p.poll() is None
        a.shutdown()
        b.shutdown()
        assert p.wait(20) == 0  # the last client left: it stops long before 30 s
        assert FRAMES[1].data.hex().upper() in log.read_text()  # logged
        assert not private.exists()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)


def test_run_log_tally_equals_python_cans_reader(sockdir: Path) -> None:
    """The launcher's direct candump reading says what can.LogReader says, for every
    frame kind; a line it does not know sends the file to can.LogReader."""
    from hil.framenames import frame_name
    from hil.launcher.canlog import _data_id, _tally, log_frames
    from protocol import codec, framekinds, frametable

    torque = codec.encode_input_torque(bytearray(8), -1.5)
    frames = [*FRAMES, can.Message(arbitration_id=frametable.ID_TORQUE_RIGHT, data=torque,
                                   is_extended_id=False),
              can.Message(arbitration_id=frametable.ID_ENCODER_LEFT, is_remote_frame=True,
                          is_extended_id=False),
              can.Message(is_error_frame=True)]  # fmt: skip
    log = sockdir / "kinds.log"
    w = can.CanutilsLogWriter(str(log))
    for m in frames:
        w.on_message_received(m)
    w.stop()

    def reference(path: Path) -> dict[str, object]:
        return _tally(
            (framekinds.classify_message(m), frame_name(m), bytes(m.data), _data_id(m))
            for m in can.LogReader(str(path))
        )

    got = log_frames(log)
    assert got == reference(log) and got["torques"] == ([-1.5], [])
    assert got["setpoints"] == [-1.5]
    assert got["by_kind"]["RTR_GET_ENCODER_ESTIMATES_LEFT"] == 2  # 0x029 of FRAMES, and this
    odd = sockdir / "odd.log"
    odd.write_text(log.read_text() + "(1.0) vcan0 123#ABC\n")  # odd hex: LogReader's pairs
    assert log_frames(odd) == reference(odd) and log_frames(odd)["total"] == len(frames) + 1


def test_a_peer_that_closed_is_read_to_the_end_before_it_is_dropped(sockdir: Path) -> None:
    """A node sends its last frames (a safe stop) and exits; before the relay reads them,
    it forwards another client's frame to the closed node and finds the peer gone. The
    node's last frames must still be relayed and logged, not dropped with its socket."""
    r = Relay(sockdir / "bus.sock", log_path=sockdir / "can.log")  # driven by hand, no thread
    a = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    b = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        a.connect(str(r.path))
        b.connect(str(r.path))
        r._accept()
        fd_a, fd_b = sorted(r._clients)
        last = [
            can.Message(arbitration_id=0x00E, data=bytes(4), is_extended_id=False),
            can.Message(arbitration_id=0x007, data=b"\x01\0\0\0", is_extended_id=False),
        ]
        for m in last:
            a.send(pack_frame(m))
        a.close()  # the node exits with its safe-stop frames unread by the relay
        b.send(pack_frame(can.Message(arbitration_id=0x001, data=bytes(8), is_extended_id=False)))
        r._service(fd_b)  # the forward to the closed node fails: it is gone, not yet dropped
        assert r._clients[fd_a].gone
        r._service(fd_a)  # its queued frames are relayed, then it is dropped at end of file
        assert fd_a not in r._clients
        got = [unpack_frame(b.recv(FRAME_SIZE)).arbitration_id for _ in last]
        assert got == [0x00E, 0x007]
    finally:
        b.close()
        r._close()
    ids = [line.split()[2].split("#")[0] for line in (sockdir / "can.log").read_text().splitlines()]
    assert ids == ["001", "00E", "007"]
