"""A service run by hand (or by a container runtime) stops cleanly on SIGTERM and on SIGINT.

Each service is started on its own, as `python -m services.<name>` with a loopback listener and
no peers, and signalled once it has said it is up: it must close its session, log that it
stopped and exit 0 (not die of the signal in one of numpy's or Zenoh's threads: exit 143).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from shared.names import SERVICES

pytestmark = pytest.mark.multiproc


def _wait_for_text(path: Path, text: str, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if text in path.read_text(errors="replace"):
            return True
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_every_service_exits_0_on_a_stop_signal(
    tmp_path: Path, no_orphans: None, sig: signal.Signals
) -> None:
    procs: dict[str, tuple[subprocess.Popen[bytes], Path]] = {}
    try:
        for name in SERVICES:
            log = tmp_path / f"{name}.log"
            with log.open("wb") as f:
                procs[name] = (
                    subprocess.Popen(
                        [sys.executable, "-m", f"services.{name}", "--mode", "peer",
                         "--listen", "tcp/127.0.0.1:0", "--clock", "realtime",
                         "--start", "immediately"],
                        stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                    ),
                    log,
                )
        for name, (_p, log) in procs.items():
            assert _wait_for_text(log, f"{name} up (realtime clock)", 60.0), log.read_text()
        for p, _log in procs.values():
            p.send_signal(sig)
        for name, (p, log) in procs.items():
            code = p.wait(timeout=20.0)
            text = log.read_text(errors="replace")
            assert code == 0, (name, code, text[-1500:])
            assert f"{name} stopped" in text, (name, text[-1500:])
    finally:
        for p, _log in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
