"""Realtime replay: a synthetic session's inputs are identified (a lagging node, a
stall), and the deadlines of the cycles follow from the torque frames' timestamps."""

from __future__ import annotations

from replaylogs import synthetic_realtime, unlimited, write_log

from hil.replay.engine import replay
from hil.replay.log import load_log
from hil.replay.realtime import infer_deadlines
from hil.replay.settings import build_controller_config, resolve_settings


def test_realtime_replay_identifies_what_the_node_had_read(tmp_path):
    inp = load_log(write_log(tmp_path / "rt.log", synthetic_realtime()), max_speed=200.0)
    st, _ = resolve_settings(tmp_path / "rt.log", mode="dual", seed=0)
    cfg = build_controller_config(unlimited(st))
    res = replay(inp, cfg, "realtime")
    assert len(res.steps) == 18 and not res.mismatches, [s.k for s in res.mismatches]
    assert res.identified == 2 and res.skipped_deadlines == 2
    assert [s.deadline for s in res.steps] == [k for k in range(20) if k not in (7, 8)]
    # another firmware (here: another ŵ0) is different from the first step on
    st1, _ = resolve_settings(tmp_path / "rt.log", mode="dual", seed=1)
    other = replay(inp, build_controller_config(unlimited(st1)), "realtime")
    assert other.mismatches and other.mismatches[0].k == 0


def test_realtime_deadlines_from_timestamps():
    T = 0.05
    # send offsets after each deadline (lateness + compute): the first cycle slower
    # than most, k = 3 sent 0.7 T late (no skip), deadlines 7 and 8 skipped
    ks = [0, 1, 2, 3, 4, 5, 6, 9, 10, 11]
    offsets = [0.008, 0.002, 0.004, 0.035, 0.001, 0.010, 0.002, 0.003, 0.012, 0.002]
    times = [100.0 + k * T + o for k, o in zip(ks, offsets)]
    assert infer_deadlines(times, T) == ks
    assert infer_deadlines([], T) == [] and infer_deadlines([5.0], T) == [0]
