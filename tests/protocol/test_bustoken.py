"""Nobody else at the wheel: python-can-remote needs our token, the relay is user-only.

* the python-can-remote server (``--interface remote``) refuses a client without its
  token (HTTP 401) and serves one with it; the token file is 0600 in a 0700 directory;
  a token file others could read is refused;
* as another user (uid 65534, in a forked child that dropped root): the remote server
  refuses them (they cannot read the token file) unless given the token; the relay's
  socket (0600 in a 0700 directory) cannot even be reached. Needs root to change uid:
  skipped otherwise, naming why.
"""

from __future__ import annotations

import os
import socket
import stat
import uuid
from collections.abc import Callable
from pathlib import Path

import can
import pytest

from protocol.bus import open_bus
from protocol.bustoken import ENV_TOKEN, ENV_TOKEN_FILE, TOKEN_HEADER, read_token, write_token
from protocol.errors import BusOpenError
from protocol.relay import Relay
from protocol.remote import _TimeoutWebSocket
from protocol.remoteserver import EmbeddedBusServer

NOBODY = 65534


@pytest.fixture
def server(monkeypatch: pytest.MonkeyPatch):  # type: ignore[no-untyped-def]
    for env in (ENV_TOKEN, ENV_TOKEN_FILE):
        monkeypatch.delenv(env, raising=False)
    with EmbeddedBusServer(port=0, channel=f"tok-{uuid.uuid4()}") as srv:
        yield srv


def _handshake(url: str, headers: dict[str, str] | None) -> None:
    """A WebSocket upgrade as python-can-remote's clients make it, with these headers."""
    ws = _TimeoutWebSocket(url, ["can.binary+json.v1"], None, 5.0, headers)
    ws.socket.close()


def test_remote_refuses_a_client_without_the_token_and_serves_one_with_it(server) -> None:  # type: ignore[no-untyped-def]
    import can_remote
    from can_remote.protocol import RemoteError
    from can_remote.websocket import WebsocketClosed

    url = server.url
    # python-can-remote's own client sends no token: refused before any frame
    with pytest.raises(WebsocketClosed, match="needs its token") as refused:
        can_remote.RemoteBus(url)
    # ... and is told what this client can do: the config key (it reads no env variable)
    assert "token=" in str(refused.value) and "$DUALCAN" not in str(refused.value)
    with pytest.raises(WebsocketClosed, match="needs its token"):
        can_remote.RemoteBus(url, token="not-the-token")
    with pytest.raises(RemoteError, match="HTTP 401"):  # a wrong token in the upgrade
        _handshake(url, {TOKEN_HEADER: "not-the-token"})
    with pytest.raises(RemoteError, match="HTTP 401"):
        _handshake(url + "?token=" + server.token[:-1], None)
    with pytest.raises(BusOpenError, match="wants its token"):
        open_bus("remote", url, token="wrong")
    assert server.refused == 5 and server.clients == 0
    _handshake(url, {TOKEN_HEADER: server.token})  # the header ...
    _handshake(url + "?token=" + server.token, None)  # ... or the URL (browsers)
    lib = can_remote.RemoteBus(url, token=server.token)  # ... or the bus config (python-can)
    # our client finds this user's token file by itself, and frames flow
    a, b = open_bus("remote", url), open_bus("remote", url)
    try:
        a.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x07"))
        got = b.recv(5.0)
        assert got is not None and bytes(got.data) == b"\x07"
    finally:
        a.shutdown()
        b.shutdown()
        lib.shutdown()
    p = server.token_file
    assert p is not None and read_token(p) == server.token
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    assert stat.S_IMODE(p.parent.stat().st_mode) == 0o700
    server.stop()
    assert not p.exists()  # removed with the server


def test_a_token_file_others_can_read_is_refused(tmp_path: Path) -> None:
    p = write_token(tmp_path / "d" / "t.token", "s3cret")
    assert read_token(p) == "s3cret" and stat.S_IMODE(p.stat().st_mode) == 0o600
    p.chmod(0o644)
    with pytest.raises(BusOpenError, match="mode 0600"):
        read_token(p)


def _as_nobody(probe: Callable[[], str]) -> str:
    """Run ``probe`` in a forked child that dropped to uid/gid 65534 and no groups;
    returns what it returned (or the exception it raised, as text)."""
    if os.geteuid() != 0:
        pytest.skip("changing to another uid needs root (os.setuid); run the suite as root")
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            os.close(r)
            os.setgroups([])
            os.setgid(NOBODY)
            os.setuid(NOBODY)
            try:
                out = probe()
            except BaseException as exc:
                out = f"{type(exc).__name__}: {exc}"
            os.write(w, out.encode()[:4000])
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as fh:
        text = fh.read().decode()
    os.waitpid(pid, 0)
    return text


def test_another_user_cannot_drive_the_remote_bus_without_the_token(server) -> None:  # type: ignore[no-untyped-def]
    url, token = server.url, server.token

    def join() -> str:
        bus = open_bus("remote", url)
        bus.shutdown()
        return "joined"

    def join_with_token() -> str:
        bus = open_bus("remote", url, token=token)
        bus.send(can.Message(arbitration_id=0x002, is_extended_id=False))  # an Estop
        bus.shutdown()
        return "joined"

    got = _as_nobody(join)  # they cannot read this user's token file
    assert "needs its token" in got and "joined" not in got, got
    assert _as_nobody(join_with_token) == "joined"  # the token, and only it, lets them in


def test_another_user_cannot_reach_the_relay_socket(tmp_path: Path) -> None:
    relay = Relay(tmp_path / "private" / "bus.sock").start()
    try:
        path = relay.path
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
        tmp_path.chmod(0o755)  # the pytest folder around it must not be what stops them

        def connect() -> str:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                s.connect(str(path))
                return "connected"
            finally:
                s.close()

        def join() -> str:
            open_bus("dualcan", str(path)).shutdown()
            return "joined"

        assert "PermissionError" in _as_nobody(connect)
        assert "joined" not in _as_nobody(join)
        # even with the directory open to them, the socket's own mode 0600 refuses them
        path.parent.chmod(0o711)
        assert "PermissionError" in _as_nobody(connect)
        path.parent.chmod(0o700)
        assert connect() == "connected"  # and its owner gets in
    finally:
        relay.stop()
