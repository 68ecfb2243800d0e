"""Lockstep replay: the pairing rules on synthetic logs.

Start-up and safe-stop torques are not steps, dropped estimates do not count, a
cycle whose torques are missing is not a step, another firmware mismatches at once.
"""

from __future__ import annotations

from pathlib import Path

import can
import pytest
from replaylogs import synthetic_frames, write_log

from hil.replay.engine import detect_clock, replay
from hil.replay.log import ReplayInput, load_log
from hil.replay.settings import build_controller_config, resolve_settings


def replay_frames(tmp_path: Path, frames: list[can.Message], seed: int = 0):
    inp: ReplayInput = load_log(write_log(tmp_path / "s.log", frames), max_speed=200.0)
    st, _ = resolve_settings(tmp_path / "s.log", mode="dual", seed=seed)
    return replay(inp, build_controller_config(st), "lockstep")


@pytest.mark.parametrize("pre_stop_pair", [True, False])
def test_start_up_and_safe_stop_torques_are_not_steps(tmp_path, pre_stop_pair):
    res = replay_frames(tmp_path, synthetic_frames(30, pre_stop_pair=pre_stop_pair))
    assert len(res.steps) == 30 and not res.mismatches
    assert [s.k for s in res.steps] == list(range(30))
    assert not res.notes, res.notes  # a normal end needs no comment


def test_estimates_answering_the_safe_stop_are_no_cycle(tmp_path):
    """Both end races at once: the emulator published the pair after the last torques,
    then stepped on the stop's zero torques and published another before the IDLE
    request: neither is a step, and no cycle is missing its torques."""
    res = replay_frames(tmp_path, synthetic_frames(30, stop_answered=True))
    assert len(res.steps) == 30 and not res.mismatches
    assert res.unanswered == 0 and not res.notes, res.notes


@pytest.mark.parametrize("idle_stream", [1, 3])
def test_the_drives_idle_stream_before_closed_loop_is_no_step(tmp_path, idle_stream):
    """The drives broadcast estimates while IDLE; those logged after the request, before
    both heartbeats confirmed closed loop, are not a step's (as the firmware), and the
    log is still recognised as lockstep."""
    frames = synthetic_frames(30, idle_stream=idle_stream)
    res = replay_frames(tmp_path, frames)
    assert len(res.steps) == 30 and not res.mismatches
    inp = load_log(write_log(tmp_path / "s.log", frames), max_speed=200.0)
    assert detect_clock(inp, 0.05)[0] == "lockstep"


def test_a_dropped_estimate_does_not_make_a_cycle(tmp_path):
    res = replay_frames(tmp_path, synthetic_frames(20, bad_estimate_at=7))
    assert len(res.steps) == 20 and not res.mismatches
    assert any("non-finite or out of range" in n for n in res.notes)


def test_a_cycle_whose_torques_are_lost_is_not_a_step(tmp_path):
    res = replay_frames(tmp_path, synthetic_frames(20, lose_torque_at=5))
    assert [s.k for s in res.steps] == [k for k in range(20) if k != 5]
    assert not res.mismatches and res.unanswered == 1


def test_another_seed_mismatches_from_step_0(tmp_path):
    res = replay_frames(tmp_path, synthetic_frames(10), seed=1)
    assert res.mismatches and res.mismatches[0].k == 0
