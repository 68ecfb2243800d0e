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
import os
import select
import socket
import stat
import struct
import threading
import time
from pathlib import Path
from typing import IO, Final

from protocol.errors import BusOpenError
from protocol.relayrecord import (
    F_OWN,
    FRAME_SIZE,
    KIND_ACK,
    KIND_FRAME,
    KIND_HELLO,
    KIND_OVERRUN,
    MAX_RECORD,
    OVERRUN,
    TIMESTAMP_OFFSET,
    candump_line,
    frame_problem,
    unpack_hello,
)

__all__ = ["Relay", "prepare_socket_dir"]

BATCH: Final = 64  #: records taken from one client per wake-up
MAX_CLIENTS: Final = 64  #: connections beyond this are closed at once (counted in refused)
SNDBUF: Final = 1 << 20  #: requested send buffer per client [bytes] (the kernel caps it)
_STD_ALL: Final = 0x7FF
_EXT_ALL: Final = 0x1FFFFFFF
_F64: Final = struct.Struct("<d")


class _Client:
    """One connected client: its socket, acceptance filters and counters."""

    __slots__ = ("dropped", "exact", "fd", "gone", "masks", "owed", "own", "reset", "sock")

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.fd = sock.fileno()
        self.own = False
        self.exact: frozenset[tuple[int, bool]] | None = None  #: None = accept all
        self.masks: tuple[tuple[int, int, int], ...] = ()  #: the filters that are not exact
        self.dropped = 0  #: frames lost because its socket buffer was full
        self.owed = 0  #: of those, how many it has not been told of yet (an overrun record)
        self.reset = False  #: it closed with frames unread (ECONNRESET seen)
        #: a forward to it found the peer closed: nothing more is sent to it, and what it
        #: sent before closing is still read (and logged) before it is dropped
        self.gone = False

    def set_filters(self, filters: list[tuple[int, int, int]], own: bool) -> None:
        self.own = own
        if not filters:
            self.exact, self.masks = None, ()
            return
        exact, masks = set(), []
        for can_id, mask, ext in filters:
            if ext != -1 and mask == (_EXT_ALL if ext else _STD_ALL):
                exact.add((can_id & mask, bool(ext)))
            else:
                masks.append((can_id, mask, ext))
        self.exact, self.masks = frozenset(exact), tuple(masks)

    def accepts(self, arb: int, extended: bool) -> bool:
        """python-can's filter semantics (``BusABC._matches_filters``)."""
        if self.exact is None or (arb, extended) in self.exact:
            return True
        for can_id, mask, ext in self.masks:
            if (ext == -1 or ext == extended) and (arb ^ can_id) & mask == 0:
                return True
        return False


def _tell_overrun(c: _Client) -> None:
    """The overrun record: ``c`` lost ``c.owed`` frames to its full receive buffer since
    the last record it got. Raises BlockingIOError if that buffer is still full."""
    c.sock.send(OVERRUN.pack(KIND_OVERRUN, min(c.owed, 0xFFFFFFFF)))
    c.owed = 0


def _send_echo(c: _Client, buf: bytearray, rec: memoryview) -> None:
    """The sender's own frame back to it (``receive_own_messages``), flagged ``F_OWN``
    so that it reads ``is_rx=False``, as socketcan's echo; ``rec`` views ``buf``."""
    buf[1] |= F_OWN
    try:
        c.sock.send(rec)
    finally:
        buf[1] &= ~F_OWN & 0xFF


def prepare_socket_dir(path: str | os.PathLike[str]) -> Path:
    """Make ``path``'s directory (mode 0700) and check that only this user can enter it;
    remove a stale socket left at ``path``. Returns ``path``."""
    p = Path(path)
    if len(os.fsencode(p)) > 107:
        raise BusOpenError(f"socket path too long for a Unix socket (max 107 bytes): {p}")
    d = p.parent
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = d.stat()
    except OSError as exc:
        raise BusOpenError(f"cannot create the bus socket directory {d}: {exc.strerror}") from exc
    if st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise BusOpenError(
            f"bus socket directory {d} must belong to this user with mode 0700 "
            f"(it has uid {st.st_uid}, mode {stat.S_IMODE(st.st_mode):04o})"
        )
    if p.exists() or p.is_symlink():
        if not stat.S_ISSOCK(p.lstat().st_mode):
            raise BusOpenError(f"{p} exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            probe.connect(str(p))
        except OSError:
            p.unlink()  # stale: nobody listens
        else:
            raise BusOpenError(f"a bus relay already listens on {p} (another 'dualcan bus'?)")
        finally:
            probe.close()
    return p


class Relay:
    """The relay bus server on a Unix socket, served by :meth:`serve` (or a thread).

    ``log_path``: write every frame there as candump lines (channel ``log_channel``),
    flushed every ``flush_period`` seconds.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        log_path: str | os.PathLike[str] | None = None,
        log_channel: str = "dualcan",
        flush_period: float = 0.5,
    ) -> None:
        self.path = prepare_socket_dir(path)
        self.log_channel = log_channel
        self.flush_period = flush_period
        self.frames = 0  #: frames relayed
        self.rejected = 0  #: clients disconnected for an invalid record
        self.refused = 0  #: connections closed at once: MAX_CLIENTS reached or no fds left
        self.connections_total = 0
        self.dropped_total = 0  #: receive overruns of the clients that left (all, once stopped)
        self.left: dict[str, int] = {}  #: clients that left, by why
        self._clients: dict[int, _Client] = {}
        self._log: IO[str] | None = None
        if log_path is not None:
            try:
                self._log = open(log_path, "w", encoding="ascii", buffering=1 << 16)  # noqa: SIM115
            except OSError as exc:
                raise BusOpenError(f"cannot write the CAN log {log_path}: {exc.strerror}") from exc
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

    @property
    def clients(self) -> int:
        return len(self._clients)

    def dropped(self) -> int:
        """Frames lost to full receiver buffers, over the clients connected now."""
        return sum(c.dropped for c in self._clients.values())

    # ------------------------------------------------------------------ the loop
    def serve(self) -> None:
        """Relay until :meth:`stop`; then close every client and remove the socket."""
        flush_due = time.monotonic() + self.flush_period
        poll, listen_fd, wake_fd = self._ep.poll, self._listener.fileno(), self._wake_r
        wait = self.flush_period / 2
        try:
            while not self._stop:
                for fd, _ev in poll(wait):
                    if fd == listen_fd:
                        self._accept()
                    elif fd == wake_fd:
                        os.read(wake_fd, 64)
                    else:
                        self._service(fd)
                if self._log is not None and time.monotonic() >= flush_due:
                    self._log.flush()
                    flush_due = time.monotonic() + self.flush_period
                wait = self._woken()
        finally:
            self._drain()
            self._close()

    def _woken(self) -> float:
        """The poll timeout until the next wake-up (a relay with a wire hooks here:
        :class:`protocol.arbitration.ArbitratedRelay`)."""
        return self.flush_period / 2

    def _drain(self) -> None:
        """Relay (and log) what clients sent before the stop: nothing sent is lost."""
        for _ in range(1000):
            before = self.frames
            for fd in list(self._clients):
                self._service(fd)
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
            c = _Client(sock)
            self._clients[c.fd] = c
            self._ep.register(c.fd, select.EPOLLIN | select.EPOLLRDHUP)
            self.connections_total += 1

    def _service(self, fd: int) -> None:
        c = self._clients.get(fd)
        if c is None:
            return
        buf, view = self._buf, memoryview(self._buf)
        for _ in range(BATCH):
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
            if kind == KIND_FRAME and frame_problem(view, n) is None:
                self._forward(c, view[:FRAME_SIZE])
            elif kind == KIND_HELLO:
                try:
                    c.set_filters(*unpack_hello(view, n))
                    c.sock.send(bytes([KIND_ACK]) + bytes(view[1:4]))
                except (ValueError, OSError):
                    self._reject(c)
                    return
            else:
                self._reject(c)
                return
        # a peer that hung up is dropped when its queued records are read (recv → 0)

    def _forward(self, sender: _Client, rec: memoryview, ts: float | None = None) -> None:
        """``rec`` (a view of the relay's buffer) to every client that takes it, stamped
        now, or at ``ts`` (Unix seconds: when its last bit ended on a wire)."""
        ts = time.time() if ts is None else ts
        _F64.pack_into(self._buf, TIMESTAMP_OFFSET, ts)
        arb = int.from_bytes(rec[4:8], "little")
        ext = bool(rec[1] & 1)
        self.frames += 1
        dead: list[tuple[_Client, str]] = []
        for c in self._clients.values():
            if (c is sender and not c.own) or c.gone or not c.accepts(arb, ext):
                continue
            try:
                if c.owed:
                    _tell_overrun(c)
                if c is sender:
                    _send_echo(c, self._buf, rec)
                else:
                    c.sock.send(rec)
            except (BlockingIOError, InterruptedError):
                c.dropped += 1  # a receive overrun, as a CAN controller's
                c.owed += 1
            except (BrokenPipeError, ConnectionResetError):
                # the peer has closed; records it sent before closing may still be queued
                # here (a node's safe-stop frames): _service reads them, then drops it
                c.gone = True
            except OSError as exc:
                dead.append((c, f"send: {errno.errorcode.get(exc.errno or 0, exc)}"))
        for c, why in dead:
            self._drop(c, why)
        if self._log is not None:
            self._log.write(candump_line(rec, self.log_channel))

    def _reject(self, c: _Client) -> None:
        self.rejected += 1
        self._drop(c, "invalid record")

    def _drop(self, c: _Client, why: str = "relay stopped") -> None:
        if self._clients.pop(c.fd, None) is None:
            return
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
        if self._log is not None:
            with contextlib.suppress(OSError):
                self._log.flush()
                self._log.close()
        self._ep.close()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> Relay:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
