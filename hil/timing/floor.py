"""The floor model of the lockstep loop: the steps/s its own pieces allow.

A lockstep cycle is strictly sequential. The firmware decodes the two encoder
estimates and runs the core; it encodes the two torques and sends them; they cross the
relay bus to the emulator (over a link: direct delivery, docs/protocol.md), which
decodes them, integrates one interval T of physics, reads the encoders, encodes and
sends the two estimates; they cross back. Nothing of one cycle overlaps the next, so
one cycle costs at least

    core + physics + relay round trip (two frames each way) + codec

and the loop can run at most ``1 / that`` steps per second. The pieces are measured
alone (:mod:`hil.timing.bench`): ``core`` the dual controller's ``step()``,
``physics`` one interval of :class:`Plant` plus its encoders, ``relay round trip`` the
ping-pong of two frames each way between two processes on the relay bus
(:mod:`hil.timing.buslatency`, burst 2: it includes python-can's send and receive in
both clients and their wake-ups; with direct delivery two, through the relay four),
``codec`` the four CANSimple frames of a
cycle encoded, classified and decoded (:func:`codec_cycle_us`).

What the model leaves out is what a measured loop pays on top: the telemetry, status
and heartbeat frames (each one more send), the per-step record, the launcher
following progress, and waiting for a core on a loaded machine. The measured rate over
the floor says how much that is.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import can
import numpy as np

from protocol import codec, framekinds


@dataclass(frozen=True)
class CyclePieces:
    """The measured pieces of one lockstep cycle [µs] (medians)."""

    core_us: float
    physics_us: float
    relay_round_trip_us: float
    codec_us: float

    def __post_init__(self) -> None:
        for name, v in asdict(self).items():
            if not (isinstance(v, int | float) and np.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name}: expected a finite duration >= 0 µs, got {v!r}")

    @property
    def cycle_us(self) -> float:
        """The shortest a cycle can be: the sum of its sequential pieces [µs]."""
        return self.core_us + self.physics_us + self.relay_round_trip_us + self.codec_us

    @property
    def steps_per_second(self) -> float:
        """The floor model's prediction: 1 / cycle."""
        return 1e6 / self.cycle_us

    def share(self, measured_steps_per_second: float) -> float:
        """The measured rate as a fraction of the floor's (1.0: the loop costs only its
        pieces)."""
        return measured_steps_per_second / self.steps_per_second

    def line(self) -> str:
        return (
            f"floor model {self.steps_per_second:.0f} steps/s = 1 / ({self.core_us:.0f} core"
            f" + {self.physics_us:.0f} physics + {self.relay_round_trip_us:.0f} relay round"
            f" trip + {self.codec_us:.0f} codec µs = {self.cycle_us:.0f} µs)"
        )


def codec_cycle_us(n: int = 2000) -> float:
    """Median [µs] of one cycle's CANSimple work at both ends: the firmware classifies and
    decodes two encoder estimates and encodes two torques; the emulator classifies and
    decodes the two torques and encodes two estimates."""
    cls = framekinds.FrameClassifier()
    ids = cls.ids

    def msg(kind: int) -> can.Message:
        return can.Message(arbitration_id=ids[kind], is_extended_id=False, data=bytearray(8))

    enc = (msg(framekinds.ENCODER_RIGHT), msg(framekinds.ENCODER_LEFT))
    tq = (msg(framekinds.TORQUE_RIGHT), msg(framekinds.TORQUE_LEFT))
    for m in enc:
        codec.encode_encoder_estimates(m.data, 1.25, -0.5)
    ns = np.empty(n, dtype=np.int64)
    for i in range(n):
        t = time.perf_counter_ns()
        for m in enc:  # firmware: receive
            cls.classify_message(m)
            codec.decode_encoder_estimates(m.data)
        for m in tq:  # firmware: send
            codec.encode_input_torque(m.data, 0.125)
        for m in tq:  # emulator: receive
            cls.classify_message(m)
            codec.decode_input_torque(m.data)
        for m in enc:  # emulator: send
            codec.encode_encoder_estimates(m.data, 1.25, -0.5)
        ns[i] = time.perf_counter_ns() - t
    return float(np.median(ns)) / 1e3
