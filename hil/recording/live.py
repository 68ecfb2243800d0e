"""The live view: a bus listener that serves the recording's channels on a Foxglove
WebSocket server (``dualcan run --live`` / ``controller --live``).

It runs as its own process (``python -m hil.recording.live``), a bus client like any other:
the control loop never waits for it. It decodes every frame it receives and
publishes the channels of :mod:`hil.recording.channels` that the bus carries: the raw and
decoded frames, the true pose (Sim_Pose frames) with its reference pose and the
paths. The firmware's per-step internals (``/controller/step``, odometry) are not
on the bus: they are in ``run.mcap`` after the run. The server binds 127.0.0.1 only.

Log times: lockstep, the step's sim time k·T (the same rule as the recording);
realtime, the frame's capture time.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

HOST = "127.0.0.1"
SCENE_EVERY_S = 1.0  #: republish the paths this often (late subscribers see them)
MAX_PATH_POINTS = 20_000


def _args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m hil.recording.live", description=__doc__)
    p.add_argument("--interface", "-i", required=True)
    p.add_argument("--channel", "-c", required=True)
    p.add_argument("--port", type=int, default=0, help="0: any free port")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--scenario", default="paper")
    p.add_argument("--seconds", type=float, default=None)
    p.add_argument("--period", type=float, default=None)
    p.add_argument("--config", default=None)
    return p.parse_args(argv)


class LivePublisher:
    """Frames in, channels out (one bus message at a time)."""

    def __init__(self, ch: Any, sc: Any, clock: str) -> None:
        from firmware.core.reference import Reference
        from hil.grid import reference_path
        from protocol import frametable, telemetry

        self.ch, self.sc, self.clock = ch, sc, clock
        self.frametable, self.telemetry = frametable, telemetry
        self.ref = Reference(sc.reference)
        self.rk = np.zeros(5)
        self.ref_xy = reference_path(sc, sc.steps)
        self.driven = np.zeros((MAX_PATH_POINTS, 2))
        self.n_driven = 0
        self.xy = (0.0, 0.0)
        self.count = 0
        self.k = 0
        self.published = 0
        self._scene_at = 0.0

    def t_ns(self, msg: Any) -> int:
        from hil.recording.channels import grid_time_ns

        if self.clock == "lockstep":
            return grid_time_ns(self.k, 0, self.sc.T)
        return round(float(msg.timestamp) * 1e9) if msg.timestamp else time.time_ns()

    def on_message(self, msg: Any) -> None:
        from hil.recording.channels import T_REF, T_TRUE

        ft, tm = self.frametable, self.telemetry
        if msg.arbitration_id == ft.ID_ENCODER_RIGHT and not msg.is_remote_frame:
            self.count += 1
            self.k = self.count - 1
        t = self.t_ns(msg)
        self.ch.log_frame(msg, self.k, t)
        self.published += 1
        if msg.arbitration_id == ft.ID_SIM_POSE_XY:
            xy = tm.decode_sim_pose_xy(msg.data)
            if xy is not None:
                self.xy = xy
        elif msg.arbitration_id == ft.ID_SIM_POSE_PHI:
            v = tm.decode_sim_pose_phi(msg.data)
            if v is not None:
                phi, step = v
                self.ch.log_pose(T_TRUE, (self.xy[0], self.xy[1], phi), t)
                self.ref.sample(step * self.sc.T, self.rk)
                self.ch.log_pose(T_REF, self.rk[:3], t)
                if self.n_driven < MAX_PATH_POINTS:
                    self.driven[self.n_driven] = self.xy
                    self.n_driven += 1
        now = time.monotonic()
        if now - self._scene_at >= SCENE_EVERY_S:
            self._scene_at = now
            paths = {"reference": self.ref_xy, "driven": self.driven[: self.n_driven]}
            self.ch.log_paths(paths, t)


def main(argv: Sequence[str] | None = None) -> int:
    import foxglove

    from hil.recording.channels import VizChannels
    from hil.runconfig import load_run_config
    from hil.scenario import with_fields
    from protocol.bus import open_bus

    a = _args(argv)
    sc, _ = load_run_config(a.config, a.scenario, a.seconds)
    if a.period:
        sc = with_fields(sc, T=a.period)
    ctx = foxglove.Context()
    server = foxglove.start_server(name="dualcan", host=HOST, port=a.port, context=ctx)
    pub = LivePublisher(VizChannels(ctx), sc, a.clock)
    bus = open_bus(a.interface, a.channel)
    stop = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: stop.set())
    print(f"ws://{HOST}:{server.port}", flush=True)
    try:
        while not stop.is_set():
            try:
                msg = bus.recv(timeout=0.1)
            except Exception as exc:  # the bus went away: the run is over
                print(f"dualcan live: bus closed ({type(exc).__name__}: {exc})", file=sys.stderr)
                break
            if msg is not None:
                pub.on_message(msg)
    finally:
        with contextlib.suppress(Exception):
            bus.shutdown()
        server.stop()
    print(f"dualcan live: published {pub.published} frames", file=sys.stderr)
    return 0


def start_live(
    iface: str, chan: str, port: int, node_args: Sequence[str], log_path: Path,
    timeout: float = 20.0,
) -> tuple[subprocess.Popen[bytes], str]:  # fmt: skip
    """Start ``python -m hil.recording.live`` on the bus; returns it and its ws:// URL."""
    root = str(Path(__file__).resolve().parents[2])  # the folder that holds hil/ (two up)
    env = dict(os.environ)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["PYTHONUNBUFFERED"] = "1"
    cmd = [sys.executable, "-m", "hil.recording.live", "--interface", iface, "--channel", chan,
           "--port", str(port), *node_args]  # fmt: skip
    from hil import lifeline  # no orphan server if we are killed

    p = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=open(log_path, "wb"),  # noqa: SIM115
        env=env, process_group=0,
        preexec_fn=lifeline.preexec(signal.SIGTERM),
    )  # fmt: skip
    assert p.stdout is not None
    t_end = time.monotonic() + timeout
    line = b""
    while time.monotonic() < t_end:
        line = p.stdout.readline()
        if line.startswith(b"ws://") or not line:
            break
    if not line.startswith(b"ws://"):
        p.kill()
        p.wait(5)
        raise RuntimeError(f"the live view did not start (see {log_path})")
    stdout = p.stdout
    threading.Thread(target=lambda: [None for _ in iter(stdout.readline, b"")],
                     name="live-stdout", daemon=True).start()  # fmt: skip
    return p, line.decode().strip()


if __name__ == "__main__":
    sys.exit(main())
