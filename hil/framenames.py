"""Truthful names for what a CAN log holds: frame kinds and the channel it was on."""

from __future__ import annotations

import can

from protocol import codec

#: names of the firmware's remote (RTR) requests for an axis' Get_ values: its
#: estimates at each deadline, and the pre-flight's errors and bus voltage (every Get_
#: whose reply is a kind of codec's, named after the reply)
RTR_NAMES = {
    codec.ENCODER_RIGHT: "RTR_GET_ENCODER_ESTIMATES_RIGHT",
    codec.ENCODER_LEFT: "RTR_GET_ENCODER_ESTIMATES_LEFT",
    **{
        kind: f"RTR_GET_{codec.kind_name(kind)}"
        for kind in range(codec.MOTOR_ERROR_RIGHT, codec.CONTROLLER_ERROR_LEFT + 1)
    },
}


def frame_name(
    msg: can.Message, classifier: codec.FrameClassifier = codec.DEFAULT_CLASSIFIER
) -> str:
    """Kind of a logged frame by name; an RTR Get_Encoder_Estimates is named as one."""
    if msg.is_remote_frame and not msg.is_extended_id and not msg.is_error_frame:
        kind = classifier.classify(msg.arbitration_id, codec.FRAME_LEN)
        name = RTR_NAMES.get(kind)
        if name is not None:
            return name
    return codec.kind_name(classifier.classify_message(msg))


def log_channel(interface: str, channel: str | None) -> str:
    """The channel field of a candump line: the bus the run actually used (the embedded
    bus's URL, ``vcan0`` for SocketCAN, ...), one token, never a made-up ``vcan0``."""
    text = str(channel) if channel else interface
    return "".join(text.split()) or interface
