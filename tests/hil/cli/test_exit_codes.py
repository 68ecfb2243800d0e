"""One exit-code contract, the README's table, for every subcommand.

0 success; 1 a run that failed (the fault class named in the message and in
summary.json); 2 a usage or configuration error (the whole matrix of those is
tests/hil/cli/test_user_errors.py); 130 stopped by SIGINT/SIGTERM; 3-11, the firmware's fault
class, from ``controller`` only (what a deployment supervisor reads). Each case runs
the real entry point (``python -m hil``) and checks the code it returns.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware.faults import Fault
from hil.cli import COMMANDS
from tests.support import child_env

ROOT = Path(__file__).resolve().parents[3]
#: every encoder estimate lost: the controller faults (stale feedback), the run fails
NO_FEEDBACK = "drop=1,dir=recv,ids=0x009+0x029"


def hil(*argv: str, cwd: Path, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hil", *argv], cwd=cwd, env=child_env(),
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


def catches(pid: int, sig: int) -> bool:
    """Process ``pid`` has a handler for ``sig`` (Linux: SigCgt of /proc/PID/status)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = next(int(ln.split()[1], 16) for ln in status.splitlines() if ln.startswith("SigCgt"))
    return bool(mask & (1 << (sig - 1)))


def interrupted(argv: list[str], cwd: Path, sig: int, after: str | None = None) -> int:
    """Start ``python -m hil argv``, send ``sig`` once it is under way, return its code."""
    p = subprocess.Popen([sys.executable, "-m", "hil", *argv], cwd=cwd, env=child_env(),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert p.stderr is not None
        if after is not None:  # wait for the line that says it is running
            for line in p.stderr:
                if after in line:
                    break
        else:  # until hil.cli.main runs: it handles SIGTERM (Python itself only SIGINT)
            t_end = time.monotonic() + 120
            while not catches(p.pid, signal.SIGTERM) and time.monotonic() < t_end:
                time.sleep(0.05)
            time.sleep(0.5)
        p.send_signal(sig)
        p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
    return p.returncode


def readme_table() -> dict[str, str]:
    """code -> the commands column of the README's exit-code table."""
    text = (ROOT / "README.md").read_text()
    rows = re.findall(r"^\| (\d+(?:–\d+)?) \| .*? \| (.*?) \|$", text, re.M)
    return dict(rows)


def test_the_readme_table_is_the_contract() -> None:
    table = readme_table()
    assert set(table) == {"0", "1", "2", "130", "141", "3–11"}, table
    assert table["0"] == table["1"] == table["2"] == table["141"] == "all"
    assert table["3–11"] == "`controller` only"
    assert set(re.findall(r"`(\w+)`", table["130"])) <= set(COMMANDS)


def test_run_that_fails_exits_1_naming_the_fault(tmp_path: Path) -> None:
    r = hil("run", "--seconds", "5", "--no-progress", "--faults", NO_FEEDBACK,
            "--out", "out", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 1, r.stdout + r.stderr
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    ctl = s["processes"]["controller"]
    assert 3 <= ctl["returncode"] <= 11  # the firmware's own class, kept in the summary
    assert s["fault"] == Fault(ctl["returncode"]).label == s["controller"]["fault"]
    assert f"FAILED: {s['fault']}" in r.stdout


def test_jitter_that_fails_exits_1_naming_the_fault(tmp_path: Path) -> None:
    r = hil("jitter", "--seconds", "5", "--no-cyclictest", "--no-progress", "--no-plot",
            "--faults", NO_FEEDBACK, "--out", "out", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 1, r.stdout + r.stderr
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["fault"] in r.stderr and 3 <= s["processes"]["controller"]["returncode"] <= 10


def test_controller_exits_with_its_fault_class(tmp_path: Path) -> None:
    """No drives on its bus: the start-up handshake fails, class 6 (not 1)."""
    r = hil("controller", "--interface", "virtual", "--channel", "nobody", cwd=tmp_path)
    assert r.returncode == Fault.STARTUP, r.stdout + r.stderr
    assert "FAULT startup" in r.stderr + r.stdout


def test_emulator_that_fails_exits_1(tmp_path: Path) -> None:
    """Nobody ever ran its axes: the idle exit is a failure."""
    r = hil("emulator", "--interface", "virtual", "--channel", "x", "--idle-exit", "0.5s",
            cwd=tmp_path)  # fmt: skip
    assert r.returncode == 1, r.stdout + r.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sim_interrupted_exits_130(tmp_path: Path, sig: int) -> None:
    assert interrupted(["sim", "--seconds", "86400"], tmp_path, sig) == 130


def test_montecarlo_interrupted_exits_130(tmp_path: Path) -> None:
    argv = ["montecarlo", "--trials", "50", "--workers", "1", "--no-progress", "--no-plots",
            "--out", "mc"]  # fmt: skip
    assert interrupted(argv, tmp_path, signal.SIGINT, after="dualcan montecarlo:") == 130


def test_bus_stopped_exits_0(tmp_path: Path) -> None:
    assert interrupted(["bus", "--port", "0"], tmp_path, signal.SIGTERM) == 0


def test_fuzz_exits_0(tmp_path: Path) -> None:
    r = hil("fuzz", "--interface", "virtual", "--channel", "x", "--count", "100", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr


def test_replay_match_0_mismatch_1(tmp_path: Path) -> None:
    r = hil("run", "--seconds", "1", "--no-progress", "--out", "out", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    same = hil("replay", "out/can.log", cwd=tmp_path)
    assert same.returncode == 0, same.stdout + same.stderr
    other = hil("replay", "out/can.log", "--mode", "tna", cwd=tmp_path)
    assert other.returncode == 1, other.stdout + other.stderr
    assert "mismatch" in other.stdout


def test_every_command_has_a_case() -> None:
    """Each subcommand's codes are exercised above (2 in tests/hil/cli/test_user_errors.py;
    run's 130 in tests/hil/faults/test_faults_e2e.py)."""
    names = {n.split("_")[1] for n in globals() if n.startswith("test_")}
    assert set(COMMANDS) <= names, set(COMMANDS) - names


def test_an_interrupt_swallowed_while_the_command_imports_still_stops_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A library's bare ``except:`` around an import may eat the KeyboardInterrupt of a
    Ctrl-C that lands then; the command must stop anyway (130), not run on."""
    import hil.cli as cli

    (tmp_path / "swallower.py").write_text(
        "import os, signal, time\n"
        "try:\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "    time.sleep(1)\n"
        "except:  # noqa: E722 - the swallowing library\n"
        "    pass\n"
        "def add_arguments(p): pass\n"
        "def run(args): return 0\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(cli.COMMANDS, "swallow", ("swallower", "swallows an interrupt"))
    monkeypatch.setattr(cli, "_interrupted", False)
    assert cli.main(["swallow"]) == 130


def test_a_reader_that_leaves_ends_the_run_quietly_with_sigpipes_status(tmp_path: Path) -> None:
    """``dualcan run | head -1``: once the reader has gone, the run stops as a command
    whose pipe broke does (141 = 128 + SIGPIPE), without a traceback, and its outputs
    are still written."""
    p = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", "--seconds", "3", "--no-progress", "--out", "r"],
        cwd=tmp_path, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    assert p.stdout is not None and p.stderr is not None
    first = p.stdout.readline()
    p.stdout.close()  # the reader leaves after one line
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 128 + signal.SIGPIPE, err
    assert first.startswith(b"drive limits:") and "Traceback" not in err, err
    assert (tmp_path / "r" / "summary.json").is_file()
