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


def path_title(
    source: str,
    scenario: str,
    mode: str,
    seed: int,
    cost: float,
    failed: str | None = None,
    steps: tuple[int, int] | None = None,
    T: float | None = None,
) -> str:
    """The one title of every path plot: ``run lockstep · paper · dual · seed 0: cost 34.5
    (a sum over steps of T = 50 ms)``, prefixed ``FAILED (why):`` when the run failed;
    ``steps`` = (evaluated, planned) says what a partial cost covers. The cost is a sum
    over steps, so it is comparable only between runs of the same T: the title says T."""
    text = f"{source} · {scenario} · {mode} · seed {seed}: cost {cost:.1f}"
    if T is not None:
        text += f" (a sum over steps of T = {T * 1000:g} ms)"
    if steps is not None and steps[0] != steps[1]:
        text += f" over {steps[0]} of {steps[1]} steps"
    return f"FAILED ({failed}): {text}" if failed else text


#: the pose-error norm of the paper's cost: √(Δx² + Δy² + Δφ²), metres and radians
#: added as numbers (1 rad of heading weighs as 1 m of position), the paper's choice
POSE_ERROR_LABEL = "‖p_r − p‖ = √(Δx² + Δy² + Δφ²)  [m and rad, mixed]"
#: the cost: that norm summed over the steps of a run (so it grows with the steps: at
#: another T the same run has another cost)
COST_LABEL = "cost Σ_k ‖p_r,k − p_k‖  [m and rad, mixed; per step of T]"

#: the start transient [s] left out of the worst distance on long runs (the paper's Fig. 2
#: shows the first 10 s apart); runs shorter than twice this are taken whole
TRANSIENT_S = 10.0


def worst_error(
    ref_xy: npt.NDArray[np.float64], xy: npt.NDArray[np.float64], first: int = 0
) -> tuple[int, float]:
    """(step k, distance [m]) of the largest ‖robot − reference‖ over the common steps
    from ``first`` on (both shape (n, 2) [m], row k at t = k·T); (-1, nan) if none."""
    n = min(len(ref_xy), len(xy))
    if n <= first:
        return -1, float("nan")
    d = np.hypot(*(xy[first:n] - ref_xy[first:n]).T)
    d = np.where(np.isfinite(d), d, -1.0)
    k = int(np.argmax(d))
    return first + k, float(d[k])


def distance_text(d: float) -> str:
    """A distance with the digits it needs: ``0.72 m`` from 10 cm up, ``4.3 mm`` below
    (a converged run's few millimetres are not "0.00 m")."""
    return f"{d:.2f} m" if d >= 0.1 else f"{d * 1000:.2g} mm" if d < 1e-3 else f"{d * 1000:.1f} mm"


def plot_path(
    ref_xy: npt.NDArray[np.float64],
    paths: Mapping[str, npt.NDArray[np.float64]],
    out: str | Path,
    title: str = "Reference vs robot path",
    failed: bool = False,
    T: float | None = None,
) -> Path:
    """Reference path (shape (n, 2) [m], row k at t = k·T) and robot paths (same rows).

    The reference is a thin black line drawn *above* each robot's wide translucent band
    (a good run still shows both); each robot's start (circle), end (square) and worst
    distance from the reference (a red segment to the reference point of the same step;
    after the first :data:`TRANSIENT_S` on runs long enough, given ``T``) are marked; a
    failed run's title is red.
    """
    fig, ax = plt.subplots(figsize=(6.5, 6))
    first = 0
    if T and len(ref_xy) * T >= 2 * TRANSIENT_S:
        first = round(TRANSIENT_S / T)
    for label, xy in paths.items():
        (line,) = ax.plot(xy[:, 0], xy[:, 1], lw=4.0, alpha=0.45, label=label, zorder=2)
        if not len(xy):
            continue
        color = line.get_color()
        ax.plot(*xy[0], "o", ms=7, color=color, zorder=4, label="start")
        ax.plot(*xy[-1], "s", ms=7, color=color, mfc="white", mew=1.5, zorder=4, label="end")
        k, dist = worst_error(ref_xy, xy, first)
        if k >= 0:
            when = f" at t = {k * T:.1f} s" if T else f" at step {k}"
            when += f" (after the first {TRANSIENT_S:g} s)" if first else ""
            seg = np.array([ref_xy[k], xy[k]])
            ax.plot(seg[:, 0], seg[:, 1], "-", color="red", lw=1.5, zorder=5)
            ax.plot(*xy[k], "x", ms=9, mew=2, color="red", zorder=5,
                    label=f"worst distance {distance_text(dist)}{when}")  # fmt: skip
    ax.plot(ref_xy[:, 0], ref_xy[:, 1], "-", color="black", lw=0.7, zorder=3,
            label="reference (virtual vehicle)")  # fmt: skip
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title, color="red" if failed else "black", fontsize=10)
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
    # (b): HCE first, wide and translucent, DUAL thin on top: where they coincide both
    # stay visible (drawn the other way round, HCE hid DUAL)
    width = {"hce": (3.0, 0.45)}
    for ax, modes, tag in ((a, ("dual",), "(a)"), (b, ("hce", "dual"), "(b)")):
        ax.plot(ref_xy[:, 0], ref_xy[:, 1], "k--", lw=1.0, label="reference")
        for m in modes:
            if m in paths:
                xy = paths[m]
                lw, alpha = width.get(m, (0.9, 1.0)) if len(modes) > 1 else (0.9, 1.0)
                ax.plot(xy[:, 0], xy[:, 1], lw=lw, alpha=alpha, color=styles.get(m),
                        label=m.upper())  # fmt: skip
                if len(xy):
                    ax.plot(xy[0, 0], xy[0, 1], "o", ms=4, color=styles.get(m))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        shown = sorted((m for m in modes if m in paths), key=lambda m: m != "dual")
        ax.set_title(f"{tag} reference & " + " & ".join(m.upper() for m in shown))
    for ax, (lo, hi), tag in ((c, transient, "(c) transient"), (d, steady, "(d) steady state")):
        for m, e in errors.items():
            tt = t[: len(e)]
            sel = (tt >= lo) & (tt <= hi)
            ax.plot(tt[sel], e[sel], lw=0.9, color=styles.get(m), label=m.upper())
        ax.set_xlim(lo, hi)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(POSE_ERROR_LABEL)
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
    ax.set_ylabel(f"log10 of {COST_LABEL}" if log else COST_LABEL, fontsize=9)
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
    ax.set_ylabel(f"mean {COST_LABEL} (± 1 s.e.)", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or f"mean cost against {param}", fontsize=10)
    return _save(fig, out)
