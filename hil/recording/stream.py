"""``run.mcap`` while the run goes: the frames of ``can.log`` as they are written.

``python -m hil.recording.stream CAN_LOG MCAP --clock ... --period T`` runs beside a
``dualcan run`` (started by the launcher, niced: it never competes with the loop for
its priority; once the loop is over the launcher puts it back at its own priority, if
it may). Every :data:`FLUSH_PERIOD` it reads the lines the bus has added to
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

What this file holds while the run goes: the raw frames, bit for bit as in
``can.log``. In lockstep they are placed on k·T by the lockstep rule
(:class:`FramePlacer`, the same as :mod:`hil.recording.writer`'s) and decoded as they
come (the ``/can/<DBC message>`` channels), so the file is the full recording's
frames already; with ``--finish`` (the launcher's), SIGINT then appends what only the
run's files hold — the paths, the truth on the grid and the firmware's per-step
record (:func:`hil.recording.writer.append_run_records`) — and writes what it wrote to
``--result``. In realtime a frame's log time is its capture time (Unix ns, the wall
clock) with ``step`` −1: the firmware's grid is known only from its summary, so when
the run ends the launcher rewrites the file on that grid from the run's files.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import select
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from hil.samplegate import ClosedLoopGate
from protocol import strictjson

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
    """An MCAP file written a batch of log lines at a time: in realtime ``/can/frames``
    only; in lockstep every channel, the frames on the grid and decoded."""

    def __init__(self, path: Path, clock: str, period: float) -> None:
        import foxglove

        from hil.recording import channels as vc

        self._vc = vc
        self.ctx = foxglove.Context()
        self.realtime = clock == "realtime"
        only_frames = (lambda ch: ch.topic == vc.T_FRAMES) if self.realtime else None
        self.writer = foxglove.open_mcap(
            str(path), allow_overwrite=True, context=self.ctx, channel_filter=only_frames
        )
        self.ch = vc.VizChannels(self.ctx)
        self.period = period
        self.placer = FramePlacer()
        self.n = 0

    def add(self, text: str) -> None:
        """The frames of these complete candump lines (python-can's reader parses them)."""
        import can

        if not text:
            return
        vc = self._vc
        for msg in can.CanutilsLogReader(io.StringIO(text)):
            if self.realtime:
                self.ch.frames.log(vc.frame_message(msg, -1), log_time=round(msg.timestamp * 1e9))
            else:
                k = self.placer.place(msg.arbitration_id, msg.is_remote_frame, msg.data)
                self.ch.log_frame(msg, k, vc.grid_time_ns(k, 0, self.period))
            self.n += 1

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def finish(rec: StreamRecording, args: argparse.Namespace) -> dict[str, Any]:
    """The run's own records appended to a lockstep recording (module doc); what was
    written, or why not (then the launcher rewrites the file)."""
    from hil.recording.writer import append_run_records
    from hil.runconfig import load_run_config

    if rec.realtime:
        return {"written": False, "reason": "realtime: the frames are not on the grid"}
    t_start = time.perf_counter()
    sc, _ = load_run_config(args.config, args.scenario, args.seconds, args.period)
    added = append_run_records(rec.ch, args.out.parent, sc, sc.steps)
    if added is None:
        return {"written": False, "reason": "the firmware's grid does not start at 0"}
    return {"written": True, "path": str(args.out), "frames": rec.n, **added,
            "read_error": None, "finish_s": time.perf_counter() - t_start,
            "by": "written while the run went, finished by the recorder"}  # fmt: skip


def _args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m hil.recording.stream", description=__doc__)
    p.add_argument("log", type=Path, help="the run's can.log (followed as it grows)")
    p.add_argument("out", type=Path, help="the MCAP file to write (run.mcap)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--period", type=float, default=0.05, help="T [s] (lockstep log times k·T)")
    p.add_argument(
        "--finish",
        type=Path,
        default=None,
        metavar="RESULT",
        help="lockstep, on SIGINT: append the run's records from the files "
        "beside OUT and write what was written to RESULT (JSON)",
    )
    p.add_argument("--scenario", default="paper", help="the run's scenario (--finish)")
    p.add_argument("--config", default=None, help="the run's config file (--finish)")
    p.add_argument("--seconds", type=float, default=None, help="the run's length (--finish)")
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
    woken = _wakeup_pipe()  # a signal ends the wait between reads at once
    rec = StreamRecording(args.out, args.clock, args.period)
    tail = LogTail(args.log)
    t_asked: float | None = None
    result: dict[str, Any] | None = None
    try:
        while True:
            rec.add(tail.read())
            rec.flush()
            if rec.n and args.finish is not None:
                _import_finish()  # once the loop runs, not beside the nodes' imports
            if asked and t_asked is None:
                t_asked = time.monotonic()
            if asked and _done(asked[0], tail, t_asked):
                rec.add(tail.read())
                if asked[0] == "SIGINT" and args.finish is not None:
                    result = _finished(rec, args)
                return 0
            select.select([woken], [], [], FLUSH_PERIOD)
            with contextlib.suppress(BlockingIOError):
                os.read(woken, 512)
    finally:
        rec.close()
        tail.close()
        if result is not None:
            _write_result(args.finish, args.out, result)
        print(f"recorded {rec.n} frames to {args.out} while the run went", file=sys.stderr)


def _wakeup_pipe() -> int:
    """The read end of a pipe the interpreter writes a byte to on every signal."""
    r, w = os.pipe()
    os.set_blocking(r, False)
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w)
    return r


def _import_finish() -> None:
    import hil.recording.writer
    import hil.runconfig  # noqa: F401


def _finished(rec: StreamRecording, args: argparse.Namespace) -> dict[str, Any]:
    """:func:`finish`, a failure reported (one line) rather than raised: the file keeps
    its frames and the launcher rewrites it."""
    try:
        return finish(rec, args)
    except Exception as exc:
        return {"written": False, "reason": f"{type(exc).__name__}: {exc}"}


def _write_result(path: Path, mcap: Path, result: dict[str, Any]) -> None:
    """What was written, once the file is closed (its size then is final)."""
    if result.get("written"):
        result["bytes"] = mcap.stat().st_size
    part = path.with_name(path.name + ".part")
    part.write_text(strictjson.dumps(result) + "\n")
    os.replace(part, path)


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
    code = record(_args(argv))
    if argv is None:  # the process's own: the launcher waits for its exit
        lifeline.exit_without_collecting()
    return code


if __name__ == "__main__":
    sys.exit(main())
