"""`hil echo` and `hil pub`: key resolution, rendering, message building, and both verbs
against a real Zenoh session on loopback (a router opened by the test, as a run's would be)."""

from __future__ import annotations

import json
import queue
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from hil.observe.echo import build_message, format_block, format_json, key_matches, resolve_key
from hil.observe.mcap import write_messages
from shared.bus import BusConfig, session_locators, zenoh_config
from shared.protocol import TOPICS, AcqBuffer, DataChunk, Fix, ThrustCommand, decode
from tests.bringup_util import REPO, hil_cmd, run_hil


def test_resolve_and_match_keys() -> None:
    assert resolve_key("fix", "hil", "auv1") == "hil/auv1/loc/fix"
    assert resolve_key("loc/fix", "p", "v") == "p/v/loc/fix"
    assert resolve_key("hil/auv1/loc/fix", "hil", "auv1") == "hil/auv1/loc/fix"
    assert resolve_key("clock/done/*", "hil", "auv1") == "hil/auv1/clock/done/*"
    assert key_matches("hil/auv1/clock/done/*", "hil/auv1/clock/done/plant")
    assert not key_matches("hil/auv1/clock/done/*", "hil/auv1/clock/tick")
    assert key_matches("hil/auv1/**", "hil/auv1/loc/fix")


def test_render_block_and_json() -> None:
    fix = Fix(seq=3, t_s=1.25, valid=1, e_x_m=2.5, cov_xx=0.1)
    key = TOPICS["fix"].key("hil", "auv1")
    block = format_block(key, fix.encode())
    assert block.startswith("hil/auv1/loc/fix  Fix  seq 3  t 1.250 s")
    assert "  e_x_m: 2.5\n" in block
    doc = json.loads(format_json(key, fix.encode()))
    assert doc["type"] == "Fix" and doc["e_x_m"] == 2.5 and doc["seq"] == 3
    buf = AcqBuffer(seq=1, t_s=0.05, samples=np.ones((4, 500), np.float32))
    bkey = TOPICS["buffer"].key("hil", "auv1")
    assert "samples: float32[4, 500] [1, 1, 1, 1, 1, 1, ...]" in format_block(bkey, buf.encode())
    assert len(json.loads(format_json(bkey, buf.encode()))["samples"][3]) == 500
    bad = json.loads(format_json(key, b"AH\x01\x09short"))
    assert "truncated" in bad["error"] or "length" in bad["error"]
    assert "UNDECODABLE" in format_block(key, b"xx")


def test_build_message() -> None:
    t = TOPICS["thrust"]
    msg = build_message(t, ["tau_surge_n=20", "mode=1"], seq=4, t_s=0.5)
    assert isinstance(msg, ThrustCommand)
    assert (msg.tau_surge_n, msg.mode, msg.seq, msg.t_s) == (20.0, 1, 4, 0.5)
    chunk = build_message(TOPICS["data_tx"], ["data=hello", "chunk_id=7"], 0, 0.0)
    assert isinstance(chunk, DataChunk) and chunk.n_bytes == 5 and chunk.data == b"hello"
    with pytest.raises(ValueError, match="no field 'tau_surge'"):
        build_message(t, ["tau_surge=1"], 0, 0.0)
    with pytest.raises(ValueError, match="is not a number"):
        build_message(t, ["tau_surge_n=lots"], 0, 0.0)
    with pytest.raises(ValueError, match="would reject"):
        build_message(t, ["mode=9"], 0, 0.0)
    with pytest.raises(ValueError, match="FIELD=VALUE"):
        build_message(t, ["tau_surge_n"], 0, 0.0)


def test_echo_recording(tmp_path: Path) -> None:
    key = TOPICS["fix"].key("hil", "auv1")
    items = [(key, Fix(seq=i, t_s=0.05 * i).encode(), 1000 + i) for i in range(5)]
    items.append((TOPICS["thrust"].key("hil", "auv1"), ThrustCommand(seq=0, t_s=0.0).encode(), 9))
    path = tmp_path / "r.mcap"
    write_messages(path, items, {"prefix": "hil", "vehicle": "auv1"})
    res = run_hil("echo", "fix", "--recording", str(path), "--json", "--count", "3")
    assert res.returncode == 0, res.stderr
    lines = [json.loads(s) for s in res.stdout.splitlines() if s.strip()]
    assert [d["seq"] for d in lines] == [0, 1, 2] and all(d["type"] == "Fix" for d in lines)
    res = run_hil("echo", "nav", "--recording", str(path))
    assert res.returncode == 1 and "no message on hil/auv1/auv/nav" in res.stderr


@pytest.fixture
def router() -> Iterator[tuple[zenoh.Session, str]]:
    cfg = BusConfig(prefix="hil", vehicle="auv1", mode="router", listen=("tcp/127.0.0.1:0",))
    session = zenoh.open(zenoh_config(cfg))
    try:
        loc = next(s for s in session_locators(session) if "127.0.0.1" in s)
        yield session, loc
    finally:
        session.close()


@pytest.mark.multiproc
def test_pub_then_echo_live(router: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    session, loc = router
    got: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    key = TOPICS["thrust"].key("hil", "auv1")
    sub = session.declare_subscriber(key, lambda s: got.put(s.payload.to_bytes()))
    try:
        res = run_hil("pub", "thrust", "tau_yaw_nm=1.5", "--connect", loc, "--count", "3",
                      "--rate", "50")  # fmt: skip
        assert res.returncode == 0, res.stderr
        msgs = [decode(got.get(timeout=10.0), ThrustCommand) for _ in range(3)]
        # Nothing else on the key: numbered from 1, as a service numbers a topic.
        assert [m.seq for m in msgs] == [1, 2, 3] and all(m.tau_yaw_nm == 1.5 for m in msgs)
    finally:
        sub.undeclare()
    # echo: started first, then fed by the test until it has printed --count messages
    pub = session.declare_publisher(TOPICS["fix"].key("hil", "auv1"))
    with subprocess.Popen(
        hil_cmd("echo", "loc/fix", "--connect", loc, "--count", "2", "--json"),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    ) as proc:  # fmt: skip
        try:
            seq = 0
            deadline = time.monotonic() + 60
            while proc.poll() is None and time.monotonic() < deadline:
                pub.put(Fix(seq=seq, t_s=0.05 * seq, valid=1).encode())
                seq += 1
                time.sleep(0.05)
            out, err = proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0, err
    lines = [json.loads(s) for s in out.splitlines() if s.strip()]
    assert len(lines) == 2 and all(d["type"] == "Fix" and d["valid"] == 1 for d in lines)
