"""What ``dualcan sim --out DIR`` leaves: ``series.npz``, ``path.png``, ``run.mcap`` and
``summary.json`` of one in-process trial."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hil.nodeargs import save_npz
from hil.trial import TrialResult
from protocol import strictjson


def write_sim_outputs(out: Path, res: TrialResult, sc: Any) -> dict[str, Any]:
    """The trial's files in ``out``; returns its summary with ``recording`` and ``out``."""
    summary = res.summary()
    assert res.series is not None
    save_npz(str(out / "series.npz"), dict(res.series), compressed=True)
    from hil.plots import path_title, plot_path

    failed = res.fault or (f"diverged at step {res.diverged_at}" if res.diverged else None)
    plot_path(
        res.series["ref"][:, :2],
        {f"robot ({res.mode})": res.series["pose"][:, :2]},
        out / "path.png",
        title=path_title("sim", sc.name, res.mode, res.seed, res.cost, failed, T=sc.T),
        failed=failed is not None,
        T=sc.T,
    )
    from hil.recording.writer import write_sim_recording

    rec = write_sim_recording(out, dict(res.series), sc.T)
    summary["recording"] = rec
    (out / "summary.json").write_text(strictjson.dumps(summary) + "\n")
    summary["out"] = str(out)
    return summary
