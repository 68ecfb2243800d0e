"""Direct delivery on the client side: :class:`protocol.relaybus.RelayBus`'s other path.

When the relay grants it (docs/protocol.md, "Direct delivery"), the bus receives from an
epoll of its relay socket and its links, reads the relay's control records (the log
pipe, peers, peers gone: :mod:`protocol.relaypeers` keeps them), and sends each frame
itself: into the log pipe, over the links of the peers that take it, and through the
relay only for a peer without a link. This module is that path, a mixin of the bus;
:func:`unpack_frame` (a record to a :class:`can.Message`) serves both paths.
"""

from __future__ import annotations

import array
import os
import select
import socket
import struct
import threading
import time
from typing import Final

import can

from protocol.relayclient import Exact, Masks, accepts
from protocol.relaypeers import Peers, record_waiting
from protocol.relayrecord import (
    F_BRS,
    F_DELIVERED,
    F_ERROR,
    F_ESI,
    F_EXTENDED,
    F_FD,
    F_OWN,
    F_REMOTE,
    FRAME,
    FRAME_SIZE,
    GONE,
    KIND_FRAME,
    KIND_GONE,
    KIND_LOG,
    KIND_OVERRUN,
    KIND_PEER,
    LOG,
    MAX_RECORD,
    OVERRUN,
    TIMESTAMP_OFFSET,
    frame_problem,
)
from protocol.relaywait import poll_precisely

__all__ = ["DirectDelivery", "unpack_frame"]

_F64: Final = struct.Struct("<d")
#: room for the descriptors of one relay record (a valid one carries at most 1; 4 taken)
_CMSG_FDS: Final = socket.CMSG_LEN(4 * array.array("i").itemsize)


class DirectDelivery:
    """The direct path of :class:`protocol.relaybus.RelayBus` (which sets these)."""

    channel: str
    _sock: socket.socket
    _buf: bytearray
    _lost: str | None
    _want_direct: bool
    _peers: Peers | None  #: the direct view once the relay granted it, else None
    _ep: select.epoll | None  #: the relay socket and the links, when direct
    _ready: list[int]  #: descriptors epoll reported readable, not yet read
    _takes: tuple[Exact, Masks]  #: this client's filters, compiled (what a link may bring)
    #: held while a record is read and decoded, and while a frame is sent directly: a
    #: Notifier's thread may receive while another sends, and both read the relay's
    #: records, share the buffer, and open and close links
    _lock: threading.Lock

    def _fail(self, why: str) -> can.CanOperationError:
        raise NotImplementedError

    def _overrun(self, lost: int) -> None:
        raise NotImplementedError

    def _send_record(self, rec: bytes, timeout: float | None) -> None:
        raise NotImplementedError

    @property
    def direct(self) -> bool:
        """Whether the relay granted direct delivery (this client sends to its peers)."""
        return self._peers is not None

    def _recv_direct(self, timeout: float | None) -> can.Message | None:
        """The next frame from the relay socket or a link, waiting on the epoll of both
        (level-triggered: each descriptor it reports is read once, then asked again)."""
        assert self._ep is not None
        ready, relay_fd = self._ready, self._sock.fileno()
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            while ready:
                fd = ready.pop()
                with self._lock:
                    msg = self._read_relay() if fd == relay_fd else self._read_link(fd)
                if msg is not None:
                    return msg
            try:
                if deadline is None:
                    events = self._ep.poll()
                else:  # to the microsecond
                    events = poll_precisely(self._epoll_ms, self._ep.fileno(),
                                            deadline - time.monotonic())  # fmt: skip
                    if not events and time.monotonic() >= deadline:
                        return None
            except (ValueError, OSError) as exc:  # shut down by another thread meanwhile
                raise can.CanOperationError(self._lost or f"bus wait failed: {exc}") from exc
            ready.extend(fd for fd, _ev in events)

    def _epoll_ms(self, ms: int) -> list[tuple[int, int]]:
        """The epoll's events within ``ms`` whole milliseconds (a microsecond less in
        seconds, which Python's rounding up makes exactly ``ms``; 0: at once)."""
        assert self._ep is not None
        return self._ep.poll(ms / 1000.0 - 1e-6 if ms > 0 else 0)

    def _read_relay(self) -> can.Message | None:
        n, fds = self._recv_fds()
        if n < 0:
            return None
        if n == 0:
            raise self._fail("bus relay closed the connection")
        if n == FRAME_SIZE and self._buf[0] == KIND_FRAME:
            _close_all(fds)
            return unpack_frame(self._buf, self.channel)
        if not self._control(n, fds):
            raise self._fail(f"bus relay sent a record of {n} bytes")
        return None

    def _read_link(self, fd: int) -> can.Message | None:
        """One record of the link ``fd``: a frame, checked as the relay checks what it
        relays (a link that sends anything else is closed, and counted), or an overrun."""
        assert self._peers is not None
        p = self._peers.links.get(fd)
        if p is None or p.link is None:
            return None
        buf = self._buf
        try:
            n = p.link.recv_into(buf, MAX_RECORD, socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return None
        except ConnectionResetError:
            # the peer closed with frames of ours unread: its own queued ones follow
            self._ready.append(fd)
            return None
        except OSError:
            self._peers.link_closed(fd)
            return None
        if n == FRAME_SIZE and buf[0] == KIND_FRAME and frame_problem(buf, n) is None:
            if p.leaving:
                self._peers.drained(p)
            exact, masks = self._takes
            if exact is not None and not accepts(
                exact, masks, int.from_bytes(buf[4:8], "little"), bool(buf[1] & F_EXTENDED)
            ):
                return None  # not for us: our filters, as the relay would have applied them
            return unpack_frame(buf, self.channel)
        if n == OVERRUN.size and buf[0] == KIND_OVERRUN:
            self._overrun(OVERRUN.unpack_from(buf)[1])
            if p.leaving:
                self._peers.drained(p)
            return None
        self._peers.link_closed(fd, invalid=n != 0)
        return None

    def _control(self, n: int, fds: list[int]) -> bool:
        """A relay record that is not a frame: the log pipe, a peer, a peer gone, an
        overrun. False (its descriptors closed) if it is none of them."""
        kind, buf = self._buf[0], self._buf
        try:
            if kind == KIND_OVERRUN and n == OVERRUN.size and not fds:
                self._overrun(OVERRUN.unpack_from(buf)[1])
                return True
            if kind == KIND_LOG and n == LOG.size and len(fds) == 1 and self._want_direct:
                if self._peers is None:
                    self._ep = select.epoll()
                    self._ep.register(self._sock.fileno(), select.EPOLLIN)
                    self._peers = Peers(self._ep, fds.pop())
                    return True
            elif kind == KIND_PEER and self._peers is not None:
                self._peers.peer_record(bytes(buf[:n]), fds)
                fds = []
                return True
            elif kind == KIND_GONE and n == GONE.size and self._peers is not None and not fds:
                self._peers.gone_record(bytes(buf[:n]))
                return True
        except ValueError:
            fds = []  # closed by peer_record
        _close_all(fds)
        return False

    def _take_control(self) -> None:
        """Before a direct send: the relay's records waiting for us that are not frames
        (a peer joined, changed its filters or left), so that the frame goes to every
        client the relay had acknowledged when it was sent. Frames are left for ``recv``."""
        while record_waiting(self._sock):
            try:
                head = self._sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                raise self._fail(f"bus relay connection lost: {exc}") from exc
            if not head or head[0] == KIND_FRAME:
                return  # the relay closed, or a frame: recv reads (and reports) them
            n, fds = self._recv_fds()
            if n <= 0:
                return
            if not self._control(n, fds):
                raise self._fail(f"bus relay sent a record of {n} bytes")

    def _send_direct(self, rec: bytes, timeout: float | None) -> None:
        """Stamp ``rec``, write it into the log pipe, then over the links of the peers
        that take it, then (flagged ``F_DELIVERED``) to the relay if one without a link
        does: in that order, so that the log has a frame before anyone can answer it."""
        if self._lost is not None:
            raise can.CanOperationError(self._lost)
        peers = self._peers
        assert peers is not None
        buf = bytearray(rec)
        with self._lock:
            self._take_control()
            arb, ext = int.from_bytes(buf[4:8], "little"), bool(buf[1] & F_EXTENDED)
            linked, relayed = peers.route(arb, ext)
            _F64.pack_into(buf, TIMESTAMP_OFFSET, time.time())
            try:
                peers.log(buf)
            except OSError as exc:
                raise self._fail(f"bus relay's log pipe lost: {exc}") from exc
            peers.deliver(buf, linked)
        if relayed:
            buf[1] |= F_DELIVERED
            self._send_record(bytes(buf), timeout)

    def _recv_fds(self) -> tuple[int, list[int]]:
        """One relay record into the buffer, with the descriptors that came with it:
        (its size, or -1 if none was waiting; the descriptors)."""
        try:  # not socket.recv_fds: Python 3.11's drops its flags (it would block)
            data, anc, _flags, _addr = self._sock.recvmsg(
                MAX_RECORD, _CMSG_FDS, socket.MSG_DONTWAIT | socket.MSG_CMSG_CLOEXEC
            )
        except (BlockingIOError, InterruptedError):
            return -1, []
        except OSError as exc:
            raise self._fail(f"bus relay connection lost: {exc}") from exc
        fds = array.array("i")
        for level, kind, cdata in anc:
            if level == socket.SOL_SOCKET and kind == socket.SCM_RIGHTS:
                fds.frombytes(cdata[: len(cdata) - len(cdata) % fds.itemsize])
        n = len(data)
        self._buf[:n] = data
        return n, list(fds)


def unpack_frame(rec: bytes | bytearray | memoryview, channel: str | None = None) -> can.Message:
    """The :class:`can.Message` of a frame record (:mod:`protocol.relayrecord`); the relay
    checked it. Its own frame echoed back (``F_OWN``) reads ``is_rx=False``, as socketcan's.

    Built attribute by attribute, as ``can.Message.__init__`` sets them with a DLC and
    bytes given (its ``check=False`` path: a remote frame's data empty, any other's a
    bytearray), without the call's twelve keywords: every received frame comes this way."""
    _kind, flags, dlc, n, arb, ts, data = FRAME.unpack_from(rec)
    m: can.Message = _new_message(can.Message)
    m.timestamp = ts
    m.arbitration_id = arb
    m.is_extended_id = bool(flags & F_EXTENDED)
    m.is_remote_frame = remote = bool(flags & F_REMOTE)
    m.is_error_frame = bool(flags & F_ERROR)
    m.channel = channel
    m.is_fd = bool(flags & F_FD)
    m.is_rx = not flags & F_OWN
    m.bitrate_switch = bool(flags & F_BRS)
    m.error_state_indicator = bool(flags & F_ESI)
    m.data = bytearray() if remote else bytearray(data[:n])
    m.dlc = dlc
    return m


_new_message = can.Message.__new__


def _close_all(fds: list[int]) -> None:
    """Descriptors that came with a record that has no use for them."""
    for fd in fds:
        os.close(fd)
