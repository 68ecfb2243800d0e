"""python-can-remote's client, hardened: the bus returned for ``interface="remote"``.

Imported only when ``interface="remote"`` is used (``--interface remote`` on a node):
python-can-remote costs start-up time the default relay bus does not need. See
:mod:`protocol.bus` for how a bus is chosen; the server it talks to is
:mod:`protocol.remoteserver`.

The remote client returned for ``interface="remote"`` is :class:`RemoteBus`, a
subclass of python-can-remote's client that adds a connect timeout, sets
``TCP_NODELAY`` explicitly, bounds ``shutdown()`` and turns a lost connection into
:class:`can.CanOperationError` (the library raises its own ``WebsocketClosed``, or
silently drops frames sent after the server closed). It is its own room because it
changes with the client side of the library (its WebSocket, its handshake), not with
how a server relays frames or checks its token.
"""

from __future__ import annotations

import base64
import contextlib
import os
import socket
import sys
import time
import urllib.parse
from http.client import HTTPConnection, HTTPSConnection
from typing import Any, Final

import can
import can_remote
from can_remote.client import DEFAULT_SSL_CONTEXT, RemoteClientProtocol
from can_remote.protocol import RemoteError
from can_remote.websocket import WebSocket, WebsocketClosed, get_accept_key

from protocol.bustoken import TOKEN_HEADER, client_token
from protocol.errors import BusOpenError

__all__ = ["RemoteBus"]

_WS_PROTOCOLS: Final = ["can.binary+json.v1", "can.json.v1"]


class _TimeoutWebSocket(WebSocket):  # type: ignore[misc]
    """python-can-remote's WebSocket with a connect timeout and no ``assert`` checks."""

    def __init__(
        self,
        url: str,
        protocols: list[str],
        ssl_context: Any,
        timeout: float,
        headers: dict[str, str] | None = None,
    ):
        self._timeout = timeout
        super().__init__(url, protocols, headers=headers, ssl_context=ssl_context)

    def connect(
        self, protocols: list[str], headers: dict[str, str] | None = None, ssl_context: Any = None
    ) -> None:
        o = urllib.parse.urlparse(self.url, scheme="ws")
        conn: HTTPConnection
        if o.scheme == "wss":
            conn = HTTPSConnection(o.netloc, timeout=self._timeout, context=ssl_context)
            self._ssl = True
        elif o.scheme == "ws":
            conn = HTTPConnection(o.netloc, timeout=self._timeout)
        else:
            raise RemoteError(f"unsupported URL scheme {o.scheme!r} (use ws:// or wss://)")
        key = base64.b64encode(os.urandom(16)).decode()
        hdrs = dict(headers or {})
        hdrs.update(
            {
                "User-Agent": f"python-can/{can.__version__} dualcan ({sys.platform})",
                "Upgrade": "WebSocket",
                "Connection": "Upgrade",
                "Sec-WebSocket-Key": key,
                "Sec-WebSocket-Version": "13",
                "Sec-WebSocket-Protocol": ",".join(protocols),
            }
        )
        conn.request("GET", (o.path or "/") + (f"?{o.query}" if o.query else ""), headers=hdrs)
        res = conn.getresponse()
        if res.status == 401:
            sent = "a token it did not accept" if TOKEN_HEADER in hdrs else "no token"
            raise RemoteError(
                f"HTTP 401: the bus server wants its token and got {sent} (this user's "
                "clients find it in the server's token file; others: $DUALCAN_BUS_TOKEN or "
                "$DUALCAN_BUS_TOKEN_FILE, docs/protocol.md)"
            )
        if res.status != 101:
            raise RemoteError(
                f"HTTP {res.status} {res.reason} instead of a WebSocket upgrade "
                "(not a python-can-remote server?)"
            )
        if (res.getheader("Upgrade") or "").lower() != "websocket" or res.getheader(
            "Sec-WebSocket-Accept"
        ) != get_accept_key(key):
            raise RemoteError("bad WebSocket handshake (not a python-can-remote server?)")
        self.protocol = res.getheader("Sec-WebSocket-Protocol")
        if self.protocol not in protocols:
            raise RemoteError(f"server chose unsupported protocol {self.protocol!r}")
        self.socket = conn.sock


def _set_nodelay(sock: socket.socket, on: bool) -> bool:
    """Set TCP_NODELAY and read it back (the value the kernel really has)."""
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1 if on else 0)
    return bool(sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))


class RemoteBus(can_remote.RemoteBus):  # type: ignore[misc]
    """python-can-remote client (``interface="remote"``) hardened for dualcan.

    Differences from the library's class: ``connect_timeout`` bounds the TCP connect,
    the HTTP upgrade and the bus handshake; ``TCP_NODELAY`` is set to ``nodelay`` and
    read back (:attr:`nodelay`); ``send``/``recv`` on a lost connection raise
    :class:`can.CanOperationError` instead of ``WebsocketClosed`` or dropping frames;
    ``shutdown()`` waits at most ``close_timeout`` for the server's close reply.
    The server's token (:mod:`protocol.bustoken`) goes in the ``X-Dualcan-Token``
    header: ``token``, else ``$DUALCAN_BUS_TOKEN``, ``$DUALCAN_BUS_TOKEN_FILE`` or the
    server's default token file for the URL's port. Failures to connect raise
    :class:`BusOpenError`.
    """

    def __init__(
        self,
        channel: str,
        *,
        connect_timeout: float = 5.0,
        nodelay: bool = True,
        close_timeout: float = 1.0,
        ssl_context: Any = None,
        token: str | None = None,
        **config: Any,
    ) -> None:
        self._is_shutdown = True  # until fully open: no "not properly shut down" warning
        url = channel if "://" in channel else "ws://" + channel
        self.close_timeout = close_timeout
        tok = client_token(url, token)
        headers = {TOKEN_HEADER: tok} if tok else None
        ws = None
        try:
            ws = _TimeoutWebSocket(
                url,
                _WS_PROTOCOLS,
                DEFAULT_SSL_CONTEXT if ssl_context is None else ssl_context,
                connect_timeout,
                headers,
            )
            ws.socket.settimeout(connect_timeout)
            self.remote_protocol = RemoteClientProtocol(config, ws)
            ws.socket.settimeout(None)
            self.nodelay = _set_nodelay(ws.socket, nodelay)
        except (OSError, RemoteError, WebsocketClosed, ValueError) as exc:
            if ws is not None and ws.socket is not None:
                with contextlib.suppress(OSError):
                    ws.socket.close()
            raise BusOpenError(_connect_error(url, exc)) from exc
        self._websocket = ws
        self._lost: str | None = None  # why the connection is gone, once it is
        self.socket = ws.socket
        self.channel_info = self.remote_protocol.channel_info
        self.channel = channel
        can.BusABC.__init__(self, channel)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self._lost is not None or self._websocket.closed:
            raise can.CanOperationError(self._lost or "bus server connection is closed")
        try:
            msg: can.Message | None = super().recv(timeout)
        except WebsocketClosed as exc:
            self._lost = f"bus server closed the connection ({exc})"
            raise can.CanOperationError(self._lost) from exc
        except (OSError, ValueError) as exc:
            self._lost = f"bus server connection lost: {exc}"
            raise can.CanOperationError(self._lost) from exc
        return msg

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._lost is not None or self._websocket.closed:
            raise can.CanOperationError(self._lost or "bus server connection is closed")
        try:
            self.remote_protocol.send_msg(msg)
        except (OSError, ValueError) as exc:
            self._lost = f"bus server connection lost: {exc}"
            raise can.CanOperationError(self._lost) from exc

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        try:
            with contextlib.suppress(OSError, ValueError, WebsocketClosed):
                self.remote_protocol.close()
                deadline = time.monotonic() + self.close_timeout
                while (left := deadline - time.monotonic()) > 0:
                    with contextlib.suppress(RemoteError):
                        self.remote_protocol.recv(left)
        finally:
            with contextlib.suppress(OSError):
                self.socket.close()
            can.BusABC.shutdown(self)


def _connect_error(url: str, exc: BaseException) -> str:
    if isinstance(exc, ConnectionRefusedError):
        why = "connection refused: no bus server listening (start one with 'dualcan bus')"
    elif isinstance(exc, socket.timeout | TimeoutError):
        why = "timed out (is that a python-can-remote server?)"
    elif isinstance(exc, socket.gaierror):
        why = f"cannot resolve host ({exc})"
    else:
        why = f"{type(exc).__name__}: {exc}"
    return f"cannot connect to the CAN bus server at {url}: {why}"
