"""The frame table: every identifier of the dualcan wire protocol (``protocol/wmr.dbc``).

The one place the protocol's numbers live, as ODrive's ``can_simple`` is for its
firmware: node ids, command ids, ODrive's axis states, control modes and axis error
bits, the enumerations and flags of the project's own frames, how a node and a command
make an 11-bit id (:func:`arbitration_id`, :func:`split_id`), the ids of the default
nodes, and the DBC itself (:func:`load_dbc`). It is its own room because it changes
when the protocol changes (a new command, a new flag), not when the way frames are
packed (:mod:`protocol.codec`, :mod:`protocol.telemetry`) or classified
(:mod:`protocol.framekinds`) does.

* Standard 11-bit IDs, ``arbitration_id(node, cmd) = node << 5 | cmd``, little-endian,
  float32 IEEE-754 (ODrive CANSimple for the axis frames).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import TYPE_CHECKING, Final

if TYPE_CHECKING:  # pragma: no cover
    import cantools.database

DBC_PATH: Final = Path(__file__).with_name("wmr.dbc")

# --------------------------------------------------------------------------- node ids
AXIS_RIGHT: Final = 0  #: ODrive node id of the right wheel
AXIS_LEFT: Final = 1  #: ODrive node id of the left wheel
FIRMWARE_NODE: Final = 0x10  #: the dualcan firmware's project frames
SIM_NODE: Final = 0x11  #: the plant emulator's truth frames ("sim" node)
MAX_NODE: Final = 0x3F  #: 6-bit node id

# ------------------------------------------------------------------ axis command ids
CMD_HEARTBEAT: Final = 0x01
CMD_ESTOP: Final = 0x02
CMD_SET_AXIS_STATE: Final = 0x07
CMD_GET_ENCODER_ESTIMATES: Final = 0x09
CMD_SET_CONTROLLER_MODE: Final = 0x0B
CMD_SET_INPUT_TORQUE: Final = 0x0E
CMD_CLEAR_ERRORS: Final = 0x18
CMD_GET_MOTOR_ERROR: Final = 0x03
CMD_GET_ENCODER_ERROR: Final = 0x04
CMD_GET_SENSORLESS_ERROR: Final = 0x05
CMD_GET_ENCODER_COUNT: Final = 0x0A
CMD_SET_LIMITS: Final = 0x0F
CMD_GET_IQ: Final = 0x14
CMD_GET_SENSORLESS_ESTIMATES: Final = 0x15
CMD_GET_BUS_VOLTAGE_CURRENT: Final = 0x17
CMD_GET_CONTROLLER_ERROR: Final = 0x1D
#: the Get_ requests an ODrive 0.5.x answers (RTR or DLC 0) with a frame of the same id
GET_COMMANDS: Final = (CMD_GET_MOTOR_ERROR, CMD_GET_ENCODER_ERROR, CMD_GET_SENSORLESS_ERROR,
                       CMD_GET_ENCODER_ESTIMATES, CMD_GET_ENCODER_COUNT, CMD_GET_IQ,
                       CMD_GET_SENSORLESS_ESTIMATES, CMD_GET_BUS_VOLTAGE_CURRENT,
                       CMD_GET_CONTROLLER_ERROR)  # fmt: skip
# -------------------------------------------------------------- firmware command ids
CMD_CONTROLLER_STATUS: Final = 0x01
CMD_TRACKING_ERROR: Final = 0x02
CMD_ESTIMATOR_HEALTH: Final = 0x03
CMD_CONTROLLER_TIMING: Final = 0x04
CMD_CONTROLLER_INSTANT: Final = 0x05
# ------------------------------------------------------------------- sim command ids
CMD_SIM_POSE_XY: Final = 0x01
CMD_SIM_POSE_PHI: Final = 0x02

# ------------------------------------------------------------- ODrive enumerations
AXIS_STATE_UNDEFINED: Final = 0
IDLE: Final = 1
CLOSED_LOOP_CONTROL: Final = 8
TORQUE_CONTROL: Final = 1  #: Control_Mode
INPUT_MODE_PASSTHROUGH: Final = 1  #: Input_Mode
# ODrive 0.5 axis error bits (Heartbeat Axis_Error)
AXIS_ERROR_NONE: Final = 0
AXIS_ERROR_INVALID_STATE: Final = 0x1
AXIS_ERROR_WATCHDOG_TIMER_EXPIRED: Final = 0x800
AXIS_ERROR_ESTOP_REQUESTED: Final = 0x4000

# ------------------------------------------------------- Controller_Status enumerations
STATE_INIT: Final = 0
STATE_STARTUP: Final = 1
STATE_RUNNING: Final = 2
STATE_FAULT: Final = 3
STATE_STOPPED: Final = 4
MODE_HCE: Final = 0
MODE_CAUTIOUS: Final = 1
MODE_DUAL: Final = 2
MODE_TNA: Final = 3
MODE_NAMES: Final = ("hce", "cautious", "dual", "tna")  #: index = Mode signal value
STATE_NAMES: Final = ("INIT", "STARTUP", "RUNNING", "FAULT", "STOPPED")

# ------------------------------------------------------------ Controller_Instant flags
INSTANT_LAW_RAN: Final = 0x1  #: the law (14)/(7) ran on the sample (clear: coasted)
INSTANT_LEARNT: Final = 0x2  #: the estimator (12) was updated at this instant
INSTANT_SATURATED_RIGHT: Final = 0x4  #: the right torque was clipped at the limit
INSTANT_SATURATED_LEFT: Final = 0x8  #: the left torque was clipped at the limit
INSTANT_FLAGS: Final = 0xF  #: every defined flag bit; others are zero on the wire
DEADLINE_WRAP: Final = 1 << 16  #: Controller_Instant's Deadline is k mod this

EMPTY: Final = b""  #: payload of Estop and Clear_Errors
FRAME_LEN: Final = 8  #: DLC of every non-empty frame


def arbitration_id(node: int, cmd: int) -> int:
    """11-bit CAN id of command ``cmd`` (5 bits) of node ``node`` (6 bits)."""
    if not (0 <= node <= MAX_NODE and 0 <= cmd <= 0x1F):
        raise ValueError(f"node must be 0..63 and cmd 0..31, got node={node} cmd={cmd}")
    return node << 5 | cmd


def split_id(arb_id: int) -> tuple[int, int]:
    """Inverse of :func:`arbitration_id`: ``(node, cmd)`` of an 11-bit id."""
    if not 0 <= arb_id <= 0x7FF:
        raise ValueError(f"not an 11-bit CAN id: {arb_id:#x}")
    return arb_id >> 5, arb_id & 0x1F


# ---------------------------------------------------------------- default-node ids
ID_HEARTBEAT_RIGHT: Final = arbitration_id(AXIS_RIGHT, CMD_HEARTBEAT)
ID_HEARTBEAT_LEFT: Final = arbitration_id(AXIS_LEFT, CMD_HEARTBEAT)
ID_ESTOP_RIGHT: Final = arbitration_id(AXIS_RIGHT, CMD_ESTOP)
ID_ESTOP_LEFT: Final = arbitration_id(AXIS_LEFT, CMD_ESTOP)
ID_SET_AXIS_STATE_RIGHT: Final = arbitration_id(AXIS_RIGHT, CMD_SET_AXIS_STATE)
ID_SET_AXIS_STATE_LEFT: Final = arbitration_id(AXIS_LEFT, CMD_SET_AXIS_STATE)
ID_ENCODER_RIGHT: Final = arbitration_id(AXIS_RIGHT, CMD_GET_ENCODER_ESTIMATES)
ID_ENCODER_LEFT: Final = arbitration_id(AXIS_LEFT, CMD_GET_ENCODER_ESTIMATES)
ID_SET_CONTROLLER_MODE_RIGHT: Final = arbitration_id(AXIS_RIGHT, CMD_SET_CONTROLLER_MODE)
ID_SET_CONTROLLER_MODE_LEFT: Final = arbitration_id(AXIS_LEFT, CMD_SET_CONTROLLER_MODE)
ID_TORQUE_RIGHT: Final = arbitration_id(AXIS_RIGHT, CMD_SET_INPUT_TORQUE)
ID_TORQUE_LEFT: Final = arbitration_id(AXIS_LEFT, CMD_SET_INPUT_TORQUE)
ID_CLEAR_ERRORS_RIGHT: Final = arbitration_id(AXIS_RIGHT, CMD_CLEAR_ERRORS)
ID_CLEAR_ERRORS_LEFT: Final = arbitration_id(AXIS_LEFT, CMD_CLEAR_ERRORS)
ID_CONTROLLER_STATUS: Final = arbitration_id(FIRMWARE_NODE, CMD_CONTROLLER_STATUS)
ID_TRACKING_ERROR: Final = arbitration_id(FIRMWARE_NODE, CMD_TRACKING_ERROR)
ID_ESTIMATOR_HEALTH: Final = arbitration_id(FIRMWARE_NODE, CMD_ESTIMATOR_HEALTH)
ID_CONTROLLER_TIMING: Final = arbitration_id(FIRMWARE_NODE, CMD_CONTROLLER_TIMING)
ID_CONTROLLER_INSTANT: Final = arbitration_id(FIRMWARE_NODE, CMD_CONTROLLER_INSTANT)
ID_SIM_POSE_XY: Final = arbitration_id(SIM_NODE, CMD_SIM_POSE_XY)
ID_SIM_POSE_PHI: Final = arbitration_id(SIM_NODE, CMD_SIM_POSE_PHI)


@functools.cache
def load_dbc() -> cantools.database.Database:
    """The parsed ``protocol/wmr.dbc`` (strict), cached: treat it as read-only."""
    import cantools  # not needed on the hot path; keeps `import protocol.frametable` light

    db = cantools.database.load_file(DBC_PATH, strict=True)
    assert isinstance(db, cantools.database.Database)
    return db
