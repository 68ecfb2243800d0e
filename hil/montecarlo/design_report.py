"""The map of the claims as the design's outputs: ``design.txt`` (one line per cell,
the main effects, what diverged), ``design.png``, and ``design_summary.json``."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hil.montecarlo.design import DesignRun
from hil.montecarlo.design_run import DesignResult
from hil.montecarlo.design_stats import ORDERINGS, OTHERS, analyse, divergences
from hil.montecarlo.outputs import dump_json
from hil.montecarlo.stats import MIN_TRIALS_SPREAD, MIN_TRIALS_VARIANCE, MIN_TRIALS_Z, not_enough

#: Diverged trials rerun and diagnosed, at most: every one a design of a few hundred
#: runs can lose (a diverged trial stops early, so its rerun is short).
DIAGNOSED_AT_MOST = 512

SHORT = dict(
    zip(ORDERINGS, ("d<caut", "d<tna", "d<hce", "var d lowest", "var h>=10d"), strict=True)
)


def _z(x: float) -> str:
    return "    n/a" if not math.isfinite(x) else f"{x:+7.1f}"


def _detect(x: float) -> str:
    return f"{x:.3g}" if math.isfinite(x) else "n/a"


def _short_of_trials(trials: int) -> list[str]:
    """The line saying which statistics the design has too few trials for, if any."""
    short = [
        f"{what}: {why}"
        for what, minimum in (("orderings of means and z", MIN_TRIALS_Z),
                              ("orderings of variances", MIN_TRIALS_VARIANCE))
        if (why := not_enough(trials, minimum))
    ]  # fmt: skip
    return ["; ".join(short) + " (no verdict)"] if short else []


def _cell_line(c: Mapping[str, Any]) -> str:
    """One cell: each ordering's verdict and z (n/a below its trials), power, divergences,
    every mode's peak torque."""
    o = c["orderings"]
    cols = []
    for name in ORDERINGS:
        if name in o:
            h = o[name]["holds"]
            verdict = f"{'yes' if h else 'NO':>5} {_z(o[name]['z'])}"
            cols.append(f"{'n/a':>13}" if h is None else verdict)
        else:
            cols.append(f"{'':>13}")
    det = "/".join(_detect(c["diff"][m]["detectable"]) for m in OTHERS if m in c["diff"])
    dv = "/".join(str(c["diverged"].get(m, 0)) for m in ("hce", "cautious", "dual", "tna"))
    peak = "/".join(
        f"{c['max_torque'].get(m, math.nan):.0f}" for m in ("hce", "cautious", "dual", "tna")
    )
    return f"{c['cell']:<8} " + " ".join(cols) + f"   {det:<24} {dv:<17} {peak}"


def format_design_table(summary: Mapping[str, Any]) -> str:
    """The map as text: one line per cell, then the main effects."""
    d = summary["design"]
    names = [f["name"] for f in d["design"]["factors"]]
    res = summary["resolution"]
    roman = {3: "III", 4: "IV", 5: "V", 6: "VI", 7: "VII", 8: "VIII"}
    frac = (
        f"2^({len(names)}-1) half fraction, resolution {roman.get(res, res)}"
        if res
        else "full factorial"
    )
    lines = [
        f"MAP OF THE CLAIMS  design '{d['design']['name']}' ({frac}), base scenario "
        f"'{d['base_scenario']['name']}', {d['trials']} trials x "
        f"{d['base_scenario']['seconds']:g} s per cell, modes {','.join(d['modes'])}",
        "",
        "factors (cell sign: - low, + high): "
        + "; ".join(
            f"{f['name']} ({f['low_label']} / {f['high_label']})" for f in d["design"]["factors"]
        ),
        "",
        "z > 0: the paper's ordering holds; |z| >= 2: resolved. 'detect' = smallest paired "
        "difference the cell resolves at z = 2 (dual vs cautious / tna / hce).",
        *_short_of_trials(d["trials"]),
        "orderings: " + "; ".join(f"{SHORT[o]} = {o}" for o in ORDERINGS),
        "",
        f"{'cell':<8} "
        + " ".join(f"{SHORT[o]:>13}" for o in ORDERINGS)
        + "   detect c/t/h            diverged h/c/d/t  peak tau h/c/d/t",
    ]
    lines += [_cell_line(c) for c in summary["cells"]]
    lines += [
        "",
        "MAIN EFFECTS on cost(other) - cost(dual) (high minus low level), z in brackets",
        "",
    ]
    short = not_enough(d["trials"], MIN_TRIALS_SPREAD)
    if short:  # no spread, no standard error
        return "\n".join([*lines, f"main effects: {short}"])
    others = [m for m in OTHERS if m in d["modes"]]
    lines.append(f"{'factor':<16}" + "".join(f"{m:>22}" for m in others))
    for f in names:
        eff = summary["main_effects"][f]
        lines.append(
            f"{f:<16}"
            + "".join(
                f"{eff[m]['effect']:>13.3g} ({_z(eff[m]['z']).strip():>6})"
                for m in OTHERS
                if m in eff
            )
        )
    return "\n".join(lines)


def _pyplot() -> Any:
    import matplotlib.pyplot as plt

    return plt


def plot_design(summary: Mapping[str, Any], out: Path) -> Path:
    """design.png: z of each ordering per cell (left), main effects' z (right)."""
    from hil.plots import _save  # selects the Agg backend first

    plt = _pyplot()

    cells = summary["cells"]
    z = np.array([[c["orderings"].get(o, {}).get("z", np.nan) for o in ORDERINGS] for c in cells])
    names = [f["name"] for f in summary["design"]["design"]["factors"]]
    others = [m for m in OTHERS if m in summary["design"]["modes"]]
    me = np.array([[summary["main_effects"][f][m]["z"] for m in others] for f in names])
    fig, (a, b) = plt.subplots(
        1, 2, figsize=(13, max(5, 0.28 * len(cells) + 2)), gridspec_kw={"width_ratios": [5, 3]}
    )
    lim = 10.0
    for ax, data, xl, yl in (
        (a, z, ORDERINGS, [c["cell"] for c in cells]),
        (b, me, [f"{m} - dual" for m in others], names),
    ):
        im = ax.imshow(np.clip(data, -lim, lim), cmap="RdBu", vmin=-lim, vmax=lim, aspect="auto")
        ax.set_xticks(range(len(xl)), xl, rotation=30, ha="right", fontsize=8)
        ax.set_yticks(range(len(yl)), yl, fontsize=7, family="monospace")
        for (r, k), v in np.ndenumerate(data):
            ax.text(
                k,
                r,
                "n/a" if not np.isfinite(v) else f"{v:+.1f}",
                ha="center",
                va="center",
                fontsize=6,
            )
    a.set_title("per cell: z of the paper's ordering (blue: holds)", fontsize=9)
    b.set_title(
        "main effect (z) on the paired difference; blue: the high level favours dual", fontsize=9
    )
    a.set_ylabel("cell: levels of " + ", ".join(names), fontsize=8)
    fig.colorbar(im, ax=b, shrink=0.6, label="z (clipped at ±10)")
    fig.suptitle(
        f"map of the claims: factors {', '.join(names)}; {summary['design']['trials']} trials/cell",
        fontsize=10,
    )
    return _save(fig, out)


def format_divergences(div: Mapping[str, Any]) -> str:
    lines = [f"DIVERGED TRIALS: {div['count']} (diagnosed: {div['diagnosed']})"]
    if div["count"]:
        for f, levels in div["by_level"].items():
            lines.append(
                f"  {f:<16}"
                + "   ".join(
                    f"{lab}: " + (", ".join(f"{m} {n}" for m, n in sorted(c.items())) or "0")
                    for lab, c in levels.items()
                )
            )
    lines.append(
        f"  {'cell':<8}{'trial':>6} {'mode':<9}{'cost':>9}{'div at s':>9}  true g1,g2    "
        "g1 sign  to g1>0  tau peak (at s)  left chi_f at s (steps)  max|nu|  max err  fault"
    )
    for t in div["trials"]:
        at = "-" if t["diverged_at_s"] is None else f"{t['diverged_at_s']:.2f}"
        left = "never" if t["left_chi_f_at_s"] is None else f"{t['left_chi_f_at_s']:.2f}"
        lines.append(
            f"  {t['cell']:<8}{t['trial']:>6} {t['mode']:<9}{t['cost']:>9.1f}{at:>9}  "
            f"{t['true_g'][0]:.3f},{t['true_g'][1]:.3f}  {t['g1_sign_first_steps']:<8} "
            f"{t['steps_to_positive_g1']!s:>7}  {t['torque_peak']:8.0f} "
            f"({t['torque_peak_at_s']:.2f})"
            f"  {left:>8} ({t['steps_outside_chi_f']})  {t['max_abs_nu']:8.1f}"
            f"  {t.get('max_error', math.nan):7.2f}  {t.get('fault') or '-'}"
        )
    return "\n".join(lines)


def write_design_outputs(
    drun: DesignRun, out: Path, res: DesignResult, timing: dict[str, Any], plots: bool
) -> str:
    """design.txt, design.png (with ``plots``) and design_summary.json of a finished
    design; ``timing`` gains the median CPU time and the rate. The text of design.txt."""
    summary = analyse(drun, res.rows)
    summary["divergences"] = div = divergences(drun, res.rows, limit=DIAGNOSED_AT_MOST)
    cpu = [float(r["cpu_time"]) for rs in res.rows.values() for r in rs]
    summary["timing"] = {
        **timing,
        "cpu_time_median_s": sorted(cpu)[len(cpu) // 2] if cpu else math.nan,
        "runs_per_s": res.new / res.wall_time if res.wall_time > 0 else math.nan,
    }
    text = format_design_table(summary) + "\n\n" + format_divergences(div)
    (out / "design.txt").write_text(text + "\n", encoding="utf-8")
    if plots:
        plot_design(summary, out / "design.png")
    (out / "design_summary.json").write_text(dump_json(summary))
    return text
