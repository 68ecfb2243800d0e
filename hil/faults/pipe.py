"""The fault pipeline of one direction: what happens to each matched frame, and when.

:class:`FaultPipe` takes the frames of one direction of a bus, decides their faults
from its own seeded ``random.Random`` and hands them back when they are due; the bus
(:class:`hil.faults.faultybus.FaultyBus`) feeds it under its lock and moves the frames.

Order of the faults on one matched frame: drop, corrupt, truncate, duplicate,
reorder, delay. Each direction has its own ``random.Random`` seeded from
``(seed, direction)``, so the same seed on the same frame sequence gives the same
faults, bit for bit, whatever the other direction does.

Delay semantics. Delay is latency on a FIFO link: a matched frame is released no
earlier than ``entry + sample`` and never before a matched frame that entered
before it (head-of-line blocking), so every frame is late by *at least* its sample
and delay alone never reorders (that is ``reorder``'s job). Unmatched frames are not
queued and may overtake delayed ones.
"""

from __future__ import annotations

import copy
import heapq
import itertools
import math
import random
from collections import Counter
from collections.abc import Callable

import can

from hil.faults.spec import FaultSpec

__all__ = ["COUNTER_KEYS", "FaultPipe", "Match"]

Match = Callable[[can.Message], bool]

#: Every counter a :class:`FaultyBus` keeps (all start at 0).
COUNTER_KEYS = (
    "frames",
    "matched",
    "drop",
    "dup",
    "reorder",
    "corrupt",
    "truncate",
    "delay",
    "discarded",
    "send_error",
)


class FaultPipe:
    """The fault pipeline of one direction. Not thread-safe: the bus holds a lock."""

    def __init__(
        self,
        spec: FaultSpec,
        direction: str,
        match: Match | None,
        copy_on_entry: bool,
        restamp: bool,
    ) -> None:
        self.spec = spec
        self.rng = random.Random(f"dualcan-faults:{spec.seed}:{direction}")
        self.match = match
        self.copy_on_entry = copy_on_entry
        self.restamp = restamp
        self.counters: Counter[str] = Counter(dict.fromkeys(COUNTER_KEYS, 0))
        self._delay = None if spec.delay is None or spec.delay.is_zero() else spec.delay
        self._heap: list[tuple[float, int, float, can.Message]] = []
        self._seq = itertools.count()
        self._last_due = -math.inf
        self._held: list[can.Message] | None = None
        self._held_at = 0.0
        self._held_until = 0.0

    # -- public (called under the bus lock)

    def feed(self, msg: can.Message, now: float) -> list[can.Message]:
        """Put ``msg`` through the faults; return the frames to deliver now, in order."""
        out: list[tuple[can.Message, float]] = []
        self._release_held(now, out, expired_only=True)
        c = self.counters
        c["frames"] += 1
        if msg.is_error_frame or (self.match is not None and not self.match(msg)):
            # unmatched: after what is already due, never queued behind held frames
            return [*self._deliver(out, now), msg]
        c["matched"] += 1
        spec, rng = self.spec, self.rng
        if spec.drop and rng.random() < spec.drop:
            c["drop"] += 1
            return self._deliver(out, now)
        if self.copy_on_entry:  # the caller may reuse its Message object
            msg = copy.deepcopy(msg)
        if spec.corrupt and rng.random() < spec.corrupt and _has_payload(msg):
            msg.data = bytearray(msg.data)
            byte = rng.randrange(len(msg.data))
            msg.data[byte] ^= 1 << rng.randrange(8)
            c["corrupt"] += 1
        if spec.truncate and rng.random() < spec.truncate and _has_payload(msg):
            n = rng.randrange(len(msg.data))
            msg.data = bytearray(msg.data[:n])
            msg.dlc = n
            c["truncate"] += 1
        unit = [msg]
        if spec.dup and rng.random() < spec.dup:
            unit.append(copy.deepcopy(msg))
            c["dup"] += 1
        if self._held is not None:
            c["reorder"] += 1
            held, self._held = self._held, None
            self._emit(unit, now, now, out)
            self._emit(held, self._held_at, now, out)
        elif spec.reorder and rng.random() < spec.reorder:
            self._held, self._held_at, self._held_until = unit, now, now + spec.hold
        else:
            self._emit(unit, now, now, out)
        return self._deliver(out, now)

    def poll(self, now: float) -> list[can.Message]:
        """Frames that have become due by ``now`` (expired reorder holds included)."""
        out: list[tuple[can.Message, float]] = []
        self._release_held(now, out, expired_only=True)
        return self._deliver(out, now)

    def next_event(self) -> float | None:
        """Monotonic time of the next release, or None if nothing is held."""
        times = [self._heap[0][0]] if self._heap else []
        if self._held is not None:
            times.append(self._held_until)
        return min(times) if times else None

    def pending(self) -> int:
        return len(self._heap) + (len(self._held) if self._held else 0)

    def release_holds(self, now: float) -> list[can.Message]:
        """End any reorder hold now; return what is due (delays still apply)."""
        out: list[tuple[can.Message, float]] = []
        self._release_held(now, out, expired_only=False)
        return self._deliver(out, now)

    def drain(self, now: float) -> list[can.Message]:
        """Everything still held, in release order, ignoring due times."""
        out: list[tuple[can.Message, float]] = []
        self._release_held(now, out, expired_only=False)
        frames = [m for m, _ in out]
        while self._heap:
            _, _, entered, m = heapq.heappop(self._heap)
            frames.append(self._stamp(m, entered, now))
        return frames

    # -- internals

    def _release_held(
        self, now: float, out: list[tuple[can.Message, float]], *, expired_only: bool
    ) -> None:
        if self._held is not None and (not expired_only or now >= self._held_until):
            held, self._held = self._held, None
            self._emit(held, self._held_at, now, out)

    def _emit(
        self,
        frames: list[can.Message],
        entered: float,
        now: float,
        out: list[tuple[can.Message, float]],
    ) -> None:
        """Hand frames to the delay stage (or straight to ``out`` without delay)."""
        for m in frames:
            if self._delay is None:
                out.append((m, entered))
                continue
            sample = self._delay.sample(self.rng)
            if sample > 0:
                self.counters["delay"] += 1
            due = max(now + sample, self._last_due)
            self._last_due = due
            heapq.heappush(self._heap, (due, next(self._seq), entered, m))

    def _pop_due(self, now: float) -> list[can.Message]:
        frames = []
        while self._heap and self._heap[0][0] <= now:
            _, _, entered, m = heapq.heappop(self._heap)
            frames.append(self._stamp(m, entered, now))
        return frames

    def _deliver(self, out: list[tuple[can.Message, float]], now: float) -> list[can.Message]:
        return [self._stamp(m, entered, now) for m, entered in out] + self._pop_due(now)

    def _stamp(self, msg: can.Message, entered: float, now: float) -> can.Message:
        if self.restamp and now > entered:
            msg.timestamp += now - entered
        return msg


def _has_payload(msg: can.Message) -> bool:
    return not msg.is_remote_frame and len(msg.data) > 0
