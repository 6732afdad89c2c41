"""`hil router`: the run's router without Docker, as a real process on loopback."""

from __future__ import annotations

import queue
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from hil.harness.join import target_security
from shared.bus import BusConfig, zenoh_config
from tests.bringup_util import REPO, hil_cmd, run_hil


def _read_line(proc: subprocess.Popen[str], pattern: str, timeout_s: float) -> re.Match[str]:
    """The first line of ``proc``'s stdout that matches ``pattern``."""
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break  # the process ended
        seen.append(line)
        m = re.search(pattern, line)
        if m:
            return m
    raise AssertionError(f"no line matching {pattern!r} in {''.join(seen)!r}")


def _through_router(args: list[str], scheme: str, keys: Path | None = None) -> None:
    """Start `hil router ARGS`, put loc/fix from one client (the localizer's identity with
    ``keys``) and take it in at another (the monitor's), then SIGTERM it: exit 0, no
    traceback."""
    proc = subprocess.Popen(
        hil_cmd("router", *args),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        loc = _read_line(proc, rf"listening on ({scheme}/127\.0\.0\.1:\d+)", 60.0).group(1)

        def client(identity: str) -> zenoh.Session:
            sec = None if keys is None else target_security({"secure": True}, keys, identity)
            return zenoh.open(zenoh_config(BusConfig(mode="client", connect=(loc,), security=sec)))

        a, b = client("localizer"), client("monitor")
        try:
            got: queue.SimpleQueue[bytes] = queue.SimpleQueue()
            sub = b.declare_subscriber("hil/auv1/loc/fix", lambda s: got.put(s.payload.to_bytes()))
            token = a.liveliness().declare_token("hil/auv1/alive/localizer")
            # A client's subscription reaches the publisher through the router once declared:
            # put until one arrives (no sleep guesses how long declaring takes).
            payload = None
            deadline = time.monotonic() + 30
            while payload is None and time.monotonic() < deadline:
                a.put("hil/auv1/loc/fix", b"through the router")
                try:
                    payload = got.get(timeout=0.2)
                except queue.Empty:
                    continue
            assert payload == b"through the router"
            assert _read_line(proc, r"localizer (alive)", 30.0).group(1) == "alive"
            token.undeclare()
            sub.undeclare()
        finally:
            a.close()
            b.close()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "Traceback" not in err, err
    assert "hil router: stopped" in out


@pytest.mark.multiproc
def test_router_carries_pub_sub_and_stops_cleanly_on_sigterm() -> None:
    _through_router(["--listen", "tcp/127.0.0.1:0"], "tcp")


@pytest.mark.multiproc
def test_secure_router_is_compose_s_router(tmp_path: Path) -> None:
    """With --keys: mutual TLS as the harness and the folder's policy, as compose's zenohd."""
    res = run_hil("keys", "init", str(tmp_path / "keys"))
    assert res.returncode == 0, res.stderr
    _through_router(["--keys", str(tmp_path / "keys"), "--listen", "tcp/127.0.0.1:0"], "tls",
                    tmp_path / "keys")  # fmt: skip


def test_router_refuses_to_listen_beyond_loopback_without_keys() -> None:
    res = run_hil("router", "--listen", "tcp/lab-pc.invalid:0")  # refused, never bound
    assert res.returncode == 2
    assert "give --keys DIR" in res.stderr and "Traceback" not in res.stderr
