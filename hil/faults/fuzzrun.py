"""The running hostile node: :func:`run_fuzzer` sends a :class:`FrameFuzzer`'s frames on
a bus at a rate until a count, a duration or a stop event, and returns a
:class:`FuzzReport` counting what was sent per kind."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can

from hil.faults.fuzzframes import FrameFuzzer

__all__ = ["MAX_CONSECUTIVE_ERRORS", "FuzzReport", "run_fuzzer"]


@dataclass
class FuzzReport:
    """What :func:`run_fuzzer` sent."""

    seed: int
    kinds: tuple[str, ...]
    rate: float | None  #: requested frames/s (None: max)
    sent: dict[str, int] = field(default_factory=dict)  #: frames sent per kind
    send_errors: int = 0  #: sends the bus refused (the frame counts as not sent)
    seconds: float = 0.0
    reason: str = ""
    ok: bool = True  #: False if the bus failed for good

    @property
    def total(self) -> int:
        return sum(self.sent.values())

    @property
    def achieved_rate(self) -> float:
        return self.total / self.seconds if self.seconds > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "kinds": list(self.kinds),
            "rate": "max" if self.rate is None else self.rate,
            "total": self.total,
            "sent": dict(self.sent),
            "send_errors": self.send_errors,
            "seconds": self.seconds,
            "achieved_rate": self.achieved_rate,
            "reason": self.reason,
            "ok": self.ok,
        }

    def line(self) -> str:
        per = ", ".join(f"{k} {n}" for k, n in self.sent.items())
        rate = "max" if self.rate is None else f"{self.rate:g}/s"
        return (
            f"sent {self.total} frames in {self.seconds:.2f} s ({self.achieved_rate:.0f}/s, "
            f"rate {rate}, seed {self.seed}): {per or 'none'}; send errors {self.send_errors}; "
            f"stopped: {self.reason}"
        )


#: consecutive refused sends after which the bus is considered gone
MAX_CONSECUTIVE_ERRORS = 200


def run_fuzzer(
    bus: can.BusABC,
    fuzzer: FrameFuzzer,
    rate: float | None = None,
    seconds: float | None = None,
    count: int | None = None,
    stop: threading.Event | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> FuzzReport:
    """Send ``fuzzer``'s frames on ``bus`` until ``count`` frames, ``seconds`` or ``stop``.

    ``rate`` frames/s on an absolute schedule (a late sender catches up, never
    drifts); None sends back to back. A send the bus refuses (full transmit queue,
    ENOBUFS) is counted in ``send_errors`` and retried after 1 ms with the next frame;
    :data:`MAX_CONSECUTIVE_ERRORS` in a row end the run with ``ok=False``.
    """
    report = FuzzReport(seed=fuzzer.seed, kinds=fuzzer.kinds, rate=rate)
    sent = dict.fromkeys(fuzzer.kinds, 0)
    report.sent = sent
    t0 = clock()
    t_end = math.inf if seconds is None else t0 + seconds
    period = 0.0 if rate is None else 1.0 / rate
    i = 0
    errors_in_row = 0
    reason = "stopped"
    send = bus.send
    nxt = fuzzer.next
    while True:
        if count is not None and i >= count:
            reason = f"{count} frames sent"
            break
        now = clock()
        if now >= t_end:
            reason = f"{seconds:g} s elapsed"
            break
        if stop is not None and stop.is_set():
            reason = "stop requested"
            break
        if period and _wait_until(t0 + i * period, now, t_end):
            continue
        kind, msg = nxt()
        try:
            send(msg)
        except (can.CanError, OSError, ValueError, TypeError) as exc:
            report.send_errors += 1
            errors_in_row += 1
            if errors_in_row >= MAX_CONSECUTIVE_ERRORS:
                reason = f"bus error: {exc}"
                report.ok = False
                break
            time.sleep(0.001)
            continue
        errors_in_row = 0
        sent[kind] += 1
        i += 1
    report.seconds = clock() - t0
    report.reason = reason
    return report


def _wait_until(due: float, now: float, t_end: float) -> bool:
    """Sleep towards ``due``, the next frame's time on the absolute schedule; False
    (no sleep) if it is due already."""
    if due > now:
        time.sleep(min(due - now, t_end - now, 0.1))  # stay responsive to stop
        return True
    return False
