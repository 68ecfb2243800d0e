"""The stall torture's verdict on the torque limit compares like with like: the largest
torque frame (wire units: N·m at the motor behind the default 10:1 gearbox) against
the limit in the same units, which the firmware reports, not the wheel's limit."""

from __future__ import annotations

from hil.faults.torture import Cell, summarise, table

WHEEL_LIMIT = 12.0006  # the default profile's limit at the wheel [N·m]
WIRE_LIMIT = 1.33340  # the same at the motor: 12.0006 / (10 · 0.9)


def _run(max_torque: float, wire_limit: float | None = WIRE_LIMIT) -> dict[str, object]:
    return {"seed": 0, "ok": True, "reason": None, "max_torque": max_torque,
            "wire_torque_limit": wire_limit, "cost": 60.0, "skipped": 0, "coasted": 0,
            "stalls_done": 0, "recovery_s": []}  # fmt: skip


def test_a_frame_over_the_motor_limit_fails_though_under_the_wheels() -> None:
    cell = Cell(0.05, None)
    ok = summarise(cell, [_run(1.3334)], {}, {0: 60.0}, WHEEL_LIMIT)
    over = summarise(cell, [_run(1.5)], {}, {0: 60.0}, WHEEL_LIMIT)  # < 12.0006, > 1.3334
    assert ok["within_limit"] and not over["within_limit"]
    assert over["wire_torque_limit"] == WIRE_LIMIT
    assert "1.5 / 1.333" in table([over])


def test_without_a_profile_the_wire_carries_wheel_torques() -> None:
    row = summarise(Cell(0.05, None), [_run(11.9, None)], {}, {0: 60.0}, WHEEL_LIMIT)
    assert row["wire_torque_limit"] == WHEEL_LIMIT and row["within_limit"]
