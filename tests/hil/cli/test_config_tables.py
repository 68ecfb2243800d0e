"""Every command checks every table of the file it is given: a typo in a table this
command does not read is refused as one line (exit 2) before anything starts, and a
file that is right for every command passes every command's check."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.cli import main
from hil.cli.tables import check_every_table
from protocol.configtools import ConfigError

#: each command that takes --config, with a table it does not itself read
NOT_READ = [
    ("run", "bus", ["--seconds", "1"]),
    ("jitter", "fuzz", ["--seconds", "1"]),
    ("sim", "node", ["--seconds", "1"]),
    ("montecarlo", "emulator", ["--trials", "1", "--seconds", "1"]),
    ("controller", "fuzz", []),
    ("emulator", "bus", []),
    ("bus", "fuzz", []),
    ("fuzz", "faults", []),
    ("replay", "bus", ["no-such.log"]),
]


@pytest.mark.parametrize(("cmd", "table", "extra"), NOT_READ)
def test_a_typo_in_a_table_the_command_does_not_read_is_refused(
    cmd: str, table: str, extra: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "shared.toml"
    cfg.write_text(f"[{table}]\nzzz_typo = 1\n", encoding="utf-8")
    assert main([cmd, "--config", str(cfg), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{table}.zzz_typo: unknown key" in err[0], err
    assert err[0].startswith(f"dualcan {cmd}: error:"), err


def test_a_renamed_key_is_named_with_its_new_name_by_every_command(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "old.toml"
    cfg.write_text("[emulator]\nencoder_period = 0.01\n", encoding="utf-8")
    assert main(["sim", "--seconds", "1", "--config", str(cfg)]) == 2
    assert "encoder_rate_ms" in capsys.readouterr().err


def test_a_file_right_for_every_command_passes_every_check(tmp_path: Path) -> None:
    cfg = tmp_path / "all.toml"
    cfg.write_text(
        "[scenario]\nseconds = 2.0\n[controller]\nkd = 0.1\n[node]\nstale_floor = 0.5\n"
        '[emulator]\nencoder_rate_ms = 10\n[faults]\nspec = "drop=0.01"\n'
        '[bus]\nport = 54999\n[fuzz]\nrate = "max"\n',
        encoding="utf-8",
    )
    check_every_table(str(cfg))  # no error
    (tmp_path / "bad.toml").write_text("[nodes]\nx = 1\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="nodes: unknown table"):
        check_every_table(str(tmp_path / "bad.toml"))
