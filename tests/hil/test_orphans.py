"""No child of a ``dualcan`` command outlives it, whatever kills it (``kill -9`` too).

Each test starts a command, waits until its children are up, records every process
whose ancestry is the command (pid and start time, from /proc), kills the command
with SIGKILL and asserts that none of them remains within a bounded wait: the pool
workers and the multiprocessing resource tracker of ``montecarlo``; the bus,
emulator and controller of ``run``; the same and cyclictest for ``jitter``.
"""

from __future__ import annotations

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
