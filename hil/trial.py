"""One trial in one process: the controller core closed around the plant physics.

The loop is exactly what the two nodes do over CAN in lockstep: at each k the
plant reports its encoders, the core computes τ_k, the plant integrates T with
τ_k held. With a hardware profile (``hardware``) the wire is the motor shaft's, as
on an ODrive: the encoders are read through the gearbox
(:class:`plant_emulator.gearbox.Gearbox`), the firmware's edge converts them to the
wheel and the wheel torques to the motors' (:class:`protocol.hardware.WireUnits`),
the firmware saturates at the profile's torque limit, and the plant is driven,
internal step by internal step, through the drives' limits and the gearbox exactly
as the emulated axes apply them (:meth:`protocol.hardware.HardwareProfile.applied_torque`);
a drive's overspeed trip ends the trial with a fault. Without one (the default, the paper's setting)
nothing is limited. The cost is the paper's: the accumulated Euclidean norm of the pose
error p_r,k − p_k over the run, from the *true* pose, heading error wrapped.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from firmware.core.config import Mode
from firmware.core.kinematic import wrap_angle
from firmware.core.reference import Reference
from hil.scenario import Scenario, controller_config, get_scenario, plant_config, with_fields
from plant_emulator.gearbox import Gearbox
from plant_emulator.physics.plant import Plant
from protocol.configtools import check_record_rows
from protocol.hardware import HardwareProfile, WireUnits

F64 = npt.NDArray[np.float64]
TWO_PI = 2.0 * math.pi

#: A trial whose pose-error norm exceeds this [m] (or turns non-finite) has diverged;
#: it is stopped there and its cost is accumulated with this norm for the remaining
#: steps (reported, never silently: ``diverged`` and ``diverged_at``).
DIVERGENCE_NORM = 50.0


def pose_error_norm(ref: F64, pose: tuple[float, float, float]) -> float:
    """‖p_r − p‖ with the heading error wrapped to (−π, π]."""
    dx, dy = ref[0] - pose[0], ref[1] - pose[1]
    dphi = wrap_angle(ref[2] - pose[2])
    return math.sqrt(dx * dx + dy * dy + dphi * dphi)


@dataclass
class TrialResult:
    """Outcome of one trial. Series have one row per step k (shape (steps, …))."""

    mode: str
    seed: int
    scenario: str
    steps: int
    T: float
    cost: float
    final_error: float
    max_torque: float
    diverged: bool
    diverged_at: int | None
    fault: str | None
    wall_time: float
    series: dict[str, F64] | None = None
    torque_limit: float | None = None  #: the firmware's saturation [N·m] (None: none)
    saturated_steps: tuple[int, int] = (0, 0)  #: per wheel (right, left)
    max_abs_law_torque: float = 0.0  #: largest |τ| the law asked for [N·m]
    drive_limits: str | None = None  #: the hardware profile's name (None: no limits)

    def summary(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "series"}
        d["seconds"] = self.steps * self.T
        return d


def run_trial(
    mode: Mode,
    seed: int = 0,
    seconds: float | None = None,
    scenario: str | Scenario = "paper",
    record: bool = False,
    controller_overrides: dict[str, Any] | None = None,
    hardware: HardwareProfile | None = None,
) -> TrialResult:
    """Run one trial and return its cost (and, with ``record``, its time series).

    Series: t [s], ref (x_r, y_r, φ_r) [m, m, rad], pose (true x, y, φ), odom
    (odometry x, y, φ), tau (τ_r, τ_l) [N·m], err (pose error norm), nu (ν_r, ν_l)
    [rad/s], g_hat (ĝ1, ĝ2 of (10) used at step k; ŵ0's for TNA, which does not learn).
    """
    if isinstance(scenario, str):
        sc = get_scenario(scenario, seconds)
    else:
        sc = scenario if seconds is None else with_fields(scenario, seconds=seconds)
    over = dict(controller_overrides or {})
    if hardware is not None:  # the scenario's own limit, if any, checked against the drives'
        over["torque_limit"] = _limit_under(hardware, over.get("torque_limit", sc.torque_limit))
    ccfg = controller_config(sc, mode, seed, **over)
    from firmware.core.controller import Controller  # filterpy/scipy: only when a trial runs

    ctrl = Controller(ccfg)
    plant = Plant(plant_config(sc, seed))
    series = _Series(sc.steps, 2 * ccfg.rbf.L_f) if record else None
    t0 = time.perf_counter()
    run = _close_the_loop(sc, ctrl, plant, hardware, series)
    wall = time.perf_counter() - t0
    return TrialResult(
        mode=mode,
        seed=seed,
        scenario=sc.name,
        steps=sc.steps,
        T=sc.T,
        cost=run.cost,
        final_error=run.err,
        max_torque=run.max_tau,
        diverged=run.diverged_at is not None,
        diverged_at=run.diverged_at,
        fault=ctrl.fault or run.drive_fault,
        wall_time=wall,
        series=series.arrays(run.diverged_at) if series is not None else None,
        torque_limit=ccfg.torque_limit,
        saturated_steps=(ctrl.saturated[0], ctrl.saturated[1]),
        max_abs_law_torque=ctrl.max_abs_law,
        drive_limits=hardware.name if hardware is not None else None,
    )


@dataclass
class _Run:
    """What the closed loop of one trial accumulated."""

    cost: float = 0.0
    max_tau: float = 0.0
    err: float = 0.0
    diverged_at: int | None = None
    drive_fault: str | None = None


class _Series:
    """The recorded time series of a trial, one row per step k."""

    def __init__(self, n: int, L2: int) -> None:
        check_record_rows(n, "seconds/T")  # bounded before it is allocated
        self.L2 = L2  # ĝ1, ĝ2 are ŵ's last two components
        self.S = {
            "t": np.zeros(n),
            "ref": np.zeros((n, 3)),
            "pose": np.zeros((n, 3)),
            "odom": np.zeros((n, 3)),
            "tau": np.zeros((n, 2)),
            "err": np.zeros(n),
            "nu": np.zeros((n, 2)),
            "g_hat": np.zeros((n, 2)),
        }

    def put(
        self, k: int, t: float, rk: F64, pose: Any, ctrl: Any, tau: Any, err: float, nu: Any
    ) -> None:
        S = self.S
        S["t"][k] = t
        S["ref"][k] = rk[:3]
        S["pose"][k] = pose
        S["odom"][k] = ctrl.pose
        S["tau"][k] = tau
        S["err"][k] = err
        S["nu"][k] = nu
        S["g_hat"][k] = ctrl.estimator.w[self.L2 : self.L2 + 2]

    def arrays(self, diverged_at: int | None) -> dict[str, F64]:
        """The series, cut where a diverged trial stopped."""
        if diverged_at is not None:
            return {key: v[:diverged_at] for key, v in self.S.items()}
        return self.S


def _close_the_loop(
    sc: Scenario, ctrl: Any, plant: Plant, hardware: HardwareProfile | None, series: _Series | None
) -> _Run:
    """At each k: the plant reports its encoders, the core computes τ_k, the plant
    integrates T with τ_k held; the pose error accumulates into the cost."""
    ref = Reference(sc.reference)
    n = sc.steps
    rk = np.zeros(5)
    run = _Run()
    gear, units = Gearbox(hardware), WireUnits(hardware)
    w, m = units.wheel, units.motor_torque
    for k in range(n):
        ref.sample(k * sc.T, rk)
        pose = plant.true_pose
        err = pose_error_norm(rk, pose)
        if not math.isfinite(err) or err > DIVERGENCE_NORM:
            run.diverged_at = k
            run.cost += DIVERGENCE_NORM * (n - k)
            run.err = DIVERGENCE_NORM
            return run
        run.cost += err
        run.err = err
        pr, pl, vr, vl = gear.encoders(plant)  # the wire: motor shaft units
        tau = ctrl.step(w(pr), w(pl), w(vr), w(vl))
        run.max_tau = max(run.max_tau, abs(tau[0]), abs(tau[1]))
        if series is not None:
            series.put(k, k * sc.T, rk, pose, ctrl, tau, err, plant.nu)
        if hardware is None:
            plant.advance(tau[0], tau[1])
        else:
            run.drive_fault = advance_through_drives(plant, hardware, (m(tau[0]), m(tau[1])))
            if run.drive_fault is not None:
                run.diverged_at = k + 1
                run.cost += DIVERGENCE_NORM * (n - k - 1)
                return run
    return run


def _limit_under(hw: HardwareProfile, asked: Any) -> float:
    """The firmware's saturation under profile ``hw`` (asked, if not above the drives')."""
    from hil.nodeargs import firmware_torque_limit

    limit = firmware_torque_limit(hw, asked)
    assert limit is not None
    return limit


def advance_through_drives(
    plant: Plant, hw: HardwareProfile, tau: tuple[float, float]
) -> str | None:
    """One interval T with motor setpoints ``tau`` [N·m at the motor, as on the wire]
    held, internal step by internal step, through the drives' limits at the motors'
    rates and the gearbox, as the emulated axes apply them (the same arithmetic, the
    same order, so lockstep runs match bit for bit). Returns the overspeed trip, if
    any: the drive disarms there, and a trial stops."""
    trip = hw.overspeed_at()
    gear = Gearbox(hw)
    rate, wheel = gear.motor_rate, gear.wheel_torque
    for _ in range(round(plant.cfg.T / plant.cfg.h)):
        nr, nl = plant.nu
        plant.advance(
            wheel(hw.applied_torque(tau[0], rate(nr))),
            wheel(hw.applied_torque(tau[1], rate(nl))),
            1,
        )
        if trip is not None:
            for side, nu in enumerate(plant.nu):
                if not abs(rate(nu)) <= trip:
                    return f"drive {side}: overspeed ({abs(rate(nu)):.2f} turns/s at the motor)"
    return None
