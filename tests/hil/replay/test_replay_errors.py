"""``dualcan replay`` on unusable input: a log or a configuration it cannot use exits 2
with one line on stderr (and, with ``--json``, a JSON object)."""

from __future__ import annotations

import json

import can
from replaylogs import synthetic_frames, write_log

from hil import cli
from protocol import codec, frametable


def replay_main(*argv: str, capsys) -> tuple[int, str, str]:
    code = cli.main(["replay", *argv])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_unusable_logs_exit_2_with_one_line(tmp_path, capsys):
    cases = {
        "missing.log": None,
        "empty.log": "",
        "garbage.log": "this is not\na CAN log\n",
        "notes.txt": "x",
    }
    for name, text in cases.items():
        p = tmp_path / name
        if text is not None:
            p.write_text(text, encoding="utf-8")
        code, out, err = replay_main(str(p), capsys=capsys)
        assert code == 2, (name, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("dualcan replay: error:"), (name, err)
    hb = tmp_path / "heartbeats.log"
    with can.CanutilsLogWriter(str(hb)) as w:
        for i in range(20):
            msg = can.Message(arbitration_id=frametable.ID_HEARTBEAT_RIGHT, is_extended_id=False,
                              data=bytes(codec.encode_heartbeat(bytearray(8), 0, 8)),
                              timestamp=float(i))  # fmt: skip
            w.on_message_received(msg)
    code, _, err = replay_main(str(hb), capsys=capsys)
    assert code == 2 and "no Get_Encoder_Estimates" in err, err
    code, out, _ = replay_main(str(hb), "--json", capsys=capsys)
    doc = json.loads(out)
    assert code == 2 and doc["exit_code"] == 2 and "no Get_Encoder_Estimates" in doc["error"]


def test_a_bad_config_is_a_usage_error(tmp_path, capsys):
    log = write_log(tmp_path / "s.log", synthetic_frames(5))
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller]\nkd = 7\n", encoding="utf-8")
    code, _, err = replay_main(str(log), "--config", str(bad), capsys=capsys)
    assert code == 2 and "kd" in err, err
