"""protocol.bus: the embedded bus server, open_bus and its errors, and ``dualcan bus``."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from busclients import frame, wait_for
from can.interfaces import virtual
from support import child_env

from hil.timing import buslatency
from protocol.bus import (
    DEFAULT_URL,
    ENV_URL,
    BusOpenError,
    EmbeddedBusServer,
    RemoteBus,
    open_bus,
    resolve_bus,
)


@pytest.fixture
def two_clients(server: EmbeddedBusServer) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    a = open_bus(channel=server.url)
    b = open_bus(channel=server.url)
    try:
        yield a, b
    finally:
        a.shutdown()
        b.shutdown()


@pytest.fixture
def no_python_can_config(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG", ENV_URL):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(tmp_path / "absent.conf")])
    monkeypatch.setattr(can, "rc", {})


# ----------------------------------------------------------------- the server
def test_server_start_stop_on_free_port() -> None:
    srv = EmbeddedBusServer(port=0, channel="test-bus-startstop")
    url = srv.start()
    host, port = srv.address
    assert url == f"ws://127.0.0.1:{port}/" and port > 0 and srv.running
    with socket.create_connection((host, port), timeout=1):
        pass
    srv.stop()
    assert not srv.running
    with pytest.raises(OSError), socket.create_connection((host, port), timeout=1):
        pass
    srv.stop()  # idempotent


def test_server_binds_loopback_only(server: EmbeddedBusServer) -> None:
    assert server.address[0] == "127.0.0.1"
    assert server._server.socket.getsockname()[0] == "127.0.0.1"


def test_tcp_nodelay_on_both_ends(
    server: EmbeddedBusServer, two_clients: tuple[can.BusABC, can.BusABC]
) -> None:
    a, b = two_clients
    assert wait_for(lambda: server.clients == 2)
    a.send(frame(0x00E, bytes(8)))
    assert b.recv(2) is not None
    assert isinstance(a, RemoteBus) and a.nodelay and b.nodelay
    assert server.nodelay_verified  # server-side sockets have TCP_NODELAY (read back)


def test_ordering_preserved_for_1000_frames(two_clients: tuple[can.BusABC, can.BusABC]) -> None:
    a, b = two_clients
    for i in range(1000):
        a.send(frame(0x200 | (i % 5), i.to_bytes(4, "little")))
    got = []
    while len(got) < 1000:
        m = b.recv(3)
        assert m is not None, f"only {len(got)} frames arrived"
        got.append(int.from_bytes(m.data, "little"))
    assert got == list(range(1000))


def test_abrupt_client_loss_frees_its_virtual_bus(server: EmbeddedBusServer) -> None:
    a = open_bus(channel=server.url)
    b = open_bus(channel=server.url)
    try:
        assert wait_for(lambda: len(virtual.channels.get(server.channel, ())) == 2)
        b.socket.close()  # the process died: no close handshake
        for i in range(300):
            a.send(frame(0x10, i.to_bytes(2, "little")))
        assert wait_for(lambda: server.clients == 1)
        assert wait_for(lambda: len(virtual.channels.get(server.channel, ())) == 1)
    finally:
        a.shutdown()
        b.shutdown()


def test_misbehaving_peers_are_dropped_quietly(
    server: EmbeddedBusServer, capfd: pytest.CaptureFixture[str]
) -> None:
    host, port = server.address
    with socket.create_connection((host, port), timeout=2) as s:  # not HTTP at all
        s.sendall(b"\x00\xff garbage\r\n\r\n")
        s.recv(100)
    with socket.create_connection((host, port), timeout=2) as s:  # path traversal
        s.sendall(b"GET /../../__init__.py HTTP/1.0\r\n\r\n")
        assert s.recv(100).startswith(b"HTTP/1.1 404")
    key = "dGhlIHNhbXBsZSBub25jZQ=="
    upgrade = (
        f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
    )
    with socket.create_connection((host, port), timeout=2) as s:  # a foreign web page
        s.sendall((upgrade + "Origin: http://evil.example\r\n\r\n").encode())
        assert s.recv(100).startswith(b"HTTP/1.1 403")
    with socket.create_connection((host, port), timeout=2) as s:  # a wrong token: refused
        s.sendall((upgrade + "X-Dualcan-Token: guess\r\n\r\n").encode())
        assert s.recv(200).startswith(b"HTTP/1.1 401")
    with socket.create_connection((host, port), timeout=2) as s:  # upgrade, then nonsense
        s.sendall((upgrade + "\r\n").encode())
        assert s.recv(200).startswith(b"HTTP/1.1 101")
        s.sendall(b"\x81\x05hello")  # unmasked text frame that is not a bus request
        s.settimeout(2)
        s.recv(100)
    assert wait_for(lambda: server.clients == 0)
    a = open_bus(channel=server.url)  # the server still works
    b = open_bus(channel=server.url)
    try:
        a.send(frame(0x21, b"\x01"))
        assert b.recv(2) is not None
    finally:
        a.shutdown()
        b.shutdown()
    out, err = capfd.readouterr()
    assert "Traceback" not in err and out == ""


def test_web_page_still_served(server: EmbeddedBusServer) -> None:
    host, port = server.address
    with socket.create_connection((host, port), timeout=2) as s:
        s.sendall(b"GET / HTTP/1.0\r\n\r\n")
        assert s.recv(100).startswith(b"HTTP/1.1 200")


# ------------------------------------------------------------------ open_bus
def test_unknown_interface_is_named() -> None:
    with pytest.raises(BusOpenError, match=r"'nosuchcan'.*socketcan"):
        open_bus(interface="nosuchcan", channel="x")


def test_remote_closed_port_is_one_line_error() -> None:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # now nothing listens there
    with pytest.raises(BusOpenError, match=f"127.0.0.1:{port}.*refused") as err:
        open_bus(channel=f"ws://127.0.0.1:{port}/")
    assert "\n" not in str(err.value)


def test_remote_silent_server_times_out() -> None:
    with socket.create_server(("127.0.0.1", 0)) as ls:
        port = ls.getsockname()[1]
        t = time.monotonic()
        with pytest.raises(BusOpenError, match="timed out"):
            open_bus(channel=f"ws://127.0.0.1:{port}/", connect_timeout=0.3)
        assert time.monotonic() - t < 2


def test_missing_socketcan_device() -> None:
    with pytest.raises(BusOpenError, match="'dcan-nosuch0' does not exist"):
        open_bus(interface="socketcan", channel="dcan-nosuch0")


@pytest.mark.skipif(not Path("/sys/class/net/vcan0").exists(), reason="kernel vcan0 absent")
def test_socketcan_vcan0() -> None:
    a = open_bus(interface="socketcan", channel="vcan0")
    b = open_bus(interface="socketcan", channel="vcan0")
    try:
        a.send(frame(0x009, bytes(8)))
        got = b.recv(2)
        assert got is not None and got.arbitration_id == 0x009
    finally:
        a.shutdown()
        b.shutdown()


def test_resolution_order(
    no_python_can_config: None, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    assert resolve_bus() == ("dualcan", str(tmp_path / "dualcan/bus.sock"), "embedded default")
    assert resolve_bus(interface="remote")[1] == DEFAULT_URL
    monkeypatch.setenv(ENV_URL, str(tmp_path / "other.sock"))
    assert resolve_bus() == ("dualcan", str(tmp_path / "other.sock"), "embedded default")
    assert resolve_bus(interface="remote")[1] == DEFAULT_URL
    assert resolve_bus(channel="/run/x/bus.sock")[:2] == ("dualcan", "/run/x/bus.sock")
    monkeypatch.setenv(ENV_URL, "ws://127.0.0.1:9/")
    assert resolve_bus() == ("remote", "ws://127.0.0.1:9/", "embedded default")
    assert resolve_bus(interface="remote")[1] == "ws://127.0.0.1:9/"
    assert resolve_bus(channel="ws://127.0.0.1:7/")[:2] == ("remote", "ws://127.0.0.1:7/")
    assert resolve_bus(channel="vcan0")[:2] == ("socketcan", "vcan0")
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "fromenv")
    assert resolve_bus() == ("virtual", "fromenv", "python-can config")
    assert resolve_bus(channel="other")[:2] == ("virtual", "other")
    assert resolve_bus(interface="remote")[1] == "ws://127.0.0.1:9/"
    conf = tmp_path / "can.conf"
    conf.write_text("[default]\ninterface = socketcan\nchannel = can7\n")
    assert resolve_bus(config_file=conf) == ("socketcan", "can7", "python-can config")
    assert resolve_bus("virtual", "x", conf) == ("virtual", "x", "arguments")
    with pytest.raises(BusOpenError, match="not found"):
        resolve_bus(config_file=tmp_path / "nope.conf")
    monkeypatch.setenv("CAN_INTERFACE", "bogus")
    with pytest.raises(BusOpenError, match="'bogus'"):
        open_bus()


def test_open_bus_uses_python_can_config(
    no_python_can_config: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "test-bus-env")
    a, b = open_bus(), open_bus()
    try:
        assert "test-bus-env" in a.channel_info
        a.send(frame(5))
        assert b.recv(1) is not None
    finally:
        a.shutdown()
        b.shutdown()


def test_default_url_reaches_env_server(
    no_python_can_config: None, monkeypatch: pytest.MonkeyPatch, server: EmbeddedBusServer
) -> None:
    monkeypatch.setenv(ENV_URL, server.url)
    bus = open_bus()
    try:
        assert isinstance(bus, RemoteBus) and server.url in bus.channel_info
    finally:
        bus.shutdown()


def test_latency_ping_pong_in_process(server: EmbeddedBusServer) -> None:
    import threading

    a, b = open_bus(channel=server.url), open_bus(channel=server.url)
    stop = threading.Event()
    t = threading.Thread(target=buslatency.echo_loop, args=(b, stop))
    t.start()
    try:
        samples, lost, _ = buslatency.ping_loop(a, 0.3, burst=2, warmup=5)
    finally:
        stop.set()
        t.join()
        a.shutdown()
        b.shutdown()
    st = buslatency.LatencyStats.from_samples("t", samples, lost)
    assert lost == 0 and st.n > 10 and 0 < st.median_us <= st.p99_us <= st.max_us


# ------------------------------------------------------------------ dualcan bus
def test_dualcan_bus_subprocess_status_and_sigterm(tmp_path: Path) -> None:
    status = tmp_path / "run" / "bus.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "bus", "--port", "0", "--status-file", str(status)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=child_env(),
        cwd=tmp_path,
    )
    try:
        assert proc.stdout is not None
        url = proc.stdout.readline().strip()
        assert url.startswith("ws://127.0.0.1:") and url.endswith("/"), url
        doc = json.loads(status.read_text())
        assert doc["node"] == "bus" and doc["state"] == "running" and doc["url"] == url
        assert abs(doc["time"] - time.time()) < 5
        bus = open_bus(channel=url)
        try:
            assert wait_for(lambda: json.loads(status.read_text())["clients"] == 1, 3)
            t0 = json.loads(status.read_text())["time"]
            assert wait_for(lambda: json.loads(status.read_text())["time"] > t0, 1.5)
        finally:
            bus.shutdown()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert json.loads(status.read_text())["state"] == "stopped"
        assert "Traceback" not in proc.stderr.read()  # type: ignore[union-attr]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_dualcan_bus_measure(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "hil", "bus", "--port", "0", "--measure", "0.5", "--burst", "2"],
        capture_output=True, text=True, env=child_env(), cwd=tmp_path, timeout=60, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].startswith("ws://127.0.0.1:")
    assert "median" in lines[1] and "p99" in lines[1] and "lost=0" in lines[1]


def test_dualcan_bus_port_in_use_is_user_error(server: EmbeddedBusServer, tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "hil", "bus", "--port", str(server.address[1])],
        capture_output=True, text=True, env=child_env(), cwd=tmp_path, timeout=30, check=False,
    )  # fmt: skip
    assert out.returncode == 2
    assert "already in use" in out.stderr and "Traceback" not in out.stderr
