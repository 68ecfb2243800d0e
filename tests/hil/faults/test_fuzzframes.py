"""hil.faults.fuzzframes: the fuzzer's frames are seeded and of the kind asked for."""

from __future__ import annotations

import math

import pytest

from hil.faults.fuzzframes import GROUPS, KINDS, FrameFuzzer, parse_kinds
from protocol import codec, framekinds
from protocol.configtools import ConfigError
from protocol.onemaster import emulator_own_ids, firmware_own_ids


def test_same_seed_same_frames_other_seed_other_frames() -> None:
    def sig(seed: int) -> list[tuple[str, int, bool, bytes]]:
        fz = FrameFuzzer("all", seed)
        return [(k, m.arbitration_id, m.is_remote_frame, bytes(m.data)) for k, m in fz.frames(3000)]

    assert sig(5) == sig(5)
    assert sig(5) != sig(6)


def test_kinds_make_what_they_say() -> None:
    cls = framekinds.DEFAULT_CLASSIFIER
    owned = set(firmware_own_ids(cls)) | set(emulator_own_ids(cls))
    for kind in KINDS:
        fz = FrameFuzzer(kind, seed=1)
        for _, m in fz.frames(2000):
            k = cls.classify_message(m)
            if kind == "random":  # never a well-formed axis frame, nor any node's own id
                assert not framekinds.AXIS_KIND_FIRST <= k <= framekinds.AXIS_KIND_LAST
                assert m.is_extended_id or m.arbitration_id not in owned
            elif kind == "badlen":
                assert k == framekinds.BAD_LENGTH
            elif kind == "flood":
                assert m.arbitration_id == 0 and k == framekinds.UNKNOWN
            elif kind == "encoder":
                assert k in (framekinds.ENCODER_RIGHT, framekinds.ENCODER_LEFT)
                pos, vel = codec.decode_encoder_estimates(m.data)
                assert not (math.isfinite(pos) and math.isfinite(vel)) or (
                    abs(pos) >= 1e8 or abs(vel) >= 1e3
                )
            elif kind == "torque":
                assert k in (framekinds.TORQUE_RIGHT, framekinds.TORQUE_LEFT)
                t = codec.decode_input_torque(m.data)
                assert t is not None and (not math.isfinite(t) or abs(t) >= 1e6)
            elif kind == "heartbeat":
                assert k in (framekinds.HEARTBEAT_RIGHT, framekinds.HEARTBEAT_LEFT)
            elif kind == "estop":
                assert k in (framekinds.ESTOP_RIGHT, framekinds.ESTOP_LEFT)
            elif kind == "state":
                assert k in range(framekinds.AXIS_KIND_FIRST, framekinds.AXIS_KIND_LAST + 1)
            elif kind == "foreign":  # other nodes' commands: nobody's own id here
                assert k == framekinds.UNKNOWN and m.arbitration_id not in owned
            elif kind == "project":  # the firmware's or the emulator's own ids
                assert k >= framekinds.CONTROLLER_STATUS and m.arbitration_id in owned
            elif kind == "rtr":
                assert m.is_remote_frame


def test_kinds_parsing() -> None:
    assert parse_kinds("nan") == ("encoder", "torque")
    assert parse_kinds("random,nan,random") == ("random", "encoder", "torque")
    assert parse_kinds("all") == KINDS
    assert set(GROUPS["absorb"]) | set(GROUPS["disrupt"]) == set(KINDS)
    assert not set(GROUPS["absorb"]) & set(GROUPS["disrupt"])
    with pytest.raises(ConfigError, match="unknown kind 'bogus'"):
        parse_kinds("random,bogus")


def test_absorb_never_uses_a_nodes_own_ids_and_disrupt_impersonates() -> None:
    """What ``absorb`` sends never looks like a second master to either node; every
    ``disrupt`` kind but ``estop`` sends with some node's own ids (protocol.onemaster)."""
    from protocol.onemaster import SecondSenderWatch, emulator_request_ids

    cls = framekinds.DEFAULT_CLASSIFIER
    for kind in KINDS:
        fw = SecondSenderWatch(firmware_own_ids(cls))
        emu = SecondSenderWatch(emulator_own_ids(cls), request_ids=emulator_request_ids(cls))
        for _, m in FrameFuzzer(kind, seed=2).frames(3000):
            fw.check(m)
            emu.check(m)
        seen = fw.count + emu.count
        if kind in GROUPS["absorb"] or kind == "estop":
            assert seen == 0, kind
        else:
            assert seen > 0, kind
