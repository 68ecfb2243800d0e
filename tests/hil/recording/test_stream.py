"""run.mcap while the run goes (hil.recording.stream): chunks flushed as can.log grows,
readable after a kill -9, finished on SIGINT/SIGTERM, frames placed as the writer does."""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

pytest.importorskip("foxglove", reason="foxglove-sdk (the viz extra) is not installed")
mcap_reader = pytest.importorskip("mcap.reader", reason="mcap (the viz extra) is not installed")

from hil.recording import channels as vc  # noqa: E402
from hil.recording.reader import McapFrameReader  # noqa: E402
from hil.recording.stream import FLUSH_PERIOD  # noqa: E402
from hil.recording.writer import frame_steps  # noqa: E402
from protocol import frametable  # noqa: E402
from protocol.relayrecord import TIMESTAMP_OFFSET, candump_line, pack_frame  # noqa: E402
from tests.support import child_env  # noqa: E402


def _lines(first: int, n: int, t0: float) -> str:
    """``n`` candump lines, as the relay writes them: encoder pairs and a torque."""
    out = []
    for i in range(first, first + n):
        arb = (frametable.ID_ENCODER_RIGHT, frametable.ID_ENCODER_LEFT, frametable.ID_TORQUE_RIGHT)[
            i % 3
        ]
        msg = can.Message(arbitration_id=arb, is_extended_id=False, data=i.to_bytes(8, "little"))
        rec = bytearray(pack_frame(msg))
        struct.pack_into("<d", rec, TIMESTAMP_OFFSET, t0 + i * 1e-3)  # as the relay stamps
        out.append(candump_line(rec, "/tmp/x/bus.sock"))
    return "".join(out)


def _start(log: Path, out: Path, clock: str = "realtime") -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "hil.recording.stream", str(log), str(out), "--clock", clock,
         "--period", "0.05"], env=child_env(), stderr=subprocess.PIPE,
    )  # fmt: skip


def _append(log: Path, text: str) -> None:
    with open(log, "a", encoding="ascii") as f:
        f.write(text)


def _wait_for_frames(out: Path, n: int, timeout: float = 60.0) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if out.exists() and len(_frames(out)) >= n:
            return
        time.sleep(0.1)
    raise AssertionError(f"{out} never held {n} frames")


def _frames(out: Path) -> list[can.Message]:
    from mcap.exceptions import McapError

    try:
        r = McapFrameReader(out)
    except McapError:  # not even its header yet
        return []
    try:
        return list(r)
    except ValueError:  # no frames yet
        return []
    finally:
        r.stop()


def test_a_killed_recorder_leaves_every_frame_up_to_its_last_chunk(tmp_path: Path) -> None:
    log, out = tmp_path / "can.log", tmp_path / "run.mcap"
    t0 = time.time()
    log.write_text("")
    p = _start(log, out)
    try:
        _append(log, _lines(0, 300, t0))
        _wait_for_frames(out, 300)  # on disk in a finished chunk, while it runs
        _append(log, _lines(300, 200, t0) + "(1.0) /tmp/x/bus.sock 00")  # a line cut mid-way
        _wait_for_frames(out, 500)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    got = McapFrameReader(out)
    frames = list(got)
    got.stop()
    assert not got.complete  # no footer: it was killed ...
    assert [int.from_bytes(m.data, "little") for m in frames] == list(range(500))  # ... all there
    assert frames[0].timestamp == pytest.approx(t0) and frames[0].channel == "/tmp/x/bus.sock"


def test_sigterm_follows_the_log_until_it_is_quiet_then_finishes(tmp_path: Path) -> None:
    """What a dead launcher's recorder does: the nodes' safe-stop frames, logged after
    the signal, are in the file, and the file is finished (mcap's indexed reader)."""
    log, out = tmp_path / "can.log", tmp_path / "run.mcap"
    t0 = time.time()
    log.write_text(_lines(0, 100, t0))
    p = _start(log, out)
    _wait_for_frames(out, 100)
    p.send_signal(signal.SIGTERM)
    time.sleep(FLUSH_PERIOD / 2)
    _append(log, _lines(100, 50, t0))  # after the signal
    assert p.wait(60) == 0
    with open(out, "rb") as fh:
        reader = mcap_reader.make_reader(fh)
        assert reader.get_summary() is not None  # finished: summary and footer
        n = sum(1 for _ in reader.iter_messages(topics=[vc.T_FRAMES]))
    assert n == 150


def test_sigint_finishes_at_once_and_lockstep_frames_are_placed_as_the_writer_does(
    tmp_path: Path,
) -> None:
    log, out = tmp_path / "can.log", tmp_path / "run.mcap"
    log.write_text(_lines(0, 90, time.time()))
    p = _start(log, out, clock="lockstep")
    _wait_for_frames(out, 90)
    p.send_signal(signal.SIGINT)
    assert p.wait(60) == 0
    want = [(k, round(k * 0.05e9)) for _m, k in frame_steps(iter(can.LogReader(str(log))),
                                                             "lockstep", None)]  # fmt: skip
    with open(out, "rb") as fh:
        msgs = list(mcap_reader.make_reader(fh).iter_messages(log_time_order=False))
    got = [(json.loads(m.data)["step"], m.log_time) for _s, c, m in msgs
           if c.topic == vc.T_FRAMES]  # fmt: skip
    assert got == want and want[-1][0] == 29  # 30 steps of (right, left, torque)
    # and decoded as they came: the right encoder's 30 estimates at their frames' times
    enc = [m.log_time for _s, c, m in msgs if c.topic == "/can/Axis0_Get_Encoder_Estimates"]
    assert enc == [t for (_k, t), (m, _k2) in zip(want, frame_steps(
        iter(can.LogReader(str(log))), "lockstep", None))
        if m.arbitration_id == frametable.ID_ENCODER_RIGHT]  # fmt: skip
