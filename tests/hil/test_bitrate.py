"""``--bitrate``: parsed strictly on every command that has it (exit 2, one line); a run
with it reports the relay wire's load, one without it the would-be load from can.log."""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest

from hil.bitrate import NOMINAL_BITRATE, _frame_of_line, log_load
from hil.cli import main
from hil.launcher import RunOptions, run_hil
from hil.wirebits import many_frame_bits
from protocol.busload import LoadAccount, parse_bitrate
from protocol.canwire import frame_bits

COMMANDS = {
    "run": ["run", "--seconds", "1", "--no-progress", "--no-mcap"],
    "jitter": ["jitter", "--seconds", "1", "--no-cyclictest", "--no-progress", "--no-plot"],
    "bus": ["bus"],
}


def call(argv: list[str]) -> int:
    """``hil.cli.main``'s exit code, argparse's exit (SystemExit) included."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def one_line(err: str, *needles: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], err


@pytest.mark.parametrize("text", ["1M", "500k", "250k", "125k", "1000000", " 500000 "])
def test_the_standard_rates_parse(text: str) -> None:
    assert parse_bitrate(text) in (125_000, 250_000, 500_000, 1_000_000)


@pytest.mark.parametrize("value", ["2M", "1m", "500K", "500", "0", "-1M", "1e6", "fast", ""])
@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_a_bad_bitrate_exits_2_with_one_line(
    name: str, value: str, tmp_path: Path, capsys, monkeypatch
) -> None:
    monkeypatch.chdir(tmp_path)
    code = call([*COMMANDS[name], f"--bitrate={value}"])
    one_line(capsys.readouterr().err, "--bitrate", "125k, 250k, 500k, 1M")
    assert code == 2


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_a_bad_bitrate_in_the_bus_table_exits_2_with_one_line(
    name: str, tmp_path: Path, capsys, monkeypatch
) -> None:
    monkeypatch.chdir(tmp_path)
    cfg = tmp_path / "b.toml"
    cfg.write_text('[bus]\nbitrate = "2M"\n')
    code = call([*COMMANDS[name], "--config", str(cfg)])
    one_line(capsys.readouterr().err, "bus.bitrate", "1M")
    assert code == 2


@pytest.mark.parametrize(
    ("name", "bus"),
    [("run", ["--interface", "socketcan", "--channel", "vcan0"]), ("jitter", ["-c", "vcan0"]),
     ("bus", ["--interface", "remote"])],
)  # fmt: skip
def test_a_bitrate_is_the_relays_alone(
    name: str, bus: list[str], tmp_path: Path, capsys, monkeypatch
) -> None:
    monkeypatch.chdir(tmp_path)
    code = call([*COMMANDS[name], "--bitrate", "1M", *bus])
    one_line(capsys.readouterr().err, "--bitrate")
    assert code == 2


def test_the_log_account_reads_every_kind_of_line(tmp_path: Path) -> None:
    log = tmp_path / "can.log"
    log.write_text(
        "(1.000000) ch 009#0011223344556677 R\n"
        "(1.001000) ch 009#R R\n"
        "(1.002000) ch 1ABCDE00#00 R\n"
        "(1.003000) ch 20000080# R\n"
        "not a frame line\n"
    )
    rep = log_load(log, 500_000)
    bits = [
        frame_bits(9, bytes.fromhex("0011223344556677")),
        frame_bits(9, b"", remote=True, dlc=0),
        frame_bits(0x1ABCDE00, b"\x00", extended=True),
        17,
    ]
    assert rep["frames"] == 4 and rep["bits"] == sum(bits)
    assert set(rep["by_id"]) == {"0x009", "0x009 RTR", "0x1ABCDE00 ext", "0x000"}


def test_the_frames_bits_together_are_each_frames_own() -> None:
    """hil.wirebits in columns against protocol.canwire frame by frame: every shape
    (standard, extended, remote with any DLC, 0..8 bytes, error, FD), random ids and
    payloads, and payloads made of long runs (the most stuff bits)."""
    rng = random.Random(5)
    rows = []
    for _ in range(3000):
        flags = rng.choice([0, 0, 1, 2, 3, 4, 8, 9])
        arb = rng.getrandbits(29 if flags & 1 else 11)
        n = 0 if flags & 2 else rng.randint(0, 8)
        data = bytes(rng.choice([0, 0xFF, rng.getrandbits(8)]) for _ in range(n))
        rows.append((arb, flags, rng.randint(0, 15) if flags & 2 else n, data))
    arbs, flags, dlcs, datas = zip(*rows, strict=True)
    got = many_frame_bits(arbs, flags, dlcs, datas).tolist()
    want = [frame_bits(a, d, extended=bool(f & 1), remote=bool(f & 2), dlc=c,
                       error=bool(f & 4), fd=bool(f & 8))
            for a, f, c, d in rows]  # fmt: skip
    assert got == want


def test_the_log_account_is_the_frame_by_frame_one(tmp_path: Path) -> None:
    """log_load's totals equal a LoadAccount fed one frame at a time, to the last
    float (first start, per-id bits, shares)."""
    rng = random.Random(9)
    lines, t = [], 1.0
    for _ in range(2000):
        t += rng.random() * 1e-3
        ident = rng.choice(["009", "00E", "02E", "201", "1ABCDE00", "20000080"])
        kind = rng.random()
        data = "R" if kind < 0.2 else ("#1" if kind < 0.25 else "") + rng.randbytes(
            rng.randint(0, 8)).hex().upper()  # fmt: skip
        lines.append(f"({t:.6f}) ch {ident}#{data} R\n")
    lines.insert(7, "not a frame line\n")
    log = tmp_path / "can.log"
    log.write_text("".join(lines))
    acc = LoadAccount(1_000_000)
    for line in lines:
        parsed = _frame_of_line(line)
        if parsed is not None:
            ts, arb, fl, dlc, data = parsed
            bits = acc.bits_of(arb, fl, dlc, data)
            acc.add(arb, fl, bits, ts - acc.seconds(bits), ts)
    got = log_load(log, 1_000_000)
    assert got == acc.report(got["source"]) and got["frames"] == 2000


def test_a_run_reports_its_wire_and_the_log_agrees(tmp_path: Path) -> None:
    """With --bitrate the summary's bus_load is the relay's own account; made again from
    the can.log the relay wrote it is the same frames and, but for the RTR requests'
    DLC (the log does not keep it), the same bits. Without, the would-be load at the
    nominal rate, said to be so."""
    code, s = run_hil(RunOptions(seconds=2, bitrate=1_000_000, out=str(tmp_path / "a"),
                                 progress=False, recording=False))  # fmt: skip
    assert code == 0, s["fault_reason"]
    wire = s["bus_load"]
    assert wire["bitrate"] == 1_000_000 and "relay's wire" in wire["source"]
    again = log_load(tmp_path / "a" / "can.log", 1_000_000)
    assert again["frames"] == wire["frames"] == s["frames"]["total"]
    rtr = sum(v["frames"] for k, v in wire["by_id"].items() if k.endswith("RTR"))
    assert abs(again["bits"] - wire["bits"]) <= 4 * rtr + 2 * rtr  # DLC's 4 bits, stuffing
    assert wire["busy_s"] == pytest.approx(wire["bits"] / 1e6)
    assert 0 < wire["load"] < 1
    code, s = run_hil(RunOptions(seconds=2, out=str(tmp_path / "b"), progress=False,
                                 recording=False))  # fmt: skip
    assert code == 0
    assert s["bus_load"]["bitrate"] == NOMINAL_BITRATE
    assert "no --bitrate" in s["bus_load"]["source"]
    # lockstep runs faster than real time: its load is over the simulated time, steps·T
    # (over the wall clock these frames would load a 1 Mbit/s bus to nearly 100 %)
    sim = s["bus_load"]
    assert sim["clock"] == "simulated" and sim["window_s"] == pytest.approx(s["cycles"] * 0.05)
    assert sim["load"] == pytest.approx(sim["busy_s"] / sim["window_s"]) and sim["load"] < 0.1
    assert not (tmp_path / "b" / "bus_load.json").exists()
    assert json.loads((tmp_path / "a" / "bus_load.json").read_text())["frames"] == wire["frames"]


def test_without_a_bitrate_every_bus_server_is_the_plain_relay(tmp_path: Path) -> None:
    """Off by default: ``dualcan bus`` and a run's relay in a thread are today's relay,
    not a wire that happens to be fast."""
    import argparse

    from hil.busnode import bus_server
    from hil.launcher.bus import _thread_relay
    from protocol.relay import Relay

    args = argparse.Namespace(interface="dualcan", channel=str(tmp_path / "a.sock"), log=None,
                              bitrate=None, load_file=None)  # fmt: skip
    for relay in (bus_server(args).relay, _thread_relay(tmp_path / "b.sock", tmp_path / "l", None)):
        try:
            assert type(relay) is Relay
        finally:
            relay.stop()
            relay._close()
