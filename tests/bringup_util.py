"""Helpers of the bring-up tests: `hil` and the example device as real processes, cleaned up."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEVICE = REPO / "examples" / "external_daq.py"


def hil_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "hil", *args]


def run_hil(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    """Run `hil ARGS` to completion (from the repository root)."""
    return subprocess.run(
        hil_cmd(*args), cwd=REPO, capture_output=True, text=True, timeout=timeout, check=False
    )


def start_hil(*args: str, log: Path) -> subprocess.Popen[bytes]:
    """Start `hil ARGS` in the background; stdout and stderr go to ``log``."""
    with open(log, "wb") as f:
        return subprocess.Popen(
            hil_cmd(*args), cwd=REPO, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
        )


def wait_run_json(out: Path, proc: subprocess.Popen[bytes], timeout: float = 60.0) -> str:
    """The locator from ``out/run.json`` once the launcher has written it."""
    path = out / "run.json"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            try:
                return str(json.loads(path.read_text())["locator"])
            except (ValueError, KeyError):
                pass
        if proc.poll() is not None:
            raise AssertionError(f"hil exited ({proc.returncode}) before writing {path}")
        time.sleep(0.05)
    raise AssertionError(f"{path} did not appear within {timeout} s")


def wait_text(path: Path, text: str, timeout: float, proc: subprocess.Popen[bytes]) -> None:
    """Wait until ``text`` appears in the file ``path`` (a process's log)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(f"{text!r} not in {path}:\n{path.read_text(errors='replace')}")


@contextmanager
def device(*args: str, log: Path) -> Iterator[subprocess.Popen[bytes]]:
    """examples/external_daq.py ARGS as a process, stopped (SIGTERM, then SIGKILL) at the end."""
    with open(log, "wb") as f:
        proc = subprocess.Popen(
            [sys.executable, str(DEVICE), *args],
            cwd=REPO,
            stdout=f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    try:
        yield proc
    finally:
        stop(proc)


def stop(proc: subprocess.Popen[bytes], timeout: float = 10.0) -> None:
    """SIGTERM ``proc`` (which this test started), SIGKILL it if it does not exit."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=timeout)
