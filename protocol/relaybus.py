"""``interface="dualcan"``: the python-can client of the dualcan relay bus.

Registered through python-can's ``can.interface`` entry point, so any python-can
program joins the relay unchanged::

    bus = can.Bus(interface="dualcan", channel="/tmp/dualcan-1000/bus.sock")
    python -m can.logger -i dualcan -c /tmp/dualcan-1000/bus.sock
    python -m cantools monitor -i dualcan -c /tmp/dualcan-1000/bus.sock protocol/wmr.dbc

One frame is one 80-byte record and one ``send``/``recv`` syscall on a Unix
``SOCK_SEQPACKET`` socket (:mod:`protocol.relayrecord`). Acceptance filters
(``can_filters``) are applied by the relay: the client never wakes up for a frame it
did not ask for. :meth:`RelayBus.fileno` lets a :class:`can.Notifier` select on it.
"""

from __future__ import annotations

import collections
import os
import select
import socket
import time
from pathlib import Path
from typing import Any, Final

import can

from protocol.errors import BusOpenError
from protocol.relayrecord import (
    F_BRS,
    F_ERROR,
    F_ESI,
    F_EXTENDED,
    F_FD,
    F_REMOTE,
    FRAME,
    FRAME_SIZE,
    HELLO,
    KIND_ACK,
    MAX_RECORD,
    pack_frame,
    pack_hello,
)

__all__ = ["ENV_BUS", "RelayBus", "RelayOpenError", "default_socket_path"]

ENV_BUS: Final = "DUALCAN_BUS"  #: a socket path (or, with ``://``, a python-can-remote URL)
SOCKET_NAME: Final = "bus.sock"
ACK_SIZE: Final = HELLO.size


class RelayOpenError(BusOpenError, can.CanInitializationError):
    """The relay cannot be joined: one line, for dualcan and python-can tools alike."""


def default_socket_path() -> str:
    """``$DUALCAN_BUS`` if it is a path, else ``$XDG_RUNTIME_DIR/dualcan/bus.sock``,
    else ``/tmp/dualcan-<uid>/bus.sock`` (a directory only this user may enter)."""
    env = os.environ.get(ENV_BUS, "").strip()
    if env and "://" not in env:
        return env
    runtime = os.environ.get("XDG_RUNTIME_DIR", "")
    if runtime and Path(runtime).is_dir():
        return str(Path(runtime) / "dualcan" / SOCKET_NAME)
    return f"/tmp/dualcan-{os.getuid()}/{SOCKET_NAME}"


class RelayBus(can.BusABC):
    """A python-can bus on the dualcan relay at ``channel`` (its socket path).

    :param channel: the relay's socket path (default :func:`default_socket_path`).
    :param can_filters: python-can acceptance filters, applied by the relay.
    :param receive_own_messages: the relay echoes this client's own frames back.
    :param connect_timeout: bound on connecting [s].
    Other python-can options (``bitrate``, ...) are accepted and ignored: the relay
    has no bit timing.
    """

    def __init__(
        self,
        channel: str | os.PathLike[str] | None = None,
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        connect_timeout: float = 5.0,
        **kwargs: Any,
    ) -> None:
        self._is_shutdown = True  # until open: no "not properly shut down" warning
        path = str(channel) if channel else default_socket_path()
        self.channel = path
        self.channel_info = f"dualcan relay {path}"
        self.receive_own_messages = bool(receive_own_messages)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            sock.settimeout(connect_timeout)
            sock.connect(path)
            sock.settimeout(None)
        except OSError as exc:
            sock.close()
            raise RelayOpenError(_connect_error(path, exc)) from exc
        self._sock = sock
        self._buf = bytearray(MAX_RECORD)
        self._poll_in = select.poll()
        self._poll_in.register(sock.fileno(), select.POLLIN)
        self._lost: str | None = None
        self._early: collections.deque[can.Message] = collections.deque()
        self._ack_timeout = connect_timeout
        try:
            super().__init__(path, can_filters=can_filters, **kwargs)  # sends the hello
        except BaseException:
            sock.close()
            raise

    # ---------------------------------------------------------------- python-can API
    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        try:
            hello = pack_hello(filters, self.receive_own_messages)
        except (KeyError, TypeError, ValueError) as exc:
            raise can.CanInterfaceNotImplementedError(f"bad can_filters: {exc}") from exc
        self._send_record(hello, None)
        self._await_ack()

    def _await_ack(self) -> None:
        """Wait for the relay's acknowledgement of the hello: the filters are in effect.
        Frames that arrive before it (under the old filters) are kept, in order."""
        deadline = time.monotonic() + self._ack_timeout
        while (left := deadline - time.monotonic()) > 0:
            if not self._poll_in.poll(left * 1000.0):
                break
            n = self._recv_now()
            if n == 0:
                raise RelayOpenError(f"bus relay at {self.channel} closed the connection")
            if n == ACK_SIZE and self._buf[0] == KIND_ACK:
                return
            if n == FRAME_SIZE:
                self._early.append(unpack_frame(self._buf, self.channel))
        raise RelayOpenError(f"no answer from the bus relay at {self.channel} (not a relay?)")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._early:
            return self._early.popleft(), True
        if self._lost is not None:
            raise can.CanOperationError(self._lost)
        try:
            n = self._sock.recv_into(self._buf, MAX_RECORD, socket.MSG_DONTWAIT)
        except BlockingIOError:
            if timeout is not None and timeout <= 0:
                return None, True
            if not self._poll_in.poll(None if timeout is None else timeout * 1000.0):
                return None, True
            n = self._recv_now()
            if n < 0:
                return None, True
        except OSError as exc:
            raise self._fail(f"bus relay connection lost: {exc}") from exc
        if n == 0:
            raise self._fail("bus relay closed the connection")
        if n != FRAME_SIZE:
            raise self._fail(f"bus relay sent a record of {n} bytes")
        return unpack_frame(self._buf, self.channel), True

    def _recv_now(self) -> int:
        try:
            return self._sock.recv_into(self._buf, MAX_RECORD, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return -1  # a spurious wake-up: BusABC.recv calls again with the time left
        except OSError as exc:
            raise self._fail(f"bus relay connection lost: {exc}") from exc

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._send_record(pack_frame(msg), timeout)

    def fileno(self) -> int:
        return self._sock.fileno()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        self._sock.close()
        super().shutdown()

    # ---------------------------------------------------------------- internals
    def _send_record(self, rec: bytes, timeout: float | None) -> None:
        if self._lost is not None:
            raise can.CanOperationError(self._lost)
        try:
            if timeout is None:
                self._sock.send(rec)
                return
            try:
                self._sock.send(rec, socket.MSG_DONTWAIT)
            except BlockingIOError:
                p = select.poll()
                p.register(self._sock.fileno(), select.POLLOUT)
                if not p.poll(timeout * 1000.0):
                    raise can.CanOperationError(
                        f"send timed out after {timeout} s (bus relay not reading)"
                    ) from None
                self._sock.send(rec, socket.MSG_DONTWAIT)
        except can.CanError:
            raise
        except OSError as exc:
            raise self._fail(f"bus relay connection lost: {exc}") from exc

    def _fail(self, why: str) -> can.CanOperationError:
        self._lost = why
        return can.CanOperationError(why)


def unpack_frame(rec: bytes | bytearray | memoryview, channel: str | None = None) -> can.Message:
    """The :class:`can.Message` of a frame record (:mod:`protocol.relayrecord`); the relay
    checked it."""
    _kind, flags, dlc, n, arb, ts, data = FRAME.unpack_from(rec)
    return can.Message(
        timestamp=ts,
        arbitration_id=arb,
        is_extended_id=bool(flags & F_EXTENDED),
        is_remote_frame=bool(flags & F_REMOTE),
        is_error_frame=bool(flags & F_ERROR),
        is_fd=bool(flags & F_FD),
        bitrate_switch=bool(flags & F_BRS),
        error_state_indicator=bool(flags & F_ESI),
        dlc=dlc,
        data=data[:n],
        channel=channel,
        is_rx=True,
    )


def _connect_error(path: str, exc: OSError) -> str:
    if isinstance(exc, FileNotFoundError | ConnectionRefusedError):
        why = "no bus relay listening (start one with 'dualcan bus')"
    elif isinstance(exc, PermissionError):
        why = "permission denied (the relay's socket belongs to another user)"
    elif isinstance(exc, TimeoutError):
        why = "timed out"
    else:
        why = exc.strerror or f"{type(exc).__name__}: {exc}"
    return f"cannot connect to the CAN bus relay at {path}: {why}"
