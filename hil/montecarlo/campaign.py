"""The paper's Monte Carlo comparison (§IV, Table I) on any ``concurrent.futures`` executor.

A *campaign* is ``trials`` independent trials of one documented scenario
(:mod:`hil.scenario`), each run in every *variant*: the modes of (14) and TNA, or,
with a sweep, every (mode, sweep value). Trial ``i`` has seed ``seed + i`` and
common random numbers (:func:`hil.scenario.trial_seeds`): the same robot, noise
and ŵ0 for every variant, so the variants differ only as the paper says (Q3, or
law (7) for TNA) plus, for a sweep, the one swept value. ``dualcan sim --seed i``
reproduces trial ``i`` of a campaign with ``seed = 0``.

A trial that diverges (‖p_r − p‖ > :data:`hil.trial.DIVERGENCE_NORM` or
non-finite) is *kept and counted*: it is stopped there and accrues
DIVERGENCE_NORM per remaining step (its cost is *capped*); every report says how
many trials were capped. Variances are sample variances (ddof = 1).

Files in the output folder:

- ``campaign.json``: what was run (scenario, modes, sweep, seeds, code version);
- ``results.csv``: one row per (trial, variant), appended as trials finish and
  rewritten sorted at the end, so an interrupted and resumed campaign leaves the
  same file as an uninterrupted one (``wall_time`` and ``cpu_time`` aside: measured);
- ``summary.json``, ``table1.txt`` and the plots, written by :mod:`hil.cli.montecarlo`.
"""

from __future__ import annotations

import csv
import ctypes
import dataclasses
import io
import json
import math
import os
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Executor, Future, as_completed, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware.core.config import MODES
from hil.montecarlo.protocol import caveat
from hil.scenario import Scenario
from hil.trial import DIVERGENCE_NORM, run_trial
from protocol.configtools import ConfigError, from_mapping
from protocol.hardware import HardwareProfile

#: Table I of the paper (100 trials, 3 min): mode -> (mean cost, variance).
PAPER_TABLE_I: dict[str, tuple[float, float]] = {
    "hce": (1602.0, 6.2e7),
    "cautious": (398.0, 186.0),
    "dual": (362.0, 33.0),
    "tna": (408.0, 1381.0),
}
DEFAULT_MODES: tuple[str, ...] = ("hce", "cautious", "dual", "tna")
#: Q3 as the sweep parameter: the dual mode with Q3 = q3_scale·Q1 for each value.
Q3_PARAM = "q3_scale"
#: Controller overrides that set Q3; they apply to the dual mode only.
_Q3_KEYS = ("q3", "q3_scale")

COLUMNS: tuple[str, ...] = (
    "trial",
    "seed",
    "mode",
    "sweep_param",
    "sweep_value",
    "cost",
    "capped",
    "diverged",
    "diverged_at",
    "final_error",
    "max_torque",
    "wall_time",
    "cpu_time",
    "fault",
)
#: The first layout (before ``cpu_time``), still read: its cpu_time reads as NaN.
_COLUMNS_V1 = tuple(c for c in COLUMNS if c != "cpu_time")
RESULTS = "results.csv"
CAMPAIGN = "campaign.json"


# --------------------------------------------------------------------------- campaign
@dataclass(frozen=True)
class Sweep:
    """One swept scalar: ``q3_scale`` (dual mode, Q3 = value·Q1) or a scenario field.

    A scenario field may be nested with dots (``spread.friction``); the swept
    scenario is the same for every mode.
    """

    param: str
    values: tuple[float, ...]

    @property
    def is_q3(self) -> bool:
        return self.param == Q3_PARAM


def parse_sweep(text: str) -> Sweep:
    """``"name=v1,v2,…"`` -> :class:`Sweep`; a one-line :class:`ConfigError` if malformed."""
    name, sep, rest = text.partition("=")
    name = name.strip()
    if not sep or not name:
        raise ConfigError(f"--sweep: expected NAME=V1,V2,..., got {text!r}")
    try:
        values = tuple(float(v) for v in rest.split(",") if v.strip())
    except ValueError:
        raise ConfigError(f"--sweep {name}: expected numbers separated by commas") from None
    if not values:
        raise ConfigError(f"--sweep {name}: no values given")
    if len(set(values)) != len(values):
        raise ConfigError(f"--sweep {name}: repeated values in {list(values)}")
    sw = Sweep(name, values)
    if sw.is_q3:
        for v in values:
            if not -1.0 <= v <= 0.0:
                raise ConfigError(
                    f"--sweep q3_scale: {v!r} is outside [-1, 0] (Q3 = q3_scale·Q1 must lie "
                    "in [-Q1, 0], Def. 3.10)"
                )
    return sw


def scenario_mapping(sc: Scenario) -> dict[str, Any]:
    """The scenario as plain data (nested dicts, tuples as lists): JSON- and TOML-like."""
    out: dict[str, Any] = json.loads(json.dumps(dataclasses.asdict(sc)))
    return out


def scenario_from_mapping(data: Mapping[str, Any]) -> Scenario:
    return from_mapping(Scenario, data, "scenario")


def scenario_with(sc: Scenario, param: str, value: float) -> Scenario:
    """``sc`` with the scalar field ``param`` (dotted for nested) set to ``value``."""
    data = scenario_mapping(sc)
    node: Any = data
    parts = param.split(".")
    for i, part in enumerate(parts):
        if not isinstance(node, dict) or part not in node:
            where = ".".join(parts[: i + 1])
            known = ", ".join(sorted(node)) if isinstance(node, dict) else ""
            raise ConfigError(f"--sweep {param}: {where} is not a scenario field; known: {known}")
        if i < len(parts) - 1:
            node = node[part]
    old = node[parts[-1]]
    if isinstance(old, bool) or not isinstance(old, (int, float)):
        raise ConfigError(
            f"--sweep {param}: only scalar numeric fields can be swept (it is {old!r})"
        )
    node[parts[-1]] = int(value) if isinstance(old, int) and float(value).is_integer() else value
    return scenario_from_mapping(data)


@dataclass(frozen=True)
class TrialSpec:
    """Everything one trial needs; picklable, so it can travel to any executor."""

    trial: int
    seed: int
    mode: str
    sweep_param: str | None
    sweep_value: float | None
    scenario: Scenario
    overrides: dict[str, Any] = field(default_factory=dict)
    hardware: HardwareProfile | None = None  #: drive limits (None: the paper's, none)

    @property
    def key(self) -> tuple[str, int, str]:
        return (_fmt_value(self.sweep_value), self.trial, self.mode)


@dataclass(frozen=True)
class Campaign:
    """What a campaign runs. ``scenario.seconds`` is the duration of every trial."""

    scenario: Scenario
    trials: int = 100
    modes: tuple[str, ...] = DEFAULT_MODES
    seed: int = 0
    controller_overrides: dict[str, Any] = field(default_factory=dict)
    sweep: Sweep | None = None
    hardware: HardwareProfile | None = None  #: drive limits (None: the paper's, none)

    def __post_init__(self) -> None:
        if self.trials < 1:
            raise ConfigError(f"--trials: expected an integer >= 1, got {self.trials!r}")
        if not self.modes:
            raise ConfigError("--modes: no modes given")
        for m in self.modes:
            if m not in MODES:
                raise ConfigError(f"--modes: expected some of {', '.join(MODES)}, got {m!r}")
        if len(set(self.modes)) != len(self.modes):
            raise ConfigError(f"--modes: repeated mode in {','.join(self.modes)}")
        if self.sweep is not None and self.sweep.is_q3:
            if any(k in self.controller_overrides for k in _Q3_KEYS):
                raise ConfigError(
                    "--sweep q3_scale: the config file's [controller] also sets Q3; remove one"
                )
        elif self.sweep is not None:
            scenario_with(self.scenario, self.sweep.param, self.sweep.values[0])  # validate

    # ------------------------------------------------------------- variants
    def variants(self) -> list[tuple[str, float | None]]:
        """(mode, sweep value) columns, in report order."""
        if self.sweep is None:
            return [(m, None) for m in self.modes]
        if self.sweep.is_q3:
            return [("dual", v) for v in self.sweep.values]
        return [(m, v) for v in self.sweep.values for m in self.modes]

    def scenario_for(self, sweep_value: float | None) -> Scenario:
        if self.sweep is None or self.sweep.is_q3 or sweep_value is None:
            return self.scenario
        return scenario_with(self.scenario, self.sweep.param, sweep_value)

    def overrides_for(self, mode: str, sweep_value: float | None) -> dict[str, Any]:
        """Controller overrides of ``mode``: Q3 settings reach the dual mode only."""
        out = dict(self.controller_overrides)
        if mode != "dual":
            for k in _Q3_KEYS:
                out.pop(k, None)
        if self.sweep is not None and self.sweep.is_q3:
            out[Q3_PARAM] = sweep_value
        return out

    def check(self) -> None:
        """Build every variant's controller configuration once, before any trial runs,
        so a bad ``[controller]`` value is one :class:`ConfigError`, not N failed trials."""
        from hil.nodeargs import firmware_torque_limit
        from hil.scenario import controller_config

        for mode, value in self.variants():
            over = self.overrides_for(mode, value)
            if self.hardware is not None:
                over["torque_limit"] = firmware_torque_limit(
                    self.hardware, over.get("torque_limit")
                )
            controller_config(
                self.scenario_for(value),
                mode,  # type: ignore[arg-type]  # one of MODES, checked by the CLI
                self.seed,
                **over,
            )

    def specs(self) -> list[TrialSpec]:
        """All trials, trial-major (every variant of trial 0 first)."""
        scen = {v: self.scenario_for(v) for _, v in self.variants()}
        param = self.sweep.param if self.sweep else None
        return [
            TrialSpec(
                trial=i,
                seed=self.seed + i,
                mode=mode,
                sweep_param=param,
                sweep_value=value,
                scenario=scen[value],
                overrides=self.overrides_for(mode, value),
                hardware=self.hardware,
            )
            for i in range(self.trials)
            for mode, value in self.variants()
        ]

    # ---------------------------------------------------------- persistence
    def to_json(self) -> dict[str, Any]:
        return {
            "trials": self.trials,
            "seconds": self.scenario.seconds,
            "T": self.scenario.T,
            "modes": list(self.modes),
            "seed": self.seed,
            "sweep": None
            if self.sweep is None
            else {"param": self.sweep.param, "values": list(self.sweep.values)},
            "controller_overrides": json.loads(json.dumps(self.controller_overrides)),
            "scenario": scenario_mapping(self.scenario),
            "hardware": None if self.hardware is None else dataclasses.asdict(self.hardware),
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Campaign:
        sw = data.get("sweep")
        return cls(
            scenario=scenario_from_mapping(data["scenario"]),
            trials=int(data["trials"]),
            modes=tuple(data["modes"]),
            seed=int(data["seed"]),
            controller_overrides=dict(data.get("controller_overrides") or {}),
            sweep=None if sw is None else Sweep(sw["param"], tuple(float(v) for v in sw["values"])),
            hardware=None
            if data.get("hardware") is None
            else from_mapping(HardwareProfile, data["hardware"], "hardware"),
        )

    def identity(self) -> dict[str, Any]:
        """What must match for a resume (everything but the number of trials)."""
        d = self.to_json()
        d.pop("trials")
        return d


# ------------------------------------------------------------------------ trials
_blas_limited = False


def limit_blas_threads(n: int = 1) -> bool:
    """Limit OpenBLAS to ``n`` threads in this process (ctypes; False if not found).

    One trial per core is the parallelism: a BLAS thread pool on top of it only
    oversubscribes the cores. It also makes results independent of where a trial
    runs: OpenBLAS's threaded and single-threaded paths round differently (the
    same trial's cost differs in the 9th digit), so every executor runs trials
    single-threaded.
    """
    found = False
    try:
        with open("/proc/self/maps", encoding="utf-8") as fh:
            libs = {line.split()[-1] for line in fh if "openblas" in line.lower()}
    except OSError:
        libs = set()
    for path in sorted(libs):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in (
            "scipy_openblas_set_num_threads64_",
            "scipy_openblas_set_num_threads",
            "openblas_set_num_threads64_",
            "openblas_set_num_threads",
        ):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn(ctypes.c_int(n))
                found = True
                break
    return found


def worker_init(parent: int | None = None) -> None:
    """Process-pool initializer: Ctrl-C is the parent's business; one BLAS thread; the
    worker dies with its parent ``parent`` (SIGKILL, whatever killed the parent)."""
    import signal

    from hil.lifeline import die_with_parent

    die_with_parent(signal.SIGKILL, parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    global _blas_limited
    limit_blas_threads(1)
    _blas_limited = True


def run_one(spec: TrialSpec) -> dict[str, str]:
    """Run one trial and return its ``results.csv`` row (strings, exactly as written).

    Never raises for a trial's own failure: an exception becomes a row with cost
    NaN and ``fault = "exception: …"``, counted as an error in the summary.
    """
    global _blas_limited
    if not _blas_limited:
        limit_blas_threads(1)
        _blas_limited = True
    t0, c0 = time.perf_counter(), time.thread_time()
    try:
        res = run_trial(
            spec.mode,  # type: ignore[arg-type]
            spec.seed,
            scenario=spec.scenario,
            controller_overrides=spec.overrides,
            hardware=spec.hardware,
        )
    except Exception as exc:  # a bug, not a divergence: keep it visible
        return format_row(
            {
                "trial": spec.trial,
                "seed": spec.seed,
                "mode": spec.mode,
                "sweep_param": spec.sweep_param,
                "sweep_value": spec.sweep_value,
                "cost": math.nan,
                "capped": False,
                "diverged": False,
                "diverged_at": None,
                "final_error": math.nan,
                "max_torque": math.nan,
                "wall_time": time.perf_counter() - t0,
                "cpu_time": time.thread_time() - c0,
                "fault": f"exception: {type(exc).__name__}: {exc}".replace("\n", " "),
            }
        )
    return format_row(
        {
            "trial": spec.trial,
            "seed": spec.seed,
            "mode": spec.mode,
            "sweep_param": spec.sweep_param,
            "sweep_value": spec.sweep_value,
            "cost": res.cost,
            "capped": res.diverged,  # hil.trial caps every diverged trial
            "diverged": res.diverged,
            "diverged_at": res.diverged_at,
            "final_error": res.final_error,
            "max_torque": res.max_torque,
            "wall_time": res.wall_time,
            "cpu_time": time.thread_time() - c0,
            "fault": res.fault,
        }
    )


def _fmt_value(v: float | None) -> str:
    return "" if v is None else repr(float(v))


def format_row(values: Mapping[str, Any]) -> dict[str, str]:
    """One results row as strings: floats by ``repr`` (exact round trip), None as ''."""
    out: dict[str, str] = {}
    for col in COLUMNS:
        v = values[col]
        if v is None:
            out[col] = ""
        elif isinstance(v, bool):
            out[col] = "true" if v else "false"
        elif isinstance(v, float):
            out[col] = repr(v)
        else:
            out[col] = str(v)
    out["sweep_value"] = _fmt_value(values["sweep_value"])
    return out


@dataclass
class Row:
    """A parsed results row."""

    trial: int
    seed: int
    mode: str
    sweep_value: float | None
    cost: float
    capped: bool
    diverged: bool
    diverged_at: int | None
    final_error: float
    max_torque: float
    wall_time: float
    cpu_time: float
    fault: str | None

    @classmethod
    def parse(cls, r: Mapping[str, str]) -> Row:
        return cls(
            trial=int(r["trial"]),
            seed=int(r["seed"]),
            mode=r["mode"],
            sweep_value=float(r["sweep_value"]) if r["sweep_value"] else None,
            cost=float(r["cost"]),
            capped=r["capped"] == "true",
            diverged=r["diverged"] == "true",
            diverged_at=int(r["diverged_at"]) if r["diverged_at"] else None,
            final_error=float(r["final_error"]),
            max_torque=float(r["max_torque"]),
            wall_time=float(r["wall_time"]),
            cpu_time=float(r["cpu_time"] or "nan"),
            fault=r["fault"] or None,
        )

    @property
    def error(self) -> bool:
        return bool(self.fault and self.fault.startswith("exception:"))


# ------------------------------------------------------------------ results file
def read_results(path: Path) -> tuple[list[dict[str, str]], int]:
    """Rows of a results file and the number of malformed lines skipped (a torn last line)."""
    if not path.exists():
        return [], 0
    rows: list[dict[str, str]] = []
    bad = 0
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            return [], 0
        cols = tuple(header)
        if cols not in (COLUMNS, _COLUMNS_V1):
            raise ConfigError(f"{path}: not a dualcan montecarlo results file (header {header})")
        for rec in reader:
            if len(rec) != len(cols):
                bad += 1
                continue
            row = {c: "" for c in COLUMNS} | dict(zip(cols, rec))
            try:
                Row.parse(row)
            except ValueError:
                bad += 1
                continue
            rows.append(row)
    return rows, bad


def row_key(row: Mapping[str, str]) -> tuple[str, int, str]:
    return (row["sweep_value"], int(row["trial"]), row["mode"])


def sort_rows(rows: Iterable[dict[str, str]], campaign: Campaign) -> list[dict[str, str]]:
    """Rows in campaign order: sweep value, trial, mode (the order of ``variants``)."""
    order = {(_fmt_value(v), m): i for i, (m, v) in enumerate(campaign.variants())}
    big = len(order)

    def k(r: dict[str, str]) -> tuple[int, int, int, str, str]:
        vi = order.get((r["sweep_value"], r["mode"]), big)
        # sweep value's position first, then trial, then mode's position
        sv = [i for (s, _), i in order.items() if s == r["sweep_value"]]
        return (min(sv) if sv else big, int(r["trial"]), vi, r["sweep_value"], r["mode"])

    return sorted(rows, key=k)


def write_results(path: Path, rows: Sequence[Mapping[str, str]]) -> None:
    """Write the whole results file atomically (temporary file, then rename)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([r[c] for c in COLUMNS])
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(buf.getvalue(), encoding="utf-8")
    os.replace(tmp, path)


def code_version() -> dict[str, Any]:
    """The git commit of the code that ran (and whether the tree had local changes)."""
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "firmware", "plant_emulator", "hil"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": head or None, "dirty": bool(dirty)}


# ---------------------------------------------------------------------- executors
class InlineExecutor(Executor):
    """Runs each call at ``submit`` in this process (``--workers 0``): for debugging."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        f: Future[Any] = Future()
        f.set_running_or_notify_cancel()
        try:
            f.set_result(fn(*args, **kwargs))
        except BaseException as exc:
            if isinstance(exc, KeyboardInterrupt):
                raise
            f.set_exception(exc)
        return f


def process_pool(workers: int) -> Executor:
    """A local process pool of ``workers`` fresh (spawned) processes, one BLAS thread each."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=worker_init,
        initargs=(os.getpid(),),
    )


def dask_executor(address: str) -> tuple[Executor, Callable[[], None]]:
    """A ``concurrent.futures`` executor on the Dask scheduler at ``address``, and its closer.

    Dask is an optional extra (``pip install 'dualcan[dask]'``), imported only here.
    The workers must be able to import dualcan (the same version).
    """
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError(
            "--scheduler: Dask is not installed; install the extra: pip install 'dualcan[dask]'"
        ) from None
    try:
        client = Client(address, timeout="20s")  # type: ignore[no-untyped-call]
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"--scheduler: cannot connect to {address}: {exc}") from None
    return client.get_executor(pure=False), client.close  # type: ignore[no-untyped-call]


def shutdown_executor(ex: Executor, cancel: bool) -> None:
    try:
        ex.shutdown(wait=not cancel, cancel_futures=cancel)
    except TypeError:  # Dask's ClientExecutor has no cancel_futures
        ex.shutdown(wait=not cancel)


# ------------------------------------------------------------------------ running
@dataclass
class CampaignRun:
    """What :func:`run_campaign` did."""

    rows: list[dict[str, str]]
    total: int
    new: int
    complete: bool
    interrupted: bool
    wall_time: float
    skipped_lines: int = 0
    errors: list[str] = field(default_factory=list)


def prepare_out(out: Path, campaign: Campaign, resume: bool) -> tuple[list[dict[str, str]], int]:
    """Create or check the output folder; the rows already there and torn lines skipped."""
    cpath, rpath = out / CAMPAIGN, out / RESULTS
    if resume:
        if not cpath.exists():
            raise ConfigError(f"--resume: {out} has no {CAMPAIGN}; nothing to resume")
        saved = Campaign.from_json(json.loads(cpath.read_text(encoding="utf-8")))
        if saved.identity() != campaign.identity():
            a, b = saved.identity(), campaign.identity()
            diff = sorted(k for k in a if a[k] != b.get(k))
            raise ConfigError(
                f"--resume: {out} holds a different campaign (differs in: {', '.join(diff)})"
            )
        return read_results(rpath)
    if rpath.exists() or cpath.exists():
        raise ConfigError(
            f"--out: {out} already holds a campaign; use --resume to continue it or a new folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    return [], 0


def write_campaign_json(out: Path, campaign: Campaign, extra: Mapping[str, Any]) -> None:
    data = {**campaign.to_json(), **extra}
    (out / CAMPAIGN).write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")


def run_campaign(
    campaign: Campaign,
    out: str | Path,
    executor: Executor,
    *,
    resume: bool = False,
    progress: bool = True,
    on_row: Callable[[dict[str, str]], None] | None = None,
    grace: float = 120.0,
) -> CampaignRun:
    """Run the campaign's missing trials on ``executor``; keep every finished one.

    Rows are appended to ``results.csv`` as they finish. On KeyboardInterrupt
    (Ctrl-C, or raised by ``on_row``) pending trials are cancelled, trials
    already running are waited for (up to ``grace`` s; a second Ctrl-C stops
    waiting) and kept, and the file is rewritten sorted: ``--resume`` continues.
    """
    out = Path(out)
    existing, skipped = prepare_out(out, campaign, resume)
    rpath = out / RESULTS
    saved_json: dict[str, Any] = {}
    if resume and (out / CAMPAIGN).exists():
        saved_json = json.loads((out / CAMPAIGN).read_text(encoding="utf-8"))
    version = code_version()
    if resume and saved_json.get("code") and saved_json["code"] != version:
        print(
            f"dualcan montecarlo: warning: {out} was started with code {saved_json['code']}, "
            f"now {version}; resumed trials may not be comparable",
            file=sys.stderr,
        )
    write_campaign_json(out, campaign, {"code": saved_json.get("code", version)})
    specs = campaign.specs()
    wanted = {s.key for s in specs}
    rows: dict[tuple[str, int, str], dict[str, str]] = {}
    for r in existing:
        rows[row_key(r)] = r  # rows beyond --trials are kept in the file
    pending = [s for s in specs if s.key not in rows]
    done_before = sum(1 for k in rows if k in wanted)
    write_results(rpath, sort_rows(rows.values(), campaign))

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=len(specs),
            initial=done_before,
            desc="montecarlo",
            unit="trial",
            file=sys.stderr,
            dynamic_ncols=True,
            smoothing=0.05,
        )
    n_div = sum(1 for r in rows.values() if r["diverged"] == "true")
    errors: list[str] = []
    t0 = time.perf_counter()
    interrupted = False
    futures: dict[Future[dict[str, str]], TrialSpec] = {}
    fh = rpath.open("a", newline="", encoding="utf-8")
    writer = csv.writer(fh, lineterminator="\n")

    def record(spec: TrialSpec, fut: Future[dict[str, str]]) -> None:
        nonlocal n_div
        if spec.key in rows:
            return
        try:
            row = fut.result()
        except Exception as exc:  # the executor failed (e.g. a worker died)
            errors.append(f"trial {spec.trial} {spec.mode}: {type(exc).__name__}: {exc}")
            return
        rows[spec.key] = row
        writer.writerow([row[c] for c in COLUMNS])
        fh.flush()
        if row["diverged"] == "true":
            n_div += 1
        if bar is not None:
            bar.update(1)
            if n_div:
                bar.set_postfix(diverged=n_div, refresh=False)
        if on_row is not None:
            on_row(row)

    try:
        try:
            for spec in pending:
                futures[executor.submit(run_one, spec)] = spec
            for fut in as_completed(futures):
                record(futures[fut], fut)
        except KeyboardInterrupt:
            interrupted = True
            for f in futures:
                f.cancel()
            running = [f for f in futures if not f.cancelled() and futures[f].key not in rows]
            if running:
                print(
                    f"\ndualcan montecarlo: interrupted; waiting for {len(running)} running "
                    "trial(s) to finish (Ctrl-C again to drop them)",
                    file=sys.stderr,
                )
                try:
                    done, _ = wait(running, timeout=grace)
                    for f in done:
                        if not f.cancelled():
                            record(futures[f], f)
                except KeyboardInterrupt:
                    pass
    finally:
        fh.close()
        if bar is not None:
            bar.close()
        final = sort_rows(rows.values(), campaign)
        write_results(rpath, final)
    complete = all(s.key in rows for s in specs)
    return CampaignRun(
        rows=final,
        total=len(specs),
        new=sum(1 for s in pending if s.key in rows),
        complete=complete,
        interrupted=interrupted,
        wall_time=time.perf_counter() - t0,
        skipped_lines=skipped,
        errors=errors,
    )


# ------------------------------------------------------------------------ summary
def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def cost_stats(costs: Sequence[float]) -> dict[str, Any]:
    """n, mean, sample variance (ddof = 1), std, median, min, max (None where undefined)."""
    a = np.asarray([c for c in costs if math.isfinite(c)], dtype=float)
    n = int(a.size)
    if n == 0:
        return {k: None for k in ("mean", "variance", "std", "median", "min", "max")} | {"n": 0}
    var = float(np.var(a, ddof=1)) if n > 1 else math.nan
    return {
        "n": n,
        "mean": float(a.mean()),
        "variance": _finite(var),
        "std": _finite(math.sqrt(var)) if n > 1 else None,
        "median": float(np.median(a)),
        "min": float(a.min()),
        "max": float(a.max()),
    }


def group_stats(rows: Sequence[Row]) -> dict[str, Any]:
    """Statistics of one (mode, sweep value) over its trials. Diverged trials are in."""
    st = cost_stats([r.cost for r in rows])
    kept = [r.cost for r in rows if not r.diverged]
    nd = cost_stats(kept)
    st.update(
        trials=len(rows),
        diverged=sum(r.diverged for r in rows),
        capped=sum(r.capped for r in rows),
        faults=sum(1 for r in rows if r.fault and not r.error),
        errors=sum(r.error for r in rows),
        mean_not_diverged=nd["mean"],
        variance_not_diverged=nd["variance"],
        max_torque_median=float(np.median([r.max_torque for r in rows])) if rows else None,
        max_torque_max=float(max(r.max_torque for r in rows)) if rows else None,
        wall_time_median=float(np.median([r.wall_time for r in rows])) if rows else None,
        cpu_time_median=float(np.median([r.cpu_time for r in rows])) if rows else None,
    )
    return st


def paired(a: Sequence[Row], b: Sequence[Row]) -> dict[str, Any] | None:
    """Paired comparison on common trials: cost(a) − cost(b), its standard error, wins of b."""
    cb = {r.trial: r.cost for r in b}
    d = np.asarray(
        [r.cost - cb[r.trial] for r in a if r.trial in cb and math.isfinite(r.cost - cb[r.trial])]
    )
    if d.size == 0:
        return None
    se = float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else None
    return {
        "n": int(d.size),
        "mean_diff": float(d.mean()),
        "se": se,
        "z": float(d.mean() / se) if se else None,
        "other_lower_in": int((d > 0).sum()),
        "ties": int((d == 0).sum()),
    }


def summarise(campaign: Campaign, rows: Sequence[Mapping[str, str]]) -> dict[str, Any]:
    """summary.json's content from the results rows of ``campaign``."""
    parsed = [Row.parse(r) for r in rows if int(r["trial"]) < campaign.trials]
    by: dict[tuple[str, float | None], list[Row]] = {}
    for r in parsed:
        by.setdefault((r.mode, r.sweep_value), []).append(r)

    def modes_block(value: float | None, modes: Sequence[str]) -> dict[str, Any]:
        block: dict[str, Any] = {}
        dual_rows = by.get(("dual", value), [])
        for m in modes:
            g = by.get((m, value), [])
            st = group_stats(g)
            if m != "dual" and dual_rows:
                st["paired_vs_dual"] = paired(g, dual_rows)
            block[m] = st
        return block

    out: dict[str, Any] = {
        "campaign": campaign.to_json(),
        "cost": "accumulated Euclidean norm of the pose error p_r,k - p_k (true pose, heading "
        "wrapped) over every step k of the run (hil.trial)",
        "variance": "sample variance of the cost over trials (ddof = 1)",
        "capping": f"a diverged trial (pose-error norm > {DIVERGENCE_NORM:g} or non-finite) is "
        f"kept and counted; from its divergence step it accrues {DIVERGENCE_NORM:g} per "
        "remaining step (capped). 'capped' counts them; '*_not_diverged' excludes them.",
        "paired_vs_dual": "per trial cost(mode) - cost(dual) on the same robot, noise and w0: "
        "mean, standard error, z = mean/se, and in how many trials dual was lower",
        "paper_table_i": {m: {"mean": v[0], "variance": v[1]} for m, v in PAPER_TABLE_I.items()},
    }
    sw = campaign.sweep
    if sw is None:
        out["modes"] = modes_block(None, campaign.modes)
        out["checks"] = paper_checks(out["modes"])
    elif sw.is_q3:
        values = []
        for v in sw.values:
            g = by.get(("dual", v), [])
            st = group_stats(g)
            for ref in (-1.0, 0.0):
                if ref in sw.values and ref != v:
                    st[f"paired_vs_q3_scale={ref:g}"] = paired(g, by.get(("dual", ref), []))
            values.append({"value": v, "dual": st})
        out["sweep"] = {"param": sw.param, "values": values}
    else:
        out["sweep"] = {
            "param": sw.param,
            "values": [
                {
                    "value": v,
                    "modes": (mb := modes_block(v, campaign.modes)),
                    "checks": paper_checks(mb),
                }
                for v in sw.values
            ],
        }
    return out


def paper_checks(modes: Mapping[str, Mapping[str, Any]]) -> dict[str, bool | None]:
    """The orderings Table I shows, on our numbers (None where a mode is missing)."""

    def mean(m: str) -> float | None:
        return modes[m]["mean"] if m in modes else None

    def var(m: str) -> float | None:
        return modes[m]["variance"] if m in modes else None

    def lt(a: float | None, b: float | None) -> bool | None:
        return None if a is None or b is None else bool(a < b)

    d = mean("dual")
    vd = var("dual")
    others = [var(m) for m in modes if m != "dual"]
    return {
        "mean dual < cautious": lt(d, mean("cautious")),
        "mean dual < tna": lt(d, mean("tna")),
        "mean dual < hce": lt(d, mean("hce")),
        "variance of dual lowest": None
        if vd is None or any(v is None for v in others) or not others
        else bool(all(vd < v for v in others if v is not None)),
        "variance hce >= 10 x dual": None
        if vd is None or var("hce") is None
        else bool(var("hce") >= 10.0 * vd),  # type: ignore[operator]
    }


# ---------------------------------------------------------------------- reporting
def _num(x: float | None, width: int = 11) -> str:
    if x is None or not math.isfinite(x):
        return "—".rjust(width)
    ax = abs(x)
    s = f"{x:.3g}" if ax != 0 and (ax >= 1e5 or ax < 1e-2) else f"{x:.4g}"
    if "e" in s:
        s = f"{x:.2e}"
    return s.rjust(width)


def format_table_i(
    modes: Mapping[str, Mapping[str, Any]], campaign: Campaign, title: str | None = None
) -> str:
    """Table I in the paper's layout (mean cost, variance per mode) beside the paper's."""
    cols = [m for m in DEFAULT_MODES if m in modes] + [m for m in modes if m not in DEFAULT_MODES]
    sc = campaign.scenario
    head = title or (
        f"TABLE I  MONTE CARLO ANALYSIS RESULTS  ({campaign.trials} trials x {sc.seconds:g} s, "
        f"T = {sc.T * 1000:g} ms, scenario '{sc.name}')"
    )
    w0 = 22
    note = caveat(campaign) if title is None else None
    lines = [head, *(textwrap.wrap(note, 88) if note else []), ""]
    lines.append(" " * w0 + "".join(m.upper().rjust(11) for m in cols))

    def row(label: str, vals: Iterable[float | None]) -> str:
        return label.ljust(w0) + "".join(_num(v) for v in vals)

    dual = modes.get("dual", {}).get("mean")
    pd = PAPER_TABLE_I["dual"][0]
    lines.append(row("Mean cost     ours", (modes[m]["mean"] for m in cols)))
    lines.append(row("              paper", (PAPER_TABLE_I.get(m, (None,))[0] for m in cols)))
    lines.append(row("Variance      ours", (modes[m]["variance"] for m in cols)))
    lines.append(row("              paper", (PAPER_TABLE_I.get(m, (0, None))[1] for m in cols)))
    if dual:
        lines.append(
            row(
                "Mean / dual   ours",
                (modes[m]["mean"] / dual if modes[m]["mean"] else None for m in cols),
            )
        )
        lines.append(
            row(
                "              paper",
                (PAPER_TABLE_I[m][0] / pd if m in PAPER_TABLE_I else None for m in cols),
            )
        )
    lines.append(
        "Diverged (capped)".ljust(w0)
        + "".join(f"{modes[m]['capped']}/{modes[m]['trials']}".rjust(11) for m in cols)
    )
    if any(modes[m]["faults"] or modes[m]["errors"] for m in cols):
        lines.append(
            "Faults / errors".ljust(w0)
            + "".join(f"{modes[m]['faults']}/{modes[m]['errors']}".rjust(11) for m in cols)
        )
    if dual is not None:
        diffs, zs = [], []
        for m in cols:
            p = modes[m].get("paired_vs_dual")
            if p and p["z"] is not None:
                diffs.append(f"{p['mean_diff']:+.3g}".rjust(11))
                zs.append(f"{p['z']:+.1f}".rjust(11))
            else:
                diffs.append("—".rjust(11))
                zs.append("—".rjust(11))
        lines.append("Paired - dual".ljust(w0) + "".join(diffs))
        lines.append("  z (paired)".ljust(w0) + "".join(zs))
        lines.append(
            "Dual lower in".ljust(w0)
            + "".join(
                (
                    f"{p['other_lower_in']}/{p['n']}"
                    if (p := modes[m].get("paired_vs_dual"))
                    else "—"
                ).rjust(11)
                for m in cols
            )
        )
    lines += [
        "",
        "Cost: accumulated Euclidean norm of the true pose error over every step (T) of a trial.",
        "Variance: sample variance over trials (ddof = 1). Diverged trials are kept; from the",
        f"divergence step they accrue {DIVERGENCE_NORM:g} per remaining step (cost capped); "
        "the row above counts them.",
    ]
    return "\n".join(lines)


def format_q3_sweep(summary: Mapping[str, Any], campaign: Campaign) -> str:
    sc = campaign.scenario
    lines = [
        f"Q3 SWEEP  dual mode with Q3 = q3_scale·Q1 ({campaign.trials} trials x {sc.seconds:g} s,"
        f" scenario '{sc.name}'; q3_scale -1 = HCE, 0 = cautious, -0.8 = the paper's dual)",
        "",
        "q3_scale".rjust(9)
        + "mean".rjust(11)
        + "variance".rjust(11)
        + "capped".rjust(9)
        + "  vs -1 (z)".rjust(16)
        + "  vs 0 (z)".rjust(16),
    ]
    vals = summary["sweep"]["values"]
    means = [v["dual"]["mean"] for v in vals if v["dual"]["mean"] is not None]
    best = min(means) if means else None
    for v in vals:
        st = v["dual"]

        def pz(key: str, st: Mapping[str, Any] = st) -> str:
            p = st.get(key)
            return (
                "—" if not p or p["z"] is None else f"{p['mean_diff']:+.3g} ({p['z']:+.1f})"
            ).rjust(16)

        mark = " <- lowest mean" if st["mean"] is not None and st["mean"] == best else ""
        lines.append(
            f"{v['value']:9.3g}"
            + _num(st["mean"])
            + _num(st["variance"])
            + f"{st['capped']}/{st['trials']}".rjust(9)
            + pz("paired_vs_q3_scale=-1")
            + pz("paired_vs_q3_scale=0")
            + mark
        )
    lines += [
        "",
        "vs -1 / vs 0: paired mean of cost(this) - cost(q3_scale = -1 or 0) on the same trials,",
        "with z = mean / standard error; negative = this setting is better. Sample variance",
        "(ddof = 1); diverged trials kept and capped.",
    ]
    return "\n".join(lines)


def format_field_sweep(summary: Mapping[str, Any], campaign: Campaign) -> str:
    sw = summary["sweep"]
    parts = []
    for v in sw["values"]:
        parts.append(
            format_table_i(
                v["modes"],
                campaign,
                title=f"{sw['param']} = {v['value']:g}  ({campaign.trials} trials x "
                f"{campaign.scenario.seconds:g} s)",
            ).split("\n\nCost:")[0]
        )
        checks = v["checks"]
        parts.append(
            "paper's orderings: "
            + ", ".join(
                f"{k}: {'yes' if ok else 'no' if ok is False else '—'}" for k, ok in checks.items()
            )
        )
        parts.append("")
    parts.append(
        "Sample variance (ddof = 1); diverged trials kept, capped at "
        f"{DIVERGENCE_NORM:g} per remaining step."
    )
    return "\n".join(parts)


def format_report(summary: Mapping[str, Any], campaign: Campaign) -> str:
    if campaign.sweep is not None and not campaign.sweep.is_q3:
        note = caveat(campaign)
        assert note is not None  # a sweep is never the paper's protocol
        return "\n".join(textwrap.wrap(note, 88)) + "\n\n" + format_field_sweep(summary, campaign)
    if campaign.sweep is None:
        text = format_table_i(summary["modes"], campaign)
        checks = summary["checks"]
        text += "\n\nThe paper's orderings on our numbers:\n" + "\n".join(
            f"  {k:28s} {'yes' if ok else 'NO' if ok is False else '—'}" for k, ok in checks.items()
        )
        return text
    if campaign.sweep.is_q3:
        return format_q3_sweep(summary, campaign)
    return format_field_sweep(summary, campaign)


def representative_trial(campaign: Campaign, rows: Sequence[Mapping[str, str]]) -> int | None:
    """The trial whose dual (else first mode's) cost is nearest the median of that mode."""
    if campaign.sweep is not None:
        return None
    mode = "dual" if "dual" in campaign.modes else campaign.modes[0]
    parsed = [Row.parse(r) for r in rows if r["mode"] == mode and int(r["trial"]) < campaign.trials]
    costs = [(r.cost, r.trial) for r in parsed if math.isfinite(r.cost)]
    if not costs:
        return None
    med = float(np.median([c for c, _ in costs]))
    return min(costs, key=lambda ct: (abs(ct[0] - med), ct[1]))[1]
