"""What a run leaves for a reader: frames and channels named truthfully, a path plot
that shows the reference, start, end, the worst error and failure, titled one way."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

import hil.plots
from hil.cli import main
from hil.framenames import frame_name, log_channel
from hil.launcher.summary import sampling_summary
from hil.plots import path_title, plot_path, worst_error
from protocol import frametable

TITLE = re.compile(
    r"^(FAILED \(.+\): )?(run (lockstep|realtime)|sim) · \w+ · \w+ · seed \d+: cost "
)


def test_rtr_requests_are_named_not_unknown() -> None:
    rtr = can.Message(arbitration_id=frametable.ID_ENCODER_LEFT, is_extended_id=False,
                      is_remote_frame=True, dlc=8)  # fmt: skip
    assert frame_name(rtr) == "RTR_GET_ENCODER_ESTIMATES_LEFT"
    data = can.Message(
        arbitration_id=frametable.ID_ENCODER_LEFT, is_extended_id=False, data=bytes(8)
    )
    assert frame_name(data) == "ENCODER_LEFT"
    vbus = can.Message(arbitration_id=frametable.arbitration_id(frametable.AXIS_RIGHT,
                       frametable.CMD_GET_BUS_VOLTAGE_CURRENT), is_extended_id=False,
                       is_remote_frame=True)  # fmt: skip
    assert frame_name(vbus) == "RTR_GET_BUS_VOLTAGE_CURRENT_RIGHT"  # the pre-flight's
    other = can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True)
    assert frame_name(other) == "UNKNOWN"


def test_the_log_channel_is_the_bus_used() -> None:
    assert log_channel("remote", "ws://127.0.0.1:5000/") == "ws://127.0.0.1:5000/"
    assert log_channel("socketcan", "vcan0") == "vcan0"
    assert log_channel("virtual", None) == "virtual"


def test_realtime_run_names_its_frames_and_channel(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    code = main(["run", "--clock", "realtime", "--seconds", "1", "--out", str(out),
                 "--no-progress"])  # fmt: skip
    s = json.loads((out / "summary.json").read_text())
    assert code == 0, s["processes"]
    kinds = s["frames"]["by_kind"]
    assert "UNKNOWN" not in kinds, kinds
    assert kinds["RTR_GET_ENCODER_ESTIMATES_RIGHT"] >= s["cycles"] - 1
    assert sum(kinds.values()) == s["frames"]["total"]
    channels = {line.split()[1] for line in (out / "can.log").read_text().splitlines()}
    assert len(channels) == 1 and "vcan0" not in channels, channels
    assert channels.pop().endswith("/bus.sock")  # the default: the relay bus's socket
    # the share of regular instants is the controller's own count of its intervals
    sm, iv = s["sampling"], s["controller"]["intervals"]
    assert sm["instants"] == s["cycles"] == sum(iv["by_reason"].values())
    assert sm["regular"] == iv["by_reason"]["regular"]
    assert sm["regular_share"] == sm["regular"] / sm["instants"]


def test_a_lockstep_step_is_regular_by_construction() -> None:
    sm = sampling_summary("lockstep", {"cycles": 400, "intervals": None})
    assert sm is not None
    assert (sm["instants"], sm["regular"], sm["regular_share"]) == (400, 400, 1.0)
    assert sampling_summary("realtime", {"cycles": 3, "intervals": None}) is None
    assert sampling_summary("lockstep", None) is None


def test_worst_error_is_the_largest_distance() -> None:
    ref = np.zeros((5, 2))
    xy = np.array([[0.1, 0], [0, 0.5], [3, 4], [0, 1], [np.nan, np.nan]])
    assert worst_error(ref, xy) == (2, 5.0)
    assert worst_error(ref, xy[:0])[0] == -1


def test_worst_distance_on_a_long_run_leaves_out_the_start_transient(
    tmp_path: Path, figs: list[Any]
) -> None:
    ref = np.zeros((600, 2))  # 30 s at T = 50 ms
    robot = np.zeros((600, 2))
    robot[0] = (0.7, 0.0)  # the start offset
    robot[400] = (0.0, 0.2)  # a later excursion at t = 20 s
    plot_path(ref, {"robot": robot}, tmp_path / "p.png", T=0.05)
    labels = [line.get_label() for line in figs[0].axes[0].lines]
    assert "worst distance 0.20 m at t = 20.0 s (after the first 10 s)" in labels


def test_path_plot_draws_the_reference_above_and_marks_what_matters(
    tmp_path: Path, figs: list[Any]
) -> None:
    t = np.linspace(0, 2 * np.pi, 50)
    ref = np.c_[np.cos(t), np.sin(t)]
    robot = ref + 0.01
    robot[20] += 0.5
    plot_path(ref, {"robot": robot}, tmp_path / "p.png", title=path_title(
        "sim", "paper", "dual", 0, 1.0, "diverged"), failed=True, T=0.05)  # fmt: skip
    ax = figs[0].axes[0]
    by_label = {line.get_label(): line for line in ax.lines}
    reference = by_label["reference (virtual vehicle)"]
    assert reference.get_zorder() > by_label["robot"].get_zorder()
    robot_line = by_label["robot"]
    assert reference.get_linewidth() < robot_line.get_linewidth() and robot_line.get_alpha() < 1
    assert {"start", "end"} <= set(by_label)
    worst = next(k for k in by_label if k.startswith("worst distance"))
    assert worst == "worst distance 0.72 m at t = 1.0 s"  # |(0.51, 0.51)|
    assert ax.title.get_text().startswith("FAILED (diverged): sim · paper")
    assert ax.title.get_color() == "red"
    assert (tmp_path / "p.png").stat().st_size > 0


def _titles(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, bool]]:
    got: list[tuple[str, bool]] = []
    real = hil.plots.plot_path

    def spy(*a: Any, **kw: Any) -> Path:
        got.append((kw["title"], kw.get("failed", False)))
        return real(*a, **kw)

    monkeypatch.setattr(hil.plots, "plot_path", spy)
    return got


def test_run_and_sim_title_their_plots_one_way(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    got = _titles(monkeypatch)
    assert main(["sim", "--seconds", "2", "--out", str(tmp_path / "s")]) == 0
    assert main(["run", "--seconds", "2", "--out", str(tmp_path / "r"), "--no-progress"]) == 0
    (sim, sim_failed), (run, run_failed) = got
    assert TITLE.match(sim) and TITLE.match(run), got
    assert sim.startswith("sim · paper · dual · seed 0: cost ")
    assert run.startswith("run lockstep · paper · dual · seed 0: cost ")
    assert not sim_failed and not run_failed


def test_a_failed_run_says_so_in_its_plot(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    got = _titles(monkeypatch)
    code = main(["run", "--seconds", "20", "--out", str(tmp_path / "f"), "--no-progress",
                 "--faults", "drop=0.2,dir=recv,seed=1"])  # fmt: skip
    assert code != 0
    [(title, failed)] = got
    assert failed and title.startswith("FAILED (") and TITLE.match(title), title
    assert re.search(r"over \d+ of 400 steps$", title), title
