"""What the figures say: path.png's title carries T (a cost is a sum over steps, so
costs at different T are not comparable) and its worst distance has the digits it
needs; fig2.png's panel (b) shows DUAL above HCE; every axis of the pose-error norm
and of the cost has a unit and says the norm mixes metres and radians."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hil.cli import main
from hil.plots import distance_text, path_title, plot_cost_distribution, plot_fig2, plot_path


def test_the_path_title_says_T_for_sim_and_run(tmp_path: Path, figs: list[Any]) -> None:
    assert path_title("sim", "paper", "dual", 0, 59.5, T=0.01).endswith(
        "cost 59.5 (a sum over steps of T = 10 ms)"
    )
    assert main(["sim", "--seconds", "1", "--out", str(tmp_path / "s")]) == 0
    assert main(["run", "--seconds", "1", "--out", str(tmp_path / "r"), "--no-progress"]) == 0
    titles = [f.axes[0].get_title() for f in figs]
    assert len(titles) == 2 and all("of T = 50 ms" in t for t in titles), titles


def test_a_converged_runs_worst_distance_is_not_zero(tmp_path: Path, figs: list[Any]) -> None:
    assert distance_text(0.72) == "0.72 m" and distance_text(0.0047) == "4.7 mm"
    assert distance_text(0.00031) == "0.31 mm"
    ref = np.zeros((600, 2))
    robot = np.full((600, 2), 0.001)
    robot[400] = (0.0, 0.0047)  # 4.7 mm at t = 20 s
    plot_path(ref, {"robot": robot}, tmp_path / "p.png", T=0.05)
    labels = [line.get_label() for line in figs[0].axes[0].lines]
    assert "worst distance 4.7 mm at t = 20.0 s (after the first 10 s)" in labels, labels


def test_fig2_shows_dual_above_hce_and_labels_the_norm(tmp_path: Path, figs: list[Any]) -> None:
    t = np.arange(200) * 0.05
    ref = np.c_[np.cos(t), np.sin(t)]
    paths = {m: ref.copy() for m in ("hce", "dual")}  # the same path: HCE must not hide DUAL
    errors = {m: np.abs(np.sin(t)) for m in ("hce", "cautious", "dual", "tna")}
    plot_fig2(t, ref, paths, errors, tmp_path / "f.png")
    (_a, b), (c, d) = np.reshape(figs[0].axes[:4], (2, 2))
    lines = {ln.get_label(): (i, ln) for i, ln in enumerate(b.lines) if ln.get_label()[0] != "_"}
    (i_hce, hce), (i_dual, dual) = lines["HCE"], lines["DUAL"]
    assert i_dual > i_hce and hce.get_linewidth() > dual.get_linewidth()
    assert hce.get_alpha() is not None and hce.get_alpha() < 1
    for ax in (c, d):
        assert "[m and rad, mixed]" in ax.get_ylabel(), ax.get_ylabel()


def test_the_cost_axis_has_a_unit(tmp_path: Path, figs: list[Any]) -> None:
    plot_cost_distribution({"dual": np.array([59.0, 60.0]), "hce": np.array([58.0, 61.0])},
                           tmp_path / "c.png")  # fmt: skip
    label = figs[0].axes[0].get_ylabel()
    assert "Σ_k ‖p_r,k − p_k‖" in label and "m and rad, mixed" in label, label
