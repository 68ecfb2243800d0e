"""No child of a ``dualcan`` command outlives it, whatever kills it (``kill -9`` too).

Each test starts a command, waits until its children are up, records every process
whose ancestry is the command (pid and start time, from /proc), kills the command
with SIGKILL and asserts that none of them remains within a bounded wait: the pool
workers and the multiprocessing resource tracker of ``montecarlo``; the bus,
emulator and controller of ``run``; the same and cyclictest for ``jitter``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.support import child_env

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")

#: how long the survivors may take to go (they are signalled at once; this is a bound
#: for a loaded machine, not a timing claim)
GRACE = 60.0


def _stat(pid: int) -> tuple[int, str, int] | None:
    """(ppid, state, start time in ticks) of ``pid``, None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[1].split()
    return int(fields[1]), fields[0], int(fields[19])


def descendants(root: int) -> dict[int, int]:
    """pid -> start time of every living process below ``root``."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            st = _stat(int(entry))
            if st is not None:
                children.setdefault(st[0], []).append(int(entry))
    found: dict[int, int] = {}
    todo = list(children.get(root, []))
    while todo:
        pid = todo.pop()
        st = _stat(pid)
        if st is not None and st[1] != "Z":
            found[pid] = st[2]
            todo += children.get(pid, [])
    return found


def alive(procs: dict[int, int]) -> dict[int, str]:
    """Those of ``procs`` still running (same pid and start time, not a zombie)."""
    out = {}
    for pid, start in procs.items():
        st = _stat(pid)
        if st is not None and st[2] == start and st[1] != "Z":
            try:
                out[pid] = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
        # else gone (or its pid reused by another process)
    return out


def kill9_and_check(argv: list[str], cwd: Path, ready: int, timeout: float = 120.0) -> int:
    """Start ``python -m hil argv``, wait for ``ready`` descendants, SIGKILL it, and
    assert every descendant is gone within :data:`GRACE`. Returns how many there were."""
    p = subprocess.Popen([sys.executable, "-m", "hil", *argv], cwd=cwd, env=child_env(),
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    procs: dict[int, int] = {}
    try:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end and p.poll() is None:
            procs = descendants(p.pid)
            if len(procs) >= ready:
                break
            time.sleep(0.2)
        assert p.poll() is None, "the command ended before its children were up"
        assert len(procs) >= ready, procs
        time.sleep(1.0)  # let them get busy
        procs.update(descendants(p.pid))
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        t_end = time.monotonic() + GRACE
        while alive(procs) and time.monotonic() < t_end:
            time.sleep(0.2)
        assert not alive(procs), f"outlived the command: {alive(procs)}"
    finally:
        for pid in alive(procs):
            os.kill(pid, signal.SIGKILL)
        if p.poll() is None:
            p.kill()
            p.wait(5)
    return len(procs)


def test_montecarlo_workers_and_resource_tracker_die_with_it(tmp_path: Path) -> None:
    # 2 workers + the resource tracker
    n = kill9_and_check(
        ["montecarlo", "--trials", "50", "--seconds", "180", "--workers", "2",
         "--no-progress", "--no-plots", "--out", str(tmp_path / "mc")],
        tmp_path, ready=3,
    )  # fmt: skip
    assert n >= 3


def test_run_nodes_and_bus_die_with_it(tmp_path: Path) -> None:
    # bus, emulator, controller
    kill9_and_check(
        ["run", "--clock", "realtime", "--seconds", "600", "--no-progress",
         "--out", str(tmp_path / "run")],
        tmp_path, ready=3,
    )  # fmt: skip


@pytest.mark.skipif(
    not any(Path(d, "cyclictest").exists() for d in [*os.get_exec_path(), "/usr/bin"]),
    reason="cyclictest not installed",
)
def test_jitter_nodes_bus_and_cyclictest_die_with_it(tmp_path: Path) -> None:
    # bus, emulator, controller, cyclictest
    kill9_and_check(
        ["jitter", "--seconds", "600", "--no-progress", "--no-plot",
         "--out", str(tmp_path / "jitter")],
        tmp_path, ready=4,
    )  # fmt: skip


def _frames_after(log: Path, t: float) -> list[tuple[int, bytes]]:
    """(id, payload) of the frames can.log stamped after ``t`` (Unix s)."""
    import can

    return [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(log)) if m.timestamp > t]


def test_a_killed_run_stops_in_order_and_leaves_its_records(tmp_path: Path) -> None:
    """``kill -9`` of ``dualcan run`` mid-run (realtime): the nodes' safe stop reaches
    the bus after the kill (zero torques, IDLE, Estop if the drives do not acknowledge),
    both nodes write their summaries, run.mcap reads to within 1.5 s of the kill,
    the private socket directory is gone, and no child outlives the command."""
    mcap_reader = pytest.importorskip("mcap.reader", reason="mcap (the viz extra) is absent")
    from hil import lifeline
    from protocol import frametable

    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "hil", "run", "--clock", "realtime",
                          "--seconds", "600", "--no-progress", "--out", str(out)],
                         cwd=tmp_path, env=child_env(), stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)  # fmt: skip
    procs: dict[int, int] = {}
    try:
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end and b"00E#" not in _read(out / "can.log"):
            time.sleep(0.2)  # the loop commands torques
        time.sleep(3.0)  # a few seconds of run, more than one recorder chunk
        procs = descendants(p.pid)
        assert len(procs) >= 4, procs  # bus, recorder, emulator, controller
        t_kill = time.time()
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        t_dead = time.monotonic()
        while alive(procs) and time.monotonic() < t_dead + GRACE:
            time.sleep(0.05)
        gone_after = time.monotonic() - t_dead
        assert not alive(procs), f"outlived the command: {alive(procs)}"
    finally:
        for pid in alive(procs):
            os.kill(pid, signal.SIGKILL)
    print(f"children gone {gone_after:.2f} s after the kill (bound {lifeline.ORPHAN_BOUND} s)")
    after = _frames_after(out / "can.log", t_kill)
    zero = bytes(4)
    ctl = json.loads((out / "controller.json").read_text())
    for torque, state, estop in (
        (frametable.ID_TORQUE_RIGHT, frametable.ID_SET_AXIS_STATE_RIGHT, frametable.ID_ESTOP_RIGHT),
        (frametable.ID_TORQUE_LEFT, frametable.ID_SET_AXIS_STATE_LEFT, frametable.ID_ESTOP_LEFT),
    ):
        assert (torque, zero) in [(i, d[:4]) for i, d in after], "no zero torque after the kill"
        assert (state, frametable.IDLE.to_bytes(4, "little") + bytes(4)) in after, (
            "no IDLE after it"
        )
        assert ctl["acknowledged"] or (estop, b"") in after, "neither IDLE acknowledged nor Estop"
    for node in ("controller", "emulator"):
        summary = out / f"{node}.json"
        assert summary.stat().st_mtime > t_kill, f"{node}.json was not written at the stop"
        assert json.loads(summary.read_text())  # whole, strict JSON
    assert ctl["reason"] == "SIGTERM" and ctl["safe_frames_failed"] == 0
    with open(out / "run.mcap", "rb") as fh:
        times = [json.loads(m.data)["timestamp"]
                 for _s, c, m in mcap_reader.make_reader(fh).iter_messages(log_time_order=False)
                 if c.topic == "/can/frames"]  # fmt: skip
    assert times and max(times) >= t_kill - 1.5, max(times, default=0) - t_kill
    channel = next(iter(can_log_channels(out / "can.log")))
    assert not Path(channel).parent.exists(), f"left behind: {Path(channel).parent}"


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError:
        return b""


def can_log_channels(log: Path) -> set[str]:
    """The channel field of can.log's lines: the relay's socket path."""
    return {line.split()[1] for line in log.read_text().splitlines() if line.strip()}
