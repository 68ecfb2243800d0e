"""``dualcan run --live``: a Foxglove WebSocket client receives the channels during a
lockstep run, and the server listens on the loopback address only."""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("foxglove", reason="foxglove-sdk (the viz extra) is not installed")
ws_client = pytest.importorskip(
    "websockets.sync.client", reason="websockets (the test extra) is not installed"
)

from tests.support import child_env  # noqa: E402

SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk 0.30 speaks


def listening_addresses(port: int) -> set[str]:
    """Local addresses of the TCP sockets in LISTEN on ``port`` (/proc/net/tcp, tcp6)."""
    found = set()
    for name in ("tcp", "tcp6"):
        path = Path("/proc/net") / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, _, p = local.partition(":")
            if state == "0A" and int(p, 16) == port:
                if len(addr) == 8:
                    found.add(".".join(str(b) for b in bytes.fromhex(addr)[::-1]))
                else:
                    found.add(addr)  # an IPv6 listener: not expected at all
    return found


def test_live_view_serves_frames_during_a_lockstep_run(tmp_path: Path) -> None:
    p = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", "--live", "0", "--seconds", "3600", "--no-progress",
         "--out", str(tmp_path / "run")],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=child_env(),
    )  # fmt: skip
    try:
        assert p.stdout is not None
        url = None
        for line in p.stdout:
            if line.startswith("live view: ws://"):
                url = line.split()[2]
                break
        assert url is not None and url.startswith("ws://127.0.0.1:")
        port = int(url.rsplit(":", 1)[1])
        assert listening_addresses(port) == {"127.0.0.1"}
        got: dict[int, int] = {}
        topics: dict[str, int] = {}
        with ws_client.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=30) as ws:
            t_end = time.monotonic() + 60
            subscribed = False
            while time.monotonic() < t_end and sum(got.values()) < 100:
                try:
                    m = ws.recv(timeout=1)
                except TimeoutError:
                    continue
                if isinstance(m, str):
                    d = json.loads(m)
                    if d["op"] == "advertise":
                        topics.update({c["topic"]: c["id"] for c in d["channels"]})
                    if not subscribed and "/can/frames" in topics and "/pose/true" in topics:
                        subs = [{"id": 1, "channelId": topics["/can/frames"]},
                                {"id": 2, "channelId": topics["/pose/true"]}]  # fmt: skip
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        subscribed = True
                else:
                    op, sub_id, _log_time = struct.unpack_from("<BIQ", m, 0)
                    assert op == 1  # MessageData
                    got[sub_id] = got.get(sub_id, 0) + 1
                    if sub_id == 1:
                        frame = json.loads(bytes(m[13:]))
                        assert set(frame) >= {"id", "dlc", "data", "direction", "timestamp"}
        assert got.get(1, 0) >= 50, got
        assert p.poll() is None  # the run was still going while we received
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)  # the launcher's orderly stop
        try:
            p.wait(60)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(10)
