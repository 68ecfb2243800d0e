"""Running a campaign (hil.montecarlo.campaign_run, executors, trials): the same numbers
on every executor and as ``dualcan sim``, resume, Ctrl-C, the command line."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from mcruns import small_campaign, stop_after, strip_wall, tiny_design

from hil.montecarlo.campaign import parse_sweep
from hil.montecarlo.campaign_run import run_campaign
from hil.montecarlo.design import DesignRun, cell_id
from hil.montecarlo.design_run import run_design
from hil.montecarlo.executors import InlineExecutor, process_pool
from hil.montecarlo.results import Row, read_results
from hil.montecarlo.stats import summarise
from protocol.configtools import ConfigError

ROOT = Path(__file__).resolve().parents[3]


def _costs(path: Path) -> dict[tuple[int, str, str], float]:
    rows, _ = read_results(path)
    return {(int(r["trial"]), r["mode"], r["sweep_value"]): float(r["cost"]) for r in rows}


# ----------------------------------------------------------------- the protocol
def test_reduced_campaign_robust_ordering(tmp_path: Path) -> None:
    """A reduced campaign of the default scenario, seeds fixed: the robust part of Table I.

    What the full protocol (docs/reproduction.md) shows robustly, and so what is
    asserted here: dual beats cautious (85/100 trials at 180 s; the cautious mode's
    start-up "turn-off", Remark 3.6), HCE's first torques are the largest
    ("excessive control actions"), nothing diverges. Not asserted, because our
    full protocol does not show it: dual below HCE and TNA, and the variance order.
    """
    camp = small_campaign(trials=6, seconds=20.0)
    with process_pool(2) as ex:
        run = run_campaign(camp, tmp_path, ex, progress=False)
    assert run.complete and len(run.rows) == 24
    rows = [Row.parse(r) for r in run.rows]
    assert not any(r.diverged or r.fault for r in rows)
    by = {(r.trial, r.mode): r for r in rows}
    s = summarise(camp, run.rows)["modes"]
    assert s["dual"]["mean"] < s["cautious"]["mean"]
    assert s["cautious"]["paired_vs_dual"]["other_lower_in"] >= 5  # dual lower in >= 5 of 6
    for i in range(6):
        assert by[(i, "hce")].max_torque >= by[(i, "dual")].max_torque  # 99 of 100 at 180 s
    assert s["hce"]["max_torque_median"] > 2.0 * s["dual"]["max_torque_median"]
    for m in ("hce", "cautious", "dual", "tna"):
        assert s[m]["trials"] == 6 and s[m]["capped"] == 0


def test_same_trial_same_cost_as_sim(tmp_path: Path) -> None:
    """Trial i of a campaign is ``dualcan sim --seed i``: bit-identical cost.

    Montecarlo runs every trial with one BLAS thread (hil.montecarlo.trials.limit_blas_threads),
    as ``sim`` does (hil/__init__.py); OpenBLAS's threaded path would round differently
    (measured: the 180-s cost changes in the 9th digit).
    """
    camp = small_campaign(trials=2, seconds=10.0, modes=("dual", "hce"))
    run_campaign(camp, tmp_path / "mc", InlineExecutor(), progress=False)
    costs = _costs(tmp_path / "mc" / "results.csv")
    for mode, seed in (("dual", 1), ("hce", 0)):
        cmd = [sys.executable, "-m", "hil", "sim", "--json", "--mode", mode, "--seed", str(seed)]
        cmd += ["--seconds", "10"]
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
        out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, check=True)
        assert json.loads(out.stdout)["cost"] == costs[(seed, mode, "")]
    # Without the variable, hil/__init__ sets one BLAS thread itself: identical again.
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    env["PYTHONPATH"] = str(ROOT)
    cmd = [sys.executable, "-m", "hil", "sim", "--json", "--seed", "1", "--seconds", "10"]
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    assert json.loads(out.stdout)["cost"] == costs[(1, "dual", "")]


# ----------------------------------------------------------------- executors
@pytest.mark.slow
@pytest.mark.parametrize("processes", [True, False])
def test_dask_local_cluster_matches_process_pool(tmp_path: Path, processes: bool) -> None:
    distributed = pytest.importorskip("distributed")
    camp = small_campaign(trials=2, seconds=5.0)
    with process_pool(2) as ex:
        run_campaign(camp, tmp_path / "pool", ex, progress=False)
    from hil.montecarlo.executors import dask_executor, shutdown_executor

    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=processes,
        protocol="tcp://",  # a real socket on loopback, also for threads in one process
        host="127.0.0.1",
        dashboard_address=None,
        worker_dashboard_address=None,
    ) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        ex, close = dask_executor(cluster.scheduler_address)  # what --scheduler uses
        try:
            run = run_campaign(camp, tmp_path / "dask", ex, progress=False)
        finally:
            shutdown_executor(ex, cancel=False)
            close()
    assert run.complete
    a = strip_wall(tmp_path / "pool" / "results.csv")
    b = strip_wall(tmp_path / "dask" / "results.csv")
    assert a == b and len(a) == 1 + 8


def test_dask_missing_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    from hil.montecarlo.executors import dask_executor

    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(ConfigError, match=r"pip install 'dualcan\[dask\]'"):
        dask_executor("tcp://127.0.0.1:1")


# ----------------------------------------------------------------- resume
def test_resume_more_trials_equals_one_run(tmp_path: Path) -> None:
    camp3 = small_campaign(trials=3, seconds=4.0)
    run_campaign(camp3, tmp_path / "full", InlineExecutor(), progress=False)
    run_campaign(
        small_campaign(trials=1, seconds=4.0), tmp_path / "r", InlineExecutor(), progress=False
    )
    r = run_campaign(camp3, tmp_path / "r", InlineExecutor(), resume=True, progress=False)
    assert r.complete and r.new == 8
    assert strip_wall(tmp_path / "full" / "results.csv") == strip_wall(
        tmp_path / "r" / "results.csv"
    )


@dataclass(frozen=True)
class _Kind:
    """A campaign or a designed experiment, as the resume tests see it."""

    #: (out, executor, resume, on_row) -> the run's result
    run: Callable[..., Any]
    #: the results files of a run's folder, relative to it
    files: Callable[[Path], list[Path]]
    total: int
    #: the word the refusals name it by
    word: str
    #: the same out folder, another run of this kind: refused on --resume
    other: Callable[..., Any]


def _campaign_kind() -> _Kind:
    camp = small_campaign(trials=8, seconds=3.0, modes=("dual", "tna"))
    other = small_campaign(trials=8, seconds=4.0, modes=("dual", "tna"))
    return _Kind(
        lambda out, ex, **kw: run_campaign(camp, out, ex, progress=False, **kw),
        lambda out: [Path("results.csv")],
        16,
        "campaign",
        lambda out, ex, **kw: run_campaign(other, out, ex, progress=False, **kw),
    )


def _design_kind() -> _Kind:
    run = tiny_design(trials=3, seconds=1.5)
    other = DesignRun(design=run.design, base=run.base, trials=3, modes=("dual", "hce"))
    return _Kind(
        lambda out, ex, **kw: run_design(run, out, ex, progress=False, **kw),
        lambda out: [Path("cells") / cell_id(c) / "results.csv" for c in run.cells],
        24,
        "design",
        lambda out, ex, **kw: run_design(other, out, ex, progress=False, **kw),
    )


@pytest.fixture(params=["campaign", "design"])
def kind(request: pytest.FixtureRequest) -> _Kind:
    return _campaign_kind() if request.param == "campaign" else _design_kind()


def test_interrupted_then_resumed_equals_one_run(tmp_path: Path, kind: _Kind) -> None:
    """KeyboardInterrupt mid-run (as Ctrl-C raises it): finished trials are kept, whole."""
    kind.run(tmp_path / "full", InlineExecutor())
    with process_pool(2) as ex:
        r1 = kind.run(tmp_path / "r", ex, on_row=stop_after(3))
    assert r1.interrupted and not r1.complete
    read = [read_results(tmp_path / "r" / f) for f in kind.files(tmp_path / "r")]
    kept = sum(len(rows) for rows, _ in read)
    assert 3 <= kept < kind.total and sum(bad for _, bad in read) == 0
    r2 = kind.run(tmp_path / "r", InlineExecutor(), resume=True)
    assert r2.complete and r2.new == kind.total - kept
    for f in kind.files(tmp_path / "r"):
        assert strip_wall(tmp_path / "full" / f) == strip_wall(tmp_path / "r" / f)


def test_a_folder_that_holds_a_run_is_refused_unless_resumed_as_the_same(
    tmp_path: Path, kind: _Kind
) -> None:
    """Without resume, a folder that holds a run is refused; resumed, it must be the same
    campaign or design (another one is refused before anything runs)."""
    out = tmp_path / "r"
    out.mkdir()
    kind.run(out, InlineExecutor(), on_row=stop_after(1))
    with pytest.raises(ConfigError, match=f"already holds a {kind.word}"):
        kind.run(out, InlineExecutor())
    with pytest.raises(ConfigError, match=f"different {kind.word}"):
        kind.other(out, InlineExecutor(), resume=True)


def test_resume_skips_a_torn_last_line(tmp_path: Path) -> None:
    camp = small_campaign(trials=2, seconds=2.0, modes=("tna",))
    run_campaign(camp, tmp_path / "full", InlineExecutor(), progress=False)
    run_campaign(small_campaign(trials=1, seconds=2.0, modes=("tna",)), tmp_path / "r",
                 InlineExecutor(), progress=False)  # fmt: skip
    with (tmp_path / "r" / "results.csv").open("a") as fh:
        fh.write("1,1,tna,,,12.5")  # a write cut short by a crash
    run_campaign(camp, tmp_path / "r", InlineExecutor(), resume=True, progress=False)
    assert strip_wall(tmp_path / "full" / "results.csv") == strip_wall(
        tmp_path / "r" / "results.csv"
    )


@pytest.mark.slow
def test_ctrl_c_on_the_command_line_then_resume(tmp_path: Path) -> None:
    """A real SIGINT to the process group (what a terminal's Ctrl-C sends)."""
    out = tmp_path / "mc"
    args = ["--trials", "24", "--seconds", "6", "--modes", "dual,tna", "--workers", "2"]
    cmd = [sys.executable, "-m", "hil", "montecarlo", *args, "--out", str(out), "--no-plots"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        start_new_session=True,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        rows, _ = read_results(out / "results.csv") if (out / "results.csv").exists() else ([], 0)
        if len(rows) >= 4:
            break
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "--resume" in err.decode()
    kept, bad = read_results(out / "results.csv")
    assert 4 <= len(kept) < 48 and bad == 0
    done = subprocess.run([*cmd, "--resume"], cwd=ROOT, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    camp = small_campaign(trials=24, seconds=6.0, modes=("dual", "tna"))
    run_campaign(camp, tmp_path / "ref", InlineExecutor(), progress=False)
    assert strip_wall(out / "results.csv") == strip_wall(tmp_path / "ref" / "results.csv")


# ----------------------------------------------------------------- sweeps
def test_q3_sweep_endpoints_are_hce_and_cautious(tmp_path: Path) -> None:
    """Q3 = −Q1 is HCE and Q3 = 0 is cautious (Remark 3.6): the same numbers."""
    sw = parse_sweep("q3_scale=-1,-0.8,0")
    camp = small_campaign(trials=2, seconds=3.0, sweep=sw)
    assert camp.variants() == [("dual", -1.0), ("dual", -0.8), ("dual", 0.0)]
    run_campaign(camp, tmp_path / "sw", InlineExecutor(), progress=False)
    ref = small_campaign(trials=2, seconds=3.0, modes=("hce", "cautious", "dual"))
    run_campaign(ref, tmp_path / "ref", InlineExecutor(), progress=False)
    a, b = _costs(tmp_path / "sw" / "results.csv"), _costs(tmp_path / "ref" / "results.csv")
    for i in range(2):
        assert a[(i, "dual", "-1.0")] == b[(i, "hce", "")]
        assert a[(i, "dual", "0.0")] == b[(i, "cautious", "")]
        assert a[(i, "dual", "-0.8")] == b[(i, "dual", "")]
    rows, _ = read_results(tmp_path / "sw" / "results.csv")
    s = summarise(camp, rows)
    assert [v["value"] for v in s["sweep"]["values"]] == [-1.0, -0.8, 0.0]
    assert s["sweep"]["values"][1]["dual"]["paired_vs_q3_scale=-1"]["n"] == 2


def test_cli_end_to_end(tmp_path: Path) -> None:
    from hil.cli import main

    out = tmp_path / "cli"
    rc = main(["montecarlo", "--trials", "2", "--seconds", "4", "--workers", "0",
               "--out", str(out), "--no-progress"])  # fmt: skip
    assert rc == 0
    for name in ("results.csv", "campaign.json", "summary.json", "table1.txt"):
        assert (out / name).exists(), name
    for name in ("fig2.png", "cost_per_mode.png"):
        assert (out / name).stat().st_size > 10_000, name
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] and set(s["modes"]) == {"hce", "cautious", "dual", "tna"}
    assert s["modes"]["dual"]["trials"] == 2
    assert main(["montecarlo", "--out", str(out), "--trials", "2"]) == 2  # exists: usage error


def test_same_trial_same_cost_as_sim_with_the_drive_limits(tmp_path: Path) -> None:
    """With the hardware profile on both sides, trial i of a campaign is still
    ``dualcan sim --seed i --hardware default``, bit for bit, saturation included;
    the output says which limits applied."""
    from protocol.hardware import load_profile

    hw = load_profile()
    camp = dataclasses.replace(small_campaign(trials=2, seconds=10.0, modes=("hce",)), hardware=hw)
    run_campaign(camp, tmp_path / "mc", InlineExecutor(), progress=False)
    costs = _costs(tmp_path / "mc" / "results.csv")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "hil", "sim", "--json", "--mode", "hce", "--seed", "1"]
    out = subprocess.run([*cmd, "--seconds", "10", "--hardware", "default"], cwd=ROOT, env=env,
                         capture_output=True, text=True, check=True)  # fmt: skip
    s = json.loads(out.stdout)
    assert s["cost"] == costs[(1, "hce", "")] and s["drive_limits"] == hw.name
    assert s["torque_limit"] == hw.torque_limit and max(s["saturated_steps"]) > 0
    plain = subprocess.run([*cmd[:4], "--seconds", "1"], cwd=ROOT, env=env,
                           capture_output=True, text=True, check=True)  # fmt: skip
    assert "drive limits: none (the paper's simulation has none)" in plain.stdout
