"""``interface="dualcan"``: the python-can client of the dualcan relay bus.

Registered through python-can's ``can.interface`` entry point, so any python-can
program joins the relay unchanged::

    bus = can.Bus(interface="dualcan", channel="/tmp/dualcan-1000/bus.sock")
    python -m can.logger -i dualcan -c /tmp/dualcan-1000/bus.sock
    python -m cantools monitor -i dualcan -c /tmp/dualcan-1000/bus.sock protocol/wmr.dbc

One frame is one 80-byte record and one ``send``/``recv`` syscall on a Unix
``SOCK_SEQPACKET`` socket (:mod:`protocol.relayrecord`). Acceptance filters
(``can_filters``) are applied by the relay when it can hold them (at most 64, each
with ``can_id`` and ``can_mask``): the client never wakes up for a frame it did not ask
for; other filters are python-can's software filtering. :meth:`RelayBus.fileno` lets a
:class:`can.Notifier` select on it.

It keeps python-can's :class:`can.BusABC` contract as socketcan does (docs/protocol.md,
"The dualcan interface and python-can's contract"): an invalid frame raises on its
``send`` (:class:`InvalidFrameError`) and the bus goes on; own frames echoed with
``receive_own_messages`` read ``is_rx=False``; ``fd=True`` reports ``CanProtocol.CAN_FD``;
frames lost because this client read too slowly are counted (:attr:`RelayBus.frames_lost`)
and the next ``recv`` warns (:class:`RelayOverrunWarning`); a shut-down bus raises
:class:`can.CanOperationError`; ``can.detect_available_configs(interfaces=["dualcan"])``
finds the relays listening.

Direct delivery (``direct=True``, the default; :mod:`protocol.relaydirect`): on a relay
without a wire, a client that does not ask for its own frames sends each frame to its
peers itself, over links the relay set up, and into the bus's log pipe; the relay is not
woken by it. What a client sees is the same either way: the frames its filters take,
each stamped when it entered the bus, losses counted and warned of.
"""

from __future__ import annotations

import collections
import logging
import os
import select
import socket
import struct
import threading
import time
import warnings
from typing import Any, Final

import can

from protocol.errors import BusOpenError
from protocol.relayclient import compile_filters
from protocol.relaydirect import DirectDelivery, unpack_frame
from protocol.relaypaths import (
    ENV_BUS,
    candidate_sockets,
    connect_error,
    default_socket_path,
    relay_listens,
)
from protocol.relayrecord import (
    FRAME_SIZE,
    HELLO,
    KIND_ACK,
    KIND_OVERRUN,
    MAX_RECORD,
    OVERRUN,
    pack_frame,
    pack_hello,
    unpack_hello,
)
from protocol.relaywait import poll_precisely, wait_readable

__all__ = [
    "ENV_BUS",
    "InvalidFrameError",
    "RelayBus",
    "RelayOpenError",
    "RelayOverrunWarning",
    "default_socket_path",
    "message_problem",
    "unpack_frame",
]

ACK_SIZE: Final = HELLO.size
_LOG: Final = logging.getLogger("can.bus")  #: python-can's BusABC.recv logs received frames here


class RelayOpenError(BusOpenError, can.CanInitializationError):
    """The relay cannot be joined: one line, for dualcan and python-can tools alike."""


class InvalidFrameError(can.CanOperationError, ValueError):
    """``send`` of a frame no CAN bus can carry (socketcan's kernel refuses it with
    EINVAL); the bus goes on. Both a :class:`can.CanOperationError` and a ValueError."""


class RelayOverrunWarning(RuntimeWarning):
    """Frames for this client were lost: its receive buffer was full (it reads too
    slowly). :attr:`RelayBus.frames_lost` counts them."""


def message_problem(msg: can.Message) -> str | None:
    """Why ``msg`` is not a frame a CAN bus can carry, or None: python-can's own rules
    (``can.Message._check``) on what the relay record holds."""
    arb, ext = msg.arbitration_id, msg.is_extended_id
    if not isinstance(arb, int) or not 0 <= arb <= (0x1FFFFFFF if ext else 0x7FF):
        kind = "extended (29-bit)" if ext else "standard (11-bit)"
        return f"arbitration id {arb!r} out of range for a {kind} frame"
    n, limit = len(msg.data), 64 if msg.is_fd else 8
    if n > limit:
        return f"{n} data bytes in a {'CAN FD' if msg.is_fd else 'classic CAN'} frame (max {limit})"
    if not isinstance(msg.dlc, int) or not 0 <= msg.dlc <= limit:
        return f"DLC {msg.dlc!r} out of range (0..{limit})"
    if msg.is_remote_frame and (msg.is_fd or msg.is_error_frame):
        return "a remote frame cannot be CAN FD or an error frame"
    if not msg.is_fd and (msg.bitrate_switch or msg.error_state_indicator):
        return "bit-rate switch and error-state indicator are CAN FD only"
    return None


class RelayBus(DirectDelivery, can.BusABC):
    """A python-can bus on the dualcan relay at ``channel`` (its socket path).

    :param channel: the relay's socket path (default :func:`default_socket_path`).
    :param can_filters: python-can acceptance filters, applied by the relay.
    :param receive_own_messages: the relay echoes this client's own frames back.
    :param connect_timeout: bound on connecting [s].
    :param fd: report ``CanProtocol.CAN_FD`` (the relay carries FD frames either way).
    :param direct: ask for direct delivery (granted by a relay without a wire, to a client
        that does not ask for its own frames); ``False``: every frame through the relay.
    Other python-can options (``bitrate``, ...) are accepted and ignored: the relay
    has no bit timing.
    """

    #: frames lost to this client's full receive buffer (it read too slowly), as the relay
    #: told; each new loss also warns on the next ``recv`` (:class:`RelayOverrunWarning`)
    frames_lost: int = 0

    def __init__(
        self,
        channel: str | os.PathLike[str] | None = None,
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        connect_timeout: float = 5.0,
        fd: bool = False,
        direct: bool = True,
        **kwargs: Any,
    ) -> None:
        self._is_shutdown = True  # until open: no "not properly shut down" warning
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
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
            raise RelayOpenError(connect_error(path, exc)) from exc
        self._sock = sock
        self._buf = bytearray(MAX_RECORD)
        self._poll_in = select.poll()  # whole milliseconds: poll_precisely does the rest
        self._poll_in.register(sock.fileno(), select.POLLIN)
        self._lost: str | None = None
        self._early: collections.deque[can.Message] = collections.deque()
        self._in_relay = True  #: the relay applies the filters (else python-can's software)
        self.frames_lost = 0
        self._ack_timeout = connect_timeout
        self._want_direct = bool(direct) and not self.receive_own_messages
        self._peers = None
        self._ep = None
        self._ready = []
        self._lock = threading.Lock()
        try:
            super().__init__(path, can_filters=can_filters, fd=fd, **kwargs)  # sends the hello
        except BaseException:
            sock.close()
            raise

    # ---------------------------------------------------------------- python-can API
    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """The relay holds at most 64 filters, each with ``can_id`` and ``can_mask``; any
        other set passes everything from the relay and ``_recv_internal`` says "not
        filtered", so python-can's software filtering (``BusABC._matches_filters``) runs."""
        try:
            hello = pack_hello(filters, self.receive_own_messages, self._want_direct)
            self._in_relay = True
        except (KeyError, TypeError, ValueError, OverflowError, struct.error):
            hello = pack_hello(None, self.receive_own_messages, self._want_direct)
            self._in_relay = False
        #: what a link may bring: a peer routes by the filters the relay told it, and one
        #: that does not (or sends under filters just changed) is filtered here
        self._takes = compile_filters(unpack_hello(hello, len(hello))[0])
        self._send_record(hello, None)
        self._await_ack()

    def _await_ack(self) -> None:
        """Wait for the relay's acknowledgement of the hello: the filters are in effect.
        Frames that arrive before it (under the old filters) are kept, in order."""
        deadline = time.monotonic() + self._ack_timeout
        while (left := deadline - time.monotonic()) > 0:
            if not wait_readable(self._sock.fileno(), left):
                break
            n, fds = self._recv_fds() if self._want_direct else (self._recv_now(), [])
            if n == 0:
                raise RelayOpenError(f"bus relay at {self.channel} closed the connection")
            if n == ACK_SIZE and self._buf[0] == KIND_ACK:
                return
            if n == FRAME_SIZE:
                self._early.append(unpack_frame(self._buf, self.channel))
            elif n > 0 and not self._control(n, fds):
                raise RelayOpenError(
                    f"bus relay at {self.channel} sent a record of {n} bytes before its "
                    "acknowledgement (not a relay?)"
                )
        raise RelayOpenError(f"no answer from the bus relay at {self.channel} (not a relay?)")

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can's ``BusABC.recv``. While the relay holds the filters every frame
        read is one to return, so that loop is written out here without its software
        filter (a node's every frame comes this way); otherwise python-can's own."""
        if self._early or not self._in_relay:
            return super().recv(timeout)
        start = time.time()
        time_left = timeout
        while True:
            msg = self._recv_internal(time_left)[0]
            if msg is not None:
                if _LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):
                    _LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
                return msg
            if timeout is None:
                continue
            time_left = timeout - (time.time() - start)
            if time_left <= 0:
                return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._early:  # taken under the filters before: python-can checks the new ones
            return self._early.popleft(), False
        if self._lost is not None:
            raise can.CanOperationError(self._lost)
        if self._peers is not None:
            return self._recv_direct(timeout), self._in_relay
        while True:
            try:
                n = self._sock.recv_into(self._buf, MAX_RECORD, socket.MSG_DONTWAIT)
            except BlockingIOError:
                if timeout is not None and timeout <= 0:
                    return None, self._in_relay
                if timeout is None:
                    self._poll_in.poll()
                elif not poll_precisely(self._poll_in.poll, self._sock.fileno(), timeout):
                    return None, self._in_relay
                n = self._recv_now()
                if n < 0:
                    return None, self._in_relay
            except OSError as exc:
                raise self._fail(f"bus relay connection lost: {exc}") from exc
            if n == FRAME_SIZE:
                return unpack_frame(self._buf, self.channel), self._in_relay
            if n == OVERRUN.size and self._buf[0] == KIND_OVERRUN:
                self._overrun(OVERRUN.unpack_from(self._buf)[1])
                continue  # the frame that follows it, if any
            if n == 0:
                raise self._fail("bus relay closed the connection")
            raise self._fail(f"bus relay sent a record of {n} bytes")

    def _overrun(self, lost: int) -> None:
        """The relay lost ``lost`` frames for us (our receive buffer was full): counted,
        and said once per loss as a warning (``-W error::...`` makes it an error)."""
        self.frames_lost += lost
        warnings.warn(
            f"dualcan bus {self.channel}: {lost} frames lost because this client read too "
            f"slowly (receive buffer full; {self.frames_lost} lost so far)",
            RelayOverrunWarning,
            stacklevel=4,
        )

    def _recv_now(self) -> int:
        try:
            return self._sock.recv_into(self._buf, MAX_RECORD, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return -1  # a spurious wake-up: BusABC.recv calls again with the time left
        except OSError as exc:
            raise self._fail(f"bus relay connection lost: {exc}") from exc

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg``; an invalid frame raises :class:`InvalidFrameError` here and is
        not sent (the bus goes on)."""
        why = message_problem(msg)
        if why is None:
            try:
                rec = pack_frame(msg)
            except (struct.error, TypeError, ValueError) as exc:
                why = f"cannot encode the frame: {exc}"
        if why is not None:
            if self._lost is not None:
                raise can.CanOperationError(self._lost)
            raise InvalidFrameError(f"not sent on {self.channel}: {why}")
        if self._peers is not None:
            self._send_direct(rec, timeout)
        else:
            self._send_record(rec, timeout)

    def fileno(self) -> int:
        """What a :class:`can.Notifier` (or asyncio) waits on: the socket, or with direct
        delivery the epoll of the socket and the links (readable when any of them is)."""
        return self._ep.fileno() if self._ep is not None else self._sock.fileno()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        self._lost = f"Cannot operate on a closed bus (dualcan relay {self.channel} was shut down)"
        self._early.clear()
        if self._peers is not None:
            self._peers.close()
        if self._ep is not None:
            self._ep.close()
        self._sock.close()
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        """The relays listening now on this user's sockets: the default path and the
        private run buses (``dualcan-run-*/bus.sock`` in the temporary directory)."""
        return [
            {"interface": "dualcan", "channel": path}
            for path in candidate_sockets()
            if relay_listens(path)
        ]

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
