"""Plots (matplotlib, Agg backend: files only, no display)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt


def _save(fig: Any, out: str | Path) -> Path:
    """Lay out, write the PNG (110 dpi) and free the figure."""
    fig.tight_layout()
    path = Path(out)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_path(
    ref_xy: npt.NDArray[np.float64],
    paths: Mapping[str, npt.NDArray[np.float64]],
    out: str | Path,
    title: str = "Reference vs robot path",
) -> Path:
    """Reference path (shape (n, 2) [m]) and one or more robot paths on one axis."""
    fig, ax = plt.subplots(figsize=(6.5, 6))
    ax.plot(ref_xy[:, 0], ref_xy[:, 1], "k--", lw=1.2, label="reference (virtual vehicle)")
    for label, xy in paths.items():
        ax.plot(xy[:, 0], xy[:, 1], lw=1.0, label=label)
        if len(xy):
            ax.plot(xy[0, 0], xy[0, 1], "o", ms=4, color=ax.lines[-1].get_color())
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    return _save(fig, out)


def plot_fig2(
    t: npt.NDArray[np.float64],
    ref_xy: npt.NDArray[np.float64],
    paths: Mapping[str, npt.NDArray[np.float64]],
    errors: Mapping[str, npt.NDArray[np.float64]],
    out: str | Path,
    transient: tuple[float, float] = (0.0, 10.0),
    steady: tuple[float, float] | None = None,
    title: str = "",
) -> Path:
    """Fig. 2 of the paper from one trial: (a) reference and dual path, (b) the same and
    HCE, (c) pose-error norm in the ``transient`` window, (d) in the ``steady`` window
    (default: the last third of the run), for every mode in ``errors``.

    ``paths`` and ``errors`` are keyed by mode; each error series has one entry per
    step of ``t`` (shorter if the trial diverged).
    """
    if steady is None:
        steady = (2.0 * float(t[-1]) / 3.0, float(t[-1]))
    styles = {"dual": "C0", "hce": "C3", "cautious": "C2", "tna": "C1"}
    fig, axes = plt.subplots(2, 2, figsize=(11, 9))
    (a, b), (c, d) = axes
    for ax, modes, tag in ((a, ("dual",), "(a)"), (b, ("dual", "hce"), "(b)")):
        ax.plot(ref_xy[:, 0], ref_xy[:, 1], "k--", lw=1.0, label="reference")
        for m in modes:
            if m in paths:
                xy = paths[m]
                ax.plot(xy[:, 0], xy[:, 1], lw=0.9, color=styles.get(m), label=m.upper())
                if len(xy):
                    ax.plot(xy[0, 0], xy[0, 1], "o", ms=4, color=styles.get(m))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        ax.set_title(f"{tag} reference & " + " & ".join(m.upper() for m in modes if m in paths))
    for ax, (lo, hi), tag in ((c, transient, "(c) transient"), (d, steady, "(d) steady state")):
        for m, e in errors.items():
            tt = t[: len(e)]
            sel = (tt >= lo) & (tt <= hi)
            ax.plot(tt[sel], e[sel], lw=0.9, color=styles.get(m), label=m.upper())
        ax.set_xlim(lo, hi)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("‖p_r − p‖")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        ax.set_title(f"{tag}: pose-error norm, {lo:.0f}–{hi:.0f} s")
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, out)


def plot_cost_distribution(
    costs: Mapping[str, npt.NDArray[np.float64]],
    out: str | Path,
    title: str = "Cost per mode",
    paper_means: Mapping[str, float] | None = None,
) -> Path:
    """Box plot with a violin behind it of the cost of every trial, one column per label.

    The y axis is logarithmic when the costs span more than a factor of 20 (a few
    diverging trials would otherwise flatten the rest). Each mean is a diamond.
    """
    labels = list(costs)
    data = [np.asarray(costs[k], dtype=float) for k in labels]
    data = [x[np.isfinite(x)] for x in data]
    fig, ax = plt.subplots(figsize=(max(5.0, 1.4 * len(labels) + 2.0), 5))
    pos = np.arange(1, len(labels) + 1)
    allv = np.concatenate([x for x in data if x.size]) if any(x.size for x in data) else None
    log = bool(allv is not None and allv.min() > 0 and allv.max() / allv.min() > 20.0)
    vdata = [np.log10(x) if log else x for x in data]
    ok = [i for i, x in enumerate(vdata) if x.size > 1 and np.ptp(x) > 0]
    if ok:
        parts = ax.violinplot([vdata[i] for i in ok], positions=pos[ok], showextrema=False)
        for body in parts["bodies"]:  # type: ignore[attr-defined]
            body.set_alpha(0.25)
    ax.boxplot(vdata, positions=pos, widths=0.25, showfliers=True)
    ax.plot(pos, [np.mean(x) if x.size else np.nan for x in vdata], "D", color="k", ms=5,
            label="mean")  # fmt: skip
    if paper_means:
        pm = [paper_means.get(k, np.nan) for k in labels]
        ax.plot(pos, [np.log10(v) if log else v for v in pm], "x", color="C3", ms=8,
                label="paper's mean")  # fmt: skip
    ax.set_xticks(pos, [k.upper() for k in labels])
    ax.set_ylabel("log10 cost" if log else "cost")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title, fontsize=10)
    return _save(fig, out)


def plot_sweep(
    param: str,
    values: npt.NDArray[np.float64],
    means: Mapping[str, npt.NDArray[np.float64]],
    sems: Mapping[str, npt.NDArray[np.float64]],
    out: str | Path,
    title: str = "",
) -> Path:
    """Mean cost ± one standard error against the swept value, one line per label."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for label, m in means.items():
        ax.errorbar(values, m, yerr=sems[label], marker="o", capsize=3, lw=1.0,
                    label=label.upper())  # fmt: skip
    ax.set_xlabel(param)
    ax.set_ylabel("mean cost (± 1 s.e.)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or f"mean cost against {param}", fontsize=10)
    return _save(fig, out)
