"""Stall injection (hil/stall.py): the spec grammar, one-line exit-2 errors, and a
frozen child that is always continued."""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.cli import main
from hil.stall import StallInjector, StallPlan, parse_stall


def test_spec_at_given_times_and_every() -> None:
    p = parse_stall("controller:100ms@5s,10s")
    assert (p.target, p.duration_s, p.at_s) == ("controller", 0.1, (5.0, 10.0))
    assert p.times(60) == [5.0, 10.0] and p.times(7) == [5.0]
    e = parse_stall("emulator:200ms/5s")
    assert e.times(20) == [5.0, 10.0, 15.0]
    assert parse_stall("emulator:200ms/5s+2s").times(13) == [2.0, 7.0, 12.0]
    assert parse_stall("controller:50ms@0,1").at_s == (0.0, 1.0)


@pytest.mark.parametrize(
    "bad",
    ["bus:100ms@5s", "controller:100ms", "controller:0ms@5s", "controller:-1s@5s",
     "controller:nan@5s", "controller:11s@5s", "controller:100ms@10s,5s",
     "controller:300ms@5s,5.1s", "emulator:200ms/100ms", "emulator:200ms/inf",
     "controller:100ms@5s,"],
)  # fmt: skip
def test_bad_specs_are_rejected(bad: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError):
        parse_stall(bad)


def test_bad_spec_on_the_command_line_is_one_line_and_exit_2(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["run", "--clock", "realtime", "--stall", "controller:100ms", "--out", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    # argparse's usage (wrapped) comes first, as for every usage error; then one line
    lines = [x for x in err.splitlines() if x.strip() and not x.startswith(("usage:", " "))]
    assert len(lines) == 1 and "--stall" in lines[0] and "controller:100ms" in lines[0], err


def _state(pid: int) -> str:
    stat = Path(f"/proc/{pid}/stat").read_text()
    return stat.rsplit(")", 1)[1].split()[0]  # R, S, T (stopped), ...


@pytest.mark.skipif(sys.platform != "linux", reason="needs Linux /proc")
def test_a_frozen_child_is_continued_when_the_injector_stops_early() -> None:
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        inj = StallInjector(StallPlan("emulator", 5.0, at_s=(0.0,)), child.pid, 60.0)
        inj.start(time.monotonic())
        for _ in range(500):  # wait until the freeze is in force (bounded, not timed)
            if _state(child.pid) == "T":
                break
            time.sleep(0.01)
        assert _state(child.pid) == "T"
        inj.stop()  # before the 5 s are up: the child must run again
        assert _state(child.pid) != "T"
        assert inj.report()["done"] == [] or inj.report()["done"][0]["frozen_s"] < 5.0
    finally:
        child.kill()
        child.wait()


@pytest.mark.skipif(sys.platform != "linux", reason="needs Linux /proc")
def test_a_stall_is_made_and_recorded_on_the_monotonic_clock() -> None:
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        inj = StallInjector(parse_stall("controller:50ms@0,0.2"), child.pid, 60.0)
        t0 = time.monotonic()
        inj.start(t0)
        while len(inj.done) < 2 and time.monotonic() - t0 < 30:
            time.sleep(0.02)
        inj.stop()
        rep = inj.report()
        assert rep["requested"] == 2 and len(rep["done"]) == 2 and rep["error"] is None
        for d, at in zip(rep["done"], (0.0, 0.2)):
            assert d["frozen_s"] >= 0.05 and d["at_s"] >= at
            assert d["cont_monotonic"] - d["stop_monotonic"] == pytest.approx(d["frozen_s"])
        assert _state(child.pid) != "T"
    finally:
        child.kill()
        child.wait()
