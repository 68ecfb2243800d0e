"""``run.mcap`` while the run goes: the frames of ``can.log`` as they are written.

``python -m hil.recording.stream CAN_LOG MCAP --clock ... --period T`` runs beside a
``dualcan run`` (started by the launcher, niced: it never competes with the loop for
its priority). Every :data:`FLUSH_PERIOD` it reads the lines the bus has added to
``can.log`` (flushed every 0.5 s by the relay or the launcher's logger), writes them
on ``/can/frames`` and finishes the MCAP chunk (``MCAPWriter.flush``: chunk written,
file flushed). So a ``kill -9`` of the run, or of this process, leaves a file whose
complete chunks hold every frame up to about a second before it
(:class:`hil.recording.reader.McapFrameReader` reads such a file to its cut).

Signals: SIGINT, the launcher's "the log is complete": one last read, the file
finished (summary and footer), exit 0. SIGTERM, also what the kernel sends when the
launcher dies (:mod:`hil.lifeline`): follow the log until it has been quiet for
:data:`QUIET` s (the nodes' safe-stop frames are logged after the launcher died), at
most ``lifeline.RECORDER_LINGER`` s, then finish the file.

When a run ends the launcher replaces this file by the full recording
(:mod:`hil.recording.writer`: truth, the firmware's per-step values, decoded
signals), from the run's files. What this one holds: the raw frames, bit for bit as in
``can.log``; log times k·T placed by the lockstep rule (:class:`FramePlacer`), and in
realtime the frame's capture time (Unix ns, the wall clock) with ``step`` −1: the
firmware's grid is known only from its summary.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO

from hil.samplegate import ClosedLoopGate

FLUSH_PERIOD = 0.5  #: read the log and finish a chunk this often [s]
QUIET = 1.0  #: after SIGTERM: the log has not grown for this long: the bus is done [s]


class FramePlacer:
    """The instant k of each frame in lockstep: a step starts with the right axis'
    encoder estimate of the exchange (the emulator sends one pair per step), so a frame
    belongs to the step of the last such estimate (0 before the first). The drives'
    cyclic estimates while the axes are not in closed loop are no step's: as the
    firmware (and replay), an estimate counts only once both heartbeats have reported
    CLOSED_LOOP_CONTROL (or always, in a log that holds no heartbeats: filtered to the
    exchange), and none after a request for IDLE."""

    def __init__(self) -> None:
        from protocol import codec, frametable

        self._codec, self._frametable = codec, frametable
        self._enc_right = frametable.ID_ENCODER_RIGHT
        self._heartbeat = {frametable.ID_HEARTBEAT_RIGHT: 0, frametable.ID_HEARTBEAT_LEFT: 1}
        self._set_state = {frametable.ID_SET_AXIS_STATE_RIGHT, frametable.ID_SET_AXIS_STATE_LEFT}
        self._gate = ClosedLoopGate()
        self._idle_requested = False
        self._count = 0

    def place(self, arbitration_id: int, is_remote: bool, data: bytes | bytearray = b"") -> int:
        c, f = self._codec, self._frametable
        side = self._heartbeat.get(arbitration_id)
        if side is not None and not is_remote:
            hb = c.decode_heartbeat(data)
            if hb is not None:
                self._gate.heartbeat(side, hb[1])
        elif arbitration_id in self._set_state and not is_remote:
            requested = c.decode_set_axis_state(data)
            if requested == f.IDLE and self._count:
                self._idle_requested = True
        elif (
            arbitration_id == self._enc_right
            and not is_remote
            and self._gate.counts()
            and not self._idle_requested
        ):
            self._count += 1
        return max(self._count - 1, 0)


class LogTail:
    """The complete lines added to a growing text file since the last read."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fh: IO[bytes] | None = None
        self._rest = b""
        self.grew_at = time.monotonic()

    def read(self) -> str:
        if self._fh is None:
            try:
                self._fh = open(self.path, "rb")  # noqa: SIM115 - closed by close()
            except OSError:
                return ""  # not written yet
        data = self._fh.read()
        if data:
            self.grew_at = time.monotonic()
        data = self._rest + data
        cut = data.rfind(b"\n") + 1
        self._rest = data[cut:]
        return data[:cut].decode("ascii", errors="replace")

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()


class StreamRecording:
    """An MCAP file on ``/can/frames`` only, written a batch of log lines at a time."""

    def __init__(self, path: Path, clock: str, period: float) -> None:
        import foxglove

        from hil.recording import channels as vc

        self._vc = vc
        self.ctx = foxglove.Context()
        self.writer = foxglove.open_mcap(
            str(path), allow_overwrite=True, context=self.ctx,
            channel_filter=lambda ch: ch.topic == vc.T_FRAMES,
        )  # fmt: skip
        self.frames = vc.VizChannels(self.ctx).frames
        self.realtime = clock == "realtime"
        self.period_ns = period * 1e9
        self.placer = FramePlacer()
        self.n = 0

    def add(self, text: str) -> None:
        """The frames of these complete candump lines (python-can's reader parses them)."""
        import can

        if not text:
            return
        for msg in can.CanutilsLogReader(io.StringIO(text)):
            if self.realtime:
                k, t_ns = -1, round(msg.timestamp * 1e9)
            else:
                k = self.placer.place(msg.arbitration_id, msg.is_remote_frame, msg.data)
                t_ns = round(k * self.period_ns)
            self.frames.log(self._vc.frame_message(msg, k), log_time=t_ns)
            self.n += 1

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def _args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m hil.recording.stream", description=__doc__)
    p.add_argument("log", type=Path, help="the run's can.log (followed as it grows)")
    p.add_argument("out", type=Path, help="the MCAP file to write (run.mcap)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--period", type=float, default=0.05, help="T [s] (lockstep log times k·T)")
    return p.parse_args(argv)


def record(args: argparse.Namespace) -> int:
    """Follow the log until told (module doc); the file is finished on every exit path."""
    from hil import lifeline

    asked: list[str] = []

    def on_signal(signum: int, _frame: object) -> None:
        if signum == signal.SIGTERM:
            lifeline.bound_if_orphaned(lifeline.RECORDER_LINGER + 0.5)
        asked.append(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    rec = StreamRecording(args.out, args.clock, args.period)
    tail = LogTail(args.log)
    t_asked: float | None = None
    try:
        while True:
            rec.add(tail.read())
            rec.flush()
            if asked and t_asked is None:
                t_asked = time.monotonic()
            if asked and _done(asked[0], tail, t_asked):
                rec.add(tail.read())
                return 0
            time.sleep(FLUSH_PERIOD)
    finally:
        rec.close()
        tail.close()
        print(f"recorded {rec.n} frames to {args.out} while the run went", file=sys.stderr)


def _done(how: str, tail: LogTail, t_asked: float | None) -> bool:
    """SIGINT: now. SIGTERM: once the log is quiet, or the linger bound is reached."""
    from hil import lifeline

    if how == "SIGINT":
        return True
    now = time.monotonic()
    assert t_asked is not None
    return now - tail.grew_at >= QUIET or now - t_asked >= lifeline.RECORDER_LINGER


def main(argv: Sequence[str] | None = None) -> int:
    from hil import lifeline

    lifeline.from_env()  # dies (SIGTERM, then bounded) with the launcher
    with contextlib.suppress(OSError):
        os.nice(10)  # the loop first
    return record(_args(argv))


if __name__ == "__main__":
    sys.exit(main())
