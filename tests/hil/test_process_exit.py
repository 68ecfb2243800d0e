"""The end of a command's processes: the launcher's waits are woken by the child's exit
(not a polling sleep), and a command's own process skips the collector's last passes
at its exit while a test's call of ``main`` does not."""

from __future__ import annotations

import gc
import subprocess
import sys
import time

import pytest
from support import ROOT, child_env

from hil.cli import main
from hil.launcher.processes import terminate, wait_exit


def _child(code: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-c", code], env=child_env(), cwd=ROOT)


def test_wait_exit_returns_the_exit_code_without_sleeping(monkeypatch) -> None:
    """Popen.wait(timeout) sleeps between looks (up to 50 ms): wait_exit must not."""
    p = _child("import time; time.sleep(0.3); raise SystemExit(3)")

    def no_sleep(_s: float) -> None:
        raise AssertionError("wait_exit polled")

    monkeypatch.setattr(time, "sleep", no_sleep)
    assert wait_exit(p, 30.0) == 3 and p.returncode == 3
    assert wait_exit(p, 0.0) == 3  # reaped already: its code again


def test_wait_exit_times_out_as_popen_wait_does() -> None:
    p = _child("import time; time.sleep(30)")
    try:
        with pytest.raises(subprocess.TimeoutExpired):
            wait_exit(p, 0.05)
        assert p.poll() is None
    finally:
        terminate(p, 5.0)
    assert p.returncode is not None and p.returncode != 0


def test_only_the_commands_own_process_freezes_the_collector(capsys) -> None:
    """main([...]) (a test, a study) leaves the collector alone; ``python -m hil``
    freezes it at its end (what is alive then dies with the process)."""
    before = gc.get_freeze_count()
    with pytest.raises(SystemExit):
        main(["bus", "--help"])  # argparse's exit, through main's own end
    capsys.readouterr()
    assert gc.get_freeze_count() == before
    code = (
        "import atexit, gc, sys\n"
        "atexit.register(lambda: print('frozen', gc.get_freeze_count() > 0))\n"
        "sys.argv = ['dualcan', 'bus', '--help']\n"
        "from hil.cli import main\n"
        "raise SystemExit(main())\n"
    )
    r = subprocess.run([sys.executable, "-c", code], env=child_env(), cwd=ROOT,
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().endswith("frozen True"), r.stdout[-500:]
