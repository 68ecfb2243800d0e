"""hil.faults.faultybus and hil.faults.pipe: the fault-injecting bus wrapper and what
it does to frames.

Every test runs over python-can's in-process ``virtual`` interface: two Bus objects
on a channel name unique to the test. Timing assertions are lower bounds only.
"""

from __future__ import annotations

import itertools
import math
import struct
import threading
import time
import uuid
from collections.abc import Iterator

import can
import pytest

from hil.faults.faultybus import FaultyBus, wrap_bus
from hil.faults.pipe import COUNTER_KEYS
from hil.faults.spec import axis_ids, parse_faults

IDS = (0x009, 0x029, 0x00E, 0x02E, 0x001, 0x021)


@pytest.fixture
def pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """Two virtual buses on a fresh channel: (a, b)."""
    channel = f"faults-{uuid.uuid4().hex}"
    a = can.Bus(interface="virtual", channel=channel)
    b = can.Bus(interface="virtual", channel=channel)
    yield a, b
    for bus in (a, b):
        bus.shutdown()


def frame(i: int, arbitration_id: int | None = None) -> can.Message:
    """A distinct standard frame per index: 8 bytes, the index in the first four."""
    return can.Message(
        arbitration_id=IDS[i % len(IDS)] if arbitration_id is None else arbitration_id,
        is_extended_id=False,
        data=struct.pack("<If", i, i * 0.5),
    )


def key(msg: can.Message) -> tuple[int, int, bytes]:
    return (msg.arbitration_id, msg.dlc, bytes(msg.data))


def index(msg: can.Message) -> int:
    return struct.unpack_from("<I", msg.data)[0]


def drain(bus: can.BusABC, idle: float = 0.2) -> list[can.Message]:
    """Everything ``bus`` receives until it has been quiet for ``idle`` seconds."""
    out = []
    while (msg := bus.recv(idle)) is not None:
        out.append(msg)
    return out


def run_through(
    pair: tuple[can.BusABC, can.BusABC], spec: str, n: int, direction: str, **kw: object
) -> tuple[list[can.Message], dict[str, int]]:
    """Send n frames a -> b with the faults on a's send side or b's recv side."""
    a, b = pair
    if direction == "send":
        fb = FaultyBus(a, f"{spec},dir=send", owns_inner=False, **kw)
        for i in range(n):
            fb.send(frame(i))
        fb.shutdown()  # releases what is still held
        got = drain(b)
    else:
        fb = FaultyBus(b, f"{spec},dir=recv", owns_inner=False, **kw)
        for i in range(n):
            a.send(frame(i))
        got = drain(fb)
        fb.shutdown()
    return got, fb.counters


# --------------------------------------------------------------------------- clean


@pytest.mark.parametrize("direction", ["send", "recv"])
@pytest.mark.parametrize("spec", ["seed=3", "drop=0,dup=0,delay=0", "ids=0x009"])
def test_clean_spec_passes_every_frame_unchanged_in_order(pair, spec, direction):
    assert parse_faults(spec).is_clean()
    got, counters = run_through(pair, spec, 600, direction)
    assert [key(m) for m in got] == [key(frame(i)) for i in range(600)]
    assert set(counters) == set(COUNTER_KEYS)
    assert all(v == 0 for v in counters.values())


def test_wrap_bus_returns_the_bus_itself_for_a_clean_spec(pair):
    a, _ = pair
    assert wrap_bus(a, None) is a
    assert wrap_bus(a, "none") is a
    assert wrap_bus(a, "seed=9,dir=recv") is a
    wrapped = wrap_bus(a, "drop=0.5", owns_inner=False)
    assert isinstance(wrapped, FaultyBus)
    wrapped.shutdown()


# --------------------------------------------------------------------------- drop


@pytest.mark.parametrize("direction", ["send", "recv"])
def test_drop_rate_is_binomial(pair, direction):
    n, p = 10_000, 0.05
    got, counters = run_through(pair, f"drop={p},seed=11", n, direction)
    dropped = n - len(got)
    sigma = math.sqrt(n * p * (1 - p))
    assert abs(dropped - n * p) <= 5 * sigma, (dropped, n * p, sigma)
    assert counters["drop"] == dropped
    assert counters["frames"] == counters["matched"] == n
    # survivors arrive unchanged and in order
    indices = [index(m) for m in got]
    assert indices == sorted(indices)
    assert all(key(m) == key(frame(index(m))) for m in got)


def test_drop_one_drops_everything_matched_and_nothing_else(pair):
    wanted = axis_ids(0x09)
    assert wanted == {0x009, 0x029}
    got, counters = run_through(pair, "drop=1,ids=0x009+0x029", 120, "recv")
    assert got and all(m.arbitration_id not in wanted for m in got)
    assert len(got) == 120 - counters["drop"]
    assert counters["matched"] == counters["drop"] == 40


def test_match_predicate_and_id_set(pair):
    got, counters = run_through(pair, "drop=1", 60, "send", match={0x00E, 0x02E})
    assert {m.arbitration_id for m in got} == {0x009, 0x029, 0x001, 0x021}
    got2, _ = run_through(pair, "drop=1", 60, "send", match=lambda m: index(m) % 2 == 0)
    assert [index(m) for m in got2] == list(range(1, 60, 2))
    assert counters["matched"] == 20


# --------------------------------------------------------------------------- determinism

MIXED = "drop=0.05,dup=0.05,reorder=0.05,corrupt=0.05,truncate=0.05,hold=10s"


@pytest.mark.parametrize("direction", ["send", "recv"])
def test_same_seed_same_output_different_seed_different(pair, direction):
    # hold=10s: a reordered frame always waits for its partner, however slow the machine
    first, c1 = run_through(pair, f"{MIXED},seed=7", 2000, direction)
    second, c2 = run_through(pair, f"{MIXED},seed=7", 2000, direction)
    other, _ = run_through(pair, f"{MIXED},seed=8", 2000, direction)
    assert [key(m) for m in first] == [key(m) for m in second]
    assert c1 == c2
    assert [key(m) for m in first] != [key(m) for m in other]
    for kind in ("drop", "dup", "reorder", "corrupt", "truncate"):
        assert c1[kind] > 0, kind


def test_directions_have_independent_streams(pair):
    """The recv side's faults do not depend on how much was sent, and vice versa."""
    a, b = pair
    fb = FaultyBus(b, "drop=0.3,seed=5", owns_inner=False, background=False)
    for i in range(50):  # traffic on the send side first: must not shift recv decisions
        fb.send(frame(i))
    drain(a)
    for i in range(300):
        a.send(frame(i))
    got_with = [key(m) for m in drain(fb)]
    fb.shutdown()
    fb2 = FaultyBus(b, "drop=0.3,seed=5", owns_inner=False)
    for i in range(300):
        a.send(frame(i))
    assert [key(m) for m in drain(fb2)] == got_with
    fb2.shutdown()


# --------------------------------------------------------------------------- dup, reorder


@pytest.mark.parametrize("direction", ["send", "recv"])
def test_duplicates_are_back_to_back_and_counted(pair, direction):
    got, counters = run_through(pair, "dup=0.2,seed=3", 1000, direction)
    assert len(got) == 1000 + counters["dup"]
    assert 100 < counters["dup"] < 300
    indices = [index(m) for m in got]
    assert sorted(set(indices)) == list(range(1000))
    doubles = sum(1 for x, y in itertools.pairwise(indices) if x == y)
    assert doubles == counters["dup"]


@pytest.mark.parametrize("direction", ["send", "recv"])
def test_reorder_swaps_with_the_next_frame(pair, direction):
    got, counters = run_through(pair, "reorder=1,hold=10s", 100, direction)
    assert [index(m) for m in got] == [i ^ 1 for i in range(100)]  # 1,0,3,2,...
    assert counters["reorder"] == 50


@pytest.mark.parametrize("direction", ["send", "recv"])
def test_reorder_partial_is_a_permutation_of_adjacent_swaps(pair, direction):
    got, counters = run_through(pair, "reorder=0.1,seed=4,hold=10s", 1000, direction)
    indices = [index(m) for m in got]
    assert sorted(indices) == list(range(1000))
    inversions = sum(1 for x, y in itertools.pairwise(indices) if x > y)
    assert inversions == counters["reorder"] > 0
    assert all(abs(pos - i) <= 1 for pos, i in enumerate(indices))


def test_reordered_frame_is_released_after_hold_when_no_frame_follows(pair):
    a, b = pair
    fb = FaultyBus(b, "reorder=1,hold=5ms,dir=recv", owns_inner=False)
    a.send(frame(0))
    t0 = time.monotonic()
    msg = fb.recv(2.0)
    assert msg is not None and index(msg) == 0
    assert time.monotonic() - t0 >= 0.005 - 1e-3  # the hold counted from the wrapper's read
    assert fb.counters["reorder"] == 0  # no swap happened
    fb.shutdown()
    # send side: the background thread releases it
    fs = FaultyBus(a, "reorder=1,hold=5ms,dir=send", owns_inner=False)
    fs.send(frame(1))
    msg = b.recv(2.0)
    assert msg is not None and index(msg) == 1
    fs.shutdown()


# --------------------------------------------------------------------------- corrupt, truncate


def _bit_difference(x: bytes, y: bytes) -> int:
    return sum(bin(p ^ q).count("1") for p, q in zip(x, y, strict=True))


@pytest.mark.parametrize("direction", ["send", "recv"])
def test_corrupt_flips_exactly_one_payload_bit(pair, direction):
    got, counters = run_through(pair, "corrupt=1,seed=2", 300, direction)
    assert len(got) == 300 == counters["corrupt"]
    for i, m in enumerate(got):
        original = frame(i)
        assert (m.arbitration_id, m.dlc) == (original.arbitration_id, original.dlc)
        assert _bit_difference(bytes(m.data), bytes(original.data)) == 1


@pytest.mark.parametrize("direction", ["send", "recv"])
def test_truncate_cuts_dlc_and_payload(pair, direction):
    got, counters = run_through(pair, "truncate=0.5,seed=2", 400, direction)
    assert len(got) == 400
    cut = [m for m in got if m.dlc < 8]
    assert len(cut) == counters["truncate"] and 120 < len(cut) < 280
    for m in cut:
        assert len(m.data) == m.dlc
    # the untruncated ones are intact, and every cut one is a prefix of some original
    originals = {bytes(frame(i).data) for i in range(400)}
    assert all(bytes(m.data) in originals for m in got if m.dlc == 8)
    assert all(any(o.startswith(bytes(m.data)) for o in originals) for m in cut)


def test_frames_without_payload_are_never_corrupted_or_truncated(pair):
    a, b = pair
    fb = FaultyBus(a, "corrupt=1,truncate=1", owns_inner=False)
    for _ in range(20):
        fb.send(can.Message(arbitration_id=0x002, is_extended_id=False, data=b""))
    got = drain(b)
    assert len(got) == 20 and all(m.dlc == 0 for m in got)
    assert fb.counters["corrupt"] == fb.counters["truncate"] == 0
    fb.shutdown()


def test_send_side_faults_never_touch_the_callers_message(pair):
    a, b = pair
    fb = FaultyBus(a, "corrupt=1,truncate=1,delay=1ms", owns_inner=False)
    msgs = [frame(i) for i in range(50)]
    before = [key(m) for m in msgs]
    for m in msgs:
        fb.send(m)
    fb.shutdown()
    assert [key(m) for m in msgs] == before
    assert len(drain(b)) == 50


# --------------------------------------------------------------------------- delay


def test_send_delay_adds_at_least_the_delay_and_does_not_block(pair):
    a, b = pair
    fb = FaultyBus(a, "delay=2s,dir=send", owns_inner=False)
    fb.send(frame(0))
    # had send() waited for the delay, the frame would be on the bus already
    assert fb.pending()["send"] == 1
    assert b.recv(0) is None
    fb.flush_tx_buffer()  # discard it, counted
    assert fb.counters["discarded"] == 1
    fb.shutdown()

    fb = FaultyBus(a, "delay=5ms,dir=send", owns_inner=False)
    for i in range(20):
        t0 = time.monotonic()
        fb.send(frame(i))
        msg = b.recv(5.0)
        assert msg is not None and index(msg) == i
        assert time.monotonic() - t0 >= 0.005
    assert fb.counters["delay"] == 20
    fb.shutdown()


@pytest.mark.parametrize("delay", ["5ms", "uniform:2:6ms", "exp:3ms"])
def test_recv_delay_moves_timestamps_later_by_at_least_the_sample(delay):
    channel = f"faults-{uuid.uuid4().hex}"
    a = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    b = can.Bus(interface="virtual", channel=channel)
    fb = FaultyBus(b, f"delay={delay},seed=1,dir=recv")
    lower = {"5ms": 0.005, "uniform:2:6ms": 0.002, "exp:3ms": 0.0}[delay]
    sent = {}
    for i in range(30):
        m = frame(i)
        m.timestamp = 1000.0 + i
        sent[i] = m.timestamp
        t0 = time.monotonic()
        a.send(m)
        got = fb.recv(5.0)
        assert got is not None and index(got) == i
        assert time.monotonic() - t0 >= lower
        assert got.timestamp - sent[i] >= lower - 1e-9
    fb.shutdown()
    a.shutdown()


def test_delay_keeps_fifo_order(pair):
    got, counters = run_through(pair, "delay=exp:1ms,seed=5", 300, "send")
    assert [index(m) for m in got] == list(range(300))
    assert counters["delay"] == 300


def test_without_background_thread_frames_go_out_only_from_calls(pair):
    a, b = pair
    fb = FaultyBus(a, "delay=1ms,dir=send", owns_inner=False, background=False)
    fb.send(frame(0))
    time.sleep(0.02)
    assert b.recv(0) is None  # nobody flushed it
    fb.flush()
    msg = b.recv(1.0)
    assert msg is not None and index(msg) == 0
    fb.send(frame(1))
    assert fb.recv(0.05) is None  # a recv() on the faulty bus flushes the send side too
    msg = b.recv(1.0)
    assert msg is not None and index(msg) == 1
    fb.shutdown()


def test_shutdown_sends_what_is_still_delayed(pair):
    a, b = pair
    fb = FaultyBus(a, "delay=30ms,dir=send", owns_inner=False)
    t0 = time.monotonic()
    for i in range(5):
        fb.send(frame(i))
    fb.shutdown()
    assert time.monotonic() - t0 >= 0.03
    assert [index(m) for m in drain(b)] == list(range(5))


def test_shutdown_discards_recv_side_held_frames(pair):
    a, b = pair
    fb = FaultyBus(b, "delay=10s,dir=recv", owns_inner=False)
    for i in range(3):
        a.send(frame(i))
    assert fb.recv(0.05) is None
    assert fb.pending()["recv"] == 3
    fb.shutdown()
    assert fb.counters["discarded"] == 3


# --------------------------------------------------------------------------- any interface


class ListBus(can.BusABC):
    """A minimal third-party interface: frames sent come back on recv."""

    def __init__(self, fail_after: int | None = None) -> None:
        self.queue: list[can.Message] = []
        self.sent = 0
        self.fail_after = fail_after
        self.channel_info = "list"
        super().__init__(channel="list")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail_after is not None and self.sent >= self.fail_after:
            raise can.CanOperationError("transmit buffer full")
        self.sent += 1
        self.queue.append(msg)

    def _recv_internal(self, timeout):
        if self.queue:
            return self.queue.pop(0), False
        if timeout:
            time.sleep(min(timeout, 0.01))
        return None, False


def test_works_over_any_bus_implementation():
    inner = ListBus()
    fb = FaultyBus(inner, "dup=1,dir=send")
    fb.send(frame(0))
    assert [index(m) for m in drain(fb, idle=0.02)] == [0, 0]
    assert "faulty[dup=1,dir=send]" in fb.channel_info
    fb.shutdown()
    assert inner._is_shutdown  # owns_inner=True by default


def test_background_send_error_is_raised_by_the_next_send():
    inner = ListBus(fail_after=0)
    fb = FaultyBus(inner, "delay=1ms,dir=send")
    fb.send(frame(0))
    deadline = time.monotonic() + 5
    while fb.counters["send_error"] == 0 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert fb.counters["send_error"] == 1
    with pytest.raises(can.CanOperationError, match="transmit buffer full"):
        fb.send(frame(1))
    fb.shutdown()


def test_notifier_and_filters_work_through_the_wrapper(pair):
    a, b = pair
    fb = FaultyBus(b, "delay=1ms,dir=recv", owns_inner=False)
    fb.set_filters([{"can_id": 0x009, "can_mask": 0x7FF, "extended": False}])
    reader = can.BufferedReader()
    notifier = can.Notifier(fb, [reader], timeout=0.01)
    for i in range(12):
        a.send(frame(i))
    got = []
    deadline = time.monotonic() + 5
    while len(got) < 2 and time.monotonic() < deadline:
        if (m := reader.get_message(0.05)) is not None:
            got.append(m)
    notifier.stop()
    fb.shutdown()
    assert [index(m) for m in got] == [0, 6]


def test_concurrent_senders_lose_nothing(pair):
    a, b = pair
    fb = FaultyBus(a, "delay=uniform:0:1ms,dir=send", owns_inner=False)

    def worker(base: int) -> None:
        for i in range(200):
            fb.send(frame(base + i))

    threads = [threading.Thread(target=worker, args=(k * 1000,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    fb.shutdown()
    got = [index(m) for m in drain(b)]
    assert sorted(got) == sorted(k * 1000 + i for k in range(4) for i in range(200))
    for k in range(4):  # each sender's frames stay in its order (FIFO delay)
        mine = [g for g in got if g // 1000 == k]
        assert mine == sorted(mine)
