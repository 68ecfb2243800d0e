"""The fault spec: which faults hit which frames, and its one-line grammar.

A :class:`FaultSpec` says what a :class:`hil.faults.faultybus.FaultyBus` does to
frames; it is usually parsed from the one-line grammar of :func:`parse_faults`::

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
"""

from __future__ import annotations

import math
import random
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

from protocol.configtools import ConfigError

__all__ = ["Delay", "FaultSpec", "FaultSpecError", "axis_ids", "parse_faults"]

Direction = Literal["send", "recv", "both"]

_PROBABILITY_KEYS = ("drop", "dup", "reorder", "corrupt", "truncate")
_KEYS = (*_PROBABILITY_KEYS, "delay", "hold", "seed", "dir", "ids")
_ALIASES = {"duplicate": "dup", "direction": "dir"}
_DEFAULT_HOLD = 0.020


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
        values[target] = _parse_value(token, key, value)
    return FaultSpec(**values)


def _parse_value(token: str, key: str, value: str) -> Any:
    """The value of one ``key=value`` token (``key`` is known, its alias resolved)."""
    if key in _PROBABILITY_KEYS:
        try:
            p = float(value)
        except ValueError:
            p = math.nan
        if not 0.0 <= p <= 1.0:
            raise _bad(token, "expected a probability in [0, 1]")
        return p
    if key == "delay":
        return _parse_delay(token, value)
    if key == "hold":
        try:
            return _parse_duration(value)
        except ValueError:
            raise _bad(token, "expected a duration like 20ms (units s, ms, us)") from None
    if key == "seed":
        try:
            return int(value)
        except ValueError:
            try:
                return int(value, 0)
            except ValueError:
                raise _bad(token, "expected an integer") from None
    if key == "dir":
        if value.lower() not in ("send", "recv", "both"):
            raise _bad(token, "expected send, recv or both")
        return value.lower()
    # ids
    return frozenset(_parse_id(token, part) for part in value.split("+"))


def axis_ids(cmd_id: int, nodes: Iterable[int] = (0, 1)) -> frozenset[int]:
    """CANSimple arbitration IDs ``node << 5 | cmd_id`` for ``nodes``.

    ``axis_ids(0x09)`` is the encoder estimates of both wheels: ``{0x009, 0x029}``.
    """
    return frozenset((n << 5) | cmd_id for n in nodes)
