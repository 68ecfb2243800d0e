"""Synthetic CAN logs for the replay tests, as the firmware node would write them.

:func:`synthetic_frames`, a lockstep session; :func:`synthetic_realtime`, a realtime
one with remote requests, a lagging node and a stall; :func:`write_log` writes either.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import can

from firmware.core.controller import Controller
from hil.replay.settings import Settings, build_controller_config, resolve_settings
from protocol import codec, frametable, telemetry


def msg(arb_id: int, data: bytes | bytearray, t: float) -> can.Message:
    return can.Message(arbitration_id=arb_id, is_extended_id=False, data=bytes(data), timestamp=t)


def synthetic_frames(
    n: int,
    *,
    seed: int = 0,
    pre_stop_pair: bool = True,
    bad_estimate_at: int | None = None,
    lose_torque_at: int | None = None,
    idle_stream: int = 0,
    stop_answered: bool = False,
) -> list[can.Message]:
    """A lockstep session as the firmware node produces it, torques from the real core.

    Start-up (mode, zero torques, CLOSED_LOOP), n cycles of (estimates, torques) with
    a slowly accelerating robot, then the next estimate pair and the safe stop (zero
    torques, IDLE). ``bad_estimate_at``: a NaN estimate the node drops, before the
    real one of that cycle. ``lose_torque_at``: that cycle's torque frames are lost.
    ``idle_stream``: that many cyclic estimate pairs of the drives still IDLE logged
    after the CLOSED_LOOP request, then both axes' heartbeats confirming closed loop
    (the drives' stream from power-on: the emulator had not yet handled the request).
    ``stop_answered``: the emulator steps on the safe stop's zero torques and its next
    estimate pair is logged before the IDLE request.
    """
    st, _ = resolve_settings("/nonexistent/x.log", mode="dual", seed=seed)
    ctrl = Controller(build_controller_config(st))
    t = [0.0]

    def at() -> float:
        t[0] += 0.001
        return t[0]

    out: list[can.Message] = []
    buf = bytearray(8)
    out.append(msg(frametable.ID_SET_CONTROLLER_MODE_RIGHT, codec.encode_set_controller_mode(
        bytearray(8), frametable.TORQUE_CONTROL, frametable.INPUT_MODE_PASSTHROUGH),
        at()))  # fmt: skip
    for arb in (frametable.ID_TORQUE_RIGHT, frametable.ID_TORQUE_LEFT):
        out.append(msg(arb, codec.encode_input_torque(buf, 0.0), at()))
    for arb in (frametable.ID_SET_AXIS_STATE_RIGHT, frametable.ID_SET_AXIS_STATE_LEFT):
        out.append(msg(arb, codec.encode_set_axis_state(buf, frametable.CLOSED_LOOP_CONTROL), at()))
    for j in range(idle_stream):
        for arb in (frametable.ID_ENCODER_RIGHT, frametable.ID_ENCODER_LEFT):
            out.append(msg(arb, codec.encode_encoder_estimates(buf, 0.0, 0.0), at()))
        if j == 0:
            for arb in (frametable.ID_HEARTBEAT_RIGHT, frametable.ID_HEARTBEAT_LEFT):
                out.append(msg(arb, codec.encode_heartbeat(buf, 0, frametable.IDLE), at()))
    if idle_stream:
        for arb in (frametable.ID_HEARTBEAT_RIGHT, frametable.ID_HEARTBEAT_LEFT):
            out.append(
                msg(arb, codec.encode_heartbeat(buf, 0, frametable.CLOSED_LOOP_CONTROL), at())
            )
    pos = [0.0, 0.0]
    for k in range(n + 1):
        vel = (0.02 * k + 0.001 * math.sin(k), 0.019 * k)
        pos = [codec.f32(pos[0] + vel[0] * 0.05), codec.f32(pos[1] + vel[1] * 0.05)]
        v = (codec.f32(vel[0]), codec.f32(vel[1]))
        if k == bad_estimate_at:
            out.append(msg(frametable.ID_ENCODER_LEFT, codec.encode_encoder_estimates(
                buf, math.nan, 0.0), at()))  # fmt: skip
        for side, arb in enumerate((frametable.ID_ENCODER_RIGHT, frametable.ID_ENCODER_LEFT)):
            out.append(msg(arb, codec.encode_encoder_estimates(buf, pos[side], v[side]), at()))
        if k == n:
            break  # the firmware has done its n cycles: safe stop follows
        tau = ctrl.step(pos[0], pos[1], v[0], v[1])
        if k != lose_torque_at:
            out.append(
                msg(frametable.ID_TORQUE_RIGHT, codec.encode_input_torque(buf, tau[0]), at())
            )
            out.append(msg(frametable.ID_TORQUE_LEFT, codec.encode_input_torque(buf, tau[1]), at()))
    stop = [
        msg(frametable.ID_TORQUE_RIGHT, codec.encode_input_torque(buf, 0.0), at()),
        msg(frametable.ID_TORQUE_LEFT, codec.encode_input_torque(buf, 0.0), at()),
        *(
            msg(arb, codec.encode_encoder_estimates(buf, pos[side] + 0.001, 0.0), at())
            for side, arb in enumerate((frametable.ID_ENCODER_RIGHT, frametable.ID_ENCODER_LEFT))
            if stop_answered
        ),
        msg(
            frametable.ID_SET_AXIS_STATE_RIGHT,
            codec.encode_set_axis_state(buf, frametable.IDLE),
            at(),
        ),
        msg(
            frametable.ID_SET_AXIS_STATE_LEFT,
            codec.encode_set_axis_state(buf, frametable.IDLE),
            at(),
        ),
    ]
    if pre_stop_pair:
        return out + stop
    # the other race: the last estimate pair is logged after the safe stop
    return out[:-2] + stop + out[-2:]


def write_log(path: Path, frames: list[can.Message]) -> Path:
    with can.Logger(str(path)) as w:
        for m in frames:
            w.on_message_received(m)
    return path


def unlimited(st: Settings) -> Settings:
    """``st`` as a run with ``--hardware none`` (no torque saturation)."""
    return dataclasses.replace(st, hardware="none")


def synthetic_realtime(seed: int = 0, lag_at=(3, 11), skip_after: int = 6) -> list[can.Message]:
    """A realtime session: cyclic estimates every 10 ms, RTR requests at each deadline
    and their answers, torques. The node uses the answers, except at ``lag_at``
    cycles, where it had not read past the last estimate before its requests; the two
    deadlines after ``skip_after`` are skipped (a stall). No drive limits: saturated
    torques cannot identify their inputs (docs/hardware.md)."""
    st, _ = resolve_settings("/nonexistent/x.log", mode="dual", seed=seed)
    ctrl = Controller(build_controller_config(unlimited(st)))
    T, t0 = 0.05, 100.0
    buf = bytearray(8)

    def enc(side: int, t: float) -> can.Message:
        vel = 0.5 + 0.3 * math.sin(3 * t + side)
        pos = 0.5 * (t - t0) + 0.1 * side
        return msg((frametable.ID_ENCODER_RIGHT, frametable.ID_ENCODER_LEFT)[side],
                    codec.encode_encoder_estimates(buf, pos, vel), t)  # fmt: skip

    out = [
        msg(frametable.ID_TORQUE_RIGHT, codec.encode_input_torque(buf, 0.0), t0 - 0.2),
        msg(frametable.ID_TORQUE_LEFT, codec.encode_input_torque(buf, 0.0), t0 - 0.2),
        msg(
            frametable.ID_SET_AXIS_STATE_RIGHT,
            codec.encode_set_axis_state(buf, frametable.CLOSED_LOOP_CONTROL),
            t0 - 0.2,
        ),
    ]
    out += [enc(s, t0 - 0.01 + 0.0001 * s) for s in (0, 1)]
    ks = [k for k in range(20) if not skip_after < k <= skip_after + 2]
    last = -1
    for k in ks:
        d = t0 + k * T
        if last >= 0 and k > last + 1:
            ctrl.skip(k - last - 1)
        last = k
        rtr = [can.Message(arbitration_id=a, is_extended_id=False, is_remote_frame=True,
                           dlc=8, timestamp=d + 0.0010)
               for a in (frametable.ID_ENCODER_RIGHT, frametable.ID_ENCODER_LEFT)]  # fmt: skip
        answers = [enc(0, d + 0.0015), enc(1, d + 0.0017)]
        before = [m for m in out if not m.is_remote_frame and m.arbitration_id in
                  (frametable.ID_ENCODER_RIGHT, frametable.ID_ENCODER_LEFT)]  # fmt: skip
        used = before[-2:] if k in lag_at else answers
        vals = {m.arbitration_id: codec.decode_encoder_estimates(m.data) for m in used}
        (pr, vr), (pl, vl) = vals[frametable.ID_ENCODER_RIGHT], vals[frametable.ID_ENCODER_LEFT]
        tau = ctrl.step(pr, pl, vr, vl)
        out += rtr + answers
        out.append(
            msg(frametable.ID_TORQUE_RIGHT, codec.encode_input_torque(buf, tau[0]), d + 0.003)
        )
        out.append(
            msg(frametable.ID_TORQUE_LEFT, codec.encode_input_torque(buf, tau[1]), d + 0.0031)
        )
        for m in range(1, 5):  # the drives' cyclic estimates until the next deadline
            out += [enc(s, d + 0.01 * m + 0.0001 * s) for s in (0, 1)]
    return out


#: one planned realtime instant: (k, reason, which estimates the node ran on:
#: "reply" the RTR answers, "race" cyclic estimates stamped just after its request)
Plan = tuple[int, int, str]


def instant_plan(k0: int = 0) -> list[Plan]:
    """Instants with every kind of decision: first, regular, a cyclic estimate that
    raced the reply, a stale sample (coasted) and the one after it, a stall that
    skips two deadlines, late torque, irregular spacing."""
    from firmware.sampling import (
        FIRST,
        LATE_TORQUE,
        REGULAR,
        SKIPPED,
        SPACING,
        STALE_PREVIOUS,
        STALE_SAMPLE,
    )

    reasons = [FIRST, REGULAR, REGULAR, REGULAR, STALE_SAMPLE, STALE_PREVIOUS, REGULAR,
               SKIPPED, REGULAR, LATE_TORQUE, SPACING, REGULAR, REGULAR, REGULAR]  # fmt: skip
    ks = [0, 1, 2, 3, 4, 5, 6, 9, 10, 11, 12, 13, 14, 15]
    use = ["reply"] * len(ks)
    use[2] = use[8] = use[12] = "race"
    return [(k0 + k, r, u) for k, r, u in zip(ks, reasons, use)]


def synthetic_instants(plan: list[Plan], seed: int = 0) -> list[can.Message]:
    """A realtime session as the node writes it, with its Controller_Instant frames.

    Start-up, two zero-torque keep-alive pairs before the first deadline, then per
    planned instant: the drives' cyclic estimates, the RTR requests, their answers,
    the torque pair from the real core (run by the node's policy) and the
    Controller_Instant naming the estimates it ran on; then the safe stop. No drive
    limits (a clipped torque would hide a changed controller)."""
    from firmware.sampling import control_instant, instant_flags, skip_to

    st, _ = resolve_settings("/nonexistent/x.log", mode="dual", seed=seed)
    ctrl = Controller(build_controller_config(unlimited(st)))
    T, t0 = 0.05, 100.0
    buf = bytearray(8)
    ids = (frametable.ID_ENCODER_RIGHT, frametable.ID_ENCODER_LEFT)

    def enc(side: int, t: float) -> can.Message:
        vel = 0.5 + 0.3 * math.sin(3 * t + side)
        pos = 0.5 * (t - t0) + 0.1 * side
        return msg(ids[side], codec.encode_encoder_estimates(buf, pos, vel), t)

    def torques(tau: tuple[float, float], t: float) -> list[can.Message]:
        r = msg(frametable.ID_TORQUE_RIGHT, codec.encode_input_torque(buf, tau[0]), t)
        return [r, msg(frametable.ID_TORQUE_LEFT, codec.encode_input_torque(buf, tau[1]), t + 1e-4)]

    out = [msg(a, codec.encode_set_axis_state(buf, frametable.CLOSED_LOOP_CONTROL), t0 - 0.3)
           for a in (frametable.ID_SET_AXIS_STATE_RIGHT,
                     frametable.ID_SET_AXIS_STATE_LEFT)]  # fmt: skip
    out += [enc(s, t0 - 0.25 + 1e-4 * s) for s in (0, 1)]
    out += torques((0.0, 0.0), t0 - 0.2) + torques((0.0, 0.0), t0 - 0.1)
    last = -1
    for k, reason, use in plan:
        d = t0 + (k - plan[0][0]) * T
        race = [enc(s, d + 0.0009 + 1e-5 * s) for s in (0, 1)]
        rtr = [can.Message(arbitration_id=a, is_extended_id=False, is_remote_frame=True,
                           dlc=8, timestamp=d + 0.0010) for a in ids]  # fmt: skip
        answers = [enc(s, d + 0.0015 + 2e-4 * s) for s in (0, 1)]
        used = race if use == "race" else answers
        vals = [codec.decode_encoder_estimates(m.data) for m in used]
        skip_to(ctrl, k, last)
        last = k
        tau = control_instant(ctrl, reason, vals[0][0], vals[1][0], vals[0][1], vals[1][1])
        out += race + rtr + answers + torques(tau, d + 0.003)
        digests = [telemetry.sample_digest(m.data) for m in used]
        frame = telemetry.encode_controller_instant(
            bytearray(8), k, reason, instant_flags(ctrl, reason), *digests
        )
        out.append(msg(frametable.ID_CONTROLLER_INSTANT, frame, d + 0.0032))
        for m in range(1, 5):  # the drives' cyclic estimates until the next deadline
            out += [enc(s, d + 0.01 * m + 0.0001 * s) for s in (0, 1)]
    t_end = t0 + (plan[-1][0] - plan[0][0] + 1) * T
    out += torques((0.0, 0.0), t_end)
    out += [msg(a, codec.encode_set_axis_state(buf, frametable.IDLE), t_end + 1e-3)
            for a in (frametable.ID_SET_AXIS_STATE_RIGHT,
                     frametable.ID_SET_AXIS_STATE_LEFT)]  # fmt: skip
    return out
