"""Fault injection on any python-can bus: drop, delay, duplicate, reorder, corrupt, truncate.

:class:`FaultyBus` wraps an open :class:`can.BusABC` (``socketcan``, ``virtual``,
``remote``, anything) and is itself a ``BusABC``, so a node uses it exactly like the
bus it wraps. What it does to frames is a :class:`hil.faults.spec.FaultSpec`
(:func:`hil.faults.spec.parse_faults` reads the one-line grammar); each direction
goes through its own :class:`hil.faults.pipe.FaultPipe`.

How delayed frames move (the delay itself: :mod:`hil.faults.pipe`):

- ``send``: :meth:`FaultyBus.send` never sleeps. A delayed frame is copied onto a
  heap of ``(due time, frame)`` and transmitted on the inner bus when due by a small
  daemon thread (``background=True``, the default), and also by any ``send``/
  ``recv``/``flush`` call made after it is due. With ``background=False`` there is no
  thread: frames go out only from those calls, so the node's own polling sets the
  resolution. An error raised by the inner bus in the thread is re-raised by the
  next ``send``.
- ``recv``: frames read from the inner bus are held and handed out by ``recv``
  when due; ``recv(timeout)`` waits for whichever comes first, the next due frame
  or a new inner frame, within ``timeout``. A frame that was held gets its
  ``timestamp`` moved later by the time it was held, so it looks like a frame that
  arrived late (works for any timestamp base).

``shutdown()`` transmits the send-side frames still held (reorder holds end at
once; delayed frames go out at their due time, waiting at most 1 s in all), so a
node's last safe-state commands are not lost to the injector; it discards recv-side
held frames (counted as ``discarded``) and shuts the inner bus down (unless
``owns_inner=False``).

Counters (:attr:`FaultyBus.counters`, and per direction :meth:`FaultyBus.counters_for`):
``frames`` seen in a faulted direction, ``matched`` by the ID filter, ``drop``,
``dup``, ``reorder`` (swaps that happened), ``corrupt``, ``truncate``, ``delay``
(frames held for a sample > 0), ``discarded``, ``send_error``.

``fileno()`` is deliberately not forwarded: a ``can.Notifier`` then polls ``recv``
instead of waiting on the inner socket, which would not wake up for held frames.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from typing import Any, Literal

import can

from hil.faults.pipe import COUNTER_KEYS, FaultPipe, Match
from hil.faults.spec import FaultSpec, parse_faults

__all__ = ["FaultyBus", "wrap_bus"]

_SHUTDOWN_DRAIN = 1.0


class FaultyBus(can.BusABC):
    """A python-can bus that applies a :class:`FaultSpec` to the frames of ``inner``.

    :param inner: the open bus to wrap (any interface).
    :param spec: a :class:`FaultSpec`, a spec string for :func:`parse_faults`, or None.
    :param match: restrict the faults to some frames: a set of arbitration IDs or a
        predicate ``(can.Message) -> bool``. Combined (AND) with ``spec.ids``.
        Unmatched frames pass through untouched and are not delayed.
    :param background: transmit delayed send-side frames from a daemon thread
        (default). With False they go out only from ``send``/``recv``/``flush`` calls.
    :param owns_inner: shut ``inner`` down with this bus (default True).
    :param can_filters: software filters of this bus (python-can semantics); the
        inner bus keeps its own filters.
    """

    def __init__(
        self,
        inner: can.BusABC,
        spec: FaultSpec | str | None = None,
        *,
        match: Iterable[int] | Match | None = None,
        background: bool = True,
        owns_inner: bool = True,
        can_filters: can.typechecking.CanFilters | None = None,
        clock: Callable[[], float] = time.monotonic,
        **kwargs: object,
    ) -> None:
        self.inner = inner
        self.spec = spec if isinstance(spec, FaultSpec) else parse_faults(spec)
        self.owns_inner = owns_inner
        self._clock = clock
        self._background = background
        predicate = _predicate(self.spec.ids, match)
        self._lock = threading.Lock()
        self._tx_lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._send_pipe = (
            FaultPipe(self.spec, "send", predicate, copy_on_entry=True, restamp=False)
            if self.spec.applies_to("send") and not self.spec.is_clean()
            else None
        )
        self._recv_pipe = (
            FaultPipe(self.spec, "recv", predicate, copy_on_entry=False, restamp=True)
            if self.spec.applies_to("recv") and not self.spec.is_clean()
            else None
        )
        self._ready: deque[can.Message] = deque()
        self._flusher: threading.Thread | None = None
        self._stopping = False
        self._flush_error: BaseException | None = None
        self._idle = Counter(dict.fromkeys(COUNTER_KEYS, 0))
        self.channel_info = f"faulty[{self.spec}]({inner.channel_info})"
        self._can_protocol = inner.protocol
        super().__init__(
            channel=getattr(inner, "channel", None),  # type: ignore[arg-type]  # any inner bus
            can_filters=can_filters,
            **kwargs,
        )

    # -- counters

    @property
    def counters(self) -> dict[str, int]:
        """Totals over both directions, one entry per key of :data:`COUNTER_KEYS`."""
        with self._lock:
            total = Counter(dict.fromkeys(COUNTER_KEYS, 0))
            for pipe in (self._send_pipe, self._recv_pipe):
                if pipe is not None:
                    total.update(pipe.counters)
            return dict(total)

    def counters_for(self, direction: Literal["send", "recv"]) -> dict[str, int]:
        pipe = self._send_pipe if direction == "send" else self._recv_pipe
        with self._lock:
            return dict(pipe.counters if pipe is not None else self._idle)

    def pending(self) -> dict[str, int]:
        """Frames currently held, per direction."""
        with self._lock:
            return {
                "send": self._send_pipe.pending() if self._send_pipe else 0,
                "recv": (self._recv_pipe.pending() if self._recv_pipe else 0) + len(self._ready),
            }

    # -- send

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        err, self._flush_error = self._flush_error, None
        if err is not None:
            raise can.CanOperationError(f"delayed frame could not be sent: {err}") from err
        pipe = self._send_pipe
        if pipe is None:
            self.inner.send(msg, timeout)
            return
        with self._tx_lock:
            with self._lock:
                frames = pipe.feed(msg, self._clock())
                if pipe.pending() and self._background:
                    self._start_flusher()
                    self._wake.notify()
            for m in frames:
                self.inner.send(m, timeout)

    def flush(self) -> None:
        """Release every frame that is due now (both directions' queues are checked)."""
        self._flush_send()

    def _flush_send(self, *, drain: bool = False, timeout: float | None = 1.0) -> None:
        pipe = self._send_pipe
        if pipe is None:
            return
        with self._tx_lock:
            with self._lock:
                now = self._clock()
                frames = pipe.drain(now) if drain else pipe.poll(now)
            for m in frames:
                self.inner.send(m, timeout)

    def _start_flusher(self) -> None:  # under self._lock
        if self._flusher is None and not self._stopping:
            self._flusher = threading.Thread(
                target=self._flush_loop, name=f"FaultyBus-flush-{id(self):x}", daemon=True
            )
            self._flusher.start()

    def _flush_loop(self) -> None:
        pipe = self._send_pipe
        assert pipe is not None
        while True:
            with self._lock:
                while not self._stopping:
                    due = pipe.next_event()
                    wait = None if due is None else due - self._clock()
                    if wait is not None and wait <= 0:
                        break
                    self._wake.wait(wait)
                if self._stopping:
                    return
            try:
                self._flush_send()
            except Exception as exc:  # re-raised by the next send()
                with self._lock:
                    pipe.counters["send_error"] += 1
                self._flush_error = exc

    # -- recv

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        pipe = self._recv_pipe
        polled_send = not self._background and self._send_pipe is not None
        if pipe is None and not polled_send:
            return self.inner.recv(timeout), False
        deadline = None if timeout is None else self._clock() + timeout
        while True:
            if polled_send:
                self._flush_send()
            now = self._clock()
            with self._lock:
                if not self._ready and pipe is not None:
                    self._ready.extend(pipe.poll(now))
                if self._ready:
                    return self._ready.popleft(), False
                pipes = (pipe, self._send_pipe if polled_send else None)
                releases = [p.next_event() for p in pipes if p is not None]
            wait = math.inf if deadline is None else deadline - now
            for t in releases:
                if t is not None:
                    wait = min(wait, t - now)
            msg = self.inner.recv(None if wait == math.inf else max(wait, 0.0))
            if msg is not None:
                if pipe is None:
                    return msg, False
                with self._lock:
                    self._ready.extend(pipe.feed(msg, self._clock()))
                continue
            if deadline is not None and self._clock() >= deadline:
                if polled_send:
                    self._flush_send()
                with self._lock:
                    if pipe is not None:
                        self._ready.extend(pipe.poll(self._clock()))
                    if self._ready:
                        return self._ready.popleft(), False
                return None, False

    # -- delegation and lifecycle

    @property
    def state(self) -> can.BusState:
        return self.inner.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self.inner.state = new_state

    def flush_tx_buffer(self) -> None:
        """Discard send-side held frames and flush the inner bus' transmit buffer."""
        if self._send_pipe is not None:
            with self._lock:
                self._send_pipe.counters["discarded"] += len(self._send_pipe.drain(self._clock()))
        with contextlib.suppress(NotImplementedError):  # most interfaces have none
            self.inner.flush_tx_buffer()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()  # stops periodic tasks, which send through us
        with self._lock:
            self._stopping = True
            self._wake.notify_all()
        if self._flusher is not None:
            self._flusher.join(timeout=2.0)
        try:
            self._drain_send()
        finally:
            if self._recv_pipe is not None:
                with self._lock:
                    n = self._recv_pipe.pending() + len(self._ready)
                    self._recv_pipe.drain(self._clock())
                    self._ready.clear()
                    self._recv_pipe.counters["discarded"] += n
            if self.owns_inner:
                self.inner.shutdown()

    def _drain_send(self) -> None:
        pipe = self._send_pipe
        if pipe is None:
            return
        limit = self._clock() + _SHUTDOWN_DRAIN
        with contextlib.suppress(can.CanError):
            with self._tx_lock:
                with self._lock:
                    frames = pipe.release_holds(self._clock())
                for m in frames:
                    self.inner.send(m, 1.0)
            while True:
                with self._lock:
                    due = pipe.next_event()
                if due is None:
                    break
                now = self._clock()
                if now >= limit:
                    self._flush_send(drain=True)
                    break
                if due > now:
                    time.sleep(min(due, limit) - now)
                self._flush_send()


def _predicate(ids: frozenset[int] | None, match: Iterable[int] | Match | None) -> Match | None:
    tests: list[Match] = []
    if ids is not None:
        id_set: frozenset[int] = ids
        tests.append(lambda m: m.arbitration_id in id_set)
    if callable(match):
        tests.append(match)
    elif match is not None:
        extra: frozenset[int] = frozenset(match)
        tests.append(lambda m: m.arbitration_id in extra)
    if not tests:
        return None
    if len(tests) == 1:
        return tests[0]
    return lambda m: all(t(m) for t in tests)


def wrap_bus(bus: can.BusABC, spec: FaultSpec | str | None, **kwargs: Any) -> can.BusABC:
    """``bus`` itself if ``spec`` is None or clean, else ``FaultyBus(bus, spec, **kwargs)``."""
    parsed = spec if isinstance(spec, FaultSpec) else parse_faults(spec)
    if parsed.is_clean():
        return bus
    return FaultyBus(bus, parsed, **kwargs)
