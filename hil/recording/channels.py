"""The channels of a dualcan recording and of the live view (docs/visualising.md).

One set of topics, schemas and encodings for ``run.mcap`` (:mod:`hil.recording.writer`)
and the live Foxglove WebSocket server (:mod:`hil.recording.live`), written with the
``foxglove-sdk`` package (the ``viz`` extra):

=========================  ==========================  ==========  ===========================
topic                      schema                      encoding    what
=========================  ==========================  ==========  ===========================
``/can/frames``            ``dualcan.CanFrame``        json        every frame of can.log
``/can/<DBC message>``     ``dualcan.<DBC message>``   json        signals decoded by wmr.dbc
``/pose/true``             ``foxglove.PoseInFrame``    protobuf    the emulator's true pose
``/pose/odometry``         ``foxglove.PoseInFrame``    protobuf    the firmware's odometry p_k
``/pose/reference``        ``foxglove.PoseInFrame``    protobuf    the virtual vehicle p_r,k
``/tf``                    ``foxglove.FrameTransform`` protobuf    world → robot (true pose)
``/scene/paths``           ``foxglove.SceneUpdate``    protobuf    reference and driven paths
``/controller/step``       ``dualcan.ControllerStep``  json        the core's per-step values
``/truth/step``            ``dualcan.TruthStep``       json        true pose error and cost
=========================  ==========================  ==========  ===========================

All poses and lines are in the frame ``world`` (x, y in metres, z = 0, yaw φ). Log
times are on one timeline, the firmware's grid (:func:`grid_time_ns`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import can

WORLD = "world"
ROBOT = "robot"
T_FRAMES = "/can/frames"
T_TRUE, T_ODOM, T_REF = "/pose/true", "/pose/odometry", "/pose/reference"
T_TF, T_SCENE = "/tf", "/scene/paths"
T_STEP, T_TRUTH = "/controller/step", "/truth/step"

_NUM = {"type": "number"}
_INT = {"type": "integer"}


def grid_time_ns(k: int, t0_ns: int, T: float) -> int:
    """Log time of instant k on the firmware's grid: t0 + k·T [ns].

    Lockstep: t0 = 0, so this is sim time. Realtime: t0 is the loop's first deadline
    on the wall clock, Unix ns (:func:`log_origin_ns`).
    """
    return int(t0_ns) + round(k * T * 1e9)


def log_origin_ns(clock: str, t0_ns: int, clock_offset_ns: int) -> int:
    """t0 of the log times. Lockstep: the loop's t0 (0: sim time). Realtime: the loop's
    first deadline (``loop.t0_ns``, monotonic) moved onto the wall clock with the offset
    the firmware measured (wall − monotonic), so a viewer shows the date of the run."""
    return int(t0_ns) + (int(clock_offset_ns) if clock == "realtime" else 0)


def _object(name: str, props: dict[str, Any], doc: str) -> dict[str, Any]:
    return {"title": name, "description": doc, "type": "object", "properties": props}


CAN_FRAME_SCHEMA = _object(
    "dualcan.CanFrame",
    {
        "timestamp": {**_NUM, "description": "capture time as in can.log [s]"},
        "id": {**_INT, "description": "arbitration id"},
        "extended": {"type": "boolean"},
        "remote": {"type": "boolean"},
        "error": {"type": "boolean"},
        "dlc": _INT,
        "data": {"type": "array", "items": _INT, "description": "payload bytes 0..255"},
        "direction": {"type": "string", "enum": ["rx", "tx"], "description": "as in can.log"},
        "channel": {"type": "string"},
        "step": {
            **_INT,
            "description": "the instant k the frame was placed on (-1: "
            "recorded while a realtime run went, before the grid was known)",
        },
    },
    "One CAN frame, bit for bit as in can.log.",
)

_PAIR = {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2}
STEP_SCHEMA = _object(
    "dualcan.ControllerStep",
    {
        "k": _INT,
        "t": {**_NUM, "description": "k·T [s]"},
        "e": {"type": "array", "items": _NUM, "description": "e_k (e1, e2, e3) [m, m, rad]"},
        "error_norm": {**_NUM, "description": "‖e_k‖"},
        "nu": {**_PAIR, "description": "ν_k (right, left) [rad/s]"},
        "nu_c": {**_PAIR, "description": "ν_c,k of (6) [rad/s]"},
        "tau": {**_PAIR, "description": "τ_k (right, left) [N·m]"},
        "G_hat": {**_PAIR, "description": "(ĝ1, ĝ2) of Ĝ_k (10)"},
        "trace_P": _NUM,
        "innovation": _PAIR,
        "innovation_norm": _NUM,
        "lateness_us": {**_NUM, "description": "wake-up lateness [µs] (0 in lockstep)"},
        "misses": {**_INT, "description": "deadline misses so far"},
        "saturated": {"type": "boolean", "description": "a wheel torque at the limit"},
    },
    "What the controller core computed at instant k.",
)
TRUTH_SCHEMA = _object(
    "dualcan.TruthStep",
    {
        "k": _INT,
        "pose": {"type": "array", "items": _NUM, "description": "true (x, y, φ)"},
        "error_norm": {**_NUM, "description": "‖p_r,k − p_k‖, heading wrapped (the cost term)"},
        "cost": {**_NUM, "description": "the paper's cost accumulated up to k"},
    },
    "The emulator's float64 truth at instant k and the paper's cost.",
)


def dbc_schema(msg: Any) -> dict[str, Any]:
    """JSON schema of one cantools DBC message: its signals, numbers, with units."""
    props = {
        s.name: {**_NUM, "description": f"{s.comment or ''} [{s.unit or '-'}]".strip()}
        for s in msg.signals
    }
    return _object(f"dualcan.{msg.name}", props, msg.comment or msg.name)


def yaw_quaternion(phi: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by φ about z."""
    return 0.0, 0.0, math.sin(phi / 2.0), math.cos(phi / 2.0)


def frame_message(msg: can.Message, step: int) -> dict[str, Any]:
    """The ``dualcan.CanFrame`` of one python-can message."""
    return {
        "timestamp": float(msg.timestamp),
        "id": int(msg.arbitration_id),
        "extended": bool(msg.is_extended_id),
        "remote": bool(msg.is_remote_frame),
        "error": bool(msg.is_error_frame),
        "dlc": int(msg.dlc),
        "data": list(bytes(msg.data)),
        "direction": "rx" if msg.is_rx else "tx",
        "channel": str(msg.channel) if msg.channel is not None else "",
        "step": int(step),
    }


def message_from_frame(d: dict[str, Any]) -> can.Message:
    """The python-can message of a ``dualcan.CanFrame`` (inverse of :func:`frame_message`)."""
    return can.Message(
        timestamp=float(d["timestamp"]),
        arbitration_id=int(d["id"]),
        is_extended_id=bool(d["extended"]),
        is_remote_frame=bool(d["remote"]),
        is_error_frame=bool(d["error"]),
        dlc=int(d["dlc"]),
        data=bytes(d["data"]),
        is_rx=d["direction"] == "rx",
        channel=d.get("channel") or None,
    )


class VizChannels:
    """The channels above on one foxglove-sdk context (an MCAP file or a server)."""

    def __init__(self, context: Any) -> None:
        import foxglove
        from foxglove.channels import FrameTransformChannel, PoseInFrameChannel, SceneUpdateChannel

        from protocol.frametable import load_dbc

        self._fg = foxglove
        self.ctx = context
        self.dbc = load_dbc()
        self.frames = self._json(T_FRAMES, CAN_FRAME_SCHEMA)
        self.decoded: dict[int, Any] = {}
        for m in self.dbc.messages:
            if m.signals:
                self.decoded[m.frame_id] = self._json(f"/can/{m.name}", dbc_schema(m))
        self.poses = {t: PoseInFrameChannel(t, context=context) for t in (T_TRUE, T_ODOM, T_REF)}
        self.tf = FrameTransformChannel(T_TF, context=context)
        self.scene = SceneUpdateChannel(T_SCENE, context=context)
        self.step = self._json(T_STEP, STEP_SCHEMA)
        self.truth = self._json(T_TRUTH, TRUTH_SCHEMA)

    def _json(self, topic: str, schema: dict[str, Any]) -> Any:
        fg = self._fg
        sch = fg.Schema(
            name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
        )
        return fg.Channel(topic, schema=sch, message_encoding="json", context=self.ctx)

    # ---------------------------------------------------------------- logging
    def log_frame(self, msg: can.Message, step: int, t_ns: int) -> None:
        """The raw frame and, when wmr.dbc knows it, its decoded signals. A channel
        nobody listens to (a live view without subscribers) costs nothing."""
        if self.frames.has_sinks():
            self.frames.log(frame_message(msg, step), log_time=t_ns)
        ch = self.decoded.get(msg.arbitration_id)
        if ch is None or not ch.has_sinks():
            return
        if not msg.is_remote_frame and not msg.is_extended_id:
            try:
                sig = self.dbc.decode_message(msg.arbitration_id, bytes(msg.data),
                                              decode_choices=False)  # fmt: skip
            except Exception:  # a malformed frame stays raw only
                return
            if isinstance(sig, dict):
                ch.log({k: float(v) for k, v in sig.items()}, log_time=t_ns)  # type: ignore[arg-type]

    def _pose(self, x: float, y: float, phi: float, t_ns: int) -> Any:
        from foxglove import messages as m

        qx, qy, qz, qw = yaw_quaternion(phi)
        return m.PoseInFrame(
            timestamp=m.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000),
            frame_id=WORLD,
            pose=m.Pose(
                position=m.Vector3(x=x, y=y, z=0.0),
                orientation=m.Quaternion(x=qx, y=qy, z=qz, w=qw),
            ),
        )

    def log_pose(self, topic: str, pose: Sequence[float] | Any, t_ns: int) -> None:
        x, y, phi = float(pose[0]), float(pose[1]), float(pose[2])
        self.poses[topic].log(self._pose(x, y, phi, t_ns), log_time=t_ns)
        if topic == T_TRUE:
            from foxglove import messages as m

            qx, qy, qz, qw = yaw_quaternion(phi)
            self.tf.log(
                m.FrameTransform(
                    timestamp=m.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000),
                    parent_frame_id=WORLD,
                    child_frame_id=ROBOT,
                    translation=m.Vector3(x=x, y=y, z=0.0),
                    rotation=m.Quaternion(x=qx, y=qy, z=qz, w=qw),
                ),
                log_time=t_ns,
            )

    def log_paths(self, paths: dict[str, Any], t_ns: int) -> None:
        """One SceneUpdate: a line strip per named (n, 2) array of (x, y) [m]."""
        from foxglove import messages as m

        colours = {"reference": (0.2, 0.5, 1.0), "driven": (1.0, 0.4, 0.1)}
        ts = m.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)
        entities = []
        for name, xy in paths.items():
            r, g, b = colours.get(name, (0.6, 0.6, 0.6))
            pts = [m.Point3(x=float(p[0]), y=float(p[1]), z=0.0) for p in xy]
            line = m.LinePrimitive(
                type=m.LinePrimitiveLineType.LineStrip, thickness=2.0, scale_invariant=True,
                points=pts, color=m.Color(r=r, g=g, b=b, a=1.0),
            )  # fmt: skip
            entities.append(m.SceneEntity(timestamp=ts, frame_id=WORLD, id=name, lines=[line]))
        self.scene.log(m.SceneUpdate(entities=entities), log_time=t_ns)
