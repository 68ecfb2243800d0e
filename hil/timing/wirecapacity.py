"""Which control periods a CAN bus can carry with dualcan's frame set: the model.

The frames a realtime run puts on the bus, per control cycle and per second (all DLC 8,
standard ids; docs/protocol.md has the set):

* per cycle: with ``rtr`` feedback, the two Get_Encoder_Estimates requests (RTR) and
  the two replies; the torque pair (Set_Input_Torque ×2); Controller_Instant;
* per second: the four telemetry frames at 10 Hz (Controller_Status, Tracking_Error,
  Estimator_Health, Controller_Timing: every ``round(0.1 / T)`` cycles); both axes'
  heartbeats at ``1000 / heartbeat_rate_ms`` Hz; both axes' cyclic estimates at
  ``1000 / encoder_rate_ms`` Hz (the drives stream them whatever the feedback source);
  the emulator's two Sim_Pose truth frames at 10 Hz (not on a robot's bus: counted
  apart).

Each frame is taken at its worst-case stuffed length (:func:`worst_bits`, the bound
⌊(34 + 8n − 1)/4⌋ of ISO 11898-1's stuffing over its 47 + 8n bits): the load is an
upper bound, the measured load of a run (``bus_load`` in summary.json) lies below it.
The sample window is the other limit: at each deadline the requests and both replies
must cross the wire within it (the firmware's ``sample_timeout``, T/4 by default).
``python -m hil.timing.wirecapacity`` prints the table docs/timing.md quotes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from protocol.busload import BITRATES
from protocol.canwire import TRAILER_BITS

#: control periods the table covers [s]
PERIODS: Final = (0.05, 0.02, 0.01, 0.005, 0.002, 0.001)


def worst_bits(n: int, remote: bool = False) -> int:
    """The longest standard frame of ``n`` data bytes (a remote frame carries none)."""
    stuffed = 34 + (0 if remote else 8 * n)
    return stuffed + (stuffed - 1) // 4 + TRAILER_BITS


@dataclass(frozen=True)
class FrameSet:
    """The traffic of one run: defaults as the packaged hardware profile's drives."""

    feedback: str = "rtr"  #: rtr (a request pair per cycle) or cyclic
    heartbeat_rate_ms: float = 100.0
    #: the drives' cyclic estimates (0: off); with cyclic feedback at most two sample
    #: windows (the firmware's rule), in whole ms, at least 1 (ODrive's fastest: at
    #: T = 1 ms that needs the window widened to T/2, as "Feedback source" does)
    encoder_rate_ms: float = 10.0
    telemetry_hz: float = 10.0
    truth_hz: float = 10.0  #: the emulator's Sim_Pose pair (0: a robot's bus)

    def bits_per_cycle(self) -> int:
        rtr = 2 * (worst_bits(8, remote=True) + worst_bits(8)) if self.feedback == "rtr" else 0
        return rtr + 2 * worst_bits(8) + worst_bits(8)  # torque pair, Controller_Instant

    def stream_ms(self, T: float) -> float:
        """The cyclic estimates' period [ms] at control period ``T``."""
        if self.feedback == "cyclic":
            return max(1.0, min(self.encoder_rate_ms, math.floor(2e3 * sample_window(T))))
        return self.encoder_rate_ms

    def bits_per_second(self, T: float) -> float:
        telemetry = 4 * min(self.telemetry_hz, 1.0 / T)  # every round(0.1/T) cycles, >= 1
        heartbeats = 2 * 1000.0 / self.heartbeat_rate_ms if self.heartbeat_rate_ms else 0.0
        stream = self.stream_ms(T)
        cyclic = 2 * 1000.0 / stream if stream else 0.0
        return (telemetry + heartbeats + cyclic + 2 * self.truth_hz) * worst_bits(8)

    def load(self, T: float, bitrate: int) -> float:
        """The fraction of the wire's time the traffic at period ``T`` takes, at most."""
        return (self.bits_per_cycle() / T + self.bits_per_second(T)) / bitrate

    def sample_wire_s(self, bitrate: int) -> float:
        """The least time the sample takes on the wire alone: both requests then both
        replies back to back (rtr); with cyclic feedback nothing is asked."""
        if self.feedback != "rtr":
            return 0.0
        return 2 * (worst_bits(8, remote=True) + worst_bits(8)) / bitrate


def sample_window(T: float) -> float:
    """The firmware's default sample window: T/4, at most 5 ms [s]."""
    return min(T / 4, 5e-3)


def table(frames: FrameSet) -> str:
    """The markdown table: load per period and bit rate, and whether the sample's wire
    time fits the sample window."""
    rates = [(name, BITRATES[name]) for name in ("125k", "250k", "500k", "1M")]
    head = "| T | " + " | ".join(f"{n}bit/s load" for n, _ in rates) + " | sample window |"
    lines = [head, "|---|" + "---:|" * len(rates) + "---|"]
    for T in PERIODS:
        window = sample_window(T)
        cells = [f"{100 * frames.load(T, r):.0f} %" for _, r in rates]
        fits = [n for n, r in rates if frames.sample_wire_s(r) <= window]
        where = "no request" if frames.feedback != "rtr" else f"fits at {', '.join(fits) or 'none'}"
        lines.append(f"| {T * 1e3:g} ms | " + " | ".join(cells)
                     + f" | {window * 1e6:.0f} µs: {where} |")  # fmt: skip
    return "\n".join(lines)


def main() -> None:
    for feedback in ("rtr", "cyclic"):
        frames = FrameSet(feedback=feedback)
        print(f"feedback {feedback}: {frames.bits_per_cycle()} bits per cycle, besides "
              f"{frames.bits_per_second(0.01):.0f} bits/s at T = 10 ms (worst-case "
              "stuffing)")  # fmt: skip
        print(table(frames))
        print()


if __name__ == "__main__":
    main()
