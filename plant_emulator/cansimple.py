"""What an ODrive accepts on CANSimple, for the emulated axes.

ODrive's firmware (``Firmware/communication/can/can_simple.cpp``, 0.5.x) subscribes to
every command id of its node (mask ``0x7E0``) and never checks a command's DLC: a
setter reads its signals at fixed offsets of the 8-byte receive buffer, and a
``Get_`` request is answered when it is a remote frame or has DLC 0. ODrive's own
examples send ``Set_Axis_State`` as ``struct.pack('<I', 8)`` (DLC 4) and
``Set_Input_Torque`` as ``struct.pack('<f', t)`` (DLC 4).

The emulator accepts a command whose DLC covers the signals it uses
(:data:`SIGNAL_BYTES`, from ODrive's DBC) and refuses a shorter one as bad-length:
there an ODrive would act on whatever bytes the receive buffer held, which no
client can mean. Every ``Get_`` request ODrive 0.5.x answers (:data:`frametable.GET_COMMANDS`)
is answered for a remote frame or a DLC-0 data frame, as ``do_command`` does. The
CANSimple commands the emulator does not emulate (velocity and position setpoints,
gains, trajectory limits, Get_ADC_Voltage, ...) are counted by name and otherwise
ignored; an ODrive in torque mode would still take ``Set_Input_Vel``'s and
``Set_Input_Pos``'s torque feed-forward as its torque setpoint: docs/protocol.md,
"ODrive's own clients".
"""

from __future__ import annotations

from typing import Final

from protocol import framekinds, frametable

#: CANSimple command id -> ODrive's name for it (can_simple.hpp, firmware 0.5).
ODRIVE_COMMANDS: Final[dict[int, str]] = {
    0x00: "CANOpen_NMT",
    0x01: "Heartbeat",
    0x02: "Estop",
    0x03: "Get_Motor_Error",
    0x04: "Get_Encoder_Error",
    0x05: "Get_Sensorless_Error",
    0x06: "Set_Axis_Node_ID",
    0x07: "Set_Axis_State",
    0x08: "Set_Axis_Startup_Config",
    0x09: "Get_Encoder_Estimates",
    0x0A: "Get_Encoder_Count",
    0x0B: "Set_Controller_Mode",
    0x0C: "Set_Input_Pos",
    0x0D: "Set_Input_Vel",
    0x0E: "Set_Input_Torque",
    0x0F: "Set_Limits",
    0x10: "Start_Anticogging",
    0x11: "Set_Traj_Vel_Limit",
    0x12: "Set_Traj_Accel_Limits",
    0x13: "Set_Traj_Inertia",
    0x14: "Get_IQ",
    0x15: "Get_Sensorless_Estimates",
    0x16: "Reboot",
    0x17: "Get_Bus_Voltage_Current",
    0x18: "Clear_Errors",
    0x19: "Set_Linear_Count",
    0x1A: "Set_Pos_Gain",
    0x1B: "Set_Vel_Gains",
    0x1C: "Get_ADC_Voltage",
    0x1D: "Get_Controller_Error",
}

#: emulated command -> bytes its signals cover (ODrive's DBC): a DLC from this to 8
#: is accepted; the bytes beyond are ignored, as on an ODrive.
SIGNAL_BYTES: Final[dict[int, int]] = {
    frametable.CMD_SET_AXIS_STATE: 4,  # Axis_Requested_State u32 @0
    frametable.CMD_SET_INPUT_TORQUE: 4,  # Input_Torque f32 @0
    frametable.CMD_SET_CONTROLLER_MODE: 8,  # Control_Mode u32 @0, Input_Mode u32 @32
    frametable.CMD_SET_LIMITS: 8,  # Velocity_Limit f32 @0, Current_Limit f32 @32
}

#: the emulated commands whose kind the classifier knows (right wheel; left is +1)
_KIND_OF_CMD: Final[dict[int, int]] = {
    frametable.CMD_SET_AXIS_STATE: framekinds.SET_AXIS_STATE_RIGHT,
    frametable.CMD_SET_INPUT_TORQUE: framekinds.TORQUE_RIGHT,
    frametable.CMD_SET_CONTROLLER_MODE: framekinds.SET_CONTROLLER_MODE_RIGHT,
    frametable.CMD_SET_LIMITS: framekinds.SET_LIMITS_RIGHT,
}

#: commands the emulator acts on (or, for the heartbeat, that are not commands)
EMULATED: Final = (
    frozenset((frametable.CMD_HEARTBEAT, frametable.CMD_ESTOP, frametable.CMD_CLEAR_ERRORS))
    | frozenset(SIGNAL_BYTES)
    | frozenset(frametable.GET_COMMANDS)
)

#: what :func:`odrive_frame` found
ACCEPT: Final = 0  #: an emulated command, padded to its DBC length: classify it again
REQUEST: Final = 1  #: a DLC-0 Get_ request: answer it like an RTR
NOT_EMULATED: Final = 2  #: a CANSimple command the emulator does not emulate: count it
REFUSE: Final = 3  #: too short for its signals, or not a CANSimple command: drop it


def _blocks(lo: int, hi: int) -> list[tuple[int, int]]:
    """[lo, hi] as aligned power-of-two blocks: (first, size)."""
    out = []
    while lo <= hi:
        size = lo & -lo if lo else 32
        while lo + size - 1 > hi:
            size //= 2
        out.append((lo, size))
        lo += size
    return out


def odrive_filters(right: int, left: int) -> list[dict[str, int | bool]]:
    """python-can ``can_filters`` for the CANSimple commands of both nodes (0x02..0x1D).

    An ODrive subscribes to its whole node (mask 0x7E0) but does nothing with 0x00
    (CANopen NMT) and 0x01 (heartbeats): leaving those out keeps a babbling node at
    id 0x000 off the emulator. Six mask filters per node.
    """
    last = max(ODRIVE_COMMANDS)
    return [
        {"can_id": node << 5 | first, "can_mask": 0x7FF & ~(size - 1), "extended": False}
        for node in (right, left)
        for first, size in _blocks(frametable.CMD_ESTOP, last)
    ]


def odrive_frame(cmd: int, dlc: int) -> int:
    """How an ODrive treats command ``cmd`` with ``dlc`` bytes that our classifier refused.

    Only called for a standard data frame addressed to one of the emulated axes whose
    (id, DLC) is not a DBC frame.
    """
    need = SIGNAL_BYTES.get(cmd)
    if need is not None:
        return ACCEPT if need <= dlc <= 8 else REFUSE
    if cmd in frametable.GET_COMMANDS:
        return REQUEST if dlc == 0 else REFUSE
    if cmd in ODRIVE_COMMANDS and cmd not in EMULATED:
        return NOT_EMULATED
    return REFUSE


def acted_on(arb_id: int, dlc: int, right: int, left: int) -> bool:
    """Whether an emulated axis acts on this standard data frame although the DBC does
    not describe it (a short setter it accepts, a DLC-0 request): not noise."""
    if arb_id >> 5 not in (right, left):
        return False
    return odrive_frame(arb_id & 0x1F, dlc) in (ACCEPT, REQUEST)


def refused_lengths(cmd: int) -> range:
    """The DLCs below 8 that the emulated axes refuse for ``cmd`` as bad-length."""
    return range(0, SIGNAL_BYTES.get(cmd, 8))


def padded(data: bytes | bytearray, length: int = frametable.FRAME_LEN) -> bytes:
    """``data`` zero-padded to ``length`` bytes (the bytes the client did not send)."""
    return bytes(data).ljust(length, b"\0")


def kind_of(cmd: int, side: int) -> int:
    """Classifier kind of emulated setter ``cmd`` for side 0 (right) or 1 (left)."""
    return _KIND_OF_CMD[cmd] + side
