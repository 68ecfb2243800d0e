"""Replay a recorded CAN log through the firmware core, offline, and compare torques.

The regression tool for firmware changes: the encoder estimates in a log are fed to
a fresh :class:`firmware.core.controller.Controller`, cycle by cycle as the firmware
node saw them, and the torques it computes are compared with the ``Set_Input_Torque``
frames that were actually sent. Any log :class:`can.LogReader` reads works (candump
``.log``, ``.blf``, ``.asc``, ``.csv``, ...), and a ``run.mcap`` recording (its
``/can/frames`` channel, :mod:`hil.recording.reader`).

Pairing (what a "step" is)
--------------------------
The log is cut to one run, from the start-up handshake to the safe stop
(:mod:`hil.replay.log`). A **lockstep** log is replayed exactly: a cycle runs on each
new pair of valid estimates, and bit-identical torques are expected
(:mod:`hil.replay.lockstep`). A **realtime** log is replayed exactly too when the
firmware sent its ``Controller_Instant`` frames (deadline, sampling decision, the
estimates the core ran on): each instant is a step, run by the node's own policy,
and bit-identical torques are expected (:mod:`hil.replay.instants`). A realtime log
without them (an older firmware) is a comparison: each cycle torque pair is a step,
on the input the node had by its rule or, while every step so far reproduced, the
one that reproduces the logged torques (:mod:`hil.replay.realtime`).

:func:`replay` does the work on a :class:`~hil.replay.log.ReplayInput`;
:func:`~hil.replay.log.load_log` reads a file into one;
:func:`~hil.replay.settings.resolve_settings` finds the run settings (``summary.json``
next to the log, overridden by the caller) and
:func:`~hil.replay.settings.build_controller_config` turns them into the firmware's
configuration exactly as ``dualcan controller`` does; :func:`replay_file` does all
of it for one file.
"""

from __future__ import annotations

import itertools
import statistics
from dataclasses import dataclass

from firmware.core.config import ControllerConfig
from firmware.core.controller import Controller
from hil.replay.instants import has_instants, replay_instants
from hil.replay.lockstep import replay_lockstep
from hil.replay.log import ENC, TORQUE, ReplayInput, confirmed_at, load_log, segment
from hil.replay.realtime import replay_realtime
from hil.replay.settings import Settings, build_controller_config, node_limits, resolve_settings
from hil.replay.steps import ReplayResult, WiredCore
from protocol.hardware import WireUnits


def replay(
    inp: ReplayInput, cfg: ControllerConfig, clock: str, units: WireUnits | None = None
) -> ReplayResult:
    """Feed ``inp`` to a fresh core with ``cfg`` behind the firmware's edge ``units``
    (None: the identity, a wire in wheel units); ``clock`` 'lockstep' or 'realtime'."""
    if clock not in ("lockstep", "realtime"):
        raise ValueError(clock)
    notes: list[str] = []
    start, end, stop = segment(inp.events, notes)
    if inp.read_error:
        notes.append(f"the log is truncated ({inp.read_error}): replayed up to there")
    elif end == len(inp.events):
        notes.append("the log ends before the firmware's safe stop (cut mid-run?)")
    ctrl = WiredCore(Controller(cfg), units or WireUnits(None))
    if clock == "lockstep":
        res = replay_lockstep(inp.events, start, end, stop, ctrl, notes)
    elif has_instants(inp.events, start, end):
        res = replay_instants(inp.events, start, end, stop, ctrl, cfg.T, notes)
    else:
        notes.append(
            "the log has no Controller_Instant frames (a firmware that did not send them, "
            "or a logger that filtered them): the deadline of each cycle, the sampling "
            "decision and the estimates the core ran on are inferred from the frames, so "
            "bit-identity cannot be expected"
        )
        res = replay_realtime(inp.events, start, end, stop, ctrl, cfg.T, notes)
    if inp.invalid_estimates:
        notes.append(
            f"{inp.invalid_estimates} encoder estimate(s) are non-finite or out of range: "
            "the firmware dropped them, and so does replay"
        )
    return res


def detect_clock(inp: ReplayInput, T: float) -> tuple[str, str]:
    """('lockstep' | 'realtime', why) from the log's structure and timing.

    Lockstep: every cycle's torques follow exactly one new estimate of each axis,
    and the run was much faster than real time (torque pairs < T/2 apart).
    """
    notes: list[str] = []
    start, end, stop = segment(inp.events, notes)
    if has_instants(inp.events, start, end):
        return "realtime", "the firmware's Controller_Instant frames (its realtime loop)"
    confirmed = confirmed_at(inp.events, start, end)  # the IDLE stream before: no step's
    new = [0, 0]
    strict = True
    times: list[float] = []
    for i in range(start, end):
        e = inp.events[i]
        if i == confirmed:
            new = [0, 0]
        if e[0] == ENC and e[5] and i > confirmed:
            new[e[1]] += 1
        elif e[0] == TORQUE and e[1] == 0 and i > start and i not in stop:
            if new != [1, 1]:
                strict = False
            new = [0, 0]
            times.append(e[4])
    if len(times) < 2:
        return "lockstep", "too few cycles to tell; assumed lockstep"
    dt = statistics.median(b - a for a, b in itertools.pairwise(times))
    if strict and dt < 0.5 * T:
        return "lockstep", f"one estimate pair per cycle, cycles {dt * 1e3:.2g} ms apart"
    why = "estimates and cycles interleave freely" if not strict else "cycles at the period"
    return "realtime", f"{why} (median {dt * 1e3:.3g} ms between cycles, T = {T * 1e3:g} ms)"


@dataclass
class Replayed:
    """One log file replayed: what it holds, what the core ran with, what came out."""

    log: ReplayInput
    settings: Settings
    cfg: ControllerConfig
    clock: str  #: as given or recorded, else detected (``settings.sources`` says which)
    result: ReplayResult
    notes: list[str]  #: the settings' notes, then the replay's


def replay_file(
    path: str,
    *,
    mode: str | None = None,
    seed: int | None = None,
    scenario: str | None = None,
    period: float | None = None,
    clock: str | None = None,
    config: str | None = None,
) -> Replayed:
    """Read ``path``, settle its settings (the caller's over the run's) and replay it.

    Raises :class:`~hil.replay.log.ReplayError` or
    :class:`~protocol.configtools.ConfigError` when the log or a setting is unusable.
    """
    # node ids and limits first (from the config the user names, else the run's)
    pre, _ = resolve_settings(path, config=config)
    inp = load_log(path, **node_limits(pre.config))
    st, notes = resolve_settings(
        path,
        mode=mode,
        seed=seed,
        scenario=scenario,
        period=period,
        clock=clock,
        config=config,
        status_modes=inp.status_modes,
    )
    cfg = build_controller_config(st)
    clk = st.clock
    if clk is None:
        clk, why = detect_clock(inp, cfg.T)
        st.sources["clock"] = f"detected: {why}"
    from protocol.hardware import resolve_profile

    res = replay(inp, cfg, clk, WireUnits(resolve_profile(st.hardware, default_on=True)))
    notes += res.notes
    return Replayed(inp, st, cfg, clk, res, notes)
