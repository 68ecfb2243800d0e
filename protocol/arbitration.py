"""The relay with a bit rate: frames serialised on one wire, by identifier priority.

Without a bit rate the relay (:mod:`protocol.relay`) forwards a frame the moment it reads
it. :class:`ArbitratedRelay` instead puts it on a modelled CAN 2.0 wire: each frame
occupies the bus for its exact stuffed length (:func:`protocol.canwire.frame_bits`) at
the bit rate, and when the bus falls free the pending frame that wins arbitration goes
next, the lowest arbitration field (:func:`protocol.canwire.arbitration_key`: the lowest
identifier; a data frame before the remote frame of its id), as ISO 11898-1's bitwise
arbitration decides it. Each client is a node with a FIFO transmit queue (a SocketCAN
interface's default queue discipline): the oldest frame of each node competes, so one
sender's frames keep their order on the bus, as the nodes rely on (the firmware takes
a step's estimates after the heartbeats that confirmed closed loop, which the same
drive sent before them). A frame reaches its readers when its last bit (intermission
included) has ended, stamped with that instant, as a CAN controller stamps a received
frame at its end of frame.

The wire keeps its own timeline (:class:`Wire`, pure: it is given the time): frames read
in one wake-up of the relay arrived together and compete together; a frame that became
due while the relay slept is still timed where it ended, only handed on late. What the
wire carried is accounted in :class:`protocol.busload.LoadAccount`: frames and bits per
identifier, busy time, load; and how long frames waited for the bus. A sender that
queues more than :data:`QUEUE_MAX` frames the bus has not yet taken (the bus is
overloaded) loses the newest, counted as a transmit overflow, as a controller whose
transmit queue is full refuses them.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import time
from typing import Any, Final

from protocol.busload import LoadAccount
from protocol.canwire import arbitration_key
from protocol.relay import Relay
from protocol.relayrecord import FRAME_SIZE
from protocol.relaywait import wait_readable

__all__ = ["QUEUE_MAX", "ArbitratedRelay", "Durations", "Wire"]

QUEUE_MAX: Final = 256  #: frames one sender may have waiting for the bus
WAIT_BIN_S: Final = 10e-6  #: resolution of the waiting-time histogram
WAIT_BINS: Final = 1000  #: bins of the histogram (the last holds every longer wait)


class _Frame:
    """A frame waiting for, or on, the wire."""

    __slots__ = ("arrived", "bits", "end", "key", "rec", "sender", "seq", "start")

    def __init__(self, rec: bytes, sender: object, arrived: float, seq: int, bits: int) -> None:
        self.rec, self.sender, self.arrived, self.seq, self.bits = rec, sender, arrived, seq, bits
        flags = rec[1]
        self.key = (arbitration_key(int.from_bytes(rec[4:8], "little"), bool(flags & 1),
                                    bool(flags & 2)), seq)  # fmt: skip
        self.start = self.end = 0.0


class Durations:
    """A histogram of durations [s]: exact zeros apart, then bins of ``WAIT_BIN_S``."""

    def __init__(self) -> None:
        self.zeros = 0
        self.bins = [0] * WAIT_BINS  #: the last bin holds every longer one
        self.max = 0.0

    def add(self, d: float) -> None:
        if d > 0:
            self.bins[min(int(d / WAIT_BIN_S), WAIT_BINS - 1)] += 1
            self.max = max(self.max, d)
        else:
            self.zeros += 1

    def quantile(self, q: float) -> float:
        """0 if that many were zero, else the upper edge of the bin it falls in."""
        seen, total = self.zeros, self.zeros + sum(self.bins)
        if seen >= q * total:
            return 0.0
        for i, n in enumerate(self.bins):
            seen += n
            if seen >= q * total:
                return (i + 1) * WAIT_BIN_S
        return WAIT_BINS * WAIT_BIN_S  # pragma: no cover - the last bin holds the rest

    def summary(self, name: str) -> dict[str, float | int]:
        return {f"{name}_nonzero": sum(self.bins), f"{name}_p50_s": self.quantile(0.5),
                f"{name}_p99_s": self.quantile(0.99), f"{name}_max_s": self.max}  # fmt: skip


class Wire:
    """One CAN wire at ``bitrate``: :meth:`offer` frames, :meth:`due` takes those whose
    last bit has ended by a time, :meth:`next_end` says when the next one ends."""

    def __init__(self, bitrate: int) -> None:
        self.account = LoadAccount(bitrate)
        #: each sender's transmit queue (by its id()), oldest first; none empty
        self.queues: dict[int, collections.deque[_Frame]] = {}
        self.on_wire: _Frame | None = None
        self.free_at = -math.inf  #: when the last frame's intermission ended
        self.overflow = 0  #: frames refused: their sender had QUEUE_MAX waiting
        self.waits = Durations()  #: from a frame's arrival to its start of frame
        #: from a frame's end to when the relay handed it on (the model's lag, the host's)
        self.handed_late = Durations()
        self._seq = 0

    def offer(self, rec: bytes, sender: object, now: float) -> bool:
        """A frame record read at ``now``; False if its sender's queue was full."""
        queue = self.queues.setdefault(id(sender), collections.deque())
        if len(queue) >= QUEUE_MAX:
            self.overflow += 1
            return False
        n = rec[3]
        bits = self.account.bits_of(int.from_bytes(rec[4:8], "little"), rec[1], rec[2],
                                    bytes(rec[16 : 16 + n]))  # fmt: skip
        self._seq += 1
        queue.append(_Frame(rec, sender, now, self._seq, bits))
        return True

    @property
    def pending(self) -> int:
        """Frames waiting for the bus."""
        return sum(len(q) for q in self.queues.values())

    def _start_next(self) -> None:
        """The bus is free: arbitration among the oldest frame of each sender that had
        arrived by then (the earliest arrival if none had), the winner on the wire from
        that instant."""
        heads = [q[0] for q in self.queues.values()]
        t = max(self.free_at, min(f.arrived for f in heads))
        win = min((f for f in heads if f.arrived <= t), key=lambda f: f.key)
        queue = self.queues[id(win.sender)]
        queue.popleft()
        if not queue:
            del self.queues[id(win.sender)]
        win.start, win.end = t, t + self.account.seconds(win.bits)
        self.on_wire = win
        self.waits.add(t - win.arrived)

    def due(self, now: float) -> list[_Frame]:
        """The frames whose last bit ended by ``now``, in the order the wire carried
        them; the wire is kept busy with the next winner meanwhile."""
        done: list[_Frame] = []
        while True:
            if self.on_wire is None:
                if not self.queues:
                    return done
                self._start_next()
            f = self.on_wire
            assert f is not None
            if f.end > now:
                return done
            self.on_wire, self.free_at = None, f.end
            self.account.add(int.from_bytes(f.rec[4:8], "little"), f.rec[1], f.bits,
                             f.start, f.end)  # fmt: skip
            self.handed_late.add(now - f.end if math.isfinite(now) else 0.0)
            done.append(f)

    def next_end(self) -> float | None:
        """When the frame on the wire ends (None: nothing on or waiting for it)."""
        if self.on_wire is None and self.queues:
            self._start_next()
        return None if self.on_wire is None else self.on_wire.end

    def report(self) -> dict[str, Any]:
        """The account's ``bus_load`` section, with the waits and the overflow."""
        return self.account.report(
            "the relay's wire (frames serialised at the bit rate)",
            **self.waits.summary("wait"),
            **self.handed_late.summary("handed_late"),
            tx_overflow=self.overflow,
        )


class ArbitratedRelay(Relay):
    """:class:`protocol.relay.Relay` whose frames go through a :class:`Wire` at
    ``bitrate`` bit/s; ``load_path``: write the wire's report there (JSON) on stop."""

    grants_direct = False  #: every frame crosses the wire: none goes peer to peer

    def __init__(self, path: str | os.PathLike[str], bitrate: int, **kwargs: Any) -> None:
        super().__init__(path, **kwargs)
        self.wire = Wire(bitrate)
        self._now = time.monotonic()  #: when the relay woke for the frames it reads
        self._fresh = True  #: no frame read yet in this wake-up
        self._wall = time.time() - time.monotonic()  #: monotonic → Unix seconds

    def serve(self) -> None:
        """The relay's loop, its timer wake-ups (a frame's end) with 1 µs of slack, not
        Linux's default 50 µs: a frame is 47..135 µs at 1 Mbit/s."""
        _tight_timer_slack()
        super().serve()

    def _forward(self, sender: Any, rec: Any, ts: float | None = None) -> None:
        if ts is not None:  # a frame whose last bit has ended: to its readers
            super()._forward(sender, rec, ts)
            return
        if self._fresh:  # the frames of one wake-up arrived together
            self._now, self._fresh = time.monotonic(), False
        self.wire.offer(bytes(rec), sender, self._now)

    def _woken(self) -> float:
        """Hand on what the wire finished, then wait for a record or the end of the
        frame on the wire, to the microsecond (:func:`protocol.relaywait.wait_readable` on
        the epoll descriptor; the relay then polls it at once)."""
        self._fresh = True
        self._hand_on(time.monotonic())
        end = self.wire.next_end()
        if end is None:
            return self.flush_period / 2
        wait = min(self.flush_period / 2, end - time.monotonic())
        if wait > 0:
            wait_readable(self._ep.fileno(), wait)
        return 0.0

    def _hand_on(self, now: float) -> None:
        view = memoryview(self._buf)
        for f in self.wire.due(now):
            self._buf[:FRAME_SIZE] = f.rec
            self._forward(f.sender, view[:FRAME_SIZE], f.end + self._wall)

    def _drain(self) -> None:
        """On stop: what clients sent, and every frame the wire holds, to the readers
        (timed where the wire puts them), so nothing sent is lost."""
        for _ in range(1000):
            before = self.wire._seq
            for fd in list(self._clients):
                self._service(fd)
            self._hand_on(math.inf)
            if self.wire._seq == before:
                return


def _tight_timer_slack() -> None:
    """``prctl(PR_SET_TIMERSLACK, 1000)`` for this thread (Linux; elsewhere nothing)."""
    with contextlib.suppress(OSError, AttributeError, TypeError):
        import ctypes
        import ctypes.util

        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(29, 1000, 0, 0, 0)  # PR_SET_TIMERSLACK, in ns
