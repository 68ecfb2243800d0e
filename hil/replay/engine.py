"""Replay a recorded CAN log through the firmware core, offline, and compare torques.

The regression tool for firmware changes: the encoder estimates in a log are fed to
a fresh :class:`firmware.core.controller.Controller`, cycle by cycle as the firmware
node saw them, and the torques it computes are compared with the ``Set_Input_Torque``
frames that were actually sent. Any log :class:`can.LogReader` reads works (candump
``.log``, ``.blf``, ``.asc``, ``.csv``, ...), and a ``run.mcap`` recording (its
``/can/frames`` channel, :mod:`hil.recording.reader`).

Pairing (what a "step" is)
--------------------------
The log is cut to one run: from the firmware's ``Set_Axis_State`` CLOSED_LOOP request
(the start-up handshake; the ``Set_Input_Torque`` 0 before it is not a step) to its
first ``Set_Axis_State`` IDLE request (the safe stop; the zero torques right before
it are not a step). A log without the handshake is replayed from its first frame,
with a note: the firmware's state there is unknown.

* **lockstep** (exact): as :meth:`firmware.node.FirmwareNode._run_lockstep`, a cycle
  runs when a new, valid estimate of *both* axes has arrived (estimates that the node
  would drop, non-finite or out of range, do not count), on the newest values. The
  torque frames that follow are that step's. A cycle whose torques are not in the log
  (the log ends, or the firmware stopped first) is not a step. Bit-identical torques
  are expected: the core is pure and both sides round to float32.
* **realtime** (a comparison): each cycle torque pair is a step. The node sees the
  frames in the log's order, so its input was the newest valid estimates after some
  log event j. By the node's rule (``FirmwareNode._sample``) j is where both axes had
  answered the cycle's remote (RTR) requests, else (no requests in the log, or late
  answers) the last event before the torques. Deadlines skipped in a stall are
  inferred from the torque frames' timestamps (``Controller.skip``). Bit-identity is
  not expected, because the log does not say how far the node had read when it ran
  the core: a busy node lags behind the bus. So while every step so far reproduced,
  replay also tries the node being behind (any j since the previous step's) and the
  skip one deadline earlier or later, on a copy of the core, and keeps the one that
  reproduces the logged torques bit for bit (two float32 torques are a fingerprint
  of the input). From the first step nothing reproduces, the rule alone is used, and
  the difference is reported.

:func:`replay` does the work on a :class:`ReplayInput`; :func:`load_log` reads a
file into one; :func:`resolve_settings` finds the run settings (``summary.json`` next
to the log, overridden by the caller) and :func:`build_controller_config` turns them
into the firmware's configuration exactly as ``dualcan controller`` does.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import json
import math
import statistics
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from firmware.core.config import ControllerConfig
from firmware.core.controller import Controller
from protocol import codec
from protocol.configtools import ConfigError

#: event codes of :class:`ReplayInput` ``events``
ENC, TORQUE, AXIS_STATE, RTR = 0, 1, 2, 3
_F32 = struct.Struct("<f")
_U32 = struct.Struct("<I")


class ReplayError(Exception):
    """The log cannot be replayed (missing, unreadable, nothing to compare)."""


def f32_bits(x: float) -> int:
    """IEEE-754 binary32 bit pattern of ``x`` (what ``Set_Input_Torque`` carries)."""
    try:
        return int(_U32.unpack(_F32.pack(x))[0])
    except OverflowError:
        return int(_U32.unpack(_F32.pack(math.copysign(math.inf, x)))[0])


def bits_f32(bits: int) -> float:
    return float(_F32.unpack(_U32.pack(bits))[0])


def fmt_torque(x: float) -> str:
    """A float32 torque, shortest form that reads back as the same float32."""
    return str(np.float32(x))


# =============================================================================== input
@dataclass
class ReplayInput:
    """The frames of a log that matter, in log order.

    ``events``: ``(ENC, side, pos, vel, t, valid)``, ``(TORQUE, side, bits, value, t)``,
    ``(AXIS_STATE, side, requested_state, 0, t)``, ``(RTR, side, 0, 0, t)`` (a remote
    request for the axis' encoder estimates); side 0 right, 1 left.
    """

    events: list[tuple[Any, ...]] = field(default_factory=list)
    frames: int = 0
    encoder_frames: int = 0
    torque_frames: int = 0
    invalid_estimates: int = 0
    status_modes: Counter[str] = field(default_factory=Counter)
    read_error: str | None = None  #: why reading stopped early (a truncated file)


def load_log(
    path: str | Path,
    right_node: int = codec.AXIS_RIGHT,
    left_node: int = codec.AXIS_LEFT,
    max_speed: float = math.inf,
    max_position: float = math.inf,
) -> ReplayInput:
    """Read the frames of ``path`` that replay needs. Raises :class:`ReplayError`.

    A read error after some frames (a file cut mid-line) ends the log there and is
    kept in ``read_error``; one before any frame is a :class:`ReplayError`. Estimates
    the firmware node would drop (non-finite, ``|vel| > max_speed``, ``|pos| >
    max_position``) are kept with ``valid = False``.
    """
    p = Path(path)
    if not p.exists():
        raise ReplayError(f"{p}: no such file")
    if not p.is_file():
        raise ReplayError(f"{p}: not a file")
    cls = codec.FrameClassifier(right=right_node, left=left_node)
    out = ReplayInput()
    try:
        reader: Any = _reader(p)
    except ValueError as exc:  # unknown suffix
        raise ReplayError(f"{p}: cannot read: {exc}") from None
    except Exception as exc:  # a reader that fails on its header
        raise ReplayError(f"{p}: cannot read: {type(exc).__name__}: {exc}") from None
    ev = out.events
    rtr_ids = {cls.ids[codec.ENCODER_RIGHT]: 0, cls.ids[codec.ENCODER_LEFT]: 1}
    try:
        it = iter(reader)
        while True:
            try:
                msg = next(it)
            except StopIteration:
                break
            except Exception as exc:
                if out.frames == 0:
                    raise ReplayError(
                        f"{p}: not a CAN log python-can can read ({type(exc).__name__}: {exc})"
                    ) from None
                out.read_error = f"unreadable after frame {out.frames}: {type(exc).__name__}: {exc}"
                break
            out.frames += 1
            t = float(msg.timestamp)
            if msg.is_remote_frame and not msg.is_extended_id:
                side = rtr_ids.get(msg.arbitration_id)
                if side is not None:
                    ev.append((RTR, side, 0, 0, t))
                continue
            kind = cls.classify_message(msg)
            if kind == codec.ENCODER_RIGHT or kind == codec.ENCODER_LEFT:
                v = codec.decode_encoder_estimates(msg.data)
                if v is None:  # pragma: no cover - classify checked the length
                    continue
                pos, vel = v
                valid = (
                    math.isfinite(pos)
                    and math.isfinite(vel)
                    and abs(vel) <= max_speed
                    and abs(pos) <= max_position
                )
                out.encoder_frames += 1
                out.invalid_estimates += not valid
                ev.append((ENC, kind & 1, pos, vel, t, valid))
            elif kind == codec.TORQUE_RIGHT or kind == codec.TORQUE_LEFT:
                bits = _U32.unpack_from(bytes(msg.data), 0)[0]
                out.torque_frames += 1
                ev.append((TORQUE, kind & 1, bits, bits_f32(bits), t))
            elif kind == codec.SET_AXIS_STATE_RIGHT or kind == codec.SET_AXIS_STATE_LEFT:
                state = codec.decode_set_axis_state(msg.data)
                if state is not None:
                    ev.append((AXIS_STATE, kind & 1, state, 0, t))
            elif kind == codec.CONTROLLER_STATUS:
                st = codec.decode_controller_status(msg.data)
                if st is not None and 0 <= st[1] < len(codec.MODE_NAMES):
                    out.status_modes[codec.MODE_NAMES[st[1]]] += 1
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()
    if out.frames == 0:
        raise ReplayError(f"{p}: empty log (no frames)")
    if out.encoder_frames == 0:
        raise ReplayError(
            f"{p}: no Get_Encoder_Estimates frames from axes {right_node} and {left_node} "
            f"in {out.frames} frames: nothing to replay (wrong node ids? set them in [node])"
        )
    return out


def _reader(p: Path) -> Any:
    """python-can's LogReader, or the raw-frame channel of a ``.mcap`` recording."""
    if p.suffix.lower() == ".mcap":
        from hil.recording.reader import McapFrameReader

        return McapFrameReader(p)
    return can.LogReader(str(p))


# ============================================================================ settings
@dataclass(frozen=True)
class Settings:
    """What the firmware ran with: the inputs of :func:`build_controller_config`."""

    mode: str = "dual"
    seed: int = 0
    scenario: str = "paper"
    period: float | None = None
    clock: str | None = None  #: None: detect from the log
    config: str | None = None
    torque_limit: float | None = None
    #: the run's --hardware ('none': no limits); None: the packaged profile, as the
    #: controller defaults to
    hardware: str | None = None
    sources: dict[str, str] = field(default_factory=dict)  #: field -> where it came from


def read_summary(log_path: str | Path) -> tuple[Path | None, dict[str, Any] | None]:
    """``summary.json`` beside the log and its ``options`` (``None`` if absent/unusable)."""
    p = Path(log_path).resolve().parent / "summary.json"
    if not p.is_file():
        return None, None
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return p, None
    opts = data.get("options") if isinstance(data, dict) else None
    return p, opts if isinstance(opts, dict) else None


def _extra_float(argv: Any, flag: str) -> float | None:
    if not isinstance(argv, list | tuple):
        return None
    for i, a in enumerate(argv):
        try:
            if a == flag and i + 1 < len(argv):
                return float(argv[i + 1])
            if isinstance(a, str) and a.startswith(flag + "="):
                return float(a.split("=", 1)[1])
        except ValueError:
            return None
    return None


def _extra_str(argv: Any, flag: str) -> str | None:
    if not isinstance(argv, list | tuple):
        return None
    for i, a in enumerate(argv):
        if a == flag and i + 1 < len(argv):
            return str(argv[i + 1])
    return None


def resolve_settings(
    log_path: str | Path,
    *,
    mode: str | None = None,
    seed: int | None = None,
    scenario: str | None = None,
    period: float | None = None,
    clock: str | None = None,
    config: str | None = None,
    status_modes: Counter[str] | None = None,
) -> tuple[Settings, list[str]]:
    """Settings for replaying ``log_path``: the caller's, else ``summary.json``'s, else
    defaults (the mode from the log's Controller_Status frames). Returns notes too."""
    notes: list[str] = []
    spath, opts = read_summary(log_path)
    if spath is not None and opts is None:
        notes.append(f"{spath}: unreadable or has no 'options': ignored")
    opts = opts or {}
    src_name = "summary.json" if opts else None
    sources: dict[str, str] = {}

    def pick(name: str, given: Any, default: Any) -> Any:
        if given is not None:
            sources[name] = "command line"
            return given
        if src_name and name in opts:
            sources[name] = src_name
            return opts[name] if opts[name] is not None else default
        sources[name] = "default"
        return default

    log_mode = status_modes.most_common(1)[0][0] if status_modes else None
    m = pick("mode", mode, None)
    if m is None:
        m = log_mode or "dual"
        sources["mode"] = "Controller_Status frames" if log_mode else "default"
    s = pick("seed", seed, 0)
    sc = pick("scenario", scenario, "paper")
    per = pick("period", period, None)
    clk = pick("clock", clock, None)
    cfg = config
    if cfg is not None:
        sources["config"] = "command line"
    elif opts.get("config"):
        recorded = str(opts["config"])
        base = Path(log_path).resolve().parent
        for cand in (Path(recorded), base / recorded, base / Path(recorded).name):
            if cand.is_file():
                cfg = str(cand)
                break
        else:
            raise ConfigError(
                f"{spath}: the run used --config {recorded}, which is not there any more; "
                "pass --config FILE"
            )
        sources["config"] = src_name or "summary.json"
    tl = _extra_float(opts.get("extra_controller"), "--torque-limit")
    if tl is not None:
        sources["torque_limit"] = "summary.json (extra_controller)"
    hw = _extra_str(opts.get("extra_controller"), "--hardware")
    if log_mode is not None and m != log_mode and sources["mode"] != "command line":
        notes.append(f"mode {m} ({sources['mode']}), but the log's status frames say {log_mode}")
    return (
        Settings(
            mode=str(m),
            seed=int(s),
            scenario=str(sc),
            period=None if per is None else float(per),
            clock=clk,
            config=cfg,
            torque_limit=tl,
            hardware=hw,
            sources=sources,
        ),
        notes,
    )


def build_controller_config(st: Settings) -> ControllerConfig:
    """The firmware's :class:`ControllerConfig` for ``st``, as ``dualcan controller``
    builds it (``[scenario]`` and ``[controller]`` of the TOML file, then the period)."""
    from hil.runconfig import load_run_config
    from hil.scenario import controller_config

    sc, ctrl_over = load_run_config(st.config, st.scenario)
    if st.period is not None:
        sc = dataclasses.replace(sc, T=st.period)
    if st.torque_limit is not None:
        ctrl_over["torque_limit"] = st.torque_limit
    elif "torque_limit" not in ctrl_over:  # the controller's default: the drives' limit
        from protocol.hardware import resolve_profile

        hw = resolve_profile(st.hardware, default_on=True)
        ctrl_over["torque_limit"] = hw.torque_limit if hw is not None else None
    return controller_config(sc, st.mode, st.seed, **ctrl_over)  # type: ignore[arg-type]


def node_limits(config: str | None) -> dict[str, Any]:
    """Node ids and plausibility limits of the firmware node (``[node]`` table)."""
    from firmware.node import NodeConfig
    from hil.nodeargs import check_table
    from hil.runconfig import load_table

    n = check_table(NodeConfig, load_table(config, "node"), "node")
    return {
        "right_node": n.right_node,
        "left_node": n.left_node,
        "max_speed": n.max_speed,
        "max_position": n.max_position,
    }


# ============================================================================== replay
@dataclass
class Step:
    k: int  #: the step's index (0 = the first cycle)
    inputs: tuple[float, float, float, float]  #: pos_r, pos_l, vel_r, vel_l
    got: tuple[int, int]  #: f32 bits the replayed core computes
    expected: list[int | None]  #: f32 bits in the log (right, left)
    t: float = 0.0  #: log timestamp of the right torque frame
    fault: str | None = None  #: the replayed core latched a fault here
    deadline: int = -1  #: realtime: the deadline index k the core ran at
    seen_upto: int = -1  #: realtime: the node had handled the log up to this event

    @property
    def identical(self) -> bool:
        return self.fault is None and tuple(self.expected) == self.got


@dataclass
class ReplayResult:
    clock: str
    steps: list[Step]
    notes: list[str] = field(default_factory=list)
    skipped_deadlines: int = 0  #: realtime: deadlines inferred as skipped
    identified: int = 0  #: realtime: steps whose input was not the first candidate
    unanswered: int = 0  #: lockstep: cycles whose torques are not in the log

    @property
    def mismatches(self) -> list[Step]:
        return [s for s in self.steps if not s.identical]

    def diffs(self) -> list[float]:
        out = []
        for s in self.steps:
            for side in (0, 1):
                e = s.expected[side]
                assert e is not None
                out.append(abs(bits_f32(e) - bits_f32(s.got[side])))
        return out


def _segment(events: list[tuple[Any, ...]], notes: list[str]) -> tuple[int, int, set[int]]:
    """(start, end, stop-torque indices) of the first run in the log."""
    start = next(
        (
            i
            for i, e in enumerate(events)
            if e[0] == AXIS_STATE and e[2] == codec.CLOSED_LOOP_CONTROL
        ),
        None,
    )
    if start is None:
        notes.append(
            "no start-up handshake (Set_Axis_State CLOSED_LOOP) in the log: replaying from "
            "the first frame; the firmware's state there is unknown, so mismatches are likely"
        )
        start = 0
    end = next(
        (
            i
            for i in range(start, len(events))
            if events[i][0] == AXIS_STATE and events[i][2] == codec.IDLE
        ),
        len(events),
    )
    stop: set[int] = set()
    if end < len(events):
        # safe_stop: Set_Input_Torque 0 to both axes, then IDLE: not a step
        for side in (0, 1):
            for i in range(end - 1, start - 1, -1):
                e = events[i]
                if e[0] == TORQUE and e[1] == side:
                    if e[2] == 0:
                        stop.add(i)
                    break
        later = sum(
            1 for e in events[end:] if e[0] == AXIS_STATE and e[2] == codec.CLOSED_LOOP_CONTROL
        )
        if later:
            notes.append("the log holds more than one run: replayed the first one only")
    return start, end, stop


def replay(inp: ReplayInput, cfg: ControllerConfig, clock: str) -> ReplayResult:
    """Feed ``inp`` to a fresh core with ``cfg``; ``clock`` 'lockstep' or 'realtime'."""
    if clock not in ("lockstep", "realtime"):
        raise ValueError(clock)
    notes: list[str] = []
    start, end, stop = _segment(inp.events, notes)
    if inp.read_error:
        notes.append(f"the log is truncated ({inp.read_error}): replayed up to there")
    elif end == len(inp.events):
        notes.append("the log ends before the firmware's safe stop (cut mid-run?)")
    ctrl = Controller(cfg)
    if clock == "lockstep":
        res = _lockstep(inp.events, start, end, stop, ctrl, notes)
    else:
        res = _realtime(inp.events, start, end, stop, ctrl, cfg.T, notes)
    if inp.invalid_estimates:
        notes.append(
            f"{inp.invalid_estimates} encoder estimate(s) are non-finite or out of range: "
            "the firmware dropped them, and so does replay"
        )
    return res


def _run_core(
    ctrl: Controller, pos: list[float], vel: list[float]
) -> tuple[tuple[int, int], str | None]:
    if ctrl.fault is not None:
        return (f32_bits(0.0), f32_bits(0.0)), ctrl.fault
    tau = ctrl.step(pos[0], pos[1], vel[0], vel[1])
    return (f32_bits(tau[0]), f32_bits(tau[1])), ctrl.fault


def _lockstep(
    events: list[tuple[Any, ...]],
    start: int,
    end: int,
    stop: set[int],
    ctrl: Controller,
    notes: list[str],
) -> ReplayResult:
    pos, vel = [0.0, 0.0], [0.0, 0.0]
    count, used = [0, 0], [0, 0]
    steps: list[Step] = []
    pending: Step | None = None
    unanswered = 0
    extra = 0
    k = 0
    for i in range(end):
        e = events[i]
        code = e[0]
        if code == ENC:
            if not e[5]:
                continue
            side = e[1]
            pos[side], vel[side] = e[2], e[3]
            count[side] += 1
            if i > start and count[0] > used[0] and count[1] > used[1]:
                if pending is not None:
                    unanswered += 1  # its torques are missing from the log
                used[0], used[1] = count[0], count[1]
                got, fault = _run_core(ctrl, pos, vel)
                pending = Step(k, (pos[0], pos[1], vel[0], vel[1]), got, [None, None], fault=fault)
                k += 1
        elif code == TORQUE and i > start and i not in stop:
            side = e[1]
            if pending is None or pending.expected[side] is not None:
                extra += 1
                continue
            pending.expected[side] = e[2]
            if side == 0:
                pending.t = e[4]
            if pending.expected[0] is not None and pending.expected[1] is not None:
                steps.append(pending)
                pending = None
    if pending is not None:
        # At the end of --seconds the emulator has already published the next pair
        # when the firmware stops: that cycle is not a step (nothing to say).
        if pending.fault is not None:
            notes.append(
                f"the replayed core faults at step {pending.k} ({pending.fault}); "
                + ("the firmware stopped there too" if end < len(events) else "the log ends")
            )
        elif end < len(events):
            pass
        else:
            notes.append(f"the log ends before step {pending.k}'s torques: not compared")
    if unanswered:
        notes.append(
            f"{unanswered} cycle(s) have no torque frames in the log (frames lost?): "
            "step numbers after them still count every cycle"
        )
    if extra:
        notes.append(f"{extra} torque frame(s) follow no new pair of estimates: ignored")
    return ReplayResult("lockstep", steps, notes, unanswered=unanswered)


Inputs = tuple[float, float, float, float]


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
    ctrl: Controller,
    last_k: int,
    ks: list[int],
    cands: list[Inputs],
    expected: list[int | None],
) -> tuple[Controller, int, int, tuple[int, int]] | None:
    """(core after the step, k, candidate index, torques) of the first (deadline,
    input) that reproduces ``expected`` bit for bit, else None."""
    want = tuple(expected)
    for kk in ks:
        for n, inputs in enumerate(cands):
            trial = copy.deepcopy(ctrl)
            if last_k >= 0 and kk > last_k + 1:
                trial.skip(kk - last_k - 1)
            got, fault = _run_core(trial, list(inputs[:2]), list(inputs[2:]))
            if fault is None and got == want:
                return trial, kk, n, got
    return None


def _realtime(
    events: list[tuple[Any, ...]],
    start: int,
    end: int,
    stop: set[int],
    ctrl: Controller,
    T: float,
    notes: list[str],
) -> ReplayResult:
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

    # cycles: (j by the node's rule, recorded bits, time, index of the right torque)
    cycles: list[tuple[int, list[int | None], float, int]] = []
    unpaired = by_rtr = rtr_cycles = 0
    lo = start + 1  # the window since the previous cycle's torques
    open_: tuple[int, list[int | None], float, int] | None = None
    for i in range(start + 1, end):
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
    times = [c[2] for c in cycles]
    if len(times) > 10:
        dt = statistics.median(b - a for a, b in itertools.pairwise(times))
        if not 0.8 * T < dt < 1.25 * T:
            notes.append(
                f"cycles are {dt * 1e3:.3g} ms apart in the log but T = {T * 1e3:g} ms: "
                "pass the run's --period"
            )

    steps: list[Step] = []
    skipped = identified = 0
    last_k = -1
    j_prev = start
    in_step = True  # every step so far reproduced: keep identifying inputs
    for (j_rule, expected, t, i), k in zip(cycles, infer_deadlines(times, T)):
        chosen = None
        j = j_rule
        if in_step:
            # The bit pattern of two float32 torques is the fingerprint of the input.
            # The node's rule first; then how far it may have been behind the log (any
            # j since the previous step's, newest first) and where a skipped deadline
            # goes: tried on copies of the core, the one that reproduces the torques.
            js = [j_rule] + [
                m
                for m in range(i - 1, j_prev - 1, -1)
                if (events[m][0] == ENC and events[m][5]) or m == j_prev
            ]
            js = [m for m in dict.fromkeys(js) if newest[m] is not None]
            seen: dict[Inputs, int] = {}
            for m in js:
                seen.setdefault(newest[m], m)  # type: ignore[arg-type]
            ks = [k, *range(last_k + 1, k), k + 1] if last_k >= 0 else [k]
            chosen = _identify(ctrl, last_k, ks, list(seen), expected)
            in_step = chosen is not None
        if chosen is None:
            if last_k >= 0 and k > last_k + 1:
                ctrl.skip(k - last_k - 1)
            got, fault = _run_core(ctrl, list(newest[j][:2]), list(newest[j][2:]))  # type: ignore[index]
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
    if identified:
        notes.append(
            f"{identified} step(s) reproduced only with the node behind the log (it had not "
            "handled the newest estimates yet) or with a skipped deadline placed elsewhere"
        )
    if skipped:
        notes.append(f"{skipped} deadline(s) inferred as skipped from the frames' timestamps")
    return ReplayResult("realtime", steps, notes, skipped_deadlines=skipped, identified=identified)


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


def detect_clock(inp: ReplayInput, T: float) -> tuple[str, str]:
    """('lockstep' | 'realtime', why) from the log's structure and timing.

    Lockstep: every cycle's torques follow exactly one new estimate of each axis,
    and the run was much faster than real time (torque pairs < T/2 apart).
    """
    notes: list[str] = []
    start, end, stop = _segment(inp.events, notes)
    new = [0, 0]
    strict = True
    times: list[float] = []
    for i in range(start, end):
        e = inp.events[i]
        if e[0] == ENC and e[5]:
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


def to_json(res: ReplayResult, limit: int = 100) -> dict[str, Any]:
    """Machine-readable summary of a :class:`ReplayResult`."""
    mm = res.mismatches
    d = res.diffs()
    first = mm[0] if mm else None

    def pair(bits: Any) -> list[float]:
        return [bits_f32(b) for b in bits]

    return {
        "clock": res.clock,
        "steps": len(res.steps),
        "bit_identical": not mm and bool(res.steps),
        "mismatching_steps": len(mm),
        "first_mismatch": None
        if first is None
        else {
            "step": first.k,
            "expected": pair(first.expected),
            "got": pair(first.got),
            "expected_bits": [f"{b:08x}" for b in first.expected if b is not None],
            "got_bits": [f"{b:08x}" for b in first.got],
            "inputs": list(first.inputs),
            "core_fault": first.fault,
        },
        "mismatch_steps": [s.k for s in mm[:limit]],
        "max_abs_diff": max(d) if d else 0.0,
        "median_abs_diff": statistics.median(d) if d else 0.0,
        "skipped_deadlines": res.skipped_deadlines,
        "identified_steps": res.identified,
        "notes": res.notes,
    }
