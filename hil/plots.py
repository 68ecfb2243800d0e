"""Plots (matplotlib, Agg backend: files only, no display)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt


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
    fig.tight_layout()
    path = Path(out)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
