"""`hil run --view`: a Foxglove WebSocket client receives the server info, the advertised
channels and decodable messages of every channel (the Foxglove WebSocket protocol, subprotocol
``foxglove.sdk.v1``: JSON text frames ``serverInfo``/``advertise``, binary ``MessageData``
frames ``0x01 | u32 subscription | u64 log time | payload``)."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
import websockets

from hil.foxglove_view import CHANNELS, decode_view
from tests.bringup_util import start_hil, stop

SUBPROTOCOL = "foxglove.sdk.v1"


async def _client(url: str, timeout_s: float) -> dict[str, Any]:
    """Subscribe to every advertised channel; decode until the server closes (or timeout)."""
    info: dict[str, Any] = {}
    chans: dict[int, dict[str, Any]] = {}
    subs: dict[int, int] = {}
    got: Counter[str] = Counter()
    decoded: dict[str, Any] = {}
    deadline = time.monotonic() + timeout_s
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        while time.monotonic() < deadline:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=1.0)
            except TimeoutError:
                continue
            except websockets.exceptions.ConnectionClosed:
                break  # the run ended
            if isinstance(frame, str):
                doc = json.loads(frame)
                if doc["op"] == "serverInfo":
                    info = doc
                elif doc["op"] == "advertise":
                    req = []
                    for c in doc["channels"]:
                        chans[c["id"]] = c
                        sid = len(subs) + 1
                        subs[sid] = c["id"]
                        req.append({"id": sid, "channelId": c["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": req}))
                continue
            assert frame[0] == 0x01, f"unexpected binary opcode {frame[0]}"
            sid, _log_time = struct.unpack_from("<IQ", frame, 1)
            c = chans[subs[sid]]
            enc = c["schemaEncoding"]
            schema = base64.b64decode(c["schema"]) if enc == "protobuf" else c["schema"].encode()
            decoded[c["topic"]] = decode_view(
                c["schemaName"], enc, schema, c["encoding"], frame[13:]
            )
            got[c["topic"]] += 1
    return {"info": info, "channels": chans, "got": got, "decoded": decoded}


@pytest.mark.multiproc
def test_run_view_serves_every_channel(tmp_path: Path, no_orphans: None) -> None:
    out = tmp_path / "run"
    proc = start_hil(
        "run", "nominal", "--clock", "realtime", "--duration", "6", "--view", "0",
        "--out", str(out), "--quiet", log=tmp_path / "hil.log",
    )  # fmt: skip
    try:
        path = out / "view.json"
        deadline = time.monotonic() + 60
        while not path.exists():
            assert proc.poll() is None, (tmp_path / "hil.log").read_text()
            assert time.monotonic() < deadline, "view.json did not appear"
            time.sleep(0.05)
        url = json.loads(path.read_text())["url"]
        assert url.startswith("ws://127.0.0.1:")
        res = asyncio.run(_client(url, timeout_s=90.0))
        assert proc.wait(timeout=60) == 0, (tmp_path / "hil.log").read_text()
    finally:
        stop(proc)
    assert res["info"]["op"] == "serverInfo"
    assert res["info"]["capabilities"] == []  # read-only: no client publish, no parameters
    topics = {c["topic"] for c in res["channels"].values()}
    assert topics == {c.topic for c in CHANNELS}
    assert set(res["got"]) == topics, topics - set(res["got"])
    scene = res["decoded"]["/scene"]
    assert {"ship", "auv", "cone"} <= {e.id for e in scene.entities}
    assert res["decoded"]["/link"]["t_s"] > 0
