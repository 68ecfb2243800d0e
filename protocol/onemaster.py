"""One master per identifier: a frame with one of our own transmit ids that we did not send.

On a CAN bus every identifier has one sender (arbitration assumes it: two nodes that
send the same id at once both win and corrupt each other's frame). A node therefore
knows another master is on the bus when it *receives* a data frame with one of its own
transmit identifiers, since no transport of dualcan hands a node its own frames back:

* python-can buses do not echo a client's frames unless it asks for
  ``receive_own_messages`` (SocketCAN: ``CAN_RAW_RECV_OWN_MSGS`` off, the default;
  python-can's ``virtual`` bus skips the sender's queue; the relay
  (:mod:`protocol.relay`) and python-can-remote's server (:mod:`protocol.remoteserver`, a
  ``virtual`` bus per client) forward a client's frame to every *other* client). The
  nodes open their bus with ``receive_own_messages=False`` whatever a python-can
  config says (:func:`node_bus_options`), so this holds on every interface;
* the launcher's ``can.log`` recorder only listens;
* fault injection (:mod:`hil.faults.faultybus`) duplicates or delays a node's frames
  on their way *out*: the peers see them twice, the node itself never.

What does not count as a second sender (:meth:`SecondSenderWatch.check`):

* remote (RTR) frames: a request shares its id with the reply it asks for (the
  firmware asks for Get_Encoder_Estimates with the drives' ids); a DLC-0 data frame
  on an id in ``request_ids`` is CANSimple's other way to ask (ODrive answers both);
* extended-id and error frames: not our 11-bit ids.

The watch is pure and allocation-free on the hot path (one table index per frame); the
node decides what to do (the firmware: fault ``second-sender``, safe stop; the
emulator: its drives stop as on an Estop). Detection is by identifier, whatever the
DLC: a frame of the wrong length on our id is still someone else's frame.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

from protocol import framekinds, frametable

if TYPE_CHECKING:  # pragma: no cover
    import can

__all__ = [
    "SecondSenderWatch",
    "emulator_own_ids",
    "emulator_request_ids",
    "firmware_own_ids",
    "node_bus_options",
]


def node_bus_options() -> dict[str, Any]:
    """What every node's bus is opened with so that any own-id frame it receives is
    another sender's: no echo of its own frames, whatever the python-can config says."""
    return {"receive_own_messages": False}


class SecondSenderWatch:
    """Counts received data frames that carry one of ``own_ids``.

    ``names`` maps an id to what it is (for the message); ``request_ids``: ids whose
    DLC-0 data frame is a request, not data. ``clock`` stamps the first one (Unix s).
    """

    __slots__ = ("_own", "_requests", "by_id", "clock", "count", "first", "names")

    def __init__(
        self,
        own_ids: Iterable[int],
        names: dict[int, str] | None = None,
        request_ids: Iterable[int] = (),
        clock: Callable[[], float] = time.time,
    ) -> None:
        self._own = bytearray(2048)
        for i in own_ids:
            if not 0 <= i <= 0x7FF:
                raise ValueError(f"not an 11-bit CAN id: {i!r}")
            self._own[i] = 1
        self._requests = frozenset(request_ids)
        self.names = dict(names or {})
        self.clock = clock
        self.count = 0
        self.by_id: dict[int, int] = {}
        #: the first such frame: id, DLC, payload (hex), Unix time it was seen
        self.first: dict[str, Any] | None = None

    @property
    def own_ids(self) -> list[int]:
        return [i for i in range(2048) if self._own[i]]

    def check(self, msg: can.Message) -> bool:
        """True (and counted) if ``msg`` is a data frame with one of our transmit ids."""
        if msg.is_remote_frame or msg.is_extended_id or msg.is_error_frame:
            return False
        arb = msg.arbitration_id
        if not 0 <= arb < 2048 or not self._own[arb]:
            return False
        n = len(msg.data)
        if n == 0 and arb in self._requests:
            return False
        self.count += 1
        self.by_id[arb] = self.by_id.get(arb, 0) + 1
        if self.first is None:
            self.first = {"id": arb, "dlc": n, "data": bytes(msg.data).hex(), "time": self.clock()}
        return True

    @property
    def seen(self) -> bool:
        return self.count > 0

    def name(self, arb: int) -> str:
        return self.names.get(arb, "one of ours")

    def describe(self) -> str:
        """One line: which id, what it is, how many such frames so far."""
        f = self.first
        if f is None:
            return "no frame with our transmit ids from another sender"
        more = f"; {self.count} such frames so far" if self.count > 1 else ""
        return (
            f"a frame with id {f['id']:#05x} ({self.name(f['id'])}, DLC {f['dlc']}) that this "
            f"node did not send: another master is on the bus{more}"
        )

    def summary(self) -> dict[str, Any]:
        """For a node's JSON summary (ids as hex strings)."""
        f = self.first
        return {
            "frames": self.count,
            "by_id": {f"{i:#05x}": n for i, n in sorted(self.by_id.items())},
            "first": None if f is None else {**f, "id": f"{f['id']:#05x}"},
            "own_ids": [f"{i:#05x}" for i in self.own_ids],
        }


# ---------------------------------------------------------------- whose ids are whose
def _named(cls: framekinds.FrameClassifier, kinds: Iterable[int]) -> dict[int, str]:
    return {cls.ids[k]: framekinds.kind_name(k) for k in kinds}


#: axis commands the firmware sends (the DBC's sender ``Firmware``). Estop is not among
#: them: any node may stop the drives (an emergency-stop button is a second sender by
#: design), and the firmware sees its effect as the axis error ESTOP_REQUESTED.
FIRMWARE_AXIS_COMMANDS = (
    framekinds.SET_AXIS_STATE_RIGHT,
    framekinds.SET_CONTROLLER_MODE_RIGHT,
    framekinds.TORQUE_RIGHT,
    framekinds.CLEAR_ERRORS_RIGHT,
    framekinds.SET_LIMITS_RIGHT,
)
#: what the drives send: heartbeats, encoder estimates and every Get_ reply
DRIVE_FRAMES = (
    framekinds.HEARTBEAT_RIGHT,
    framekinds.ENCODER_RIGHT,
    framekinds.MOTOR_ERROR_RIGHT,
    framekinds.ENCODER_ERROR_RIGHT,
    framekinds.SENSORLESS_ERROR_RIGHT,
    framekinds.ENCODER_COUNT_RIGHT,
    framekinds.IQ_RIGHT,
    framekinds.SENSORLESS_ESTIMATES_RIGHT,
    framekinds.BUS_VOLTAGE_CURRENT_RIGHT,
    framekinds.CONTROLLER_ERROR_RIGHT,
)


def firmware_own_ids(cls: framekinds.FrameClassifier) -> dict[int, str]:
    """The firmware's transmit ids, named: its axis commands (both axes) and every frame
    of its own node (controller status and telemetry)."""
    kinds = [k + side for k in FIRMWARE_AXIS_COMMANDS for side in (0, 1)]
    kinds += [k for k in range(framekinds.N_KINDS) if k > framekinds.BAD_LENGTH
              and cls.ids[k] >> 5 == frametable.FIRMWARE_NODE]  # fmt: skip
    return _named(cls, kinds)


def emulator_own_ids(cls: framekinds.FrameClassifier) -> dict[int, str]:
    """The emulator's transmit ids, named: what its drives send (heartbeat, encoder
    estimates and the Get_ replies, both axes) and its own node's truth frames."""
    kinds = [k + side for k in DRIVE_FRAMES for side in (0, 1)]
    kinds += [k for k in range(framekinds.N_KINDS) if k > framekinds.BAD_LENGTH
              and cls.ids[k] >> 5 == frametable.SIM_NODE]  # fmt: skip
    return _named(cls, kinds)


def emulator_request_ids(cls: framekinds.FrameClassifier) -> list[int]:
    """Drive ids whose DLC-0 data frame is a CANSimple request (every Get_)."""
    return [cls.axis_id(side, cmd) for cmd in frametable.GET_COMMANDS for side in (0, 1)]
