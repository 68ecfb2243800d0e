"""hil.faults.fuzzconfig: the fuzzer's settings, from the file and the command line."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.faults.fuzzconfig import FuzzConfig, fuzz_config, parse_rate
from hil.faults.spec import FaultSpecError
from protocol.configtools import ConfigError


def test_rate_parsing() -> None:
    assert parse_rate("max") is None and parse_rate("250") == 250.0
    for bad in ("0", "-1", "fast", "nan"):
        with pytest.raises(ConfigError, match="rate"):
            parse_rate(bad)


def test_the_command_line_wins_over_the_fuzz_table_and_the_faults_spec_is_checked(
    tmp_path: Path,
) -> None:
    assert fuzz_config(None, {}) == (FuzzConfig(), None)
    path = tmp_path / "fuzz.toml"
    path.write_text('[fuzz]\nkinds = "nan"\nseed = 4\n\n[faults]\nspec = "drop=0.1"\n')
    cfg, faults = fuzz_config(str(path), {"seed": 7, "rate": 250.0})
    assert cfg == FuzzConfig(kinds="nan", seed=7, rate=250.0) and faults == "drop=0.1"
    path.write_text('[faults]\nspec = "drop=2"\n')
    with pytest.raises(FaultSpecError, match="faults: drop=2"):
        fuzz_config(str(path), {})
    path.write_text('[fuzz]\nkinds = "bogus"\n')
    with pytest.raises(ConfigError, match="unknown kind 'bogus'"):
        fuzz_config(str(path), {})
    path.write_text("[fuzzz]\n")
    with pytest.raises(ConfigError, match="fuzzz: unknown table"):
        fuzz_config(str(path), {})
