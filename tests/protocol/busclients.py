"""Helpers of the bus tests (the remote server and the relay): waiting, frames, and a
server as its clients see it (``served``, tests/protocol/conftest.py)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import can


def wait_for(pred: Callable[[], object], timeout: float = 10.0) -> bool:
    """Poll ``pred`` every 10 ms until it holds or ``timeout`` seconds have passed."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())


def frame(arb_id: int, data: bytes = b"") -> can.Message:
    """A classic standard-id data frame."""
    return can.Message(arbitration_id=arb_id, data=data, is_extended_id=False)


@dataclass
class Served:
    """A running bus server, as its clients see it."""

    #: a new client on it (python-can bus)
    open: Callable[[], can.BusABC]
    #: the server stops
    stop: Callable[[], None]
    #: how many clients it serves now
    clients: Callable[[], int]
    #: what a client's error says once the server has stopped (None: not checked)
    closed_message: str | None
