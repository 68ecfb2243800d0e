"""The kinds a received frame is classified into, and the ids each node consumes.

:class:`FrameClassifier` maps ``(arb_id, dlc)`` to a small-int kind with one table
index, so a node's receive path is one classify + one decode (:mod:`protocol.codec`,
:mod:`protocol.telemetry`). The acceptance filters a node opens its bus with
(:func:`acceptance_filters`, :func:`firmware_rx_ids`, :func:`emulator_rx_ids`) are built
from the same table. It is its own room because it changes when a node starts or stops
consuming a frame, not when the frames' identifiers (:mod:`protocol.frametable`) or their
payloads do.

Kinds of axis frames come in pairs ``X_RIGHT = 2n, X_LEFT = 2n + 1``: for an axis kind
``k`` (``AXIS_KIND_FIRST <= k <= AXIS_KIND_LAST``), ``k & 1`` is the side (0 right,
1 left) and ``k & ~1`` the right-wheel kind of the same command.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Final

from protocol.frametable import (
    AXIS_LEFT,
    AXIS_RIGHT,
    CMD_CLEAR_ERRORS,
    CMD_CONTROLLER_INSTANT,
    CMD_CONTROLLER_STATUS,
    CMD_CONTROLLER_TIMING,
    CMD_ESTIMATOR_HEALTH,
    CMD_ESTOP,
    CMD_GET_BUS_VOLTAGE_CURRENT,
    CMD_GET_CONTROLLER_ERROR,
    CMD_GET_ENCODER_COUNT,
    CMD_GET_ENCODER_ERROR,
    CMD_GET_ENCODER_ESTIMATES,
    CMD_GET_IQ,
    CMD_GET_MOTOR_ERROR,
    CMD_GET_SENSORLESS_ERROR,
    CMD_GET_SENSORLESS_ESTIMATES,
    CMD_HEARTBEAT,
    CMD_SET_AXIS_STATE,
    CMD_SET_CONTROLLER_MODE,
    CMD_SET_INPUT_TORQUE,
    CMD_SET_LIMITS,
    CMD_SIM_POSE_PHI,
    CMD_SIM_POSE_XY,
    CMD_TRACKING_ERROR,
    FIRMWARE_NODE,
    SIM_NODE,
    arbitration_id,
)

if TYPE_CHECKING:  # pragma: no cover
    import can


UNKNOWN: Final = 0  #: not a dualcan frame (or extended / remote / error frame)
BAD_LENGTH: Final = 1  #: a dualcan id with the wrong DLC: count and drop
HEARTBEAT_RIGHT: Final = 2
HEARTBEAT_LEFT: Final = 3
ESTOP_RIGHT: Final = 4
ESTOP_LEFT: Final = 5
SET_AXIS_STATE_RIGHT: Final = 6
SET_AXIS_STATE_LEFT: Final = 7
ENCODER_RIGHT: Final = 8
ENCODER_LEFT: Final = 9
SET_CONTROLLER_MODE_RIGHT: Final = 10
SET_CONTROLLER_MODE_LEFT: Final = 11
TORQUE_RIGHT: Final = 12
TORQUE_LEFT: Final = 13
CLEAR_ERRORS_RIGHT: Final = 14
CLEAR_ERRORS_LEFT: Final = 15
SET_LIMITS_RIGHT: Final = 16
SET_LIMITS_LEFT: Final = 17
MOTOR_ERROR_RIGHT: Final = 18  #: Get_Motor_Error replies (requests are RTR)
MOTOR_ERROR_LEFT: Final = 19
ENCODER_ERROR_RIGHT: Final = 20
ENCODER_ERROR_LEFT: Final = 21
SENSORLESS_ERROR_RIGHT: Final = 22
SENSORLESS_ERROR_LEFT: Final = 23
ENCODER_COUNT_RIGHT: Final = 24
ENCODER_COUNT_LEFT: Final = 25
IQ_RIGHT: Final = 26
IQ_LEFT: Final = 27
SENSORLESS_ESTIMATES_RIGHT: Final = 28
SENSORLESS_ESTIMATES_LEFT: Final = 29
BUS_VOLTAGE_CURRENT_RIGHT: Final = 30
BUS_VOLTAGE_CURRENT_LEFT: Final = 31
CONTROLLER_ERROR_RIGHT: Final = 32
CONTROLLER_ERROR_LEFT: Final = 33
CONTROLLER_STATUS: Final = 34
TRACKING_ERROR: Final = 35
ESTIMATOR_HEALTH: Final = 36
CONTROLLER_TIMING: Final = 37
SIM_POSE_XY: Final = 38
SIM_POSE_PHI: Final = 39
CONTROLLER_INSTANT: Final = 40
N_KINDS: Final = 41
AXIS_KIND_FIRST: Final = HEARTBEAT_RIGHT
AXIS_KIND_LAST: Final = CONTROLLER_ERROR_LEFT

KIND_NAMES: Final = (
    "UNKNOWN",
    "BAD_LENGTH",
    "HEARTBEAT_RIGHT",
    "HEARTBEAT_LEFT",
    "ESTOP_RIGHT",
    "ESTOP_LEFT",
    "SET_AXIS_STATE_RIGHT",
    "SET_AXIS_STATE_LEFT",
    "ENCODER_RIGHT",
    "ENCODER_LEFT",
    "SET_CONTROLLER_MODE_RIGHT",
    "SET_CONTROLLER_MODE_LEFT",
    "TORQUE_RIGHT",
    "TORQUE_LEFT",
    "CLEAR_ERRORS_RIGHT",
    "CLEAR_ERRORS_LEFT",
    "SET_LIMITS_RIGHT",
    "SET_LIMITS_LEFT",
    "MOTOR_ERROR_RIGHT",
    "MOTOR_ERROR_LEFT",
    "ENCODER_ERROR_RIGHT",
    "ENCODER_ERROR_LEFT",
    "SENSORLESS_ERROR_RIGHT",
    "SENSORLESS_ERROR_LEFT",
    "ENCODER_COUNT_RIGHT",
    "ENCODER_COUNT_LEFT",
    "IQ_RIGHT",
    "IQ_LEFT",
    "SENSORLESS_ESTIMATES_RIGHT",
    "SENSORLESS_ESTIMATES_LEFT",
    "BUS_VOLTAGE_CURRENT_RIGHT",
    "BUS_VOLTAGE_CURRENT_LEFT",
    "CONTROLLER_ERROR_RIGHT",
    "CONTROLLER_ERROR_LEFT",
    "CONTROLLER_STATUS",
    "TRACKING_ERROR",
    "ESTIMATOR_HEALTH",
    "CONTROLLER_TIMING",
    "SIM_POSE_XY",
    "SIM_POSE_PHI",
    "CONTROLLER_INSTANT",
)

ANY_LENGTH: Final = -1  #: expected DLC of frames whose payload is ignored

#: axis command -> (right-wheel kind, expected DLC). Estop and Clear_Errors accept any
#: DLC: a safety command is honoured whatever its payload (ODrive 0.6 adds an optional
#: byte to Clear_Errors; some hosts send Estop with DLC 8).
_AXIS_FRAMES: Final = (
    (CMD_HEARTBEAT, HEARTBEAT_RIGHT, 8),
    (CMD_ESTOP, ESTOP_RIGHT, ANY_LENGTH),
    (CMD_SET_AXIS_STATE, SET_AXIS_STATE_RIGHT, 8),
    (CMD_GET_ENCODER_ESTIMATES, ENCODER_RIGHT, 8),
    (CMD_SET_CONTROLLER_MODE, SET_CONTROLLER_MODE_RIGHT, 8),
    (CMD_SET_INPUT_TORQUE, TORQUE_RIGHT, 8),
    (CMD_CLEAR_ERRORS, CLEAR_ERRORS_RIGHT, ANY_LENGTH),
    (CMD_SET_LIMITS, SET_LIMITS_RIGHT, 8),
    (CMD_GET_MOTOR_ERROR, MOTOR_ERROR_RIGHT, 8),
    (CMD_GET_ENCODER_ERROR, ENCODER_ERROR_RIGHT, 8),
    (CMD_GET_SENSORLESS_ERROR, SENSORLESS_ERROR_RIGHT, 8),
    (CMD_GET_ENCODER_COUNT, ENCODER_COUNT_RIGHT, 8),
    (CMD_GET_IQ, IQ_RIGHT, 8),
    (CMD_GET_SENSORLESS_ESTIMATES, SENSORLESS_ESTIMATES_RIGHT, 8),
    (CMD_GET_BUS_VOLTAGE_CURRENT, BUS_VOLTAGE_CURRENT_RIGHT, 8),
    (CMD_GET_CONTROLLER_ERROR, CONTROLLER_ERROR_RIGHT, 8),
)
_FIRMWARE_FRAMES: Final = (
    (CMD_CONTROLLER_STATUS, CONTROLLER_STATUS, 8),
    (CMD_TRACKING_ERROR, TRACKING_ERROR, 8),
    (CMD_ESTIMATOR_HEALTH, ESTIMATOR_HEALTH, 8),
    (CMD_CONTROLLER_TIMING, CONTROLLER_TIMING, 8),
    (CMD_CONTROLLER_INSTANT, CONTROLLER_INSTANT, 8),
)
_SIM_FRAMES: Final = (
    (CMD_SIM_POSE_XY, SIM_POSE_XY, 8),
    (CMD_SIM_POSE_PHI, SIM_POSE_PHI, 8),
)


class FrameClassifier:
    """Maps an incoming frame to a kind (``ENCODER_RIGHT``, ``TORQUE_LEFT``, ...) with a
    preallocated 2048-entry table, so a receive path is one index and one unpack::

        kind = classify(msg.arbitration_id, len(msg.data))
        if kind == ENCODER_RIGHT:
            v = decode_encoder_estimates_checked(msg.data)

    Unknown ids give :data:`UNKNOWN`; a known id with the wrong DLC gives
    :data:`BAD_LENGTH`. Node ids are configurable (``right``/``left``); the DBC names
    nodes 0 and 1. The caller filters extended/remote/error frames, or uses
    :meth:`classify_message`, which does.
    """

    __slots__ = ("_dlc", "_kind", "ids", "left", "right")

    def __init__(
        self,
        right: int = AXIS_RIGHT,
        left: int = AXIS_LEFT,
        firmware: int = FIRMWARE_NODE,
        sim: int = SIM_NODE,
    ) -> None:
        nodes = (right, left, firmware, sim)
        if len(set(nodes)) != 4:
            raise ValueError(f"node ids must be distinct, got {nodes}")
        self.right = right
        self.left = left
        self._kind: list[int] = [UNKNOWN] * 2048
        self._dlc: list[int] = [ANY_LENGTH] * 2048
        #: kind -> arbitration id (0 for UNKNOWN / BAD_LENGTH)
        self.ids: list[int] = [0] * N_KINDS
        for cmd, kind, dlc in _AXIS_FRAMES:
            self._add(arbitration_id(right, cmd), kind, dlc)
            self._add(arbitration_id(left, cmd), kind + 1, dlc)
        for cmd, kind, dlc in _FIRMWARE_FRAMES:
            self._add(arbitration_id(firmware, cmd), kind, dlc)
        for cmd, kind, dlc in _SIM_FRAMES:
            self._add(arbitration_id(sim, cmd), kind, dlc)

    def _add(self, arb_id: int, kind: int, dlc: int) -> None:
        self._kind[arb_id] = kind
        self._dlc[arb_id] = dlc
        self.ids[kind] = arb_id

    def classify(self, arb_id: int, dlc: int) -> int:
        """Kind of a standard data frame with id ``arb_id`` and ``dlc`` payload bytes."""
        if 0 <= arb_id < 2048:
            exp = self._dlc[arb_id]
            if exp == dlc or exp < 0:
                return self._kind[arb_id]
            return BAD_LENGTH
        return UNKNOWN

    def classify_message(self, msg: can.Message) -> int:
        """Kind of a :class:`can.Message`: extended, remote and error frames are UNKNOWN."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return UNKNOWN
        return self.classify(msg.arbitration_id, len(msg.data))

    def axis_id(self, side: int, cmd: int) -> int:
        """Arbitration id of axis command ``cmd`` for side 0 (right) or 1 (left)."""
        return arbitration_id(self.left if side else self.right, cmd)


def acceptance_filters(ids: list[int] | tuple[int, ...]) -> list[dict[str, int | bool]]:
    """python-can ``can_filters`` accepting exactly these standard ids (mask 0x7FF).

    Like a CAN controller's hardware acceptance filters: a node opens its bus with the
    ids it consumes, and the interface (the kernel for SocketCAN, the server for the
    embedded bus) drops the rest before the node sees them.
    """
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(set(ids))]


def firmware_rx_ids(cls: FrameClassifier) -> list[int]:
    """Ids the firmware consumes: both axes' heartbeats and encoder estimates, and the
    replies its pre-flight asks for (motor and encoder errors, bus voltage)."""
    kinds = (HEARTBEAT_RIGHT, ENCODER_RIGHT, MOTOR_ERROR_RIGHT, ENCODER_ERROR_RIGHT,
             BUS_VOLTAGE_CURRENT_RIGHT)  # fmt: skip
    return [cls.ids[k + side] for k in kinds for side in (0, 1)]


def emulator_rx_ids(cls: FrameClassifier) -> list[int]:
    """Ids the emulated axes consume: their commands, and (RTR) Get_ requests."""
    kinds = (ESTOP_RIGHT, SET_AXIS_STATE_RIGHT, SET_CONTROLLER_MODE_RIGHT, TORQUE_RIGHT,
             CLEAR_ERRORS_RIGHT, SET_LIMITS_RIGHT, ENCODER_RIGHT, MOTOR_ERROR_RIGHT,
             ENCODER_ERROR_RIGHT, SENSORLESS_ERROR_RIGHT, ENCODER_COUNT_RIGHT, IQ_RIGHT,
             SENSORLESS_ESTIMATES_RIGHT, BUS_VOLTAGE_CURRENT_RIGHT,
             CONTROLLER_ERROR_RIGHT)  # fmt: skip
    return [cls.ids[k + side] for k in kinds for side in (0, 1)]


#: the default classifier (nodes 0/1/0x10/0x11) and its bound method
DEFAULT_CLASSIFIER: Final = FrameClassifier()
classify = DEFAULT_CLASSIFIER.classify
classify_message = DEFAULT_CLASSIFIER.classify_message


def kind_name(kind: int) -> str:
    """Name of a kind, e.g. ``'ENCODER_LEFT'`` (``'?<n>'`` if out of range)."""
    return KIND_NAMES[kind] if 0 <= kind < N_KINDS else f"?{kind}"
