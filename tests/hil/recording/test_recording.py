"""run.mcap read back with the ``mcap`` reader: channels, frames, grid, decoding, replay."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest

pytest.importorskip("foxglove", reason="foxglove-sdk (the viz extra) is not installed")
mcap_reader = pytest.importorskip("mcap.reader", reason="mcap (the viz extra) is not installed")

from hil.launcher import RunOptions, run_hil  # noqa: E402
from hil.recording import channels as vc  # noqa: E402
from protocol import frametable  # noqa: E402
from protocol.hardware import WireUnits, load_profile  # noqa: E402
from tests.support import ROOT, child_env  # noqa: E402

DBC = cantools.database.load_file(str(ROOT / "protocol" / "wmr.dbc"))
T_NS = 50_000_000


def _messages(path: Path) -> list[tuple[Any, Any, Any]]:
    with open(path, "rb") as fh:
        return list(mcap_reader.make_reader(fh).iter_messages(log_time_order=False))


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("lockstep")
    code, s = run_hil(RunOptions(seconds=5, seed=1, out=str(out), progress=False))
    assert code == 0, s["processes"]
    assert s["recording"]["written"], s["recording"]
    return out


def _log_frames(out: Path) -> list[can.Message]:
    return list(can.LogReader(str(out / "can.log")))


def test_channels_schemas_and_encodings_are_the_documented_ones(lockstep_run: Path) -> None:
    with open(lockstep_run / "run.mcap", "rb") as fh:
        summ = mcap_reader.make_reader(fh).get_summary()
    assert summ is not None
    got = {
        c.topic: (summ.schemas[c.schema_id].name, summ.schemas[c.schema_id].encoding,
                  c.message_encoding)
        for c in summ.channels.values()
    }  # fmt: skip
    pose = ("foxglove.PoseInFrame", "protobuf", "protobuf")
    want = {
        vc.T_FRAMES: ("dualcan.CanFrame", "jsonschema", "json"),
        vc.T_TRUE: pose, vc.T_ODOM: pose, vc.T_REF: pose,
        vc.T_TF: ("foxglove.FrameTransform", "protobuf", "protobuf"),
        vc.T_SCENE: ("foxglove.SceneUpdate", "protobuf", "protobuf"),
        vc.T_STEP: ("dualcan.ControllerStep", "jsonschema", "json"),
        vc.T_TRUTH: ("dualcan.TruthStep", "jsonschema", "json"),
    }  # fmt: skip
    # a decoded channel appears with its first message: one per DBC message with
    # signals that the run sent as a data frame (Controller_Instant is realtime only;
    # the Get_ replies the pre-flight does not ask for are never sent)
    sent = {f.arbitration_id for f in _log_frames(lockstep_run) if not f.is_remote_frame}
    assert frametable.ID_CONTROLLER_INSTANT not in sent
    for m in DBC.messages:
        if m.signals and m.frame_id in sent:
            want[f"/can/{m.name}"] = (f"dualcan.{m.name}", "jsonschema", "json")
    assert len(want) > 8 + 15  # the exchange, telemetry, truth and the pre-flight's
    assert got == want
    counts = summ.statistics.channel_message_counts
    by_topic = {c.topic: counts.get(cid, 0) for cid, c in summ.channels.items()}
    steps = np.load(lockstep_run / "steps.npz")
    assert by_topic[vc.T_STEP] == by_topic[vc.T_ODOM] == len(steps["k"]) == 100
    assert by_topic[vc.T_SCENE] == 1


def test_raw_frame_channel_is_can_log_bit_for_bit(lockstep_run: Path) -> None:
    log = _log_frames(lockstep_run)
    rec = [json.loads(m.data) for _s, c, m in _messages(lockstep_run / "run.mcap")
           if c.topic == vc.T_FRAMES]  # fmt: skip
    assert len(rec) == len(log) > 500
    for m, d in zip(log, rec):
        assert d["timestamp"] == m.timestamp
        assert (d["id"], d["extended"], d["remote"], d["error"]) == (
            m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame)  # fmt: skip
        assert d["dlc"] == m.dlc and bytes(d["data"]) == bytes(m.data)
        assert d["direction"] == ("rx" if m.is_rx else "tx")


def _assert_on_grid(out: Path, t0: int) -> None:
    """Each channel's log times non-decreasing in file order (channels may follow one
    another: a lockstep recording's per-step records come after its frames, in chunks
    of their own), the whole file in log-time order through MCAP's chunk index, every
    time on t0 + k·T, and each cycle's torque frame on the step of the firmware record
    that computed it."""
    msgs = _messages(out / "run.mcap")
    by_topic: dict[str, list[int]] = {}
    for _s, c, m in msgs:
        by_topic.setdefault(c.topic, []).append(m.log_time)
    assert all(times == sorted(times) for times in by_topic.values())
    with open(out / "run.mcap", "rb") as fh:
        ordered = [m.log_time for _s, _c, m in
                   mcap_reader.make_reader(fh).iter_messages(log_time_order=True)]  # fmt: skip
    times = [m.log_time for _s, _c, m in msgs]
    assert ordered == sorted(times)
    assert all((t - t0) % T_NS == 0 and t >= t0 for t in times)
    steps = np.load(out / "steps.npz")
    wire = WireUnits(load_profile())  # the run's default profile: torques at the motor
    tau_r = {int(k): wire.motor_torque(float(t)) for k, t in zip(steps["k"], steps["tau"][:, 0])}
    placed = 0
    for _s, c, m in msgs:
        if c.topic == vc.T_FRAMES:
            d = json.loads(m.data)
            assert m.log_time == t0 + d["step"] * T_NS
            if d["id"] == 0x00E and d["step"] in tau_r:
                placed += struct.unpack("<f", bytes(d["data"][:4]))[0] == tau_r[d["step"]]
    assert placed >= len(tau_r) - 2  # start-up and safe-stop zeros share the end steps


def test_log_times_are_monotonic_and_on_the_lockstep_grid(lockstep_run: Path) -> None:
    _assert_on_grid(lockstep_run, 0)


@pytest.mark.slow
def test_log_times_are_on_the_realtime_firmware_grid(tmp_path: Path) -> None:
    _code, s = run_hil(RunOptions(seconds=3, clock="realtime", out=str(tmp_path), progress=False))
    # a realtime run may end in a timing fault on a loaded machine: its recording is
    # on the grid all the same, which is what this test is about
    assert s["cycles"] >= 10 and s["recording"]["written"], s["processes"]
    offset = int(np.load(tmp_path / "steps.npz")["clock_offset_ns"])  # wall − monotonic
    t0 = int(s["controller"]["loop"]["t0_ns"]) + offset
    # wall-clock (Unix) time, as a viewer shows dates: the run started minutes ago, not
    # at the boot clock's origin
    assert abs(t0 * 1e-9 - time.time()) < 600, t0
    _assert_on_grid(tmp_path, t0)


def test_decoded_channels_agree_with_cantools_on_can_log(lockstep_run: Path) -> None:
    want: dict[str, list[dict[str, float]]] = {}
    for m in _log_frames(lockstep_run):
        try:
            msg = DBC.get_message_by_frame_id(m.arbitration_id)
        except KeyError:
            continue
        if msg.signals and not m.is_remote_frame:
            sig = msg.decode(bytes(m.data), decode_choices=False)
            want.setdefault(f"/can/{msg.name}", []).append(
                {k: float(v) for k, v in sig.items()}  # type: ignore[union-attr, arg-type]
            )
    got: dict[str, list[dict[str, float]]] = {}
    for _s, c, m in _messages(lockstep_run / "run.mcap"):
        if c.topic.startswith("/can/") and c.topic != vc.T_FRAMES:
            got.setdefault(c.topic, []).append(json.loads(m.data))
    assert got == want
    assert len(got["/can/Tracking_Error"]) >= 40


def test_controller_step_channel_is_the_firmware_record(lockstep_run: Path) -> None:
    steps = np.load(lockstep_run / "steps.npz")
    rows = [json.loads(m.data) for _s, c, m in _messages(lockstep_run / "run.mcap")
            if c.topic == vc.T_STEP]  # fmt: skip
    assert [r["k"] for r in rows] == list(range(100))
    assert [r["tau"] for r in rows] == steps["tau"].tolist()
    assert [r["nu_c"] for r in rows] == steps["nu_c"].tolist()
    assert [r["G_hat"] for r in rows] == steps["G_hat"].tolist()
    assert all(r["trace_P"] > 0 and r["lateness_us"] == 0 for r in rows)


def _replay(path: Path) -> dict[str, Any]:
    p = subprocess.run([sys.executable, "-m", "hil", "replay", str(path), "--json"],
                       capture_output=True, text=True, env=child_env(), timeout=120)  # fmt: skip
    assert p.returncode == 0, p.stderr
    out: dict[str, Any] = json.loads(p.stdout)
    out.pop("log")
    return out


def test_replay_from_run_mcap_gives_the_can_log_verdict(lockstep_run: Path) -> None:
    from_log = _replay(lockstep_run / "can.log")
    assert from_log["steps"] == 100 and from_log["bit_identical"]
    assert _replay(lockstep_run / "run.mcap") == from_log


def _by_topic(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    got: dict[str, list[tuple[int, bytes]]] = {}
    for _s, c, m in _messages(path):
        got.setdefault(c.topic, []).append((m.log_time, bytes(m.data)))
    return got


def test_a_lockstep_recording_is_finished_by_its_recorder_not_rewritten(
    lockstep_run: Path, tmp_path: Path
) -> None:
    """The file written while the run went, with the run's records appended, holds on
    every channel the messages, times and order of one made from the run's files."""
    from hil.recording.writer import write_run_recording
    from hil.scenario import get_scenario

    rec = json.loads((lockstep_run / "summary.json").read_text())["recording"]
    assert rec["by"].startswith("written while the run went"), rec
    assert rec == json.loads((lockstep_run / "recorder.json").read_text())
    for name in ("can.log", "truth.npz", "steps.npz", "controller.json"):
        (tmp_path / name).write_bytes((lockstep_run / name).read_bytes())
    made = write_run_recording(tmp_path, get_scenario("paper", 5), "lockstep", 100)
    assert made["written"] and made["frames"] == rec["frames"] and made["steps"] == rec["steps"]
    finished, rewritten = _by_topic(lockstep_run / "run.mcap"), _by_topic(tmp_path / "run.mcap")
    assert finished.keys() == rewritten.keys()
    assert {vc.T_TRUTH, vc.T_STEP, vc.T_SCENE, vc.T_FRAMES} <= finished.keys()
    for topic, msgs in rewritten.items():
        assert finished[topic] == msgs, topic


def test_a_recorder_that_could_not_finish_leaves_the_launcher_to_rewrite(
    lockstep_run: Path, tmp_path: Path
) -> None:
    """A recorder that died (no recorder.json, a failed exit): the run's files make
    the full recording all the same."""
    from hil.launcher.summary import _recording
    from hil.scenario import get_scenario

    for name in ("can.log", "truth.npz", "steps.npz", "controller.json"):
        (tmp_path / name).write_bytes((lockstep_run / name).read_bytes())
    (tmp_path / "run.mcap").write_bytes(b"cut")  # what a killed recorder may leave
    dead = subprocess.Popen([sys.executable, "-c", "raise SystemExit(1)"])
    rec = _recording(RunOptions(out=str(tmp_path)), tmp_path, get_scenario("paper", 5), 100, dead)
    assert rec["written"] and rec["by"] == "rewritten from the run's files", rec
    assert _by_topic(tmp_path / "run.mcap") == _by_topic(lockstep_run / "run.mcap")


def test_without_the_extra_the_run_says_why(
    lockstep_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from hil.recording import MISSING_EXTRA
    from hil.recording.writer import write_run_recording
    from hil.scenario import get_scenario

    for name in ("can.log", "truth.npz", "steps.npz", "controller.json"):
        (tmp_path / name).write_bytes((lockstep_run / name).read_bytes())
    monkeypatch.setitem(sys.modules, "foxglove", None)  # as if not installed
    rec = write_run_recording(tmp_path, get_scenario("paper", 5), "lockstep", 100)
    assert rec == {"written": False, "reason": MISSING_EXTRA}
    assert not (tmp_path / "run.mcap").exists()
    from hil.nodeargs import live_port
    from protocol.configtools import ConfigError

    with pytest.raises(ConfigError, match=r"--live: .*viz"):  # exit 2, named by its command
        live_port(0)


def test_sim_out_writes_a_recording_too(tmp_path: Path) -> None:
    p = subprocess.run([sys.executable, "-m", "hil", "sim", "--seconds", "2", "--out",
                        str(tmp_path)], capture_output=True, text=True, env=child_env(),
                       timeout=120)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "run.mcap" in p.stdout
    by_topic: dict[str, list[Any]] = {}
    for _s, c, m in _messages(tmp_path / "run.mcap"):
        by_topic.setdefault(c.topic, []).append(m)
    series = np.load(tmp_path / "series.npz")
    n = len(series["t"])
    assert n == 40
    for topic in (vc.T_TRUE, vc.T_REF, vc.T_ODOM, vc.T_STEP, vc.T_TRUTH):
        assert [m.log_time for m in by_topic[topic]] == [k * T_NS for k in range(n)]
    assert [json.loads(m.data)["tau"] for m in by_topic[vc.T_STEP]] == series["tau"].tolist()


def test_step_log_is_preallocated_and_counts_what_it_cannot_hold() -> None:
    from firmware.core.config import ControllerConfig
    from firmware.core.controller import Controller
    from firmware.steplog import StepLog

    ctrl = Controller(ControllerConfig(mode="dual"))
    log = StepLog(3)
    table = log.table
    taus = []
    for i in range(5):
        taus.append(list(ctrl.step(0.01 * i, 0.01 * i, 0.1, 0.1)))
        log.record(ctrl, lateness_ns=7, misses=1)
    assert (log.rows, log.overflow) == (3, 2)
    assert log.table is table and table.shape == (3, 21)
    z = log.arrays(0.05, 123)
    assert z["k"].tolist() == [0, 1, 2] and z["tau"].shape == (3, 2)
    assert z["tau"].tolist() == taus[:3]
    assert int(z["t0_ns"]) == 123 and int(z["overflow"]) == 2
    assert z["lateness_ns"].tolist() == [7, 7, 7] and z["trace_P"].min() > 0


def test_layout_panels_name_only_channels_and_fields_the_recording_has(
    lockstep_run: Path,
) -> None:
    layout = json.loads((ROOT / "docs" / "dualcan-layout.json").read_text())
    with open(lockstep_run / "run.mcap", "rb") as fh:
        summ = mcap_reader.make_reader(fh).get_summary()
    assert summ is not None
    fields: dict[str, set[str] | None] = {}
    for c in summ.channels.values():
        sch = summ.schemas[c.schema_id]
        props = json.loads(sch.data)["properties"] if sch.encoding == "jsonschema" else None
        fields[c.topic] = set(props) if props is not None else None
    panels = layout["configById"]
    plotted = 0
    for pid, cfg in panels.items():
        if pid.startswith("Plot!"):
            for series in cfg["paths"]:
                topic, _, field = series["value"].partition(".")
                known = fields[topic]
                assert known is not None and field.split("[")[0] in known, series["value"]
                plotted += 1
        elif pid.startswith("3D!"):
            assert set(cfg["topics"]) <= set(fields)
        elif pid.startswith("RawMessages!"):
            assert cfg["topicPath"] in fields

    def leaves(node: Any) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
    assert plotted >= 15


def test_a_run_folder_without_its_log_gets_a_reason_not_a_traceback(tmp_path: Path) -> None:
    from hil.recording.writer import write_run_recording
    from hil.scenario import get_scenario

    rec = write_run_recording(tmp_path, get_scenario("paper", 5), "lockstep", 100)
    assert rec["written"] is False and "can.log" in rec["reason"]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["run", "--live", "70000"], "--live: expected a port 0..65535, got 70000"),
        (["controller", "--live", "--interface", "virtual", "--channel", "x"],
         "--live needs a bus another process can open (--interface and --channel, not virtual)"),
    ],
)  # fmt: skip
def test_live_usage_errors_are_one_line_and_exit_2(argv: list[str], says: str) -> None:
    p = subprocess.run([sys.executable, "-m", "hil", *argv], capture_output=True, text=True,
                       env=child_env(), timeout=120)  # fmt: skip
    assert p.returncode == 2
    # named by its command, as every other usage error
    assert p.stderr.strip().splitlines() == [f"dualcan {argv[0]}: error: {says}"]
