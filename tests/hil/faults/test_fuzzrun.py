"""hil.faults.fuzzrun and ``dualcan fuzz``: the running fuzzer counts per kind, keeps
its rate and stops on a count, a duration, an event or a signal."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
from support import child_env

from hil.faults.fuzzframes import FrameFuzzer
from hil.faults.fuzzrun import run_fuzzer


def test_run_fuzzer_counts_per_kind_and_stops_on_count_seconds_or_event() -> None:
    ch = f"fz-{uuid.uuid4()}"
    tx, rx = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    try:
        rep = run_fuzzer(tx, FrameFuzzer("all", 3), count=5000)
        assert rep.total == 5000 and rep.reason == "5000 frames sent" and rep.ok
        got = 0
        while rx.recv(0) is not None:
            got += 1
        assert got == 5000
        assert sum(rep.to_dict()["sent"].values()) == 5000
        # rate: an absolute schedule; median of three short runs within 15 %
        rates = [
            run_fuzzer(tx, FrameFuzzer("flood", i), rate=2000, seconds=0.5).total / 0.5
            for i in range(3)
        ]
        assert 0.85 * 2000 <= sorted(rates)[1] <= 1.02 * 2000
        ev = threading.Event()
        threading.Timer(0.2, ev.set).start()
        t0 = time.monotonic()
        rep = run_fuzzer(tx, FrameFuzzer("random", 4), rate=10, stop=ev)
        assert rep.reason == "stop requested" and time.monotonic() - t0 < 1.0
    finally:
        tx.shutdown()
        rx.shutdown()


def test_cli_reports_what_it_sent_per_kind(tmp_path: Path) -> None:
    summary = tmp_path / "fuzz.json"
    out = subprocess.run(
        [sys.executable, "-m", "hil", "fuzz", "--interface", "virtual", "--channel", "cli",
         "--kinds", "random,nan,flood,heartbeat", "--count", "3000", "--seed", "9", "--json",
         "--summary", str(summary)],
        capture_output=True, text=True, env=child_env(), timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    assert rep == json.loads(summary.read_text())
    assert rep["total"] == 3000 and sum(rep["sent"].values()) == 3000
    assert set(rep["sent"]) == {"random", "encoder", "torque", "flood", "heartbeat"}
    assert rep["seed"] == 9 and rep["reason"] == "3000 frames sent"
    lines = out.stderr.strip().splitlines()
    assert "Traceback" not in out.stderr
    assert lines[-1].startswith("dualcan fuzz: sent 3000 frames") and "flood" in lines[-1]


def test_cli_stops_on_sigterm_and_still_reports(tmp_path: Path) -> None:
    p = subprocess.Popen(
        [sys.executable, "-m", "hil", "fuzz", "--interface", "virtual", "--channel", "sig",
         "--rate", "500", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env(),
    )  # fmt: skip
    try:
        # the start line is printed once the stop handlers are in place (start-up takes
        # seconds on a loaded machine: a fixed sleep would signal a process still importing)
        assert p.stderr is not None
        assert "kinds" in p.stderr.readline()
        time.sleep(1.0)
        p.send_signal(signal.SIGTERM)
        stdout, stderr = p.communicate(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, stderr
    rep = json.loads(stdout)
    assert rep["reason"] == "SIGTERM" and rep["total"] > 100
    assert "stopped: SIGTERM" in stderr
