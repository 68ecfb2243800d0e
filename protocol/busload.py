"""Bus load: how long the wire was busy, per identifier, at a bit rate.

:class:`LoadAccount` adds up the frames a bus carried, each by its exact stuffed length
(:func:`protocol.canwire.frame_bits`), and reports the fraction of the time the wire was
busy. The relay's arbitration (:mod:`protocol.arbitration`) feeds it every frame it puts
on the wire; a run without a bit rate has the same account made from its CAN log at a
nominal rate (what the load would have been), :func:`parse_bitrate` reads ``500k``.
"""

from __future__ import annotations

from typing import Any, Final

from protocol.canwire import frame_bits

__all__ = ["BITRATES", "LoadAccount", "parse_bitrate"]

#: the bit rates a ``--bitrate`` may name (CiA 301's standard rates, the ones ODrive offers)
BITRATES: Final = {"125k": 125_000, "250k": 250_000, "500k": 500_000, "1M": 1_000_000}
_CACHE_MAX: Final = 4096


def parse_bitrate(text: object) -> int:
    """``"500k"`` → 500000: one of :data:`BITRATES` by name or by its value in bit/s;
    anything else raises ValueError with a one-line message."""
    if isinstance(text, int) and not isinstance(text, bool) and text in BITRATES.values():
        return text
    if isinstance(text, str):
        t = text.strip()
        if t in BITRATES:
            return BITRATES[t]
        if t.isdigit() and int(t) in BITRATES.values():
            return int(t)
    raise ValueError(f"expected a bit rate of {', '.join(BITRATES)} (bit/s), got {text!r}")


def bitrate_name(bitrate: int) -> str:
    """500000 → ``"500k"`` (the name :func:`parse_bitrate` reads)."""
    for name, value in BITRATES.items():
        if value == bitrate:
            return name
    return f"{bitrate}"


class LoadAccount:
    """Frames and bits per identifier, and the wire's busy time, at ``bitrate``."""

    def __init__(self, bitrate: int) -> None:
        self.bitrate = bitrate
        self.frames = 0
        self.bits = 0  #: every frame's bits, SOF to the end of its intermission
        self.by_id: dict[str, list[int]] = {}  #: "0x009" / "0x009 RTR" → [frames, bits]
        self.first: float | None = None  #: when the first frame began [s]
        self.last: float | None = None  #: when the last frame ended [s]
        self._cache: dict[tuple[int, int, int, bytes], int] = {}

    def bits_of(self, arb: int, flags: int, dlc: int, data: bytes) -> int:
        """The frame's bits on the wire (relay record flags: 1 ext, 2 RTR, 4 error, 8 FD);
        a frame seen before is looked up (the RTR requests and heartbeats repeat)."""
        key = (arb, flags, dlc, data)
        n = self._cache.get(key)
        if n is None:
            n = frame_bits(arb, data, extended=bool(flags & 1), remote=bool(flags & 2),
                           dlc=dlc, error=bool(flags & 4), fd=bool(flags & 8))  # fmt: skip
            if len(self._cache) >= _CACHE_MAX:
                self._cache.clear()
            self._cache[key] = n
        return n

    def seconds(self, bits: int) -> float:
        return bits / self.bitrate

    def add(self, arb: int, flags: int, bits: int, start: float, end: float) -> None:
        """One frame on the wire from ``start`` to ``end`` [s], ``bits`` long."""
        self.add_frames(arb, flags, 1, bits)
        if self.first is None:
            self.first = start
        self.last = end

    def add_frames(self, arb: int, flags: int, frames: int, bits: int) -> None:
        """``frames`` frames of one identifier, ``bits`` long in all (the caller keeps
        :attr:`first` and :attr:`last`: :meth:`add` does)."""
        self.frames += frames
        self.bits += bits
        name = f"0x{arb:03X}" + (" RTR" if flags & 2 else "") + (" ext" if flags & 1 else "")
        row = self.by_id.setdefault(name, [0, 0])
        row[0] += frames
        row[1] += bits

    @property
    def busy_s(self) -> float:
        """The time the wire was busy: every frame's bits over the bit rate."""
        return self.bits / self.bitrate

    def report(self, source: str, **extra: Any) -> dict[str, Any]:
        """The ``bus_load`` section: load = busy time over the time from the first frame's
        start to the last one's end (the run's own traffic, not the bus's idle start-up)."""
        window = 0.0 if self.first is None or self.last is None else self.last - self.first
        return {
            "bitrate": self.bitrate,
            "bitrate_name": bitrate_name(self.bitrate),
            "source": source,
            "frames": self.frames,
            "bits": self.bits,
            "busy_s": self.busy_s,
            "window_s": window,
            "load": (self.busy_s / window) if window > 0 else None,
            "by_id": {
                k: {"frames": f, "bits": b, "share": b / self.bits if self.bits else 0.0}
                for k, (f, b) in sorted(self.by_id.items())
            },
            **extra,
        }
