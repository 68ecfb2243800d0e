"""The dualcan relay bus: frames among the clients of one Unix socket, and its CAN log.

:class:`Relay` listens on a Unix ``SOCK_SEQPACKET`` socket (mode 0600 in a directory of
mode 0700: only its user can join) and forwards every frame record
(:mod:`protocol.relayrecord`) a client sends to every other client whose acceptance
filters pass it, as a CAN bus with hardware filters would. One thread, one ``epoll``:
each frame costs one ``recv`` and one ``send`` per receiver. Clients are python-can
buses, ``can.Bus(interface="dualcan", channel=<socket path>)``
(:class:`protocol.relaybus.RelayBus`).

The relay can write the bus's CAN log itself (``log_path``): every frame as a candump
line, flushed at least every ``flush_period`` seconds, so the file is parseable up to
the last flush even after ``kill -9``.

Direct delivery (``direct=True``; never with a wire): clients that ask for it send their
frames to each other over links and into the log pipe, so no frame wakes the relay; it
introduces them (:mod:`protocol.relaymesh`), forwards for the clients without links and
reads the pipe every ``DRAIN_PERIOD`` into can.log, in the bus's order
(:mod:`protocol.relaylog`).

Hostile clients: a record that is not a valid hello or frame disconnects its sender
(counted in :attr:`Relay.rejected`); a client is served at most ``BATCH`` records per
wake-up, so a flooder cannot starve the others; a receiver whose socket buffer is full
loses that frame (counted per client, as a CAN controller's receive overrun) and is told
how many it lost by an overrun record before the next frame that fits (the relay never
waits for a slow reader: see docs/protocol.md, "A slow reader"); a
client that disconnects is dropped; connections beyond ``MAX_CLIENTS`` are closed at
once (counted in :attr:`Relay.refused`).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import select
import socket
import struct
import termios
import threading
import time
from typing import Final

from protocol.relayclient import Client, offer
from protocol.relaylog import CanLog, LogPipe
from protocol.relaymesh import Mesh
from protocol.relaypaths import prepare_socket_dir
from protocol.relayrecord import (
    F_DELIVERED,
    FRAME_SIZE,
    KIND_ACK,
    KIND_FRAME,
    KIND_HELLO,
    MAX_RECORD,
    TIMESTAMP_OFFSET,
    frame_problem,
    hello_direct,
    unpack_hello,
)

__all__ = ["Relay", "prepare_socket_dir"]

BATCH: Final = 64  #: records taken from one client per wake-up
MAX_CLIENTS: Final = 64  #: connections beyond this are closed at once (counted in refused)
SNDBUF: Final = 1 << 20  #: requested send buffer per client [bytes] (the kernel caps it)
_F64: Final = struct.Struct("<d")
_HANGUP: Final = select.EPOLLRDHUP | select.EPOLLHUP | select.EPOLLERR
_ROUTES_MAX: Final = 4096  #: (id, extended) pairs whose receivers are remembered at once
#: how often the relay reads the log pipe while direct clients write it [s]: 1 MiB of
#: pipe holds about 0.6 s of the busiest lockstep run's frames
DRAIN_PERIOD: Final = 0.01


class Relay:
    """The relay bus server on a Unix socket, served by :meth:`serve` (or a thread).

    ``log_path``: write every frame there as candump lines (channel ``log_channel``),
    flushed every ``flush_period`` seconds. ``direct``: grant direct delivery to the
    clients that ask for it (a relay with a wire never does: every frame must cross it).
    """

    #: whether this kind of relay may grant direct delivery at all
    grants_direct: bool = True

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        log_path: str | os.PathLike[str] | None = None,
        log_channel: str = "dualcan",
        flush_period: float = 0.5,
        direct: bool = True,
    ) -> None:
        self.path = prepare_socket_dir(path)
        self.log_channel = log_channel
        self.flush_period = flush_period
        self.frames = 0  #: frames on the bus (relayed, or read from the log pipe)
        self.forwarded = 0  #: of them, those the relay forwarded itself
        self.rejected = 0  #: clients disconnected for an invalid record
        self.refused = 0  #: connections closed at once: MAX_CLIENTS reached or no fds left
        self.connections_total = 0
        self.dropped_total = 0  #: receive overruns of the clients that left (all, once stopped)
        self.left: dict[str, int] = {}  #: clients that left, by why
        self._numbers = iter(range(1, 1 << 32))  #: the clients' numbers in peer records
        self._clients: dict[int, Client] = {}
        #: (id, extended) -> the clients whose filters take it and that are not gone, in
        #: the order of _clients; forgotten whenever a client, its filters or gone change
        self._routes: dict[tuple[int, bool], tuple[Client, ...]] = {}
        self._log = None if log_path is None else CanLog(log_path, log_channel, flush_period)
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        old = os.umask(0o177)  # the socket is born 0600: no window with wider modes
        try:
            self._listener.bind(str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, 0o600)
        self._listener.listen(16)
        self._listener.setblocking(False)
        self._ep = select.epoll()
        self._ep.register(self._listener.fileno(), select.EPOLLIN)
        self._wake_r, self._wake_w = os.pipe()
        self._ep.register(self._wake_r, select.EPOLLIN)
        self._stop = False
        self._buf = bytearray(MAX_RECORD + 1)
        self._thread: threading.Thread | None = None
        #: every frame of the bus in its order, or None without direct delivery
        self._pipe = LogPipe() if direct and self.grants_direct else None
        #: the direct clients and the control records owed to any client
        self._mesh = Mesh(self._pipe.w if self._pipe is not None else None, self._routes.clear)

    @property
    def clients(self) -> int:
        return len(self._clients)

    @property
    def log_lost(self) -> int:
        """Frames missing from the log: direct clients found the log pipe full."""
        return self._pipe.lost if self._pipe is not None else 0

    @property
    def log_corrupt(self) -> int:
        """Reads of the log pipe cut short by a malformed record."""
        return self._pipe.corrupt if self._pipe is not None else 0

    def dropped(self) -> int:
        """Frames lost to full receiver buffers, over the clients connected now."""
        return sum(c.dropped for c in self._clients.values())

    # ------------------------------------------------------------------ the loop
    def serve(self) -> None:
        """Relay until :meth:`stop`; then close every client and remove the socket."""
        poll, listen_fd, wake_fd = self._ep.poll, self._listener.fileno(), self._wake_r
        wait = self.flush_period / 2
        try:
            while not self._stop:
                for fd, ev in poll(wait):
                    if fd == listen_fd:
                        self._accept()
                    elif fd == wake_fd:
                        os.read(wake_fd, 64)
                    else:
                        self._service(fd, ev)
                if self._mesh.behind:
                    self._mesh.catch_up_all()
                if self._pipe is not None:
                    self._read_pipe()
                if self._log is not None:
                    self._log.write()
                wait = self._woken()
        finally:
            self._drain()
            self._close()

    def _woken(self) -> float:
        """The poll timeout until the next wake-up (a relay with a wire hooks here:
        :class:`protocol.arbitration.ArbitratedRelay`): the log pipe's drain period
        while direct clients write it."""
        return DRAIN_PERIOD if self._mesh.direct else self.flush_period / 2

    def _drain(self) -> None:
        """Relay (and log) what clients sent before the stop: nothing sent is lost."""
        for _ in range(1000):
            before = self.frames
            for fd in list(self._clients):
                self._service(fd)
            if self._pipe is not None:
                self._read_pipe()
            if self.frames == before:
                return

    def _accept(self) -> None:
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # out of file descriptors: the clients we have keep working
                self.refused += 1
                return
            if len(self._clients) >= MAX_CLIENTS:
                self.refused += 1
                sock.close()
                continue
            sock.setblocking(False)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SNDBUF)
            c = Client(sock, next(self._numbers))
            self._clients[c.fd] = c
            self._routes.clear()
            self._ep.register(c.fd, select.EPOLLIN | select.EPOLLRDHUP)
            self.connections_total += 1

    def _service(self, fd: int, events: int | None = None) -> None:
        """Read (at most ``BATCH``) records of client ``fd`` and act on them. ``events``:
        what epoll reported for it; unless it says hang-up or error, after the first
        record the relay asks whether another is queued (FIONREAD: the next record's
        size, 0 when none) rather than have ``recv`` fail with EAGAIN, whose exception
        costs three times the question. Without ``events`` it reads until EAGAIN or the
        end of file."""
        c = self._clients.get(fd)
        if c is None:
            return
        buf, view = self._buf, memoryview(self._buf)
        queued = bytearray(4)
        ask = events is not None and not events & _HANGUP
        for i in range(BATCH):
            if i and ask:
                try:
                    fcntl.ioctl(c.fd, termios.FIONREAD, queued)
                except OSError:
                    pass  # recv says what is wrong
                else:
                    if not any(queued):
                        break
            try:
                n = c.sock.recv_into(buf)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionResetError:
                # the peer closed with frames of ours unread: Linux reports that first,
                # once, before the records it sent and we have not read yet; read on
                c.reset = True
                continue
            except OSError as exc:
                self._drop(c, f"recv: {errno.errorcode.get(exc.errno or 0, exc)}")
                return
            if n == 0:
                self._drop(c, "hung up with frames unread" if c.reset else "hung up")
                return
            kind = buf[0]
            delivered = kind == KIND_FRAME and c.direct and buf[1] & F_DELIVERED
            if delivered:
                buf[1] &= ~F_DELIVERED & 0xFF
            if kind == KIND_FRAME and frame_problem(view, n) is None:
                if delivered:  # on its links and in the log pipe: to the others only
                    self.forwarded += 1
                    self._mesh.forward_indirect(view[:FRAME_SIZE], self._clients.values())
                else:
                    self._forward(c, view[:FRAME_SIZE])
            elif kind == KIND_HELLO:
                try:
                    self._routes.clear()
                    c.set_filters(*unpack_hello(view, n))
                    ack = bytes([KIND_ACK]) + bytes(view[1:4])
                except ValueError:
                    self._reject(c)
                    return
                self._mesh.introduce(c, hello_direct(view), list(self._clients.values()))
                self._mesh.tell(c, ack)
            else:
                self._reject(c)
                return
        # a peer that hung up is dropped when its queued records are read (recv → 0)

    def _forward(self, sender: Client, rec: memoryview, ts: float | None = None) -> None:
        """``rec`` (a view of the relay's buffer) to every client that takes it, stamped
        now, or at ``ts`` (Unix seconds: when its last bit ended on a wire)."""
        ts = time.time() if ts is None else ts
        _F64.pack_into(self._buf, TIMESTAMP_OFFSET, ts)
        key = (int.from_bytes(rec[4:8], "little"), bool(rec[1] & 1))
        self.forwarded += 1
        if self._pipe is not None:  # logged before anyone has it, who might answer it
            self._pipe.write(rec, self._take_line)  # (counted as read from the pipe)
        else:
            self.frames += 1
        route = self._routes.get(key)
        if route is None:
            if len(self._routes) >= _ROUTES_MAX:
                self._routes.clear()
            route = tuple(c for c in self._clients.values() if not c.gone and c.accepts(*key))
            self._routes[key] = route
        dead: list[tuple[Client, str]] = []
        for c in route:
            if (c is sender and not c.own) or c.gone:
                continue
            try:
                offer(c, rec, self._mesh.catch_up, self._buf if c is sender else None)
            except (BrokenPipeError, ConnectionResetError):
                # the peer has closed; records it sent before closing may still be queued
                # here (a node's safe-stop frames): _service reads them, then drops it
                c.gone = True
                self._routes.clear()
            except OSError as exc:
                dead.append((c, f"send: {errno.errorcode.get(exc.errno or 0, exc)}"))
        for c, why in dead:
            self._drop(c, why)
        if self._pipe is None and self._log is not None:
            self._log.add(rec)

    def _read_pipe(self) -> None:
        """The frames the log pipe holds: counted, and their lines to write."""
        assert self._pipe is not None
        self.frames += self._pipe.read(self._take_line)

    def _take_line(self, rec: memoryview) -> None:
        if self._log is not None:
            self._log.add(rec)

    def _reject(self, c: Client) -> None:
        self.rejected += 1
        self._drop(c, "invalid record")

    def _drop(self, c: Client, why: str = "relay stopped") -> None:
        if self._clients.pop(c.fd, None) is None:
            return
        self._routes.clear()
        self._mesh.left(c, tell=not self._stop)
        self.left[why] = self.left.get(why, 0) + 1
        self.dropped_total += c.dropped
        with contextlib.suppress(OSError, ValueError):
            self._ep.unregister(c.fd)
        c.sock.close()

    # --------------------------------------------------------- start / stop
    def start(self) -> Relay:
        """Serve in a daemon thread (in-process use, tests)."""
        self._thread = threading.Thread(target=self.serve, name="dualcan-relay", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Ask :meth:`serve` to end (safe from a signal handler or another thread)."""
        self._stop = True
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _close(self) -> None:
        for c in list(self._clients.values()):
            self._drop(c)
        with contextlib.suppress(OSError):
            self._listener.close()
        with contextlib.suppress(OSError):
            self.path.unlink()
        if self._pipe is not None:
            self._read_pipe()
        if self._log is not None:
            self._log.close()
        self._ep.close()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self._pipe is not None:
            self._pipe.close()

    def __enter__(self) -> Relay:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
