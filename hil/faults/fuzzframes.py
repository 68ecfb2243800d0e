"""The hostile node's frames: seeded malformed, forged and flooding frames.

:class:`FrameFuzzer` makes frames, one *kind* at a time; :mod:`hil.faults.fuzzrun`
sends them on a python-can bus, with the settings of :mod:`hil.faults.fuzzconfig`.
``dualcan fuzz`` (:mod:`hil.cli.fuzz`) is the command line.

Kinds (``--kinds``, comma-separated; groups expand):

===========  ==========================================================================
kind         frames
===========  ==========================================================================
random       random 11-bit ID (1/16 extended 29-bit, 1/32 remote), random DLC 0..8,
             random payload; never a well-formed axis frame, nor one an ODrive acts
             on, nor any id a dualcan node transmits (a random command or estimate
             would be a forgery, not noise: those are the other kinds)
badlen       an ID dualcan uses, with a DLC its frame never has (for an axis
             setter, too short for its signal: an ODrive takes a longer one)
flood        ID 0x000 (the highest priority: a babbling node wins every arbitration)
encoder      Get_Encoder_Estimates of the axes with NaN, ±inf, NaN payloads, float32
             max, or finite values far beyond any plausible wheel (``|pos| >= 1e8``
             turns, ``|vel| >= 1e3`` turns/s): the firmware must drop every one
torque       Set_Input_Torque to the axes: NaN/±inf (an axis latches
             MOTOR_FAILED 0x40 and goes IDLE, as ODrive does) or huge finite values
heartbeat    forged axis heartbeats: random error bits and states (also the
             plausible "closed loop, no error")
state        out-of-order axis commands: Set_Axis_State (IDLE, CLOSED_LOOP, undefined
             states), Set_Controller_Mode (any modes), Clear_Errors
estop        Estop to an axis
foreign      well-formed frames that are nobody's business here: CANSimple commands
             to other node IDs
project      forged project frames: controller status, telemetry (the firmware's
             ids), Sim_Pose (the emulator's)
rtr          remote (RTR) frames: Get_Encoder_Estimates of the axes, or random IDs
===========  ==========================================================================

Groups: ``all`` (every kind), ``nan`` (encoder, torque), ``absorb`` (random, flood,
foreign, rtr: what a correct node must absorb *and keep running*), ``disrupt``
(badlen, encoder, torque, heartbeat, state, estop, project: what must make a correct
system go safe). Every ``disrupt`` kind but ``estop`` sends with some dualcan node's own
transmit ids, so that node stops on it as on a second master (``second-sender``,
:mod:`protocol.onemaster`); an Estop stops the drives by itself.

Each kind draws from its own ``random.Random`` seeded from ``(seed, kind)`` and the kind
of each frame from another, so one seed gives one frame sequence.
"""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Callable, Iterable

import can

from plant_emulator.cansimple import acted_on, refused_lengths
from protocol import framekinds, frametable
from protocol.configtools import ConfigError
from protocol.onemaster import emulator_own_ids, firmware_own_ids

__all__ = ["GROUPS", "KINDS", "FrameFuzzer", "parse_kinds"]

KINDS: tuple[str, ...] = (
    "random",
    "badlen",
    "flood",
    "encoder",
    "torque",
    "heartbeat",
    "state",
    "estop",
    "foreign",
    "rtr",
    "project",
)
GROUPS: dict[str, tuple[str, ...]] = {
    "all": KINDS,
    "nan": ("encoder", "torque"),
    "absorb": ("random", "flood", "foreign", "rtr"),
    "disrupt": ("badlen", "encoder", "torque", "heartbeat", "state", "estop", "project"),
}

_F32 = struct.Struct("<f")
_U32 = struct.Struct("<I")
F32_MAX = 3.4028234663852886e38
#: float32 bit patterns that are not finite: ±inf, quiet and signalling NaNs, payloads
_NONFINITE_BITS = (0x7F800000, 0xFF800000, 0x7FC00000, 0xFFC00000, 0x7FA00000, 0x7FFFFFFF)


def parse_kinds(text: str | Iterable[str]) -> tuple[str, ...]:
    """Kinds from ``"random,nan,flood"`` (groups expanded, order kept, no repeats)."""
    items = [t.strip().lower() for t in text.split(",")] if isinstance(text, str) else list(text)
    out: list[str] = []
    for item in items:
        if not item:
            raise ConfigError(f"kinds: {text!r}: empty item (a stray comma?)")
        expanded = GROUPS.get(item, (item,))
        for k in expanded:
            if k not in KINDS:
                raise ConfigError(
                    f"kinds: unknown kind {item!r} (expected any of {', '.join(KINDS)} "
                    f"or a group: {', '.join(GROUPS)})"
                )
            if k not in out:
                out.append(k)
    if not out:
        raise ConfigError("kinds: expected at least one kind")
    return tuple(out)


def _std(arb_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arb_id, is_extended_id=False, data=data)


class FrameFuzzer:
    """Seeded generator of hostile frames: :meth:`next` gives ``(kind, frame)``.

    ``right``/``left`` are the axis node IDs to attack (the firmware's and sim's are
    fixed by the protocol). ``error_frames`` and ``fd`` add python-can error frames
    and CAN FD frames (up to 64 bytes) to ``random``: for in-process receive paths;
    most real buses refuse to send them.
    """

    def __init__(
        self,
        kinds: str | Iterable[str] = "all",
        seed: int = 0,
        right: int = frametable.AXIS_RIGHT,
        left: int = frametable.AXIS_LEFT,
        *,
        error_frames: bool = False,
        fd: bool = False,
    ) -> None:
        self.kinds = parse_kinds(kinds)
        self.seed = seed
        self.right, self.left = right, left
        self.error_frames, self.fd = error_frames, fd
        self.classifier = framekinds.FrameClassifier(right=right, left=left)
        self._pick = random.Random(f"dualcan-fuzz:{seed}:pick")
        self._rng = {k: random.Random(f"dualcan-fuzz:{seed}:{k}") for k in self.kinds}
        self._make: dict[str, Callable[[random.Random], can.Message]] = {
            k: getattr(self, f"_{k}") for k in self.kinds
        }
        ids = self.classifier.ids
        self._axis_nodes = (right, left)
        #: known IDs whose frames always have DLC 8 (badlen targets)
        self._dlc8_ids = sorted(
            {
                ids[k]
                for k in range(framekinds.AXIS_KIND_FIRST, framekinds.N_KINDS)
                if self.classifier.classify(ids[k], 8) == k
                and k not in (framekinds.ESTOP_RIGHT, framekinds.ESTOP_LEFT)
                and k not in (framekinds.CLEAR_ERRORS_RIGHT, framekinds.CLEAR_ERRORS_LEFT)
            }
        )
        #: every id a dualcan node transmits: a frame on one is a forgery, never noise
        self._owned = frozenset(firmware_own_ids(self.classifier)) | frozenset(
            emulator_own_ids(self.classifier)
        )
        taken = {right, left, frametable.FIRMWARE_NODE, frametable.SIM_NODE}
        self._other_nodes = [n for n in range(frametable.MAX_NODE + 1) if n not in taken]
        self._axis_cmds = (
            (frametable.CMD_HEARTBEAT, 8),
            (frametable.CMD_ESTOP, 0),
            (frametable.CMD_SET_AXIS_STATE, 8),
            (frametable.CMD_GET_ENCODER_ESTIMATES, 8),
            (frametable.CMD_SET_CONTROLLER_MODE, 8),
            (frametable.CMD_SET_INPUT_TORQUE, 8),
            (frametable.CMD_CLEAR_ERRORS, 0),
        )
        self._project_ids = (
            frametable.ID_CONTROLLER_STATUS,
            frametable.ID_TRACKING_ERROR,
            frametable.ID_ESTIMATOR_HEALTH,
            frametable.ID_CONTROLLER_TIMING,
            frametable.ID_SIM_POSE_XY,
            frametable.ID_SIM_POSE_PHI,
        )
        self._flood_n = 0

    def next(self) -> tuple[str, can.Message]:
        """One frame of a randomly chosen kind (of those selected)."""
        kind = self.kinds[self._pick.randrange(len(self.kinds))]
        return kind, self._make[kind](self._rng[kind])

    def frames(self, n: int) -> list[tuple[str, can.Message]]:
        return [self.next() for _ in range(n)]

    # ------------------------------------------------------------------ values
    @staticmethod
    def _nonfinite(rng: random.Random) -> bytes:
        if rng.random() < 0.5:
            return _U32.pack(rng.choice(_NONFINITE_BITS))
        # any NaN: exponent all ones, random non-zero mantissa, random sign
        bits = (rng.getrandbits(1) << 31) | 0x7F800000 | (rng.getrandbits(23) or 1)
        return _U32.pack(bits)

    @staticmethod
    def _huge(rng: random.Random, lo: float) -> bytes:
        """A finite float32 with ``lo <= |x| <= F32_MAX`` (log-uniform), random sign."""
        x = math.exp(rng.uniform(math.log(lo), math.log(F32_MAX)))
        x = min(x, F32_MAX)
        return _F32.pack(x if rng.random() < 0.5 else -x)

    def _axis_id(self, rng: random.Random, cmd: int) -> int:
        return frametable.arbitration_id(self._axis_nodes[rng.getrandbits(1)], cmd)

    # ------------------------------------------------------------------- kinds
    def _random(self, rng: random.Random) -> can.Message:
        r = rng.random()
        if self.error_frames and r < 0.02:
            return can.Message(is_error_frame=True, arbitration_id=rng.getrandbits(29),
                               data=rng.randbytes(rng.randint(0, 8)))  # fmt: skip
        if self.fd and r < 0.06:
            n = rng.choice((12, 16, 20, 24, 32, 48, 64))
            return can.Message(arbitration_id=rng.getrandbits(11), is_extended_id=False,
                               is_fd=True, data=rng.randbytes(n))  # fmt: skip
        if r < 0.0625 + 0.06:
            return can.Message(arbitration_id=rng.getrandbits(29), is_extended_id=True,
                               data=rng.randbytes(rng.randint(0, 8)))  # fmt: skip
        cls = self.classifier
        while True:
            arb, dlc = rng.getrandbits(11), rng.randint(0, 8)
            kind = cls.classify(arb, dlc)
            if (
                not framekinds.AXIS_KIND_FIRST <= kind <= framekinds.AXIS_KIND_LAST
                and not acted_on(arb, dlc, *self._axis_nodes)
                and arb not in self._owned
            ):
                break
        if r < 0.0625 + 0.06 + 0.03:
            return can.Message(arbitration_id=arb, is_extended_id=False,
                               is_remote_frame=True, dlc=dlc)  # fmt: skip
        return _std(arb, rng.randbytes(dlc))

    def _badlen(self, rng: random.Random) -> can.Message:
        arb = rng.choice(self._dlc8_ids)
        if arb >> 5 in self._axis_nodes:  # an ODrive takes a setter whose DLC covers it
            return _std(arb, rng.randbytes(rng.choice(refused_lengths(arb & 0x1F))))
        return _std(arb, rng.randbytes(rng.randint(0, 7)))

    def _flood(self, rng: random.Random) -> can.Message:
        self._flood_n += 1
        return _std(0x000, struct.pack("<Q", self._flood_n & 0xFFFFFFFFFFFFFFFF))

    def _encoder(self, rng: random.Random) -> can.Message:
        r = rng.random()
        if r < 0.4:  # position non-finite or absurd, velocity anything
            pos = self._nonfinite(rng) if rng.random() < 0.6 else self._huge(rng, 1e8)
            vel = _F32.pack(rng.uniform(-10, 10)) if rng.random() < 0.5 else self._nonfinite(rng)
        elif r < 0.8:  # velocity non-finite or absurd, a plausible position
            pos = _F32.pack(rng.uniform(-100, 100))
            vel = self._nonfinite(rng) if rng.random() < 0.6 else self._huge(rng, 1e3)
        else:  # both bad
            pos, vel = self._nonfinite(rng), self._huge(rng, 1e3)
            if rng.random() < 0.5:
                pos, vel = self._huge(rng, 1e8), self._nonfinite(rng)
        return _std(self._axis_id(rng, frametable.CMD_GET_ENCODER_ESTIMATES), pos + vel)

    def _torque(self, rng: random.Random) -> can.Message:
        value = self._nonfinite(rng) if rng.random() < 0.75 else self._huge(rng, 1e6)
        return _std(self._axis_id(rng, frametable.CMD_SET_INPUT_TORQUE), value + rng.randbytes(4))

    def _heartbeat(self, rng: random.Random) -> can.Message:
        error = rng.choice((0, 0, 0x1, 0x200, 0x800, 0x4000, rng.getrandbits(32)))
        state = rng.choice(
            (frametable.CLOSED_LOOP_CONTROL, frametable.IDLE, 0, 3, 7, rng.getrandbits(8))
        )
        tail = bytes(3) if rng.random() < 0.7 else rng.randbytes(3)
        data = struct.pack("<IB", error, state) + tail
        return _std(self._axis_id(rng, frametable.CMD_HEARTBEAT), data)

    def _state(self, rng: random.Random) -> can.Message:
        r = rng.random()
        if r < 0.5:
            req = rng.choice((frametable.IDLE, frametable.CLOSED_LOOP_CONTROL, 0, 2, 3, 7,
                              0xFFFFFFFF, rng.getrandbits(32)))  # fmt: skip
            return _std(
                self._axis_id(rng, frametable.CMD_SET_AXIS_STATE), _U32.pack(req) + bytes(4)
            )
        if r < 0.85:
            cm = rng.choice((0, 1, 2, 3, rng.getrandbits(32)))
            im = rng.choice((0, 1, 2, 5, rng.getrandbits(32)))
            return _std(
                self._axis_id(rng, frametable.CMD_SET_CONTROLLER_MODE), struct.pack("<II", cm, im)
            )
        return _std(
            self._axis_id(rng, frametable.CMD_CLEAR_ERRORS), rng.randbytes(rng.choice((0, 1)))
        )

    def _estop(self, rng: random.Random) -> can.Message:
        return _std(self._axis_id(rng, frametable.CMD_ESTOP), rng.randbytes(rng.choice((0, 0, 8))))

    def _foreign(self, rng: random.Random) -> can.Message:
        cmd, dlc = rng.choice(self._axis_cmds)
        node = rng.choice(self._other_nodes)
        return _std(frametable.arbitration_id(node, cmd), rng.randbytes(dlc))

    def _project(self, rng: random.Random) -> can.Message:
        return _std(rng.choice(self._project_ids), rng.randbytes(8))

    def _rtr(self, rng: random.Random) -> can.Message:
        if rng.random() < 0.7:
            arb = self._axis_id(rng, frametable.CMD_GET_ENCODER_ESTIMATES)
        else:
            arb = rng.getrandbits(11)
        return can.Message(arbitration_id=arb, is_extended_id=False, is_remote_frame=True,
                           dlc=rng.choice((8, 8, 0, rng.randint(0, 8))))  # fmt: skip
