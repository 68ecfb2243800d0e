"""``[node] feedback`` / ``--feedback``: the realtime feedback source, checked before
anything starts (exit 2, one line), on every command that runs the firmware."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware.nodeconfig import AUTO_FEEDBACK_BELOW, NodeConfig, feedback_source
from hil.cli import main
from protocol.configtools import ConfigError

COMMANDS = {
    "controller": ["controller"],
    "run": ["run", "--no-progress"],
    "jitter": ["jitter", "--no-cyclictest", "--no-progress", "--no-plot"],
}


def one_line(err: str, *needles: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], err


@pytest.mark.parametrize("value", ["RTR", "cyclical", "", "none"])
def test_the_source_is_one_of_three(value: str) -> None:
    with pytest.raises(ConfigError, match="feedback: expected rtr, cyclic or auto"):
        NodeConfig(feedback=value)  # type: ignore[arg-type]
    assert NodeConfig(feedback="cyclic").feedback == "cyclic"


def test_unset_the_source_follows_the_period() -> None:
    """Unset: auto below 5 ms (where a round trip and a step do not fit T/4), RTR from
    5 ms on; a source asked for is kept at every period."""
    unset = NodeConfig()
    assert unset.feedback is None and AUTO_FEEDBACK_BELOW == 5e-3
    assert feedback_source(unset, 0.001) == "auto"
    assert feedback_source(unset, 0.0049) == "auto"
    assert feedback_source(unset, 0.005) == "rtr"
    assert feedback_source(unset, 0.05) == "rtr"
    for asked in ("rtr", "cyclic", "auto"):
        for T in (0.001, 0.05):
            assert feedback_source(NodeConfig(feedback=asked), T) == asked  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("text", "needles"),
    [
        ('feedback = "poll"', ("node.feedback", "'rtr', 'cyclic'")),
        ("feedback = 1", ("node.feedback",)),
        ("request_feedback = false", ("node.request_feedback", 'feedback = "rtr"')),
        ("sample_timeout = 1e300", ("sample_timeout", "at most")),
    ],
)
@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_node_feedback_keys_in_the_file_exit_2_with_one_line(
    name: str, text: str, needles: tuple[str, ...], tmp_path: Path, capsys, monkeypatch
) -> None:
    monkeypatch.chdir(tmp_path)
    cfg = tmp_path / "n.toml"
    cfg.write_text(f"[node]\n{text}\n")
    assert main([*COMMANDS[name], "--config", str(cfg)]) == 2
    one_line(capsys.readouterr().err, *needles)
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_the_flag_takes_rtr_cyclic_or_auto(name: str, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main([*COMMANDS[name], "--feedback", "poll"])
    assert exc.value.code == 2
    assert "--feedback" in capsys.readouterr().err
