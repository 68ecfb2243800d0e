"""``dualcan replay``: a recorded run replays bit for bit; a firmware change does not.

- a lockstep ``dualcan run`` (embedded bus, 10 s) replays as a full match, from the
  candump log and from the same frames as .blf/.asc/.csv;
- ``--config`` with another gain (``[scenario.gains] k1``, ``[controller] kd``) or
  another seed reports the first mismatching step, what the log has and what the
  firmware now computes, and exits 1;
- a log cut mid-run (even mid-line) replays up to where it stops;
- a realtime run is compared, not expected to match (exit 0; ``--strict`` exits 1
  on any difference);
- unusable logs exit 2 with one line;
- the pairing rules on synthetic logs: start-up and safe-stop torques are not steps,
  dropped estimates do not count, a cycle whose torques are missing is not a step.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import can
import pytest

from firmware.core.controller import Controller
from hil import cli
from hil.replay.engine import replay
from hil.replay.log import ReplayInput, load_log
from hil.replay.realtime import infer_deadlines
from hil.replay.settings import Settings, build_controller_config, resolve_settings
from protocol import codec
from protocol.configtools import ConfigError

REPO = Path(__file__).resolve().parents[3]
MISMATCH = re.compile(
    r"mismatch at step (\d+): expected \(τr, τl\) = \((\S+), (\S+)\), got \((\S+), (\S+)\)"
)


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), e.get("PYTHONPATH")]))
    return e


def dualcan(*argv: str, cwd: Path | None = None, timeout: float = 240):
    return subprocess.run(
        [sys.executable, "-m", "hil", *argv],
        cwd=cwd,
        env=env(),
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory) -> Path:
    """A real 10 s lockstep dry run over the embedded bus: its output folder."""
    out = tmp_path_factory.mktemp("replay") / "run"
    r = dualcan("run", "--seconds", "10", "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stdout + r.stderr
    assert (out / "can.log").stat().st_size > 0
    return out


def recorded_torques(log: Path) -> list[tuple[float, float]]:
    """Torque pairs in the log in order (start-up and stop pairs included)."""
    r: list[float] = []
    left: list[float] = []
    for msg in can.LogReader(str(log)):
        kind = codec.classify_message(msg)
        if kind == codec.TORQUE_RIGHT:
            r.append(codec.decode_input_torque(msg.data))
        elif kind == codec.TORQUE_LEFT:
            left.append(codec.decode_input_torque(msg.data))
    return list(zip(r, left))


# ------------------------------------------------------------------ a real lockstep run


@pytest.mark.slow
def test_a_lockstep_run_replays_bit_for_bit(lockstep_run):
    log = lockstep_run / "can.log"
    r = dualcan("replay", str(log))
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip().splitlines()[-1] == "match: 200 steps, torques bit-identical"
    assert "from summary.json" in r.stdout  # the run's settings were used
    js = dualcan("replay", str(log), "--json")
    assert js.returncode == 0, js.stderr
    doc = json.loads(js.stdout)
    assert doc["ok"] is True and doc["bit_identical"] is True and doc["steps"] == 200
    assert doc["mismatching_steps"] == 0 and doc["max_abs_diff"] == 0.0
    assert doc["settings"]["clock"] == "lockstep" and doc["settings"]["mode"] == "dual"
    assert doc["settings"]["sources"]["mode"] == "summary.json"


@pytest.mark.slow
@pytest.mark.parametrize(
    "toml",
    ["[scenario.gains]\nk1 = 1.0\n", "[controller]\nkd = 0.3\n"],
    ids=["k1", "kd"],
)
def test_a_changed_gain_reports_the_first_mismatch(lockstep_run, tmp_path, toml):
    cfg = tmp_path / "changed.toml"
    cfg.write_text(toml, encoding="utf-8")
    log = lockstep_run / "can.log"
    r = dualcan("replay", str(log), "--config", str(cfg))
    assert r.returncode == 1, r.stdout + r.stderr
    m = MISMATCH.search(r.stdout)
    assert m, r.stdout
    step = int(m.group(1))
    expected = (float(m.group(2)), float(m.group(3)))
    got = (float(m.group(4)), float(m.group(5)))
    assert expected != got
    # "expected" is what the log holds for that step (pair 0 is the start-up zero)
    log_tau = recorded_torques(log)[1 + step]
    assert expected == pytest.approx(log_tau, rel=1e-6)
    assert re.search(r"\d+ of 200 steps differ", r.stdout), r.stdout
    doc = json.loads(dualcan("replay", str(log), "--config", str(cfg), "--json").stdout)
    assert doc["exit_code"] == 1 and doc["first_mismatch"]["step"] == step
    assert doc["first_mismatch"]["expected"] == [float(x) for x in log_tau]
    assert doc["settings"]["config"] == str(cfg)


@pytest.mark.slow
def test_command_line_settings_override_the_summary(lockstep_run):
    r = dualcan("replay", str(lockstep_run / "can.log"), "--seed", "1")
    assert r.returncode == 1 and MISMATCH.search(r.stdout), r.stdout + r.stderr
    assert "seed from command line" in r.stdout


@pytest.mark.slow
def test_a_log_cut_mid_run_replays_up_to_where_it_stops(lockstep_run, tmp_path):
    data = (lockstep_run / "can.log").read_bytes()
    cut = data[: len(data) // 2]
    cut = cut[: cut.rindex(b"#") + 5]  # mid-line, inside a payload
    log = tmp_path / "cut.log"  # no summary.json here: flags and detection
    log.write_bytes(cut)
    r = dualcan("replay", str(log), "--mode", "dual", "--seed", "0")
    assert r.returncode == 0, r.stdout + r.stderr
    m = re.search(r"^match: (\d+) steps, torques bit-identical$", r.stdout, re.M)
    assert m, r.stdout
    assert 50 < int(m.group(1)) < 200
    assert "lockstep (detected" in r.stdout
    assert "truncated" in r.stderr or "ends before" in r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("suffix", [".blf", ".asc", ".csv"])
def test_every_log_format_python_can_reads(lockstep_run, tmp_path, suffix):
    out = tmp_path / f"session{suffix}"
    with can.Logger(str(out)) as writer:
        for msg in can.LogReader(str(lockstep_run / "can.log")):
            writer.on_message_received(msg)
    r = dualcan("replay", str(out), "--clock", "lockstep")
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip().splitlines()[-1] == "match: 200 steps, torques bit-identical"


# --------------------------------------------------------------------- a realtime run


@pytest.mark.slow
def test_a_realtime_run_is_compared_not_matched(tmp_path):
    out = tmp_path / "rt"
    # limits too wide to bind: a changed gain must show from the first step on (a
    # saturated torque is the same for both gains)
    wide = tmp_path / "wide.toml"
    wide.write_text("torque_limit = 1000.0\nvel_limit = 100.0\n", encoding="utf-8")
    r = dualcan("run", "--seconds", "3", "--clock", "realtime", "--out", str(out),
                "--no-progress", "--hardware", str(wide))  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    rep = dualcan("replay", str(out / "can.log"))
    assert rep.returncode == 0, rep.stdout + rep.stderr
    assert "realtime log:" in rep.stdout and "bit-identity is not expected" in rep.stdout
    assert re.search(r"max [0-9.e+-]+ N·m, median [0-9.e+-]+ N·m", rep.stdout), rep.stdout
    doc = json.loads(dualcan("replay", str(out / "can.log"), "--json").stdout)
    assert doc["settings"]["clock"] == "realtime" and doc["steps"] > 40
    strict = dualcan("replay", str(out / "can.log"), "--strict")
    assert strict.returncode == (1 if doc["mismatching_steps"] else 0), strict.stdout
    # another gain: compared, different from the first step on; --strict fails it
    cfg = tmp_path / "kd.toml"
    cfg.write_text("[controller]\nkd = 0.3\n", encoding="utf-8")
    changed = dualcan("replay", str(out / "can.log"), "--config", str(cfg), "--json")
    assert changed.returncode == 0, changed.stderr
    assert json.loads(changed.stdout)["first_mismatch"]["step"] == 0
    strict = dualcan("replay", str(out / "can.log"), "--config", str(cfg), "--strict")
    assert strict.returncode == 1 and MISMATCH.search(strict.stdout), strict.stdout


# ------------------------------------------------------------------------ bad logs


def replay_main(*argv: str, capsys) -> tuple[int, str, str]:
    code = cli.main(["replay", *argv])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_unusable_logs_exit_2_with_one_line(tmp_path, capsys):
    cases = {
        "missing.log": None,
        "empty.log": "",
        "garbage.log": "this is not\na CAN log\n",
        "notes.txt": "x",
    }
    for name, text in cases.items():
        p = tmp_path / name
        if text is not None:
            p.write_text(text, encoding="utf-8")
        code, out, err = replay_main(str(p), capsys=capsys)
        assert code == 2, (name, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("dualcan replay: error:"), (name, err)
    hb = tmp_path / "heartbeats.log"
    with can.CanutilsLogWriter(str(hb)) as w:
        for i in range(20):
            msg = can.Message(arbitration_id=codec.ID_HEARTBEAT_RIGHT, is_extended_id=False,
                              data=bytes(codec.encode_heartbeat(bytearray(8), 0, 8)),
                              timestamp=float(i))  # fmt: skip
            w.on_message_received(msg)
    code, _, err = replay_main(str(hb), capsys=capsys)
    assert code == 2 and "no Get_Encoder_Estimates" in err, err
    code, out, _ = replay_main(str(hb), "--json", capsys=capsys)
    doc = json.loads(out)
    assert code == 2 and doc["exit_code"] == 2 and "no Get_Encoder_Estimates" in doc["error"]


def test_a_bad_config_is_a_usage_error(tmp_path, capsys):
    log = write_log(tmp_path / "s.log", synthetic_frames(5))
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nkd = 7\n", encoding="utf-8")
    code, _, err = replay_main(str(log), "--config", str(bad), capsys=capsys)
    assert code == 2 and "kd" in err, err


# ------------------------------------------------------------- the pairing, synthetic


def _msg(arb_id: int, data: bytes | bytearray, t: float) -> can.Message:
    return can.Message(arbitration_id=arb_id, is_extended_id=False, data=bytes(data), timestamp=t)


def synthetic_frames(
    n: int,
    *,
    seed: int = 0,
    pre_stop_pair: bool = True,
    bad_estimate_at: int | None = None,
    lose_torque_at: int | None = None,
) -> list[can.Message]:
    """A lockstep session as the firmware node produces it, torques from the real core.

    Start-up (mode, zero torques, CLOSED_LOOP), n cycles of (estimates, torques) with
    a slowly accelerating robot, then the next estimate pair and the safe stop (zero
    torques, IDLE). ``bad_estimate_at``: a NaN estimate the node drops, before the
    real one of that cycle. ``lose_torque_at``: that cycle's torque frames are lost.
    """
    st, _ = resolve_settings("/nonexistent/x.log", mode="dual", seed=seed)
    ctrl = Controller(build_controller_config(st))
    t = [0.0]

    def at() -> float:
        t[0] += 0.001
        return t[0]

    out: list[can.Message] = []
    buf = bytearray(8)
    out.append(_msg(codec.ID_SET_CONTROLLER_MODE_RIGHT, codec.encode_set_controller_mode(
        bytearray(8), codec.TORQUE_CONTROL, codec.INPUT_MODE_PASSTHROUGH), at()))  # fmt: skip
    for arb in (codec.ID_TORQUE_RIGHT, codec.ID_TORQUE_LEFT):
        out.append(_msg(arb, codec.encode_input_torque(buf, 0.0), at()))
    for arb in (codec.ID_SET_AXIS_STATE_RIGHT, codec.ID_SET_AXIS_STATE_LEFT):
        out.append(_msg(arb, codec.encode_set_axis_state(buf, codec.CLOSED_LOOP_CONTROL), at()))
    pos = [0.0, 0.0]
    for k in range(n + 1):
        vel = (0.02 * k + 0.001 * math.sin(k), 0.019 * k)
        pos = [codec.f32(pos[0] + vel[0] * 0.05), codec.f32(pos[1] + vel[1] * 0.05)]
        v = (codec.f32(vel[0]), codec.f32(vel[1]))
        if k == bad_estimate_at:
            out.append(_msg(codec.ID_ENCODER_LEFT, codec.encode_encoder_estimates(
                buf, math.nan, 0.0), at()))  # fmt: skip
        for side, arb in enumerate((codec.ID_ENCODER_RIGHT, codec.ID_ENCODER_LEFT)):
            out.append(_msg(arb, codec.encode_encoder_estimates(buf, pos[side], v[side]), at()))
        if k == n:
            break  # the firmware has done its n cycles: safe stop follows
        tau = ctrl.step(pos[0], pos[1], v[0], v[1])
        if k != lose_torque_at:
            out.append(_msg(codec.ID_TORQUE_RIGHT, codec.encode_input_torque(buf, tau[0]), at()))
            out.append(_msg(codec.ID_TORQUE_LEFT, codec.encode_input_torque(buf, tau[1]), at()))
    stop = [
        _msg(codec.ID_TORQUE_RIGHT, codec.encode_input_torque(buf, 0.0), at()),
        _msg(codec.ID_TORQUE_LEFT, codec.encode_input_torque(buf, 0.0), at()),
        _msg(codec.ID_SET_AXIS_STATE_RIGHT, codec.encode_set_axis_state(buf, codec.IDLE), at()),
        _msg(codec.ID_SET_AXIS_STATE_LEFT, codec.encode_set_axis_state(buf, codec.IDLE), at()),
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


def _unlimited(st: Settings) -> Settings:
    """``st`` as a run with ``--hardware none`` (no torque saturation)."""
    import dataclasses

    return dataclasses.replace(st, hardware="none")


def synthetic_realtime(seed: int = 0, lag_at=(3, 11), skip_after: int = 6) -> list[can.Message]:
    """A realtime session: cyclic estimates every 10 ms, RTR requests at each deadline
    and their answers, torques. The node uses the answers, except at ``lag_at``
    cycles, where it had not read past the last estimate before its requests; the two
    deadlines after ``skip_after`` are skipped (a stall). No drive limits: saturated
    torques cannot identify their inputs (docs/hardware.md)."""
    st, _ = resolve_settings("/nonexistent/x.log", mode="dual", seed=seed)
    ctrl = Controller(build_controller_config(_unlimited(st)))
    T, t0 = 0.05, 100.0
    buf = bytearray(8)

    def enc(side: int, t: float) -> can.Message:
        vel = 0.5 + 0.3 * math.sin(3 * t + side)
        pos = 0.5 * (t - t0) + 0.1 * side
        return _msg((codec.ID_ENCODER_RIGHT, codec.ID_ENCODER_LEFT)[side],
                    codec.encode_encoder_estimates(buf, pos, vel), t)  # fmt: skip

    out = [
        _msg(codec.ID_TORQUE_RIGHT, codec.encode_input_torque(buf, 0.0), t0 - 0.2),
        _msg(codec.ID_TORQUE_LEFT, codec.encode_input_torque(buf, 0.0), t0 - 0.2),
        _msg(
            codec.ID_SET_AXIS_STATE_RIGHT,
            codec.encode_set_axis_state(buf, codec.CLOSED_LOOP_CONTROL),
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
               for a in (codec.ID_ENCODER_RIGHT, codec.ID_ENCODER_LEFT)]  # fmt: skip
        answers = [enc(0, d + 0.0015), enc(1, d + 0.0017)]
        before = [m for m in out if not m.is_remote_frame and m.arbitration_id in
                  (codec.ID_ENCODER_RIGHT, codec.ID_ENCODER_LEFT)]  # fmt: skip
        used = before[-2:] if k in lag_at else answers
        vals = {m.arbitration_id: codec.decode_encoder_estimates(m.data) for m in used}
        (pr, vr), (pl, vl) = vals[codec.ID_ENCODER_RIGHT], vals[codec.ID_ENCODER_LEFT]
        tau = ctrl.step(pr, pl, vr, vl)
        out += rtr + answers
        out.append(_msg(codec.ID_TORQUE_RIGHT, codec.encode_input_torque(buf, tau[0]), d + 0.003))
        out.append(_msg(codec.ID_TORQUE_LEFT, codec.encode_input_torque(buf, tau[1]), d + 0.0031))
        for m in range(1, 5):  # the drives' cyclic estimates until the next deadline
            out += [enc(s, d + 0.01 * m + 0.0001 * s) for s in (0, 1)]
    return out


def test_realtime_replay_identifies_what_the_node_had_read(tmp_path):
    inp = load_log(write_log(tmp_path / "rt.log", synthetic_realtime()), max_speed=200.0)
    st, _ = resolve_settings(tmp_path / "rt.log", mode="dual", seed=0)
    cfg = build_controller_config(_unlimited(st))
    res = replay(inp, cfg, "realtime")
    assert len(res.steps) == 18 and not res.mismatches, [s.k for s in res.mismatches]
    assert res.identified == 2 and res.skipped_deadlines == 2
    assert [s.deadline for s in res.steps] == [k for k in range(20) if k not in (7, 8)]
    # another firmware (here: another ŵ0) is different from the first step on
    st1, _ = resolve_settings(tmp_path / "rt.log", mode="dual", seed=1)
    other = replay(inp, build_controller_config(_unlimited(st1)), "realtime")
    assert other.mismatches and other.mismatches[0].k == 0


def test_settings_from_the_summary_beside_the_log(tmp_path):
    options = {"mode": "tna", "seed": 4, "scenario": "circle", "clock": "realtime",
               "period": 0.02, "config": None,
               "extra_controller": ["--torque-limit", "5.0"]}  # fmt: skip
    (tmp_path / "summary.json").write_text(json.dumps({"options": options}), encoding="utf-8")
    st, notes = resolve_settings(tmp_path / "can.log")
    assert (st.mode, st.seed, st.scenario, st.clock, st.period) == (
        "tna", 4, "circle", "realtime", 0.02)  # fmt: skip
    assert st.torque_limit == 5.0 and not notes
    cfg = build_controller_config(st)
    assert cfg.torque_limit == 5.0 and cfg.T == 0.02 and cfg.mode == "tna"
    st2, _ = resolve_settings(tmp_path / "can.log", mode="dual", seed=1)
    assert (st2.mode, st2.seed, st2.scenario) == ("dual", 1, "circle")
    assert st2.sources["mode"] == "command line" and st2.sources["scenario"] == "summary.json"
    # a run's --config that is gone is an error, not a silent default
    options["config"] = "gone.toml"
    (tmp_path / "summary.json").write_text(json.dumps({"options": options}), encoding="utf-8")
    with pytest.raises(ConfigError, match=r"gone\.toml"):
        resolve_settings(tmp_path / "can.log")
    (tmp_path / "gone.toml").write_text("[controller]\nkd = 0.1\n", encoding="utf-8")
    st3, _ = resolve_settings(tmp_path / "can.log")  # found beside the log
    assert build_controller_config(st3).kd == 0.1


def test_realtime_deadlines_from_timestamps():
    T = 0.05
    # send offsets after each deadline (lateness + compute): the first cycle slower
    # than most, k = 3 sent 0.7 T late (no skip), deadlines 7 and 8 skipped
    ks = [0, 1, 2, 3, 4, 5, 6, 9, 10, 11]
    offsets = [0.008, 0.002, 0.004, 0.035, 0.001, 0.010, 0.002, 0.003, 0.012, 0.002]
    times = [100.0 + k * T + o for k, o in zip(ks, offsets)]
    assert infer_deadlines(times, T) == ks
    assert infer_deadlines([], T) == [] and infer_deadlines([5.0], T) == [0]
