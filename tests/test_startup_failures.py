"""Start-up failures surface at once, and a service honours SIGTERM at every stage of start-up.

Real processes: a service whose WAV file is missing exits non-zero with the reason (it used to
hang with its Zenoh session open and ignore SIGTERM); `hil run` names the failing service, its
exit code and its last log lines as soon as it exits; a client service whose router is not up
keeps retrying and still stops on SIGTERM. The dead endpoint is a Unix socket path in the
test's own folder (no port is guessed).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.bringup_util import REPO, run_hil, stop

pytestmark = pytest.mark.multiproc


def _missing_wav_scenario(tmp: Path) -> Path:
    path = tmp / "wav.yaml"
    path.write_text(
        "name: wav_missing\nduration_s: 2.0\n"
        f"acquisition:\n  source: wav\n  wav_path: {tmp / 'missing.wav'}\n",
        encoding="utf-8",
    )
    return path


def test_service_exits_nonzero_when_its_wav_file_is_missing(tmp_path: Path) -> None:
    cfg = tmp_path / "acq.yaml"
    cfg.write_text(f"service:\n  source: wav\n  wav_path: {tmp_path / 'missing.wav'}\n")
    res = subprocess.run(
        [sys.executable, "-m", "services.acquisition", "--config", str(cfg), "--mode", "peer",
         "--listen", "tcp/127.0.0.1:0", "--clock", "realtime"],
        cwd=REPO, capture_output=True, text=True, timeout=60, check=False,
    )
    assert res.returncode == 1, res.stderr
    assert "missing.wav" in res.stderr and "does not exist" in res.stderr


def test_launcher_names_the_failed_service_at_once(tmp_path: Path, no_orphans: None) -> None:
    res = run_hil("run", str(_missing_wav_scenario(tmp_path)), "--out", str(tmp_path / "out"),
                  timeout=120)
    assert res.returncode == 1, res.stderr
    err = res.stderr
    first = err.splitlines()[0]
    assert "lockstep clock (scenario 'wav_missing'" in first, first
    assert "service acquisition (exit code 1) died while starting" in err, err
    assert "missing.wav" in err  # the service's own last log lines, not just "see the log"
    assert "gave up after" not in err  # it did not wait for the start-up timeout


def test_external_run_says_which_clock_and_why(tmp_path: Path, no_orphans: None) -> None:
    res = run_hil("run", "nominal", "--external", "acquisition", "--wait", "1", "--out",
                  str(tmp_path / "out"), timeout=90)
    assert res.returncode == 1, res.stderr  # nobody came: gave up after 1 s
    first = res.stderr.splitlines()[0]
    assert "realtime clock (the default with --external" in first, first


def test_client_service_retries_until_sigterm(tmp_path: Path) -> None:
    log = tmp_path / "localizer.log"
    sock = tmp_path / "nobody.sock"
    with log.open("wb") as f:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.localizer", "--mode", "client", "--connect",
             f"unixsock-stream/{sock}", "--clock", "realtime"],
            cwd=REPO, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )
    try:
        deadline = time.monotonic() + 60.0
        while "retrying until it answers" not in log.read_text(errors="replace"):
            assert proc.poll() is None, log.read_text()  # it keeps trying, it does not exit
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30.0) == 0, log.read_text()
        assert "stopped before it was connected" in log.read_text()
    finally:
        stop(proc)
