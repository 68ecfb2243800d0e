"""Fault injection on any python-can bus: drop, delay, duplicate, reorder, corrupt, truncate.

:class:`FaultyBus` wraps an open :class:`can.BusABC` (``socketcan``, ``virtual``,
``remote``, anything) and is itself a ``BusABC``, so a node uses it exactly like the
bus it wraps. Faults are described by a :class:`FaultSpec`, usually parsed from the
one-line grammar of :func:`parse_faults`::

    drop=0.05,delay=2ms,dup=0.01,reorder=0.01,corrupt=0.001,truncate=0.001,seed=7,dir=recv

Grammar (comma-separated ``key=value`` tokens, any order, each key at most once;
``""``, ``none``, ``off`` mean no faults):

==========  ====================================================  =========
key         value                                                 default
==========  ====================================================  =========
drop        probability in [0, 1]: the frame is lost              0
dup         probability: the frame is delivered twice, back to    0
            back (``duplicate`` is an alias)
reorder     probability: the frame is held and delivered right    0
            after the next matched frame (a swap); if none comes
            within ``hold`` it is delivered then, in order
corrupt     probability: one random payload bit is flipped        0
            (frames without payload are never corrupted)
truncate    probability: the DLC is cut to a random shorter       0
            length 0..DLC-1 and the payload with it
delay       a latency distribution applied to every matched       none
            frame: ``2ms`` or ``fixed:2ms``, ``uniform:LO:HI``
            (``uniform:0:4ms``), ``exp:MEAN`` (exponential)
hold        duration: longest a reordered frame waits for the     20ms
            frame it swaps with
seed        integer: seeds the fault decisions                    0
dir         ``send``, ``recv`` or ``both``: which direction of    both
            this bus is faulted (``direction`` is an alias)
ids         arbitration IDs the faults apply to, ``+``-separated  all
            (``ids=0x009+0x029``: encoder estimates of nodes
            0 and 1); other frames pass untouched
==========  ====================================================  =========

Durations take a unit: ``s``, ``ms``, ``us`` (``µs``), e.g. ``2ms``, ``0.5s``,
``250us``. A bare number is accepted only for 0, or inside ``uniform:`` where it
takes the unit of the upper bound (``uniform:1:4ms`` is 1 ms to 4 ms).

Order of the faults on one matched frame: drop, corrupt, truncate, duplicate,
reorder, delay. Each direction has its own ``random.Random`` seeded from
``(seed, direction)``, so the same seed on the same frame sequence gives the same
faults, bit for bit, whatever the other direction does.

Delay semantics. Delay is latency on a FIFO link: a matched frame is released no
earlier than ``entry + sample`` and never before a matched frame that entered
before it (head-of-line blocking), so every frame is late by *at least* its sample
and delay alone never reorders (that is ``reorder``'s job). Unmatched frames are not
queued and may overtake delayed ones.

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
import copy
import heapq
import itertools
import math
import random
import re
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

import can

from protocol.configtools import ConfigError

__all__ = [
    "COUNTER_KEYS",
    "Delay",
    "FaultSpec",
    "FaultSpecError",
    "FaultyBus",
    "axis_ids",
    "parse_faults",
    "wrap_bus",
]

Direction = Literal["send", "recv", "both"]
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

_PROBABILITY_KEYS = ("drop", "dup", "reorder", "corrupt", "truncate")
_KEYS = (*_PROBABILITY_KEYS, "delay", "hold", "seed", "dir", "ids")
_ALIASES = {"duplicate": "dup", "direction": "dir"}
_DEFAULT_HOLD = 0.020
_SHUTDOWN_DRAIN = 1.0


class FaultSpecError(ConfigError):
    """A fault spec is malformed. The message is one line naming the token."""


# --------------------------------------------------------------------------- durations

_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6}
_DURATION = re.compile(r"^([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(s|ms|us|µs)?$")


def _parse_duration(text: str, default_unit: str | None = None) -> float:
    """Seconds from ``2ms`` / ``0.5s`` / ``250us``. Raises ``ValueError``."""
    m = _DURATION.match(text.strip())
    if m is None:
        raise ValueError(text)
    value = float(m.group(1))
    unit = m.group(2) or default_unit
    if unit is None:
        if value != 0.0:
            raise ValueError(text)
        unit = "s"
    seconds = value * _UNITS[unit] if unit != "s" else value
    if not math.isfinite(seconds):
        raise ValueError(text)
    return seconds


def _num(v: float) -> str:
    s = repr(float(v))
    return s[:-2] if s.endswith(".0") else s


def _format_duration(seconds: float) -> str:
    """Shortest ``<number><unit>`` that parses back to exactly ``seconds``."""
    if seconds == 0.0:
        return "0"
    candidates = [f"{_num(seconds / scale)}{unit}" for unit, scale in (("ms", 1e-3), ("us", 1e-6))]
    candidates.append(f"{_num(seconds)}s")
    exact = [c for c in candidates if _parse_duration(c) == seconds]
    return min(exact or candidates[-1:], key=len)


# --------------------------------------------------------------------------- the spec


@dataclass(frozen=True)
class Delay:
    """A latency distribution, in seconds.

    ``fixed``: always ``a``. ``uniform``: uniform on ``[a, b]``. ``exp``:
    exponential with mean ``a``.
    """

    kind: Literal["fixed", "uniform", "exp"]
    a: float
    b: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ("fixed", "uniform", "exp"):
            raise FaultSpecError(f"faults: delay kind {self.kind!r}: expected fixed, uniform, exp")
        for v in (self.a, self.b):
            if isinstance(v, bool) or not isinstance(v, int | float) or not 0 <= v < math.inf:
                raise FaultSpecError(f"faults: delay: {v!r}: expected a duration >= 0")
        if self.kind == "uniform" and self.b < self.a:
            raise FaultSpecError(
                f"faults: delay: uniform from {self.a:g} s to {self.b:g} s: "
                "expected uniform:LO:HI with LO <= HI"
            )

    def sample(self, rng: random.Random) -> float:
        if self.kind == "fixed":
            return self.a
        if self.kind == "uniform":
            return rng.uniform(self.a, self.b)
        return rng.expovariate(1.0 / self.a) if self.a > 0 else 0.0

    def is_zero(self) -> bool:
        return self.a == 0.0 and self.b == 0.0

    def __str__(self) -> str:
        if self.kind == "fixed":
            return _format_duration(self.a)
        if self.kind == "uniform":
            return f"uniform:{_format_duration(self.a)}:{_format_duration(self.b)}"
        return f"exp:{_format_duration(self.a)}"


@dataclass(frozen=True)
class FaultSpec:
    """What to do to frames. Build it with :func:`parse_faults` or directly (validated)."""

    drop: float = 0.0
    delay: Delay | None = None
    dup: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    truncate: float = 0.0
    hold: float = _DEFAULT_HOLD
    seed: int = 0
    direction: Direction = "both"
    ids: frozenset[int] | None = field(default=None)

    def __post_init__(self) -> None:
        for key in _PROBABILITY_KEYS:
            p = getattr(self, key)
            if isinstance(p, bool) or not isinstance(p, int | float) or not 0.0 <= p <= 1.0:
                raise FaultSpecError(f"faults: {key}={p}: expected a probability in [0, 1]")
            object.__setattr__(self, key, float(p))
        if self.delay is not None and not isinstance(self.delay, Delay):
            raise FaultSpecError(f"faults: delay={self.delay!r}: expected a Delay")
        if not (isinstance(self.hold, int | float) and math.isfinite(self.hold) and self.hold >= 0):
            raise FaultSpecError(f"faults: hold={self.hold}: expected a duration >= 0, e.g. 20ms")
        object.__setattr__(self, "hold", float(self.hold))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise FaultSpecError(f"faults: seed={self.seed!r}: expected an integer")
        if self.direction not in ("send", "recv", "both"):
            raise FaultSpecError(f"faults: dir={self.direction}: expected send, recv or both")
        if self.ids is not None:
            ids = frozenset(self.ids)
            for i in ids:
                if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i <= 0x1FFFFFFF:
                    raise FaultSpecError(f"faults: ids: {i!r}: expected a CAN ID 0..0x1FFFFFFF")
            if not ids:
                raise FaultSpecError("faults: ids=: expected at least one CAN ID")
            object.__setattr__(self, "ids", ids)

    def is_clean(self) -> bool:
        """True if this spec changes nothing (every frame passes unchanged, in order)."""
        no_delay = self.delay is None or self.delay.is_zero()
        return no_delay and all(getattr(self, k) == 0.0 for k in _PROBABILITY_KEYS)

    def applies_to(self, direction: Literal["send", "recv"]) -> bool:
        return self.direction in (direction, "both")

    def __str__(self) -> str:
        """The canonical spec string; ``parse_faults(str(spec)) == spec``."""
        parts = [f"{k}={_num(getattr(self, k))}" for k in _PROBABILITY_KEYS if getattr(self, k)]
        if self.delay is not None:
            parts.append(f"delay={self.delay}")
        if self.hold != _DEFAULT_HOLD:
            parts.append(f"hold={_format_duration(self.hold)}")
        if self.seed:
            parts.append(f"seed={self.seed}")
        if self.direction != "both":
            parts.append(f"dir={self.direction}")
        if self.ids is not None:
            parts.append("ids=" + "+".join(f"0x{i:03X}" for i in sorted(self.ids)))
        return ",".join(parts) or "none"


def _bad(token: str, expected: str) -> FaultSpecError:
    return FaultSpecError(f"faults: {token}: {expected}")


def _parse_delay(token: str, value: str) -> Delay:
    kind, _, rest = value.partition(":")
    kind = kind.strip().lower()
    try:
        if not rest:
            return Delay("fixed", _parse_duration(value))
        if kind == "fixed":
            return Delay("fixed", _parse_duration(rest))
        if kind in ("exp", "exponential"):
            return Delay("exp", _parse_duration(rest))
        if kind == "uniform":
            lo, sep, hi = rest.partition(":")
            if not sep:
                raise ValueError(rest)
            m = _DURATION.match(hi.strip())
            unit = m.group(2) if m else None
            return Delay("uniform", _parse_duration(lo, unit), _parse_duration(hi))
    except FaultSpecError as exc:  # before ValueError: it is one
        raise _bad(token, str(exc).split(": ", 2)[-1]) from None
    except ValueError:
        pass
    raise _bad(
        token,
        "expected a duration like 2ms, fixed:2ms, uniform:LO:HI (uniform:0:4ms) or exp:MEAN "
        "(units s, ms, us)",
    )


def _parse_id(token: str, text: str) -> int:
    text = text.strip()
    try:
        value = int(text, 0)
    except ValueError:
        raise _bad(token, f"{text!r} is not a CAN ID (expected e.g. 0x009+0x029)") from None
    if not 0 <= value <= 0x1FFFFFFF:
        raise _bad(token, f"{text} is out of range (expected a CAN ID 0..0x1FFFFFFF)")
    return value


def parse_faults(text: str | None) -> FaultSpec:
    """Parse the one-line fault grammar (see the module docstring) into a :class:`FaultSpec`.

    Raises :class:`FaultSpecError` (a ``ValueError``) with a one-line message such as
    ``faults: drop=1.5: expected a probability in [0, 1]``.
    """
    if text is None or text.strip().lower() in ("", "none", "off", "clean"):
        return FaultSpec()
    values: dict[str, Any] = {}
    for raw in text.split(","):
        token = raw.strip()
        if not token:
            raise FaultSpecError(f"faults: {text!r}: empty item (a stray comma?)")
        key, sep, value = token.partition("=")
        key = _ALIASES.get(key.strip().lower(), key.strip().lower())
        value = value.strip()
        if not sep or not value:
            raise _bad(token, f"expected key=value with a key in {', '.join(_KEYS)}")
        if key not in _KEYS:
            raise _bad(token, f"unknown fault {key!r} (expected one of {', '.join(_KEYS)})")
        target = "direction" if key == "dir" else key
        if target in values:
            raise _bad(token, f"{key} is given twice")
        if key in _PROBABILITY_KEYS:
            try:
                p = float(value)
            except ValueError:
                p = math.nan
            if not 0.0 <= p <= 1.0:
                raise _bad(token, "expected a probability in [0, 1]")
            values[target] = p
        elif key == "delay":
            values[target] = _parse_delay(token, value)
        elif key == "hold":
            try:
                values[target] = _parse_duration(value)
            except ValueError:
                raise _bad(token, "expected a duration like 20ms (units s, ms, us)") from None
        elif key == "seed":
            try:
                values[target] = int(value)
            except ValueError:
                try:
                    values[target] = int(value, 0)
                except ValueError:
                    raise _bad(token, "expected an integer") from None
        elif key == "dir":
            if value.lower() not in ("send", "recv", "both"):
                raise _bad(token, "expected send, recv or both")
            values[target] = value.lower()
        else:  # ids
            values[target] = frozenset(_parse_id(token, part) for part in value.split("+"))
    return FaultSpec(**values)


def axis_ids(cmd_id: int, nodes: Iterable[int] = (0, 1)) -> frozenset[int]:
    """CANSimple arbitration IDs ``node << 5 | cmd_id`` for ``nodes``.

    ``axis_ids(0x09)`` is the encoder estimates of both wheels: ``{0x009, 0x029}``.
    """
    return frozenset((n << 5) | cmd_id for n in nodes)


# --------------------------------------------------------------------------- the pipe


class _Pipe:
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


# --------------------------------------------------------------------------- the bus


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
            _Pipe(self.spec, "send", predicate, copy_on_entry=True, restamp=False)
            if self.spec.applies_to("send") and not self.spec.is_clean()
            else None
        )
        self._recv_pipe = (
            _Pipe(self.spec, "recv", predicate, copy_on_entry=False, restamp=True)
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
