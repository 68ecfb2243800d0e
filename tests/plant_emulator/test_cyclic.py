"""The emulator's cyclic messages, as an ODrive 0.5.x sends them: Heartbeat every
``heartbeat_rate_ms`` and Get_Encoder_Estimates every ``encoder_rate_ms``, in every
axis state, from the moment the node starts; 0 = off; bounded rates.

Lockstep runs on a scripted bus and a fake clock (deterministic, so exact counts);
realtime on python-can's virtual bus and the real clock (counts bounded by the
absolute grid, which never sends two frames for one grid point).
"""

from __future__ import annotations

import itertools
import struct
import threading
import time
import uuid
from collections import deque
from pathlib import Path

import can
import pytest

from hil.cli import main
from hil.scenario import get_scenario, plant_config
from plant_emulator.config import EmulatorNodeConfig
from plant_emulator.cyclic import RATE_MS_MAX, Periodic
from plant_emulator.node import EmulatorNode
from plant_emulator.physics.plant import Plant
from protocol import frametable
from protocol.configtools import ConfigError

HB, ENC = 0x01, 0x09
IDLE, CLOSED_LOOP = 1, 8


def _frame(node: int, cmd: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=node << 5 | cmd, data=data, is_extended_id=False)


# ------------------------------------------------------------------- the schedule


def test_periodic_is_an_absolute_grid_that_skips_rather_than_bursts() -> None:
    p = Periodic(10.0)
    sent = [t for t in (0.0, 0.004, 0.010, 0.0199, 0.020, 0.031) if p.due(t)]
    assert sent == [0.0, 0.010, 0.020, 0.031]
    assert p.next == pytest.approx(0.040)  # 0.031 was late: the grid stays on 10 ms
    assert p.due(0.095) and p.next == pytest.approx(0.100)  # a stall: one frame, not six
    assert not p.due(0.099) and p.sent == 5
    off = Periodic(0.0)
    assert not any(off.due(t) for t in (0.0, 1.0, 10.0)) and off.wait(0.0, 0.05) == 0.05


def test_periodic_on_the_step_instants_of_lockstep() -> None:
    """ODrive's schedule serviced at k·T only: 100 ms at T = 30 ms falls at 0, 120, 210,
    300 ms: on average every 100 ms, never faster."""
    p = Periodic(100.0)
    due = [k for k in range(11) if p.due(k * 0.03)]
    assert due == [0, 4, 7, 10]


# -------------------------------------------------------------- lockstep, scripted


class ScriptedBus:
    """The bus of a lockstep emulator under a fake clock, with a scripted firmware:
    it asks for closed loop at ``arm_at`` and answers each step's estimate pair with a
    torque pair 1 ms later; at ``idle_at`` steps it sets both axes IDLE."""

    def __init__(self, clock: list[float], arm_at: float, idle_at: int) -> None:
        self.clock, self.arm_at, self.idle_at = clock, arm_at, idle_at
        self.node: EmulatorNode | None = None
        self.queue: deque[can.Message] = deque()
        self.sent: list[tuple[float, int, int, bytes, tuple[int, int]]] = []
        self.armed_asked = False
        self.idled_at: float | None = None
        self.step_s = 0.001  # the firmware's time per step (fake seconds)

    def send(self, msg: can.Message) -> None:
        node = self.node
        assert node is not None
        states = (node.axes[0].state, node.axes[1].state)
        row = (self.clock[0], node.sim_step, msg.arbitration_id, bytes(msg.data), states)
        self.sent.append(row)
        if msg.arbitration_id == (1 << 5 | ENC) and node.stepping:
            if node.sim_step >= self.idle_at and self.idled_at is None:
                self.idled_at = self.clock[0]
                for n in (0, 1):
                    self.queue.append(_frame(n, 0x07, struct.pack("<I", IDLE)))
                return
            for n in (0, 1):
                self.queue.append(_frame(n, 0x0E, struct.pack("<f", 0.5)))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if not self.armed_asked and self.clock[0] >= self.arm_at:
            self.armed_asked = True
            for n in (0, 1):
                self.queue.append(_frame(n, 0x0B, struct.pack("<II", 1, 1)))
                self.queue.append(_frame(n, 0x07, struct.pack("<I", CLOSED_LOOP)))
        if self.queue:
            msg = self.queue.popleft()
            self.clock[0] += self.step_s if msg.arbitration_id & 0x1F == 0x0E else 0.001
            return msg
        self.clock[0] += max(timeout or 0.0, 1e-6)
        return None


def _lockstep(
    seconds_idle_after: float = 0.3, step_s: float = 0.0005, **cfg: object
) -> ScriptedBus:
    clock = [0.0]
    bus = ScriptedBus(clock, arm_at=0.35, idle_at=20)
    bus.step_s = step_s
    node = EmulatorNode(
        bus,  # type: ignore[arg-type]
        Plant(plant_config(get_scenario("paper"), 3)),
        EmulatorNodeConfig(idle_exit=30.0, **cfg),  # type: ignore[arg-type]
        log=lambda s: None,
        clock=lambda: clock[0],
    )
    bus.node = node

    orig = bus.recv

    def recv(timeout: float | None = None) -> can.Message | None:
        # IDLE again for a while after the run, then stop
        if bus.idled_at is not None and clock[0] >= bus.idled_at + seconds_idle_after:
            node.stop("test done")
        return orig(timeout)

    bus.recv = recv  # type: ignore[method-assign]
    node.run()
    return bus


def _ids(bus: ScriptedBus, cmd: int, node: int, phase: str) -> list[tuple[float, int]]:
    """(fake time, sim step) of the frames ``cmd`` of axis ``node`` in one phase."""
    arm = next(t for t, *_, st in bus.sent if st == (CLOSED_LOOP, CLOSED_LOOP))
    idled = bus.idled_at
    assert idled is not None
    out = []
    for t, step, arb, _data, _st in bus.sent:
        if arb != (node << 5 | cmd):
            continue
        where = "idle-before" if t < arm else ("closed-loop" if t <= idled else "idle-after")
        if where == phase:
            out.append((t, step))
    return out


def test_lockstep_cyclic_frames_per_axis_state() -> None:
    bus = _lockstep()
    for node in (0, 1):
        # IDLE before closed loop (0 .. 0.35 s): heartbeats every 100 ms of wall clock
        # from the first instant; no estimate (simulated time stands still)
        hb = [t for t, _s in _ids(bus, HB, node, "idle-before")]
        assert hb[0] == 0.0 and len(hb) >= 4  # until the fake clock takes the arming
        assert all(abs(b - a - 0.100) < 2e-3 for a, b in itertools.pairwise(hb))
        assert _ids(bus, ENC, node, "idle-before") == []
        # closed loop: one estimate per step (the step's sample: steps 0..20), heartbeats
        # on the simulated clock, every 100 ms = every second step of T = 50 ms
        enc = _ids(bus, ENC, node, "closed-loop")
        assert [s for _, s in enc] == list(range(21))
        hb_steps = [s for _, s in _ids(bus, HB, node, "closed-loop")]
        assert hb_steps == list(range(0, 21, 2))
        # IDLE after the run (0.3 s of wall clock): heartbeats go on, estimates do not
        assert _ids(bus, ENC, node, "idle-after") == []
        assert 2 <= len(_ids(bus, HB, node, "idle-after")) <= 4


def test_a_lockstep_slower_than_real_time_keeps_heartbeats_a_period_apart() -> None:
    """Steps of 60 ms of wall time at T = 50 ms: the simulated heartbeats (every second
    step) are 120 ms of wall time apart, more than the firmware's heartbeat clock
    expects; wall-clock ones fill in, so no gap exceeds a period plus one step."""
    bus = _lockstep(step_s=0.060)
    hb = [t for t, _s, arb, _d, st in bus.sent if arb == HB and st == (8, 8)]
    assert len(hb) > 11  # more than the 11 simulated ones of steps 0, 2, ..., 20
    assert max(b - a for a, b in itertools.pairwise(hb)) <= 0.100 + 0.061


def test_lockstep_cyclic_frames_are_deterministic() -> None:
    a, b = _lockstep(), _lockstep()
    assert [s[1:] for s in a.sent] == [s[1:] for s in b.sent]


def test_lockstep_streams_estimates_on_the_simulated_clock_alone() -> None:
    """In lockstep the encoder stream is the exchange, whatever encoder_rate_ms: a
    wall-clock stream while IDLE could reach the firmware after the heartbeats that
    confirm closed loop (a bus that delays some frames) and shift the exchange."""
    a = _lockstep()
    b = _lockstep(encoder_rate_ms=0)
    enc = {frametable.ID_ENCODER_RIGHT, frametable.ID_ENCODER_LEFT}

    def estimates(bus: ScriptedBus) -> list[tuple[int, bytes]]:
        return [(arb, d) for _t, _s, arb, d, _st in bus.sent if arb in enc]

    assert estimates(a) == estimates(b) and len(estimates(a)) == 2 * 21
    assert all(st == (8, 8) for _t, _s, arb, _d, st in a.sent if arb in enc)


def test_rate_zero_is_off() -> None:
    bus = _lockstep(heartbeat_rate_ms=0, encoder_rate_ms=0)
    hb = [s for s in bus.sent if s[2] in (HB, 1 << 5 | HB)]
    enc_idle = [s for s in bus.sent if s[2] in (ENC, 1 << 5 | ENC) and s[4] != (8, 8)]
    enc_steps = [s for s in bus.sent if s[2] in (ENC, 1 << 5 | ENC) and s[4] == (8, 8)]
    assert hb == [] and enc_idle == []
    assert len(enc_steps) == 2 * 21  # the lockstep exchange itself stays


# ------------------------------------------------------------------- realtime


def test_realtime_cyclic_frames_from_the_start_in_every_state() -> None:
    """On the wall clock: IDLE for 0.6 s, closed loop for 0.6 s. The schedule is an
    absolute grid that sends at most one frame per grid point, so a window of D
    seconds holds at most D/rate + 1 frames; a late wake-up (this machine is shared,
    and the emulator shares this process) can only lose frames, so the lower bound
    allows half lost. (Spacing itself is a figure, not a test: at load 14 on 2 cores
    the median gap was seen at 16 ms.) Every frame sent is counted by the node."""
    ch = f"cyc-{uuid.uuid4()}"
    rx = can.Bus(interface="virtual", channel=ch)
    tx = can.Bus(interface="virtual", channel=ch)
    node = EmulatorNode(
        can.Bus(interface="virtual", channel=ch),
        Plant(plant_config(get_scenario("paper"), 0)),
        EmulatorNodeConfig(clock="realtime", idle_exit=5.0, encoder_rate_ms=10),
        log=lambda s: None,
    )
    t = threading.Thread(target=node.run, daemon=True)
    got: list[tuple[float, int, int]] = []  # send stamp (wall), id, state
    try:
        t.start()
        t_start = time.monotonic()

        def collect(until: float, state: int) -> None:
            feed = 0.0
            while time.monotonic() < until:
                if state == CLOSED_LOOP and time.monotonic() >= feed:  # the watchdog's
                    feed = time.monotonic() + 0.02
                    for n in (0, 1):
                        tx.send(_frame(n, 0x0E, struct.pack("<f", 0.0)))
                m = rx.recv(0.01)
                while m is not None:
                    got.append((m.timestamp, m.arbitration_id, state))
                    m = rx.recv(0)

        w_start = time.time()
        collect(t_start + 0.6, IDLE)
        for n in (0, 1):
            tx.send(_frame(n, 0x0B, struct.pack("<II", 1, 1)))
            tx.send(_frame(n, 0x07, struct.pack("<I", CLOSED_LOOP)))
        t_cl = time.monotonic()
        w_cl = time.time()
        collect(t_cl + 0.6, CLOSED_LOOP)
    finally:
        node.stop()
        t.join(5)
        for b in (rx, tx):
            b.shutdown()
    assert node.axes[0].state == CLOSED_LOOP  # the second phase was in closed loop
    for n in (0, 1):
        for state, t0 in ((IDLE, w_start), (CLOSED_LOOP, w_cl + 0.05)):
            enc = [r for r, arb, s in got if arb == (n << 5 | ENC) and s == state and r >= t0]
            span = enc[-1] - enc[0]
            assert 0.5 * span / 0.010 <= len(enc) - 1 <= span / 0.010 + 1, (state, len(enc))
            assert enc[0] - t0 < 0.05  # from the start of the phase
        hb = [r for r, arb, s in got if arb == (n << 5 | HB)]
        assert hb[0] - w_start < 0.05  # from the start
        assert 6 <= len(hb) <= 14  # 1.2 s at 100 ms, plus the one at arming
    n_enc = sum(1 for _, arb, _ in got if arb == ENC)
    assert node.cyclic_estimates == node.enc_wall.sent >= n_enc  # the last may be in flight
    assert node.cyclic_estimates - n_enc <= 8  # sent while the test stopped it (<= 50 ms)


# ------------------------------------------------------------------- the bounds


@pytest.mark.parametrize("key", ["heartbeat_rate_ms", "encoder_rate_ms"])
@pytest.mark.parametrize("value", [1e300, -1, float("nan"), float("inf"), RATE_MS_MAX + 1])
def test_rates_are_bounded(key: str, value: float) -> None:
    with pytest.raises(ConfigError, match=key):
        EmulatorNodeConfig(**{key: value})  # type: ignore[arg-type]


def _one_line(err: str, *needles: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], err


@pytest.mark.parametrize(
    ("text", "needles"),
    [
        ("heartbeat_rate_ms = 1e300", ("emulator.heartbeat_rate_ms", "up to 1000")),
        ("encoder_rate_ms = 1e300", ("emulator.encoder_rate_ms", "up to 1000")),
        ("encoder_rate_ms = -10", ("emulator.encoder_rate_ms", "0 (off)")),
        ("encoder_rate_ms = nan", ("emulator.encoder_rate_ms",)),
        ('heartbeat_rate_ms = "100ms"', ("emulator.heartbeat_rate_ms",)),
        ("heartbeat_period = 1e300", ("emulator.heartbeat_period", "renamed heartbeat_rate_ms")),
        ("encoder_period = 0.01", ("emulator.encoder_period", "renamed encoder_rate_ms")),
    ],
)
@pytest.mark.parametrize("command", [["emulator"], ["run", "--no-progress"]])
def test_rate_keys_in_the_file_exit_2_with_one_line(
    text: str, needles: tuple[str, ...], command: list[str], tmp_path: Path, capsys, monkeypatch
) -> None:
    monkeypatch.chdir(tmp_path)
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"[emulator]\n{text}\n")
    assert main([*command, "--config", str(cfg)]) == 2
    _one_line(capsys.readouterr().err, *needles)
    assert not (tmp_path / "runs").exists()


def test_encoder_period_flag_is_the_rate_and_bounded(capsys) -> None:
    assert main(["emulator", "--encoder-period", "1e300"]) == 2
    _one_line(capsys.readouterr().err, "encoder_rate_ms", "up to 1000")


def test_emulator_help_states_the_encoder_default(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["emulator", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "default: 10ms" in out and "(default: T)" not in out


def test_the_summary_counts_the_cyclic_frames() -> None:
    bus = _lockstep()
    node = bus.node
    assert node is not None
    cyc = node.summary()["cyclic"]
    assert isinstance(cyc, dict)
    assert cyc["encoder_rate_ms"] == 10 and cyc["heartbeat_rate_ms"] == 100
    n_hb = sum(1 for s in bus.sent if s[2] == HB)  # axis 0's heartbeats
    assert cyc["heartbeats_on_schedule"] == n_hb
    assert frametable.AXIS_RIGHT == 0


# ------------------------------------------------------- the broadcast on its instant
class _Listener:
    """What ``Stepping._listen_until`` uses of the node, on a fake clock that advances
    50 µs a read: the receive timeouts it asks for, the frames it handles."""

    def __init__(self, spin: float, next_broadcast: float | None) -> None:
        self.cfg = EmulatorNodeConfig(clock="realtime", broadcast_spin=spin)
        self.enc_wall = Periodic(1.0)
        self.enc_wall.next = next_broadcast
        self.t = 0.0
        self.timeouts: list[float] = []
        self.handled: list[float] = []
        self.queued = [0.0105]  # a torque frame arrives 10.5 ms in

    def now(self) -> float:
        self.t += 50e-6
        return self.t

    def _recv(self, timeout: float) -> object | None:
        self.timeouts.append(timeout)
        if self.queued and self.queued[0] <= self.t + max(timeout, 0.0):
            self.t = max(self.t, self.queued.pop(0))
            return object()
        self.t += max(timeout, 0.0)
        return None

    def handle(self, msg: object) -> None:
        self.handled.append(self.t)


def _listen(spin: float, wake: float, nxt: float | None) -> _Listener:
    from plant_emulator.stepping import Stepping

    node = _Listener(spin, nxt)
    Stepping._listen_until(node, wake)  # type: ignore[arg-type]
    return node


def test_the_wait_before_a_broadcast_is_busy_for_its_last_spin() -> None:
    node = _listen(1e-3, wake=0.012, nxt=0.012)
    assert node.timeouts[0] == pytest.approx(0.011 - 50e-6, abs=1e-9)  # slept to the spin
    assert node.handled == [pytest.approx(0.0105)]  # a frame in the sleep: handled, back
    node.queued = [0.0115]  # a frame in the spin
    from plant_emulator.stepping import Stepping

    node.timeouts.clear()
    Stepping._listen_until(node, 0.012)  # type: ignore[arg-type]
    assert len(node.timeouts) > 5 and all(t == 0.0 for t in node.timeouts[1:])  # polled
    assert node.handled[-1] == pytest.approx(0.0115, abs=60e-6)  # within one poll of it
    assert 0.012 <= node.t < 0.012 + 100e-6  # out at the broadcast's instant


def test_no_spin_before_a_physics_tick_or_when_off() -> None:
    tick = _listen(1e-3, wake=0.005, nxt=0.012)  # the next wake is a tick, far from it
    off = _listen(0.0, wake=0.012, nxt=0.012)  # broadcast_spin = 0: sleep to it
    assert tick.timeouts == [pytest.approx(0.005 - 50e-6, abs=1e-9)]
    # off: slept to the frame at 10.5 ms, took what was queued, and went back
    assert off.timeouts[0] == pytest.approx(0.012 - 50e-6, abs=1e-9)
    assert len(off.timeouts) == 2 and off.t < 0.011


def test_broadcast_spin_is_bounded() -> None:
    for bad in (-1e-6, 0.006, float("nan"), True):
        with pytest.raises(ConfigError, match="broadcast_spin"):
            EmulatorNodeConfig(broadcast_spin=bad)
    assert EmulatorNodeConfig().broadcast_spin == 200e-6
