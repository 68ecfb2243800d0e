"""python-can-remote's server, hardened: the WebSocket bus of ``dualcan bus --interface remote``.

:class:`EmbeddedBusServer` relays a python-can ``virtual`` bus to every client, in a
thread: its request handler refuses cross-origin upgrades and clients without the
server's token (:mod:`protocol.bustoken`), serves the trace page from the library's
``web`` folder only, gives each client's bus request a deadline and always shuts the
client's virtual bus down. Imported only when a remote bus server is started
(python-can-remote costs start-up time). It is its own room because it changes with
the server side of the library and with who may join the bus, not with the client
(:mod:`protocol.remote`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import posixpath
import socket
import socketserver
import threading
import time
import urllib.parse
from pathlib import Path
from typing import Any, Final

import can
import can_remote
from can_remote.protocol import RemoteProtocolBase
from can_remote.server import (
    ClientRequestHandler,
    RemoteServer,
    RemoteServerError,
    RemoteServerProtocol,
)
from can_remote.websocket import WebSocket, get_accept_key

from protocol.bustoken import (
    default_token_path,
    request_token,
    server_token,
    token_matches,
    write_token,
)
from protocol.errors import BusOpenError

__all__ = ["DEFAULT_CHANNEL", "DEFAULT_HOST", "EmbeddedBusServer"]

logger = logging.getLogger(__name__)

DEFAULT_HOST: Final = "127.0.0.1"
DEFAULT_CHANNEL: Final = "dualcan"  #: name of the server's python-can virtual channel
_WEB_ROOT: Final = Path(can_remote.__file__).resolve().parent / "web"
HANDSHAKE_TIMEOUT: Final = 5.0  #: a client must send its bus request within this time


class _RelayProtocol(RemoteServerProtocol):  # type: ignore[misc]
    """The library's per-client server protocol, made robust for long runs.

    The library's ``__init__`` waits forever for the bus request and ``print``s a bad
    one to stdout; its sender thread dies on the first send error without shutting
    down its virtual bus, whose unbounded queue then grows with all bus traffic for
    the rest of the run. Here the request has a deadline, errors are logged (debug),
    and the virtual bus is always shut down when the connection ends.
    """

    def __init__(
        self, config: dict[str, Any], websocket: WebSocket, token: str | None = None
    ) -> None:
        RemoteProtocolBase.__init__(self, websocket)
        event = self.recv(HANDSHAKE_TIMEOUT)
        if not isinstance(event, dict) or event.get("type") != "bus_request":
            raise RemoteServerError("client did not send a bus request")
        client_config = (event.get("payload") or {}).get("config") or {}
        if not isinstance(client_config, dict):
            raise RemoteServerError("client bus request config is not a mapping")
        client_config = dict(client_config)
        given = client_config.pop("token", None)  # python-can's own client: a config key
        if token is not None and not token_matches(
            token, given if isinstance(given, str) else None
        ):
            exc = RemoteServerError(
                "this bus needs its token, as python-can's config key token "
                "(can.Bus(interface='remote', channel=URL, token=...), or token = ... in "
                "can.ini), read from the server's 0600 token file (docs/protocol.md)"
            )
            self.terminate(exc)
            raise exc
        self.config = {**client_config, **config}  # the server's interface/channel win
        try:
            self.bus = can.Bus(**self.config)
        except Exception as exc:
            self.terminate(exc)
            raise
        self.send_bus_response(self.bus.channel_info)
        self.running = True
        self._send_tasks: dict[int, Any] = {}
        self._send_thread = threading.Thread(
            target=self._send_to_client, name="dualcan-bus-tx", daemon=True
        )

    def _send_to_client(self) -> None:
        recv, send = self.bus.recv, self.send_msg
        try:
            while self.running:
                msg = recv(0.2)
                if msg is not None:
                    send(msg)
        except Exception:
            logger.debug("bus server: sending to a client failed", exc_info=True)
            self.running = False
            with contextlib.suppress(OSError):
                self._ws.socket.shutdown(socket.SHUT_RDWR)  # wake the receive loop
        finally:
            self.bus.shutdown()


class _QuietHandler(ClientRequestHandler):  # type: ignore[misc]
    """Request handler of :class:`EmbeddedBusServer`.

    Over the library's handler: no per-request logging; TCP_NODELAY is read back
    after ``setup()`` (the library sets it through ``disable_nagle_algorithm``);
    WebSocket upgrades from a browser page of another origin are refused (any web page
    could otherwise drive the robot through ws://127.0.0.1), and so are those without
    the server's token (any local user could: :mod:`protocol.bustoken`); the trace web page is
    served only from the library's ``web`` folder (no ``..`` traversal).
    """

    disable_nagle_algorithm = True
    server: _RelayServer

    def log_message(self, format: str, *args: Any) -> None:
        pass

    def setup(self) -> None:
        super().setup()
        self.server.note_connection(self.connection)

    def finish(self) -> None:
        try:
            super().finish()
        finally:
            self.server.forget_connection(self.connection)

    def start_websocket(self, authenticated: bool = False) -> None:
        # as the library's, with our protocol class and a client list kept exact; a
        # client that did not present the token in the upgrade must in its bus request
        self.send_response(101)
        self.send_header("Upgrade", "WebSocket")
        self.send_header("Connection", "Upgrade")
        self.send_header("Sec-WebSocket-Accept", get_accept_key(self.headers["Sec-WebSocket-Key"]))
        offered = [p.strip() for p in self.headers.get("Sec-WebSocket-Protocol", "").split(",")]
        chosen = "can.binary+json.v1" if "can.binary+json.v1" in offered else "can.json.v1"
        self.send_header("Sec-WebSocket-Protocol", chosen)
        self.end_headers()
        websocket = WebSocket(None, chosen, sock=self.request)
        try:
            token = None if authenticated else self.server.token
            protocol = _RelayProtocol(self.server.config, websocket, token)
        except Exception:
            logger.debug("bus server: rejected a client", exc_info=True)
            if not authenticated:
                self.server.refused += 1
            return
        self.server.clients.append(protocol)
        try:
            protocol.run()
        finally:
            self.server.clients.remove(protocol)

    def do_GET(self) -> None:
        if self.headers.get("Upgrade", "").lower() == "websocket":
            origin = self.headers.get("Origin")
            if origin is not None and origin not in self.server.allowed_origins():
                self.send_error(403, "cross-origin WebSocket refused")
                return
            given = request_token(self.headers, self.path)
            if given is not None and not token_matches(self.server.token, given):
                self.server.refused += 1
                self.send_error(401, "wrong bus token (X-Dualcan-Token)")
                return
            self.start_websocket(authenticated=given is not None)
        else:
            self.send_trace_webpage()

    def send_trace_webpage(self) -> None:
        raw: str = self.path  # type: ignore[has-type]
        rel = posixpath.normpath("/" + urllib.parse.unquote(urllib.parse.urlsplit(raw).path))
        target = (_WEB_ROOT / rel.lstrip("/")).resolve()
        if not target.is_relative_to(_WEB_ROOT):
            self.send_error(404)
            return
        safe = "/" + target.relative_to(_WEB_ROOT).as_posix()
        if target.is_dir():
            safe = safe.rstrip("./") + "/"
        self.path = safe
        super().send_trace_webpage()


class _RelayServer(RemoteServer):  # type: ignore[misc]
    """python-can-remote's server with our handler; binds exactly ``host``."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, host: str, port: int, handler: type, token: str, **config: Any) -> None:
        # RemoteServer.__init__ would hard-code its own handler; do its work here.
        self.config = config
        self.token = token
        self.refused = 0  #: WebSocket upgrades refused for a missing or wrong token
        self.clients: list[Any] = []
        self._conns: set[socket.socket] = set()
        self._conns_lock = threading.Lock()
        self.nodelay_all = True  #: every accepted connection had TCP_NODELAY
        self.connections_total = 0
        socketserver.TCPServer.__init__(self, (host, port), handler)

    def server_bind(self) -> None:
        # HTTPServer.server_bind does a reverse-DNS getfqdn(): slow without DNS.
        socketserver.TCPServer.server_bind(self)
        self.server_name, self.server_port = self.server_address[:2]

    def note_connection(self, conn: socket.socket) -> None:
        ok = bool(conn.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
        with self._conns_lock:
            self._conns.add(conn)
            self.connections_total += 1
            self.nodelay_all = self.nodelay_all and ok

    def forget_connection(self, conn: socket.socket) -> None:
        with self._conns_lock:
            self._conns.discard(conn)

    def allowed_origins(self) -> set[str]:
        host, port = self.server_address[:2]
        return {f"http://{h}:{port}" for h in (host, "127.0.0.1", "localhost")}

    def handle_error(self, request: Any, client_address: Any) -> None:
        # a misbehaving client must not print tracebacks on the bus' stderr
        logger.debug("client %s: error", client_address, exc_info=True)

    def drop_clients(self) -> None:
        with self._conns_lock:
            conns = list(self._conns)
        for c in conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)


class EmbeddedBusServer:
    """python-can-remote server relaying a python-can ``virtual`` bus, in a thread.

    Each connected client gets its own virtual bus on ``channel``, so frames relay among
    clients; a client does not receive its own frames. In-process code may join the same
    bus with ``can.Bus(interface="virtual", channel=channel)`` (virtual channels are
    process-global: two servers in one process need different channel names).

    Every client must present the server's token (:mod:`protocol.bustoken`): ``token``,
    else ``$DUALCAN_BUS_TOKEN``, else a random one; :meth:`start` writes it to
    ``token_file`` (default :func:`protocol.bustoken.default_token_path` of the bound
    port), mode 0600, which :meth:`stop` removes.

    ``tuned=False`` runs the library's own server class unchanged (still on ``host``),
    for latency comparisons only: it has no token (nor any other of our checks).

    >>> with EmbeddedBusServer(port=0) as srv:  # doctest: +SKIP
    ...     bus = open_bus(channel=srv.url)
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = 0,
        channel: str = DEFAULT_CHANNEL,
        *,
        tuned: bool = True,
        poll_interval: float = 0.05,
        token: str | None = None,
        token_file: str | os.PathLike[str] | None = None,
    ) -> None:
        self.token = token or server_token()
        self._token_file = token_file
        self.token_file: Path | None = None  #: where the token was written, once started
        self.host = host
        self.port = port
        self.channel = channel
        self.tuned = tuned
        self.poll_interval = poll_interval
        self._server: Any = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        if self._server is None:
            raise RuntimeError("server not started")
        host, port = self._server.server_address[:2]
        return f"ws://{host}:{port}/"

    @property
    def address(self) -> tuple[str, int]:
        """The bound ``(host, port)`` (the listening socket's ``getsockname()``)."""
        if self._server is None:
            raise RuntimeError("server not started")
        host, port = self._server.socket.getsockname()[:2]
        return host, port

    @property
    def clients(self) -> int:
        """Number of connected clients."""
        return 0 if self._server is None else len(self._server.clients)

    @property
    def nodelay_verified(self) -> bool:
        """True if every accepted connection had TCP_NODELAY (tuned server only)."""
        return bool(getattr(self._server, "nodelay_all", False))

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> str:
        """Bind, start serving in a daemon thread, return the URL ``ws://host:port/``."""
        if self._server is not None:
            return self.url
        config = {"interface": "virtual", "channel": self.channel, "ignore_config": True}
        try:
            if self.tuned:
                self._server = _RelayServer(
                    self.host, self.port, _QuietHandler, self.token, **config
                )
            else:
                self._server = RemoteServer(host=self.host, port=self.port, **config)
        except OSError as exc:
            why = exc.strerror or str(exc)
            if isinstance(exc, socket.gaierror):
                why = f"cannot resolve host ({exc})"
            raise BusOpenError(
                f"cannot listen on {self.host}:{self.port}: {why}"
                + (" (another 'dualcan bus' running?)" if "in use" in why else "")
            ) from exc
        if self.tuned:
            try:
                path = self._token_file or default_token_path(self.address[1])
                self.token_file = write_token(path, self.token)
            except (OSError, BusOpenError) as exc:
                self._server.server_close()
                self._server = None
                raise BusOpenError(f"cannot write the bus token file: {exc}") from exc
        self._thread = threading.Thread(
            target=self._server.serve_forever,
            kwargs={"poll_interval": self.poll_interval},
            name=f"dualcan-bus-{self.address[1]}",
            daemon=True,
        )
        self._thread.start()
        return self.url

    def stop(self, timeout: float = 2.0) -> None:
        """Stop serving, disconnect clients (they see the connection closed), unbind."""
        srv, self._server = self._server, None
        if srv is None:
            return
        self._remove_token_file()
        srv.shutdown()
        srv.server_close()
        if isinstance(srv, _RelayServer):
            srv.drop_clients()
            deadline = time.monotonic() + timeout
            while srv.clients and time.monotonic() < deadline:
                time.sleep(0.01)
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _remove_token_file(self) -> None:
        """Remove our token file (not one another server wrote there since)."""
        p, self.token_file = self.token_file, None
        with contextlib.suppress(OSError, ValueError):
            if p is not None and p.read_text(encoding="ascii").strip() == self.token:
                p.unlink()

    @property
    def refused(self) -> int:
        """Connections refused for a missing or wrong token."""
        return int(getattr(self._server, "refused", 0))

    def __enter__(self) -> EmbeddedBusServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
