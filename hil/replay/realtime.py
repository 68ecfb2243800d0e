"""Realtime replay of a log without Controller_Instant frames (a comparison): each
logged torque pair a step, its input inferred.

A log of a firmware that sends Controller_Instant frames replays exactly
(:mod:`hil.replay.instants`); this is what is left for one that does not: the node's
deadline index, sampling decision and sample are not in the frames, so they are
inferred here, and bit-identity cannot be expected (the core also learns on every
interval here, where the node skips learning after an irregular one and coasts on a
stale sample). Torque pairs before the first deadline's requests (the drives'
watchdog keep-alive) are not steps.

Each cycle torque pair is a step. The node sees the frames in the log's order, so
its input was the newest valid estimates after some log event j. By the node's rule
(``FirmwareNode._sample``) j is where both axes had answered the cycle's remote (RTR)
requests, else (no requests in the log, or late answers) the last event before the
torques. Deadlines skipped in a stall are inferred from the torque frames'
timestamps (``Controller.skip``). Bit-identity is not expected, because the log does
not say how far the node had read when it ran the core: a busy node lags behind the
bus. So while every step so far reproduced, replay also tries the node being behind
(any j since the previous step's) and the skip one deadline earlier or later, on a
copy of the core, and keeps the one that reproduces the logged torques bit for bit
(two float32 torques are a fingerprint of the input). From the first step nothing
reproduces, the rule alone is used, and the difference is reported.
"""

from __future__ import annotations

import copy
import itertools
import math
import statistics
from typing import Any

from hil.replay.log import ENC, RTR, TORQUE
from hil.replay.steps import Inputs, ReplayResult, Step, WiredCore, run_core

#: a cycle: (j by the node's rule, recorded bits, time, index of the right torque)
Cycle = tuple[int, list[int | None], float, int]


def replay_realtime(
    events: list[tuple[Any, ...]],
    start: int,
    end: int,
    stop: set[int],
    ctrl: WiredCore,
    T: float,
    notes: list[str],
) -> ReplayResult:
    """Replay the run in ``events[start:end]`` (``stop``: its safe-stop torques) on
    ``ctrl`` at period ``T``; what is worth saying goes to ``notes``."""
    newest = _newest(events, end)
    cycles = _cycles(events, start, end, stop, newest, notes)
    times = [c[2] for c in cycles]
    if len(times) > 10:
        dt = statistics.median(b - a for a, b in itertools.pairwise(times))
        if not 0.8 * T < dt < 1.25 * T:
            notes.append(
                f"cycles are {dt * 1e3:.3g} ms apart in the log but T = {T * 1e3:g} ms: "
                "pass the run's --period"
            )
    steps, skipped, identified = _steps(
        events, start, cycles, infer_deadlines(times, T), newest, ctrl
    )
    if identified:
        notes.append(
            f"{identified} step(s) reproduced only with the node behind the log (it had not "
            "handled the newest estimates yet) or with a skipped deadline placed elsewhere"
        )
    if skipped:
        notes.append(f"{skipped} deadline(s) inferred as skipped from the frames' timestamps")
    return ReplayResult("realtime", steps, notes, skipped_deadlines=skipped, identified=identified)


def _newest(events: list[tuple[Any, ...]], end: int) -> list[Inputs | None]:
    """The newest valid estimates of both axes after each log index (None before both)."""
    # The node sees the frames in the log's order (one bus, one order), so what it has
    # when it runs the core is the newest valid estimates after some log index j.
    newest: list[Inputs | None] = []
    pos, vel = [0.0, 0.0], [0.0, 0.0]
    count = [0, 0]
    for e in events[:end]:
        if e[0] == ENC and e[5]:
            pos[e[1]], vel[e[1]] = e[2], e[3]
            count[e[1]] += 1
        newest.append((pos[0], pos[1], vel[0], vel[1]) if count[0] and count[1] else None)
    return newest


def _cycles(
    events: list[tuple[Any, ...]],
    start: int,
    end: int,
    stop: set[int],
    newest: list[Inputs | None],
    notes: list[str],
) -> list[Cycle]:
    """The logged torque pairs of the run, each with its input index by the node's rule."""
    cycles: list[Cycle] = []
    unpaired = by_rtr = rtr_cycles = 0
    lo = start + 1  # the window since the previous cycle's torques
    open_: Cycle | None = None
    # torques before the first deadline's requests: the drives' watchdog keep-alive
    first_rtr = next((j for j in range(start + 1, end) if events[j][0] == RTR), start)
    keep_alive = sum(1 for j in range(start + 1, first_rtr) if events[j][0] == TORQUE)
    if keep_alive:
        notes.append(
            f"{keep_alive // 2} torque pair(s) before the first deadline's requests (the "
            "drives' watchdog keep-alive) are not steps"
        )
    for i in range(max(start, first_rtr) + 1, end):
        e = events[i]
        if e[0] != TORQUE or i in stop:
            continue
        if e[1] == 1:
            if open_ is None:
                unpaired += 1
            else:
                open_[1][1] = e[2]
                cycles.append(open_)
                open_ = None
            continue
        if open_ is not None:
            unpaired += 1
        window, lo = lo, i + 1
        if newest[i - 1] is None:
            unpaired += 1
            open_ = None
            continue
        j_rule = i - 1  # the newest before the torques
        rtr = next((j for j in range(window, i) if events[j][0] == RTR), None)
        if rtr is not None:
            # FirmwareNode._sample: the newest once both axes answered the request
            rtr_cycles += 1
            j = _first_both(events, rtr + 1, i)
            if j is not None:
                by_rtr += 1
                j_rule = j
        open_ = (j_rule, [e[2], None], e[4], i)
    if rtr_cycles:
        late = rtr_cycles - by_rtr
        notes.append(
            f"{rtr_cycles} cycles requested their estimates (RTR); for {by_rtr} the input is "
            "the newest pair once both answers were in"
            + (f", for {late} the newest before the torques (late answers)" if late else "")
        )
    if unpaired:
        notes.append(f"{unpaired} torque frame(s) without a partner or an estimate: ignored")
    return cycles


def _steps(
    events: list[tuple[Any, ...]],
    start: int,
    cycles: list[Cycle],
    deadlines: list[int],
    newest: list[Inputs | None],
    ctrl: WiredCore,
) -> tuple[list[Step], int, int]:
    """(steps, deadlines skipped, steps identified) of replaying ``cycles`` on ``ctrl``."""
    steps: list[Step] = []
    skipped = identified = 0
    last_k = -1
    j_prev = start
    in_step = True  # every step so far reproduced: keep identifying inputs
    for (j_rule, expected, t, i), k in zip(cycles, deadlines):
        chosen = None
        j = j_rule
        if in_step:
            # The bit pattern of two float32 torques is the fingerprint of the input.
            # The node's rule first; then how far it may have been behind the log (any
            # j since the previous step's, newest first) and where a skipped deadline
            # goes: tried on copies of the core, the one that reproduces the torques.
            seen = _candidates(events, newest, j_rule, i, j_prev)
            ks = [k, *range(last_k + 1, k), k + 1] if last_k >= 0 else [k]
            chosen = _identify(ctrl, last_k, ks, list(seen), expected)
            in_step = chosen is not None
        if chosen is None:
            if last_k >= 0 and k > last_k + 1:
                ctrl.skip(k - last_k - 1)
            got, fault = run_core(ctrl, list(newest[j][:2]), list(newest[j][2:]))  # type: ignore[index]
        else:
            ctrl, kk, n, got = chosen
            fault = None
            j = list(seen.values())[n]
            identified += j != j_rule or kk != k
            k = kk
        if last_k >= 0:
            skipped += k - last_k - 1
        last_k, j_prev = k, j
        steps.append(Step(len(steps), newest[j], got, expected, t, fault, k, j))  # type: ignore[arg-type]
    return steps, skipped, identified


def _candidates(
    events: list[tuple[Any, ...]],
    newest: list[Inputs | None],
    j_rule: int,
    i: int,
    j_prev: int,
) -> dict[Inputs, int]:
    """The inputs the node may have run the cycle of torque index ``i`` on, each with
    the first log index that gives it: the node's rule (``j_rule``) first, then any
    index since the previous step's (``j_prev``), newest first."""
    js = [j_rule] + [
        m
        for m in range(i - 1, j_prev - 1, -1)
        if (events[m][0] == ENC and events[m][5]) or m == j_prev
    ]
    js = [m for m in dict.fromkeys(js) if newest[m] is not None]
    seen: dict[Inputs, int] = {}
    for m in js:
        seen.setdefault(newest[m], m)  # type: ignore[arg-type]
    return seen


def _first_both(events: list[tuple[Any, ...]], lo: int, hi: int) -> int | None:
    """Index of the first valid estimate in [lo, hi) after which both axes have had
    one in [lo, that index]; None if they do not within the range."""
    seen = [False, False]
    for j in range(lo, hi):
        e = events[j]
        if e[0] == ENC and e[5]:
            seen[e[1]] = True
            if seen[0] and seen[1]:
                return j
    return None


def _identify(
    ctrl: WiredCore,
    last_k: int,
    ks: list[int],
    cands: list[Inputs],
    expected: list[int | None],
) -> tuple[WiredCore, int, int, tuple[int, int]] | None:
    """(core after the step, k, candidate index, torques) of the first (deadline,
    input) that reproduces ``expected`` bit for bit, else None."""
    want = tuple(expected)
    for kk in ks:
        for n, inputs in enumerate(cands):
            trial = copy.deepcopy(ctrl)
            if last_k >= 0 and kk > last_k + 1:
                trial.skip(kk - last_k - 1)
            got, fault = run_core(trial, list(inputs[:2]), list(inputs[2:]))
            if fault is None and got == want:
                return trial, kk, n, got
    return None


def infer_deadlines(times: list[float], T: float) -> list[int]:
    """Deadline index k of each realtime cycle from its torque frame's timestamp.

    A cycle is sent after its deadline, by its lateness (< T: the loop skips a
    deadline it would start a period late) plus its compute time. The grid phase is
    where the send times cluster (the end of the largest gap of ``t mod T``), so with
    ``x_i = (t_i - d_0) / T`` each ``k_i`` lies in ``[ceil(x_i - 1), floor(x_i)]``
    as long as compute is short, and the ``k_i`` increase. ``k_i`` is the smallest
    index those bounds allow (forward for the lower, backward for the upper), so a
    long compute is not taken for a skipped deadline; a skip that follows a compute
    longer than T is placed one cycle early. The first cycle is k = 0.
    """
    n = len(times)
    if n == 0:
        return []
    t_first = times[0]
    phases = sorted((t - t_first) % T for t in times)
    gaps = [(phases[0] + T - phases[-1], 0)]
    gaps += [(phases[m] - phases[m - 1], m) for m in range(1, n)]
    g = phases[max(gaps)[1]]
    d0 = t_first - ((-g) % T)
    x = [(t - d0) / T for t in times]
    lo: list[int] = []
    for xi in x:
        k = math.ceil(xi - 1.0 + 1e-9)
        lo.append(k if not lo else max(lo[-1] + 1, k))
    hi = [0] * n
    for m in range(n - 1, -1, -1):
        k = math.floor(x[m] + 1e-6)
        hi[m] = k if m == n - 1 else min(hi[m + 1] - 1, k)
    ks = [min(a, b) for a, b in zip(lo, hi)]
    return [k - ks[0] for k in ks]
