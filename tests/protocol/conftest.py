"""The two bus servers the tests run clients on: python-can-remote's embedded server
(``server``) and the relay (``relay``); ``served`` is each in turn, for what both do
alike."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from itertools import count
from pathlib import Path

import can
import pytest
from busclients import Served

from protocol.bus import EmbeddedBusServer, open_bus
from protocol.relay import Relay

_counter = count()


@pytest.fixture
def server() -> Iterator[EmbeddedBusServer]:
    srv = EmbeddedBusServer(port=0, channel=f"test-bus-{os.getpid()}-{next(_counter)}")
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture
def sockdir() -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="dc-"))  # short: a Unix socket path has ≤ 107 bytes
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def relay(sockdir: Path) -> Iterator[Relay]:
    r = Relay(sockdir / "bus.sock", log_path=sockdir / "can.log").start()
    try:
        yield r
    finally:
        r.stop()


@pytest.fixture(params=["remote", "relay"])
def served(request: pytest.FixtureRequest) -> Served:
    if request.param == "remote":
        srv: EmbeddedBusServer = request.getfixturevalue("server")
        return Served(lambda: open_bus(channel=srv.url), srv.stop, lambda: srv.clients, None)
    r: Relay = request.getfixturevalue("relay")
    return Served(
        lambda: can.Bus(interface="dualcan", channel=str(r.path)),
        r.stop,
        lambda: r.clients,
        "closed the connection",
    )
