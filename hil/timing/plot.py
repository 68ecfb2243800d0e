"""PNG plots: lateness ours vs cyclictest, compute time, and the jitter run's latencies.

:func:`plot_jitter` draws a :func:`hil.timing.compare.compare` report (two panels);
:func:`plot_report` a ``dualcan jitter`` report (three panels).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np


def plot_jitter(report: dict[str, Any], path: str | Path) -> Path:
    """PNG: lateness histogram ours vs cyclictest (log x), and compute-time histogram."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    samples = report["samples"]
    T_us = report["period_ns"] / 1e3
    fig = Figure(figsize=(10, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    series = [
        ("ours", samples["ours_lateness_ns"]),
        ("cyclictest", samples["cyclictest_lateness_ns"]),
    ]
    present = [(n, np.maximum(np.asarray(v) / 1e3, 1e-3)) for n, v in series if v is not None]
    hi = max([float(v.max()) for _, v in present if v.size] + [T_us * 2])
    bins = np.logspace(-3, math.log10(hi) + 0.05, 90)
    for name, v in present:
        ax1.hist(v, bins=bins, histtype="step", label=f"{name} (n={v.size})")
    ax1.axvline(T_us, color="k", ls="--", lw=0.8, label="one period")
    ax1.set_xscale("log")
    ax1.set_yscale("log")
    ax1.set_xlabel("wake-up lateness [µs] (values < 1 ns shown at 1 ns)")
    ax1.set_ylabel("wake-ups")
    ax1.set_title("wake-up lateness")
    ax1.legend(fontsize=8)
    compute = samples.get("compute_ns")
    if compute is not None and np.asarray(compute).size:
        c = np.maximum(np.asarray(compute) / 1e3, 1e-3)
        cb = np.logspace(math.log10(c.min()), math.log10(max(c.max(), T_us)) + 0.05, 90)
        ax2.hist(c, bins=cb, histtype="step", color="C0")
        ax2.axvline(T_us, color="k", ls="--", lw=0.8)
        ax2.set_xscale("log")
        ax2.set_yscale("log")
    else:
        ax2.text(0.5, 0.5, "no compute samples", ha="center", transform=ax2.transAxes)
    ax2.set_xlabel("compute time per cycle [µs]")
    ax2.set_ylabel("cycles")
    ax2.set_title("compute time (ours)")
    fig.suptitle(f"timing at T = {report['period_ns'] / 1e6:g} ms")
    out = Path(path)
    fig.savefig(out, dpi=110)
    return out


def plot_report(report: dict[str, Any], path: str | Path) -> Path:
    """PNG: lateness ours vs cyclictest; compute-time distributions; latencies."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    smp = report["_samples"]
    T_us = report["loop"]["period_ns"] / 1e3
    fig = Figure(figsize=(15, 4.4), layout="constrained")
    FigureCanvasAgg(fig)
    ax1, ax2, ax3 = fig.subplots(1, 3)
    spin_us = report["loop"].get("spin_margin_ns", 0) / 1e3
    _lateness_axes(ax1, smp, T_us, report["cyclictest"].get("message", ""), spin_us)
    _compute_axes(ax2, smp, T_us)
    _latency_axes(ax3, smp, T_us)
    opts = report["options"]
    fig.suptitle(
        f"dualcan jitter: T = {opts['period'] * 1e3:g} ms, {opts['seconds']:g} s, "
        f"mode {opts['mode']}; misses {report['accounting']['misses']} of "
        f"{report['accounting']['deadlines_elapsed']} deadlines"
    )
    out = Path(path)
    fig.savefig(out, dpi=100)
    return out


def _logbins(arrays: list[np.ndarray], T_us: float, lo_floor: float = 1e-3) -> np.ndarray:
    vals = [a for a in arrays if a.size]
    lo = max(lo_floor, min(float(a.min()) for a in vals)) if vals else lo_floor
    hi = max([float(a.max()) for a in vals] + [T_us * 1.5])
    return np.logspace(math.log10(lo), math.log10(hi) + 0.05, 90)


def _lateness_axes(
    ax1: Any, smp: dict[str, Any], T_us: float, message: str, spin_us: float = 0.0
) -> None:
    """Our lateness beside cyclictest's, each labelled with how it waits: ours sleeps to
    ``spin_us`` before the deadline and busy-waits the rest (its median is the spin's,
    tens of ns), cyclictest only sleeps; ``--spin-margin 0`` compares like with like."""
    ours = np.maximum(np.asarray(smp["lateness"]) / 1e3, 1e-3)
    ctl = smp.get("cyclictest_lateness")
    how = f"sleep, then a {spin_us:g}-µs busy-wait" if spin_us > 0 else "pure sleep"
    series = [(f"ours: {how}", ours)]
    if ctl is not None:
        series.append(("cyclictest: pure sleep", np.maximum(np.asarray(ctl) / 1e3, 1e-3)))
    bins = _logbins([s for _, s in series], T_us)
    for name, v in series:
        ax1.hist(v, bins=bins, histtype="step", label=f"{name} (n={v.size})")
    if ctl is None:
        ax1.text(0.5, 0.9, message, ha="center", transform=ax1.transAxes, fontsize=8)
    ax1.axvline(T_us, color="k", ls="--", lw=0.8, label="one period")
    title = "wake-up lateness" + (
        "\n(not like with like: the busy-wait hides our sleep's latency; see --spin-margin 0)"
        if spin_us > 0 and ctl is not None
        else ""
    )
    ax1.set(xscale="log", yscale="log", xlabel="wake-up lateness [µs] (< 1 ns shown at 1 ns)",
            ylabel="wake-ups")  # fmt: skip
    ax1.set_title(title, fontsize=9)
    ax1.legend(fontsize=8)


def _compute_axes(ax2: Any, smp: dict[str, Any], T_us: float) -> None:
    comp = [
        ("core step", np.asarray(smp["core_compute"]) / 1e3),
        ("cycle work", np.asarray(smp["cycle_work"]) / 1e3),
        ("bus send", np.asarray(smp["send"]) / 1e3),
    ]
    bins2 = _logbins([np.maximum(v, 1e-3) for _, v in comp], T_us, lo_floor=0.1)
    for name, v in comp:
        if v.size:
            ax2.hist(np.maximum(v, 1e-3), bins=bins2, histtype="step", label=name)
    ax2.axvline(T_us, color="k", ls="--", lw=0.8, label="one period")
    ax2.set(xscale="log", yscale="log", xlabel="time per cycle [µs]", ylabel="cycles",
            title="compute time (ours)")  # fmt: skip
    ax2.legend(fontsize=8)


def _latency_axes(ax3: Any, smp: dict[str, Any], T_us: float) -> None:
    lats = [
        ("sample RTT", np.asarray(smp["sample_rtt"]) / 1e3),
        ("feedback age", np.asarray(smp["feedback_age"]) / 1e3),
        ("e2e (reflecting, bus)", np.asarray(smp["e2e"]) / 1e3),
        ("e2e (read)", np.asarray(smp["e2e_read"]) / 1e3),
    ]
    bins3 = _logbins([np.maximum(v, 1e-3) for _, v in lats], T_us, lo_floor=1.0)
    for name, v in lats:
        if v.size:
            ax3.hist(np.maximum(v, 1.0), bins=bins3, histtype="step", label=name)
    ax3.axvline(T_us, color="k", ls="--", lw=0.8, label="one period")
    ax3.set(xscale="log", yscale="log", xlabel="latency [µs]", ylabel="cycles",
            title="feedback and end-to-end latency")  # fmt: skip
    ax3.legend(fontsize=8)
