"""The launcher follows its progress frames by reading them on a timer when the relay
writes can.log: every frame reaches the progress listener, in order, up to the last one
sent before the stop; a failing bus is kept as the listener's error, once."""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from hil.launcher.bus import POLL_PERIOD, PROGRESS_IDS, RunBus
from hil.launcher.supervise import Progress
from protocol import codec, framekinds, frametable
from protocol.bus import RELAY, open_bus
from protocol.relay import Relay


@pytest.fixture
def relay() -> Iterator[Relay]:
    d = Path(tempfile.mkdtemp(prefix="dc-"))  # short: a Unix socket path has ≤ 107 bytes
    r = Relay(d / "bus.sock").start()
    try:
        yield r
    finally:
        r.stop()
        shutil.rmtree(d, ignore_errors=True)


def _heartbeat(state: int) -> can.Message:
    data = codec.encode_heartbeat(bytearray(8), 0, state)
    return can.Message(arbitration_id=frametable.ID_HEARTBEAT_RIGHT, data=data,
                       is_extended_id=False)  # fmt: skip


def _follow(relay: Relay) -> tuple[RunBus, Progress]:
    filters = framekinds.acceptance_filters(list(PROGRESS_IDS))
    run_bus = RunBus(RELAY, str(relay.path), open_bus(RELAY, str(relay.path), can_filters=filters))
    progress = Progress()
    run_bus.follow(progress)  # no writer: the relay writes can.log
    assert run_bus.poller is not None and run_bus.notifier is None
    return run_bus, progress


def test_every_progress_frame_reaches_the_listener_up_to_the_stop(relay: Relay) -> None:
    run_bus, progress = _follow(relay)
    node = open_bus(RELAY, str(relay.path))
    try:
        for _ in range(200):
            node.send(_heartbeat(frametable.CLOSED_LOOP_CONTROL))
        node.send(_heartbeat(frametable.IDLE))  # the last one, right before the stop
        deadline = time.monotonic() + 5.0
        while progress.frames < 201 and time.monotonic() < deadline:
            time.sleep(POLL_PERIOD)
    finally:
        run_bus.stop_following()
        node.shutdown()
    assert progress.frames == 201
    assert progress.axis_state[0] == frametable.IDLE  # in order: the last frame last
    assert run_bus.poller is not None and not run_bus.poller.is_alive()


def test_a_frame_sent_before_the_stop_is_read_before_it_returns(relay: Relay) -> None:
    run_bus, progress = _follow(relay)
    node = open_bus(RELAY, str(relay.path))
    try:
        time.sleep(2 * POLL_PERIOD)
        node.send(_heartbeat(frametable.IDLE))
        time.sleep(0.05)  # in the relay's hands, and in the launcher's socket
    finally:
        run_bus.stop_following()  # at once: the follower reads once more after the stop
        node.shutdown()
    assert progress.frames == 1 and progress.axis_state[0] == frametable.IDLE


def test_a_failing_bus_is_kept_as_the_listeners_error(relay: Relay) -> None:
    run_bus, progress = _follow(relay)
    run_bus.log_bus.shutdown()  # every read now raises
    time.sleep(4 * POLL_PERIOD)
    run_bus.stop_following()
    assert progress.error is not None and "closed bus" in progress.error
