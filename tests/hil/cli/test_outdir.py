"""Output paths: two runs never share a folder; unwritable paths are user errors.

* default folders are created exclusively: concurrent launches from one directory
  (the same second, the same options) each get their own, and each summary is its own;
* an explicit ``--out`` that holds a run is refused (exit 2, one line) unless
  ``--force`` (run, sim, jitter) or ``--resume`` (montecarlo) says so;
* an ``--out`` or ``--status-file`` that cannot be written is exit 2, one line,
  before any process starts (no output folder appears).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from hil.cli import main
from hil.outdir import new_run_dir
from tests.support import child_env

#: the short, harmless arguments of each command that writes an output folder
SHORT = {
    "run": ["run", "--seconds", "1", "--no-progress"],
    "sim": ["sim", "--seconds", "1"],
    "montecarlo": ["montecarlo", "--trials", "1", "--seconds", "1", "--workers", "0",
                   "--no-progress", "--no-plots"],
    "jitter": ["jitter", "--seconds", "1", "--no-cyclictest", "--no-progress", "--no-plot"],
}  # fmt: skip


def one_error_line(err: str, *needles: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err and "error" in lines[0], err
    for n in needles:
        assert n in lines[0], err


def test_new_run_dir_is_exclusive_under_a_race(tmp_path: Path) -> None:
    """Eight threads asking for the same name get eight folders, all new."""
    base = tmp_path / "runs" / "20260101-000000-lockstep-dual-s0"
    base.parent.mkdir()
    (tmp_path / "runs" / base.name).mkdir()  # a run of the same second already there
    with ThreadPoolExecutor(8) as ex:
        got = list(ex.map(lambda _: new_run_dir(base), range(8)))
    assert len(set(got)) == 8
    assert base not in got
    assert sorted(p.name for p in got) == sorted(f"{base.name}-{i}" for i in range(2, 10))


def test_two_concurrent_runs_get_their_own_folders(tmp_path: Path) -> None:
    """Two `dualcan run` started together from one directory: two folders, and each
    summary describes its own run (its length, its cycles)."""
    procs = {
        secs: subprocess.Popen(
            [sys.executable, "-m", "hil", "run", "--seconds", secs, "--no-progress"],
            cwd=tmp_path, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True,
        )
        for secs in ("2", "3")
    }  # fmt: skip
    outs = {}
    for secs, p in procs.items():
        stdout, stderr = p.communicate(timeout=300)
        assert p.returncode == 0, stdout + stderr
        line = next(ln for ln in stdout.splitlines() if ln.startswith("outputs: "))
        outs[secs] = Path(line.removeprefix("outputs: ").split("/can.log")[0])
    assert outs["2"] != outs["3"]
    for secs, out in outs.items():
        folder = out if out.is_absolute() else tmp_path / out
        s = json.loads((folder / "summary.json").read_text())
        assert s["options"]["seconds"] == float(secs)
        assert s["cycles"] == s["steps"] == round(float(secs) / 0.05)
        assert s["out"] == str(out)


@pytest.mark.parametrize("name", sorted(SHORT))
def test_an_out_holding_a_run_is_refused(name: str, tmp_path: Path, capsys) -> None:
    out = tmp_path / "old"
    out.mkdir()
    (out / "summary.json").write_text('{"ok": true, "old": true}\n')
    assert main([*SHORT[name], "--out", str(out)]) == 2
    flag = "--resume" if name == "montecarlo" else "--force"
    one_error_line(capsys.readouterr().err, "--out", "already holds a run", flag)
    assert json.loads((out / "summary.json").read_text())["old"]  # untouched


def test_force_replaces_the_old_run(tmp_path: Path, capsys) -> None:
    out = tmp_path / "old"
    out.mkdir()
    (out / "summary.json").write_text('{"ok": true, "old": true}\n')
    (out / "can.log").write_text("(0.0) vcan0 123#\n")
    assert main([*SHORT["sim"], "--out", str(out), "--force"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert "old" not in s and s["seconds"] == 1.0
    assert not (out / "can.log").exists()  # nothing of the old run is left to mislead


def test_an_empty_or_unrelated_out_is_used(tmp_path: Path) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    assert main([*SHORT["sim"], "--out", str(out)]) == 0
    assert (out / "summary.json").exists() and (out / "notes.txt").read_text() == "mine\n"


def _bad_outs(tmp_path: Path) -> list[str]:
    f = tmp_path / "a-file"
    f.write_text("x")
    return ["/etc/passwd/x", str(f), "/proc/nope", str(f / "below")]


@pytest.mark.parametrize("name", sorted(SHORT))
def test_an_unwritable_out_is_one_line_before_anything_starts(
    name: str, tmp_path: Path, capsys, monkeypatch
) -> None:
    monkeypatch.chdir(tmp_path)
    for bad in _bad_outs(tmp_path):
        assert main([*SHORT[name], "--out", bad]) == 2, bad
        one_error_line(capsys.readouterr().err, "--out", bad)
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("name", ["run", "controller", "emulator"])
def test_an_unwritable_status_file_is_one_line(
    name: str, tmp_path: Path, capsys, monkeypatch
) -> None:
    """Refused before a bus is opened or a process started (no bus runs here: the
    check must come first, or the message would be about the bus)."""
    monkeypatch.chdir(tmp_path)
    argv = {"run": SHORT["run"], "controller": ["controller", "--seconds", "1"],
            "emulator": ["emulator"]}[name]  # fmt: skip
    bad_outs = _bad_outs(tmp_path)  # an existing file is a status file to replace
    for bad in [*bad_outs[:1], *bad_outs[2:], str(tmp_path)]:
        assert main([*argv, "--status-file", bad]) == 2, bad
        one_error_line(capsys.readouterr().err, "--status-file", bad)
    assert not (tmp_path / "runs").exists()
    assert os.listdir(tmp_path) == ["a-file"]
