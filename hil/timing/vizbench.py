"""What the recording and the live view cost: ``python -m hil.timing.vizbench``.

Runs ``dualcan run`` configurations in turn (A B C A B C ...: the machine's drift
hits all alike) and prints medians:

* lockstep: the controller's loop steps/s and the whole run's wall time without
  recording (``--no-mcap``), with ``run.mcap`` (the default) and with ``--live``;
  the time to write run.mcap and its size per simulated minute;
* realtime (``--realtime SECONDS``): the cycle work p99 (wake-up to end of the
  cycle) and the wake-up lateness p99, without and with ``--live``.

With ``--live`` a WebSocket client (``websockets``, the test extra) subscribes to
every channel, so the figure includes serving one viewer.

The machine is shared: quote medians, compare within one call, say the load.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import socket
import statistics
import sys
import tempfile
import threading
import time
from typing import Any

from hil.launcher import RunOptions, run_hil
from protocol import strictjson

CONFIGS: dict[str, dict[str, Any]] = {
    "no recording": {"recording": False},
    "run.mcap": {},
    "run.mcap + live": {"live": 0},
}


class Watcher(threading.Thread):
    """A Foxglove WebSocket client subscribed to every channel of the live view (so
    the figures include the work of serving one viewer); counts what it receives."""

    def __init__(self, port: int) -> None:
        super().__init__(name="vizbench-watcher", daemon=True)
        self.port, self.received = port, 0
        self.stopped = threading.Event()

    def run(self) -> None:
        from websockets.sync.client import connect
        from websockets.typing import Subprotocol

        while not self.stopped.is_set():
            try:
                url = f"ws://127.0.0.1:{self.port}"
                with connect(
                    url, subprotocols=[Subprotocol("foxglove.sdk.v1")], open_timeout=2
                ) as ws:
                    self._watch(ws)
            except (OSError, TimeoutError, ValueError):
                time.sleep(0.05)
            except Exception:  # the server went away at the end of the run
                time.sleep(0.05)

    def _watch(self, ws: Any) -> None:
        while not self.stopped.is_set():
            try:
                m = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(m, str):
                d = json.loads(m)
                if d.get("op") == "advertise":
                    subs = [{"id": c["id"], "channelId": c["id"]} for c in d["channels"]]
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            else:
                self.received += 1


def _free_port() -> int:
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port: int = sk.getsockname()[1]
        return port


def _one(opts: RunOptions) -> dict[str, Any] | None:
    """One run's figures; None (and one line saying why) if the run failed. With
    ``live``, a :class:`Watcher` subscribes to everything during the run."""
    watcher = None
    if opts.live is not None:
        opts = dataclasses.replace(opts, live=_free_port())
        assert opts.live is not None
        watcher = Watcher(opts.live)
        watcher.start()
    t = time.monotonic()
    code, s = run_hil(opts)
    if watcher is not None:
        watcher.stopped.set()
        watcher.join(5)
        print(f"vizbench: the watcher received {watcher.received} messages", file=sys.stderr)
    if code != 0:
        why = s["interrupted"] or s["processes"]["controller"]["reason"]
        print(f"vizbench: a run failed (exit {code}: {why}); left out", file=sys.stderr)
        return None
    rec = s.get("recording") or {}
    loop = (s.get("controller") or {}).get("loop") or {}
    return {
        "steps_per_s": s["steps_per_second"],
        "wall_s": time.monotonic() - t,
        "write_s": rec.get("write_s"),
        "bytes": rec.get("bytes"),
        "compute_p99_us": loop.get("compute_p99_ns", 0) / 1e3 if loop else None,
        "lateness_p99_us": loop.get("lateness_p99_ns", 0) / 1e3 if loop else None,
    }


def _median(rows: list[dict[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return statistics.median(vals) if vals else None


def bench(seconds: float, repeat: int, realtime: float | None, tmp: str) -> dict[str, Any]:
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in CONFIGS}
    for i in range(repeat):
        for name, extra in CONFIGS.items():
            out = os.path.join(tmp, f"lockstep-{i}-{name.replace(' ', '_')}")
            row = _one(RunOptions(seconds=seconds, out=out, progress=False, **extra))
            if row is not None:
                runs[name].append(row)
    res: dict[str, Any] = {"lockstep": {}, "seconds": seconds, "repeat": repeat}
    for name, rows in runs.items():
        b = _median(rows, "bytes")
        res["lockstep"][name] = {
            "runs": len(rows),
            "steps_per_s": _median(rows, "steps_per_s"),
            "wall_s": _median(rows, "wall_s"),
            "write_s": _median(rows, "write_s"),
            "mib_per_sim_minute": b / 2**20 * 60 / seconds if b else None,
        }
    if realtime:
        rt: dict[str, list[dict[str, Any]]] = {"without live": [], "with live": []}
        for i in range(repeat):
            for name, live in (("without live", None), ("with live", 0)):
                out = os.path.join(tmp, f"realtime-{i}-{name.replace(' ', '_')}")
                opts = RunOptions(seconds=realtime, clock="realtime", out=out, progress=False,
                                  live=live)  # fmt: skip
                row = _one(opts)
                if row is not None:
                    rt[name].append(row)
        res["realtime"] = {
            name: {
                "runs": len(rows),
                **{k: _median(rows, k) for k in ("compute_p99_us", "lateness_p99_us")},
            }
            for name, rows in rt.items()
        }
        res["realtime_seconds"] = realtime
    res["load_average"] = os.getloadavg()
    return res


def cpu_costs(log: str, steps: int = 3000) -> dict[str, float]:
    """CPU time (``time.process_time``, less load-sensitive than wall time) of the
    controller core's step beside the per-step record, and of the live view per frame
    of ``log`` with a WebSocket client subscribed to every channel."""
    import can
    import foxglove

    from firmware.core.config import ControllerConfig
    from firmware.core.controller import Controller
    from firmware.steplog import StepLog
    from hil.recording.channels import VizChannels
    from hil.recording.live import HOST, LivePublisher
    from hil.scenario import get_scenario

    ctrl, rec = Controller(ControllerConfig(mode="dual")), StepLog(steps)
    t_step = t_rec = 0.0
    for i in range(steps):
        t0 = time.process_time()
        ctrl.step(0.01 * i, 0.011 * i, 0.1, 0.11)
        t1 = time.process_time()
        rec.record(ctrl, 0, 0)
        t_step, t_rec = t_step + t1 - t0, t_rec + time.process_time() - t1
    frames = list(can.LogReader(log))
    ctx = foxglove.Context()
    server = foxglove.start_server(name="vizbench", host=HOST, port=0, context=ctx)
    pub = LivePublisher(VizChannels(ctx), get_scenario("paper"), "lockstep")
    watcher = Watcher(server.port)
    watcher.start()
    time.sleep(2.0)  # connected and subscribed
    t0 = time.process_time()
    for m in frames:
        pub.on_message(m)
    t_live = time.process_time() - t0
    time.sleep(1.0)
    watcher.stopped.set()
    server.stop()
    return {"step_us": t_step / steps * 1e6, "record_us": t_rec / steps * 1e6,
            "live_us_per_frame": t_live / len(frames) * 1e6,
            "frames_per_step": len(frames) / (pub.k + 1),
            "watcher_received": watcher.received}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.timing.vizbench", description=__doc__)
    p.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per lockstep run")
    p.add_argument("--repeat", type=int, default=3, help="runs per configuration")
    p.add_argument("--realtime", type=float, help="also realtime runs of this length [s]")
    p.add_argument("--json", action="store_true")
    p.add_argument("--cpu", metavar="CAN_LOG", help="only the CPU costs, on this run's can.log")
    a = p.parse_args(argv)
    if a.cpu:
        c = cpu_costs(a.cpu)
        print(strictjson.dumps(c, indent=None) if a.json else (
            f"CPU per step: core {c['step_us']:.0f} µs, per-step record {c['record_us']:.1f} µs; "
            f"live view {c['live_us_per_frame']:.0f} µs per frame × "
            f"{c['frames_per_step']:.1f} frames per step (a client got "
            f"{c['watcher_received']} messages)"))  # fmt: skip
        print("load average: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
        return 0
    with tempfile.TemporaryDirectory(prefix="vizbench-") as tmp:
        res = bench(a.seconds, a.repeat, a.realtime, tmp)
    if a.json:
        print(strictjson.dumps(res, indent=None))
        return 0
    print(f"lockstep, {a.seconds:g} s simulated, medians of the runs that passed:")
    for name, r in res["lockstep"].items():
        extra = ""
        if r["mib_per_sim_minute"]:
            extra = f"; write {r['write_s']:.2f} s, {r['mib_per_sim_minute']:.2f} MiB/sim-min"
        if not r["runs"]:
            print(f"  {name:16s} no run passed")
            continue
        print(f"  {name:16s} {r['steps_per_s']:7.0f} steps/s, wall {r['wall_s']:.1f} s{extra} "
              f"({r['runs']} runs)")  # fmt: skip
    for name, r in res.get("realtime", {}).items():
        if not r["runs"]:
            print(f"realtime {name:13s} no run passed")
            continue
        print(f"realtime {name:13s} cycle work p99 {r['compute_p99_us']:.0f} µs, "
              f"lateness p99 {r['lateness_p99_us']:.0f} µs ({r['runs']} runs)")  # fmt: skip
    print("load average: " + " ".join(f"{x:.2f}" for x in res["load_average"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
