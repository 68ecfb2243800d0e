"""The hardware profile in motor-shaft units: every field bounded (positive, finite,
under its documented ceiling), the packaged profiles, and the one wire conversion."""

from __future__ import annotations

import math
import uuid
from pathlib import Path

import pytest

from hil.cli import main
from protocol.configtools import ConfigError
from protocol.hardware import (
    PROFILE_CEILINGS,
    HardwareProfile,
    WireUnits,
    f32,
    load_profile,
    resolve_profile,
)

COUNTS = {"pole_pairs", "encoder_cpr"}


def _bad_values(key: str) -> list[object]:
    lim = PROFILE_CEILINGS[key]
    if key in COUNTS:
        return [0, -1, int(lim) + 1, 1.5, True, "8"]
    return [0.0, -1.0, math.nan, math.inf, -math.inf, lim * 1.01 + 1e-9, "1", True]


@pytest.mark.parametrize("key", sorted(PROFILE_CEILINGS))
def test_every_field_rejects_zero_negative_nonfinite_and_above_its_ceiling(key: str) -> None:
    for bad in _bad_values(key):
        with pytest.raises(ConfigError, match=key):
            HardwareProfile(**{key: bad})  # type: ignore[arg-type]
    # and the ceiling itself is allowed where the field's other rules allow it
    if key not in ("vbus_min",):
        ok = PROFILE_CEILINGS[key]
        HardwareProfile(**{key: int(ok) if key in COUNTS else ok})  # type: ignore[arg-type]


def test_the_voltage_range_must_be_a_range() -> None:
    with pytest.raises(ConfigError, match="vbus_min"):
        HardwareProfile(vbus_min=26.0, vbus_max=21.0)
    with pytest.raises(ConfigError, match="vel_limit_tolerance"):
        HardwareProfile(vel_limit_tolerance=0.9)


@pytest.mark.parametrize(
    ("line", "key"),
    [("gear_ratio = 0", "gear_ratio"), ("gear_efficiency = 1.2", "gear_efficiency"),
     ("torque_lim = nan", "torque_lim"), ("encoder_cpr = 0", "encoder_cpr"),
     ("vbus_max = 100.0", "vbus_max"), ("torque_constant = inf", "torque_constant"),
     ("torque_limit = 12.0", "torque_limit")],  # the old wheel-unit key is unknown now
)  # fmt: skip
def test_a_bad_profile_file_is_exit_2_with_one_line(
    tmp_path: Path, line: str, key: str, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "hw.toml"
    f.write_text(line + "\n")
    code = main(["controller", "--hardware", str(f), "--seconds", "1", "--interface",
                 "virtual", "--channel", f"t-{uuid.uuid4()}"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) in (1, 2) and err[-1].startswith("dualcan controller: error: "), err
    assert key in err[-1]


def test_the_packaged_profiles_geared_default_and_direct_hub() -> None:
    g = load_profile()
    assert (g.gear_ratio, g.gear_efficiency) == (10.0, 0.9)
    assert g.torque_limit == pytest.approx(12.0, abs=1e-3)  # at the wheel, as before
    assert g.max_available_torque() == g.torque_lim  # torque_lim binds, not current_lim
    assert g.overspeed == pytest.approx(4.8)  # turns/s at the wheel
    assert g.overspeed_at() == pytest.approx(48.0)  # at the motor
    h = resolve_profile("hub", default_on=True)
    assert h is not None and h.gear_ratio == 1.0 and h.torque_limit == pytest.approx(12.0)
    assert h.encoder_cpr == g.encoder_cpr * 10  # the same counts per wheel turn
    assert resolve_profile("default", default_on=False) == g
    assert resolve_profile("none", default_on=True) is None


def test_wire_units_convert_in_one_place() -> None:
    g = load_profile()
    u = WireUnits(g)
    assert u.wheel(10.0) == 1.0  # motor turns -> wheel turns
    assert u.motor_torque(9.0) == f32(1.0)  # wheel N·m -> motor N·m: ÷ (N·η)
    # never above the drive's limit, however the rounding falls
    lim = g.max_available_torque()
    assert u.motor_torque(g.torque_limit) <= lim and u.motor_torque(1e9) <= lim
    assert u.motor_torque(-1e9) >= -lim
    assert math.isnan(u.motor_torque(math.nan))  # NaN passes (the core latches it)
    ident = WireUnits(None)
    assert ident.wheel(1.25) == 1.25 and ident.motor_torque(3.5) == 3.5


def _drive_with_builtins(hw: HardwareProfile, torque: float, vel: float, vl: float,
                         cl: float) -> tuple[float, float]:  # fmt: skip
    """ODrive's Controller::update as min/max builtins (the form drive_torque writes out)."""
    lim = min(max(cl * hw.torque_constant, 0.0), hw.torque_lim)
    t = min(max(torque, -lim), lim)
    if hw.enable_torque_mode_vel_limit:
        t = min(max(t, (-vl - vel) * hw.vel_gain), (vl - vel) * hw.vel_gain)
    return min(max(t, -lim), lim), lim


def test_drive_torque_is_the_min_max_clamps_bit_for_bit() -> None:
    """The comparisons drive_torque writes out choose what min/max choose, the same
    float's bits, NaN, signed zeros and infinities included; applied_torque is it."""
    import itertools
    import struct

    bits = lambda x: struct.pack("<d", x)  # noqa: E731 - NaN == NaN and -0.0 != 0.0
    special = [0.0, -0.0, 1e-300, -0.4, 0.5, 1.3334, -1.3334, 2.0, -7.5, 39.99, 40.0, 55.0,
               math.inf, -math.inf, math.nan]  # fmt: skip
    for hw in (load_profile(), HardwareProfile(enable_torque_mode_vel_limit=False)):
        for torque, vel, vl, cl in itertools.product(special, special[:12], (40.0, 4.0, 0.0),
                                                      (50.0, 10.0, 0.0)):  # fmt: skip
            got = hw.drive_torque(torque, vel, vl, cl)
            want = _drive_with_builtins(hw, torque, vel, vl, cl)
            assert list(map(bits, got)) == list(map(bits, want)), (torque, vel, vl, cl)
            assert bits(hw.max_available_torque(cl)) == bits(want[1])
            assert bits(hw.applied_torque(torque, vel, vl, cl)) == bits(want[0])
