"""The live view: a WebSocket client speaking the Foxglove protocol subscribes to a running
dry run and receives its live poses."""

from __future__ import annotations

import json
import socket
import struct
import threading
import time

import pytest

from shoal.deploy.dry_run import dry_run
from shoal.deploy.live import parse_live

pytest.importorskip("foxglove")
ws_client = pytest.importorskip("websockets.sync.client")


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def connect(url: str, deadline: float):
    """Connect as Foxglove does, retrying while the session starts."""
    while True:
        try:
            return ws_client.connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=2)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def test_a_client_receives_live_poses_from_a_dry_run(runs, tmp_path):
    port = free_tcp_port()
    report: dict = {}
    kw = dict(max_steps=16, in_process=True, workdir=tmp_path, speedup=1.0, live=str(port))
    worker = threading.Thread(
        target=lambda: report.update(dry_run(runs["discrete"][1].out_dir, **kw))
    )
    worker.start()
    try:
        ws = connect(f"ws://127.0.0.1:{port}", time.monotonic() + 60)
        channels: dict[str, int] = {}
        subscribed, poses, scene = False, [], 0
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(poses) < 3:
            msg = ws.recv(timeout=10)
            if isinstance(msg, str):
                op = json.loads(msg)
                if op.get("op") == "advertise":
                    channels.update({c["topic"]: c["id"] for c in op["channels"]})
                if not subscribed and "/shoal/decision" in channels and "/shoal/pool" in channels:
                    subs = [
                        {"id": 1, "channelId": channels["/shoal/decision"]},
                        {"id": 2, "channelId": channels["/shoal/pool"]},
                    ]
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    subscribed = True
                continue
            # binary: opcode 0x01 (message data), subscription id, log time (ns), payload
            opcode, sub, stamp = struct.unpack_from("<BIQ", msg)
            assert opcode == 0x01 and stamp > 0
            if sub == 1:
                poses.append(json.loads(msg[13:]))
            elif sub == 2:
                scene += 1
        ws.close()
    finally:
        worker.join(timeout=120)
    assert {"/shoal/decision", "/shoal/poses", "/shoal/pool"} <= set(channels)
    assert len(poses) >= 3 and scene >= 1
    assert all(p["kind"] == "decision" and len(p["poses"]) == 4 for p in poses)
    assert report["frames"] is not None  # the session ran to its end with the view attached


def test_live_spec_parsing():
    assert parse_live("8765") == ("127.0.0.1", 8765)  # loopback unless a host is given
    assert parse_live("0.0.0.0:9000") == ("0.0.0.0", 9000)
    for bad in ("", "x", "70000", ":80", "host:"):
        with pytest.raises(ValueError, match="expected PORT or HOST:PORT"):
            parse_live(bad)
