"""Truthful names for what a CAN log holds: frame kinds and the channel it was on."""

from __future__ import annotations

import can

from protocol import framekinds, frametable

#: names of the firmware's remote (RTR) requests for an axis' Get_ values: its
#: estimates at each deadline, and the pre-flight's errors and bus voltage (every Get_
#: whose reply is a kind of framekinds', named after the reply)
RTR_NAMES = {
    framekinds.ENCODER_RIGHT: "RTR_GET_ENCODER_ESTIMATES_RIGHT",
    framekinds.ENCODER_LEFT: "RTR_GET_ENCODER_ESTIMATES_LEFT",
    **{
        kind: f"RTR_GET_{framekinds.kind_name(kind)}"
        for kind in range(framekinds.MOTOR_ERROR_RIGHT, framekinds.CONTROLLER_ERROR_LEFT + 1)
    },
}


def frame_name(
    msg: can.Message, classifier: framekinds.FrameClassifier = framekinds.DEFAULT_CLASSIFIER
) -> str:
    """Kind of a logged frame by name; an RTR Get_Encoder_Estimates is named as one."""
    if msg.is_remote_frame and not msg.is_extended_id and not msg.is_error_frame:
        kind = classifier.classify(msg.arbitration_id, frametable.FRAME_LEN)
        name = RTR_NAMES.get(kind)
        if name is not None:
            return name
    return framekinds.kind_name(classifier.classify_message(msg))


def log_channel(interface: str, channel: str | None) -> str:
    """The channel field of a candump line: the bus the run actually used (the embedded
    bus's URL, ``vcan0`` for SocketCAN, ...), one token, never a made-up ``vcan0``."""
    text = str(channel) if channel else interface
    return "".join(text.split()) or interface
