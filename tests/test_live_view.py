"""`hil run --view` and `hil view`: a Foxglove WebSocket client receives the server info, the
advertised channels and decodable messages of every channel (the Foxglove WebSocket protocol,
subprotocol ``foxglove.sdk.v1``: JSON text frames ``serverInfo``/``advertise``, binary
``MessageData`` frames ``0x01 | u32 subscription | u64 log time | payload``)."""

from __future__ import annotations

import asyncio
import base64
import json
import re
import struct
import threading
import time
from collections import Counter
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import pytest
import websockets

from hil.observe.foxglove.channels import CHANNELS
from hil.observe.foxglove.decode import decode_view
from tests.bringup_util import start_hil, stop, wait_run_json, wait_text

SUBPROTOCOL = "foxglove.sdk.v1"


async def _client(url: str, timeout_s: float, until_all: bool = False) -> dict[str, Any]:
    """Subscribe to every advertised channel; decode until the server closes (or timeout;
    ``until_all``: or every advertised channel has sent a message)."""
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
            if until_all and len(got) == len(chans):
                break
    return {"info": info, "channels": chans, "got": got, "decoded": decoded}


def _client_thread(url: str, timeout_s: float) -> Future[dict[str, Any]]:
    """:func:`_client` on a thread of its own (its own event loop), started now."""
    fut: Future[dict[str, Any]] = Future()

    def go() -> None:
        try:
            fut.set_result(asyncio.run(_client(url, timeout_s)))
        except BaseException as exc:  # handed to the test by fut.result()
            fut.set_exception(exc)

    threading.Thread(target=go, daemon=True).start()
    return fut


@pytest.mark.multiproc
def test_run_view_serves_every_channel(tmp_path: Path, no_orphans: None) -> None:
    out = tmp_path / "run"
    proc = start_hil(
        "run", "nominal", "--clock", "realtime", "--duration", "15", "--view", "0",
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
        # The run's own server, joined at once (it serves from before the clock starts); the
        # run lasts 15 s so that `hil view`, started next, is up before it ends on a busy machine.
        own = _client_thread(url, 90.0)
        # `hil view` joins the same run from outside, on a port of its own.
        wait_run_json(out, proc)
        view_log = tmp_path / "view.log"
        viewer = start_hil("view", "--run", str(out), "--port", "0", "--for", "120", log=view_log)
        try:
            wait_text(view_log, "ws://", 60.0, viewer)
            m = re.search(r"ws://127\.0\.0\.1:\d+", view_log.read_text())
            assert m is not None, view_log.read_text()
            res_view = asyncio.run(_client(m.group(0), 90.0, until_all=True))
            res = own.result(timeout=120.0)
        finally:
            stop(viewer)
        assert viewer.returncode == 0, view_log.read_text()  # SIGTERM: a clean stop
        assert proc.wait(timeout=60) == 0, (tmp_path / "hil.log").read_text()
    finally:
        stop(proc)
    assert set(res_view["got"]) == {c.topic for c in CHANNELS}
    assert res["info"]["op"] == "serverInfo"
    assert res["info"]["capabilities"] == []  # read-only: no client publish, no parameters
    topics = {c["topic"] for c in res["channels"].values()}
    assert topics == {c.topic for c in CHANNELS}
    assert set(res["got"]) == topics, topics - set(res["got"])
    scene = res["decoded"]["/scene"]
    assert {"ship", "auv", "cone"} <= {e.id for e in scene.entities}
    assert res["decoded"]["/link"]["t_s"] > 0
