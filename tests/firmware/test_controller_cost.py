"""The standalone controller says what it cost, and whose estimate that is."""

from __future__ import annotations

import re
import threading
import uuid
from pathlib import Path

import numpy as np
from support import vbus

from firmware.core.controller import Controller
from firmware.core.reference import Reference
from firmware.faults import Fault
from firmware.node import FirmwareNode
from firmware.nodeconfig import NodeConfig
from hil.scenario import controller_config, get_scenario, plant_config
from hil.trial import pose_error_norm, run_trial
from plant_emulator.config import EmulatorNodeConfig
from plant_emulator.node import EmulatorNode
from plant_emulator.physics.plant import Plant

ROOT = Path(__file__).resolve().parents[2]


def test_cost_estimate_is_the_papers_cost_on_the_odometry_pose() -> None:
    sc = get_scenario("paper", seconds=1.0)
    cfg = controller_config(sc, "dual", 0)
    ctrl = Controller(cfg)
    ref, rk = Reference(cfg.reference), np.zeros(5)
    expected = 0.0
    for k in range(20):  # wheels that never turn: the odometry stays at the start pose
        ctrl.step(0.0, 0.0, 0.0, 0.0)
        ref.sample(k * cfg.T, rk)
        expected += pose_error_norm(rk, cfg.initial_pose)
    assert abs(ctrl.cost_estimate - expected) < 1e-9 * expected


def test_the_controller_prints_its_cost_when_it_ends() -> None:
    ch = f"cost-{uuid.uuid4()}"
    sc = get_scenario("paper", seconds=2.0)
    emu = EmulatorNode(vbus(ch), Plant(plant_config(sc, 0)), EmulatorNodeConfig(),
                       log=lambda s: None)  # fmt: skip
    t = threading.Thread(target=emu.run, daemon=True)
    t.start()
    lines: list[str] = []
    try:
        node = FirmwareNode(vbus(ch), Controller(controller_config(sc, "dual", 0)),
                            NodeConfig(seconds=2.0), log=lines.append)  # fmt: skip
        assert node.run() == Fault.NONE
    finally:
        emu.stop()
        t.join(5)
    done = lines[-1]
    m = re.search(
        r"cost (\d+\.\d) over 40 cycles \(the controller's own estimate, odometry\)", done
    )
    assert m, done
    assert float(m.group(1)) == round(node.ctrl.cost_estimate, 1)
    assert node.summary()["cost_estimate"] == node.ctrl.cost_estimate
    # an estimate of the true cost of the same trial (the odometry drifts a little)
    true = run_trial("dual", seed=0, seconds=2.0).cost
    assert 0.8 < node.ctrl.cost_estimate / true < 1.25, (node.ctrl.cost_estimate, true)


def test_the_by_hand_example_says_how_each_piece_ends() -> None:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    block = text[text.index("By hand") :].split("```")[1]
    for piece, ends in (("dualcan bus", "until it is stopped"), ("dualcan emulator", "--idle-exit"),
                        ("dualcan controller", "prints its cost")):  # fmt: skip
        assert piece in block and ends in block, piece
    assert "kill %1" in block
