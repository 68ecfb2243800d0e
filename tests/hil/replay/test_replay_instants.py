"""Realtime replay on the firmware's Controller_Instant frames, on synthetic sessions:
every decision replays bit for bit, the estimates the node ran on are found by their
digest (also a cyclic estimate that raced the reply), k is unwrapped, and a missing,
corrupt or contradicting frame is named at its step."""

from __future__ import annotations

from pathlib import Path

import can
import pytest
from replaylogs import instant_plan, synthetic_instants, unlimited, write_log

from firmware.sampling import REGULAR, SKIPPED, STALE_SAMPLE
from hil.replay.engine import replay
from hil.replay.log import load_log
from hil.replay.settings import build_controller_config, resolve_settings
from hil.replay.verdict import exit_code
from protocol import codec, frametable, telemetry


def _replay(tmp_path: Path, frames: list[can.Message], seed: int = 0):  # type: ignore[no-untyped-def]
    log = write_log(tmp_path / "rt.log", frames)
    st, _ = resolve_settings(log, mode="dual", seed=seed)
    cfg = build_controller_config(unlimited(st))
    return replay(load_log(log, max_speed=200.0), cfg, "realtime")


def _instant_frames(frames: list[can.Message]) -> list[int]:
    return [i for i, m in enumerate(frames) if m.arbitration_id == frametable.ID_CONTROLLER_INSTANT]


@pytest.mark.parametrize("k0", [0, frametable.DEADLINE_WRAP - 6], ids=["k0", "wrapping"])
def test_every_decision_replays_bit_for_bit(tmp_path, k0):
    plan = instant_plan(k0)
    res = _replay(tmp_path, synthetic_instants(plan))
    assert res.exact and len(res.steps) == len(plan)
    assert not res.mismatches, [(s.k, s.why) for s in res.mismatches]
    assert [s.deadline for s in res.steps] == [k for k, _, _ in plan]  # unwrapped past 2**16
    assert [s.reason for s in res.steps] == [r for _, r, _ in plan]
    assert res.skipped_deadlines == 2
    assert exit_code(res, "realtime", strict=False) == 0
    assert any("keep-alive" in n for n in res.notes), res.notes  # the 2 zero pairs: no steps
    # a stale sample coasts: zero torques, as the node sent
    zero = codec.f32(0.0)
    coasted = [s for s in res.steps if s.reason == STALE_SAMPLE]
    assert coasted and all(s.got == (0, 0) and s.expected == [0, 0] for s in coasted), zero


def test_the_estimates_the_node_ran_on_are_found_by_their_digest(tmp_path):
    plan = instant_plan()
    frames = synthetic_instants(plan)
    res = _replay(tmp_path, frames)
    for step, (_, _, use) in zip(res.steps, plan):
        t = step.t - 0.003  # the deadline of the step
        want = 0.0009 if use == "race" else 0.0015
        # the right estimate it ran on is the one stamped at deadline + want
        stamped = [m for m in frames if m.arbitration_id == frametable.ID_ENCODER_RIGHT
                   and abs(m.timestamp - (t + want)) < 1e-7]  # fmt: skip
        assert len(stamped) == 1
        pos, vel = codec.decode_encoder_estimates(stamped[0].data)  # type: ignore[misc]
        assert (step.inputs[0], step.inputs[2]) == (pos, vel), (step.k, use)


def test_another_controller_reports_the_first_differing_step(tmp_path):
    res = _replay(tmp_path, synthetic_instants(instant_plan()), seed=1)  # another ŵ0
    assert res.mismatches and res.mismatches[0].k == 0
    assert exit_code(res, "realtime", strict=False) == 1  # exact: a difference is a regression


def _with(frames: list[can.Message], n: int, data: bytes | None) -> list[can.Message]:
    """``frames`` with the n-th Controller_Instant replaced by ``data`` (None: dropped)."""
    i = _instant_frames(frames)[n]
    if data is None:
        return frames[:i] + frames[i + 1 :]
    m = frames[i]
    bad = can.Message(arbitration_id=m.arbitration_id, is_extended_id=False, data=data,
                      timestamp=m.timestamp)  # fmt: skip
    return [*frames[:i], bad, *frames[i + 1 :]]


def _decoded(frames: list[can.Message], n: int) -> tuple[int, int, int, int, int]:
    v = telemetry.decode_controller_instant(frames[_instant_frames(frames)[n]].data)
    assert v is not None
    return v


def _encoded(k: int, reason: int, flags: int, sr: int, sl: int) -> bytes:
    return bytes(telemetry.encode_controller_instant(bytearray(8), k, reason, flags, sr, sl))


def test_a_missing_or_corrupt_instant_frame_is_named_at_its_step(tmp_path):
    frames = synthetic_instants(instant_plan())
    k, reason, flags, sr, sl = _decoded(frames, 3)
    assert reason == REGULAR
    cases = {
        "no Controller_Instant frame": None,
        "corrupt (DLC 5, expected 8)": b"\x03\x00\x00\x0b\x00",
        "corrupt (reason code 9 is not one of 0..6)": _encoded(k, 9, flags, sr, sl),
        "corrupt (undefined flag bits 0x13)": _encoded(k, reason, 0x13, sr, sl),
        "corrupt (deadline 2 does not follow 2)": _encoded(2, reason, flags, sr, sl),
        "the right estimate the firmware ran on (sample digest": _encoded(
            k, reason, flags, sr ^ 1, sl
        ),
        "decision: the firmware classified deadline 3 as skipped-deadline, this firmware's "
        "policy gives a timed decision": _encoded(k, SKIPPED, flags, sr, sl),
        "decision: the firmware did not learn, this firmware learnt": _encoded(
            k, reason, flags & ~frametable.INSTANT_LEARNT, sr, sl
        ),
    }
    for why, data in cases.items():
        res = _replay(tmp_path, _with(frames, 3, data))
        assert res.exact and len(res.steps) == 14, why
        first = res.mismatches[0]
        assert first.k == 3 and first.why is not None and why in first.why, (why, first.why)
        assert all(s.identical for s in res.steps[:3])


def test_a_log_without_instant_frames_replays_as_before_with_a_note(tmp_path):
    frames = [m for m in synthetic_instants(instant_plan())
              if m.arbitration_id != frametable.ID_CONTROLLER_INSTANT]  # fmt: skip
    res = _replay(tmp_path, frames)
    assert not res.exact
    assert any("no Controller_Instant frames" in n and "cannot be expected" in n
               for n in res.notes), res.notes  # fmt: skip
    assert exit_code(res, "realtime", strict=False) == 0  # a comparison, as before
