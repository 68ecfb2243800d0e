"""Start-up: no process of a dry run imports what it does not use."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from support import ROOT, child_env

#: what each process of ``dualcan run`` (default bus, lockstep) must never import
FORBIDDEN = {
    # cantools: the recorder finishes a lockstep run.mcap (the launcher rewrites it
    # only in realtime, or when the recorder could not)
    "launcher": {"filterpy", "scipy", "can_remote", "dask", "hdrh", "cantools"},
    "bus": {"can", "numpy", "filterpy", "scipy", "can_remote", "cantools", "matplotlib"},
    # scipy: filterpy's KalmanFilter alone (firmware/core/kalman.py)
    "controller": {"scipy", "matplotlib", "can_remote", "cantools", "dask", "hdrh", "tqdm"},
    "emulator": {"filterpy", "scipy", "matplotlib", "can_remote", "cantools", "dask", "tqdm"},
}


def imported(text: str) -> set[str]:
    """Top-level packages named in ``-X importtime`` output."""
    return {m[1].split(".")[0] for m in re.finditer(r"import time:.*\| +(\S+)$", text, re.M)}


def test_each_process_of_a_run_imports_only_what_it_uses(tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = subprocess.run(
        [sys.executable, "-m", "hil", "run", "--seconds", "2", "--out", str(out),
         "--no-progress"],
        env={**child_env(), "PYTHONPROFILEIMPORTTIME": "1"}, cwd=ROOT, capture_output=True,
        text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    texts = {"launcher": r.stderr}
    texts |= {n: (out / f"{n}.out").read_text() for n in ("controller", "emulator")}
    texts["bus"] = (out / "bus.out").read_text()
    for name, text in texts.items():
        mods = imported(text)
        assert mods, f"no import profile from the {name}"
        assert not mods & FORBIDDEN[name], (name, sorted(mods & FORBIDDEN[name]))
    # and what they do use is there: the profile is real
    assert "filterpy" in imported(texts["controller"]) and "can" in imported(texts["emulator"])
    assert "matplotlib" in imported(texts["launcher"])  # path.png, made at the end
