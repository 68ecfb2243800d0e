"""What every bus server does for its clients, each test run on both: python-can-remote's
embedded server (protocol.bus) and the relay (protocol.relay)."""

from __future__ import annotations

import time

import can
import pytest
from busclients import Served, frame, wait_for


def test_frames_reach_every_other_client_not_the_sender(served: Served) -> None:
    a, b = served.open(), served.open()
    try:
        assert wait_for(lambda: served.clients() == 2)
        a.send(frame(0x00E, b"\x00\x00\x00?\x00\x00\x00\x00"))
        got = b.recv(2)
        assert got is not None and got.arbitration_id == 0x00E and bytes(got.data)[3:4] == b"?"
        assert not got.is_extended_id
        b.send(frame(0x009, bytes(range(8))))
        got = a.recv(2)
        assert got is not None and got.arbitration_id == 0x009
        assert bytes(got.data) == bytes(range(8))
        assert a.recv(0.2) is None and b.recv(0.2) is None  # nobody receives its own frames
    finally:
        a.shutdown()
        b.shutdown()


def test_a_stopped_server_is_a_can_error_for_its_clients(served: Served) -> None:
    bus = served.open()
    try:
        assert wait_for(lambda: served.clients() == 1)
        served.stop()
        with pytest.raises(can.CanOperationError, match=served.closed_message):
            bus.recv(5)
        with pytest.raises(can.CanOperationError):
            bus.send(frame(1))
    finally:
        t = time.monotonic()
        bus.shutdown()
        assert time.monotonic() - t < 2


def test_a_client_that_leaves_is_dropped_and_the_others_still_served(served: Served) -> None:
    buses = [served.open() for _ in range(5)]
    try:
        assert wait_for(lambda: served.clients() == 5)
        for bus in buses[:3]:
            bus.shutdown()
        assert wait_for(lambda: served.clients() == 2)
        buses[3].send(frame(0x001))
        assert buses[4].recv(5) is not None
    finally:
        for bus in buses[3:]:
            bus.shutdown()
