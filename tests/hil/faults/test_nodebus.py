"""hil.faults.nodebus: the ``[faults]`` table, the spec a node's bus runs with (checked
before the bus opens) and the wrapping of the opened bus."""

from __future__ import annotations

import argparse
import uuid
from pathlib import Path

import can
import pytest

from hil.faults.faultybus import FaultyBus
from hil.faults.nodebus import check_faults_table, node_faults, with_faults
from hil.faults.spec import FaultSpecError, parse_faults
from protocol.configtools import ConfigError


def _file(tmp_path: Path, text: str) -> str:
    path = tmp_path / "run.toml"
    path.write_text(text)
    return str(path)


def test_the_faults_table_holds_one_string_spec(tmp_path: Path) -> None:
    assert check_faults_table(None) is None
    assert check_faults_table(_file(tmp_path, "[node]\n")) is None
    assert check_faults_table(_file(tmp_path, '[faults]\nspec = "drop=0.1"\n')) == "drop=0.1"
    with pytest.raises(ConfigError, match=r"faults\.spek: unknown key"):
        check_faults_table(_file(tmp_path, '[faults]\nspek = "drop=0.1"\n'))
    with pytest.raises(ConfigError, match=r"faults\.spec: expected a string"):
        check_faults_table(_file(tmp_path, "[faults]\nspec = 5\n"))


def test_the_command_line_spec_wins_over_the_files_and_both_are_checked(tmp_path: Path) -> None:
    path = _file(tmp_path, '[faults]\nspec = "drop=0.1"\n')
    assert node_faults(argparse.Namespace(faults=None)) is None
    assert node_faults(argparse.Namespace(faults=None, config=path), "drop=0.1") == parse_faults(
        "drop=0.1"
    )
    asked = argparse.Namespace(faults="dup=0.5,seed=2", config=path)
    assert node_faults(asked, "drop=0.1") == parse_faults("dup=0.5,seed=2")
    with pytest.raises(FaultSpecError, match="faults: drop=2"):
        node_faults(argparse.Namespace(faults="drop=2"))
    with pytest.raises(ConfigError, match=r"faults\.spec: expected a string"):
        node_faults(argparse.Namespace(faults=None), 5)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"faults\.spek"):  # the file, even with --faults
        node_faults(
            argparse.Namespace(faults="drop=0.1", config=_file(tmp_path, "[faults]\nspek = 1\n"))
        )


def test_only_a_spec_that_changes_frames_wraps_the_bus() -> None:
    bus = can.Bus(interface="virtual", channel=f"nodebus-{uuid.uuid4().hex}")
    try:
        assert with_faults(bus, None) is bus
        assert with_faults(bus, parse_faults("seed=3")) is bus
        wrapped = with_faults(bus, parse_faults("drop=0.5"))
        assert isinstance(wrapped, FaultyBus) and wrapped.inner is bus
        assert wrapped.spec == parse_faults("drop=0.5")
    finally:
        bus.shutdown()
