"""Motor-shaft units: a direct-drive robot and a geared one with the same wheel are the
same robot at the wheel; only the frames differ, by the gearbox.

The direct-drive profile here is the geared default seen at the wheel (ratio 1, η 1,
torque_lim = η·N·torque_lim, vel_limit ÷ N, vel_gain × η·N², Kt × η·N and N × the
counts per turn, so both encoders count the same per wheel turn). What may differ is
float32 rounding of the wire values (motor turns vs wheel turns, N·m at the motor vs
at the wheel): relative 6e-8 per value, carried by the closed loop over the run."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import can
import numpy as np
import pytest

from hil.launcher import RunOptions, run_hil
from hil.trial import run_trial
from protocol import codec, frametable
from protocol.hardware import HardwareProfile, load_profile

#: relative cost difference allowed between the two: float32 rounding of the wire
#: values through 400 closed-loop steps (measured: 5.4e-7 dual, 5.5e-7 TNA)
COST_REL = 1e-5


def direct_twin(g: HardwareProfile) -> HardwareProfile:
    """The direct-drive profile with ``g``'s wheel."""
    n, eta = g.gear_ratio, g.gear_efficiency
    return dataclasses.replace(
        g, name="direct-twin", gear_ratio=1.0, gear_efficiency=1.0,
        torque_lim=g.torque_lim * n * eta, torque_constant=g.torque_constant * n * eta,
        vel_limit=g.vel_limit / n, vel_gain=g.vel_gain * n * n * eta,
        encoder_cpr=g.encoder_cpr * int(n),
    )  # fmt: skip


@pytest.mark.parametrize("mode", ["dual", "tna"])
def test_direct_drive_and_geared_cost_the_same_at_the_wheel(mode: str) -> None:
    g = load_profile()
    d = direct_twin(g)
    assert d.torque_limit == pytest.approx(g.torque_limit, rel=1e-12)
    a = run_trial(mode, seed=0, seconds=20, record=True, hardware=g)  # type: ignore[arg-type]
    b = run_trial(mode, seed=0, seconds=20, record=True, hardware=d)  # type: ignore[arg-type]
    assert a.fault is None and b.fault is None
    assert a.cost == pytest.approx(b.cost, rel=COST_REL)
    assert a.cost != b.cost  # the wire really differs (else the test proves nothing)
    assert a.saturated_steps == b.saturated_steps
    assert a.series is not None and b.series is not None
    assert np.max(np.abs(a.series["pose"] - b.series["pose"])) < 1e-4


def _frames(path: Path) -> dict[int, list[tuple[float, ...]]]:
    out: dict[int, list[tuple[float, ...]]] = {}
    for m in can.LogReader(str(path)):
        if m.is_remote_frame:
            continue
        if m.arbitration_id in (frametable.ID_ENCODER_RIGHT, frametable.ID_ENCODER_LEFT):
            v = codec.decode_encoder_estimates(m.data)
        elif m.arbitration_id in (frametable.ID_TORQUE_RIGHT, frametable.ID_TORQUE_LEFT):
            t = codec.decode_input_torque(m.data)
            v = None if t is None else (t,)
        else:
            continue
        if v is not None:
            out.setdefault(m.arbitration_id, []).append(v)
    return out


def exchange(values: list[tuple[float, ...]]) -> list[tuple[float, ...]]:
    """One axis' estimates without the consecutive repeats of one reading."""
    return [v for i, v in enumerate(values) if i == 0 or v != values[i - 1]]


def test_the_geared_frames_carry_the_motor_shaft(tmp_path: Path) -> None:
    """Lockstep runs over the bus: the geared run's estimates are N × the wheel's
    (turns, turns/s at the motor) and its torques 1/(N·η) of the wheel's."""
    g = load_profile()
    d = direct_twin(g)
    prof = tmp_path / "direct.toml"
    prof.write_text("\n".join(
        f"{k} = {v!r}".replace("True", "true").replace("False", "false").replace("'", '"')
        for k, v in dataclasses.asdict(d).items()
    ))  # fmt: skip
    runs = {}
    for name, flag in (("geared", ()), ("direct", ("--hardware", str(prof)))):
        out = tmp_path / name
        code, s = run_hil(RunOptions(mode="dual", seconds=3, seed=0, out=str(out),
                                     progress=False, extra_controller=flag,
                                     extra_emulator=flag))  # fmt: skip
        assert code == 0, s["processes"]
        runs[name] = _frames(out / "can.log")
    n, eta = g.gear_ratio, g.gear_efficiency
    for arb in (frametable.ID_ENCODER_RIGHT, frametable.ID_ENCODER_LEFT):
        # the exchange: the cyclic stream's wall-clock repeats of one standing instant
        # (before closed loop and after the run) collapse into it
        geared, direct = (np.array(exchange(runs[r][arb])) for r in ("geared", "direct"))
        assert geared.shape == direct.shape and len(geared) >= 60
        assert np.abs(direct[:, 1]).max() > 0.1  # the wheels turn
        np.testing.assert_allclose(geared, n * direct, rtol=1e-4, atol=1e-4)
    for arb in (frametable.ID_TORQUE_RIGHT, frametable.ID_TORQUE_LEFT):
        geared, direct = np.array(runs["geared"][arb]), np.array(runs["direct"][arb])
        assert geared.shape == direct.shape
        assert np.abs(direct).max() > 1.0  # N·m at the wheel: torque really flows
        np.testing.assert_allclose(geared, direct / (n * eta), rtol=1e-4, atol=1e-5)
        assert np.abs(geared).max() <= g.max_available_torque()  # never beyond the drive
