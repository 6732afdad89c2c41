"""Lockstep liveness: a service that is alive but slow is waited for, not given up on.

A service stopped with SIGSTOP for 3 s (its process and its Zenoh links still there) holds the
clock; after SIGCONT the run goes on and gives the same series, bit for bit, as the in-process
reference. A service that is silent beyond ``stall_timeout_s`` still stops the run, naming it.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hil.harness.inproc import run_inproc
from hil.harness.launcher import run_scenario
from hil.harness.options import RunError, RunOptions
from hil.harness.scenario import apply_cli, load_scenario
from hil.results.series import SERIES_COLUMNS, build_series
from tests.conftest import service_pids


def _pid_of(name: str) -> int:
    for pid in service_pids():
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().split(b"\0")
        except OSError:
            continue
        if f"services.{name}".encode() in cmd:
            return pid
    raise AssertionError(f"no process of {name} found")


def _pause(name: str, after_s: float, for_s: float, log: list[str]) -> threading.Thread:
    """A thread that SIGSTOPs ``name`` ``after_s`` from now and SIGCONTs it ``for_s`` later."""

    def run() -> None:
        time.sleep(after_s)
        pid = _pid_of(name)
        os.kill(pid, signal.SIGSTOP)
        log.append("stopped")
        try:
            time.sleep(for_s)
        finally:
            with contextlib.suppress(ProcessLookupError):  # the run may have ended it
                os.kill(pid, signal.SIGCONT)
            log.append("continued")

    th = threading.Thread(target=run, daemon=True)
    return th


@pytest.mark.multiproc
def test_sigstop_for_3_s_is_waited_for_and_gives_the_same_series(
    out_dir: Path, no_orphans: None, capsys: pytest.CaptureFixture[str]
) -> None:
    # 10 s: the pause (0.3 s of wall time after the clock starts, a second or two of
    # simulated time at most) falls well inside the run, and the clock is held meanwhile.
    sc = apply_cli(load_scenario("nominal"), "pd", "lockstep", 4, 10.0)
    events: list[str] = []
    pauser = _pause("localizer", 0.3, 3.0, events)
    opts = RunOptions(out_dir=out_dir, progress=True, on_ready=lambda _loc: pauser.start())
    rec = run_scenario(sc, opts)
    pauser.join(timeout=10)
    assert events == ["stopped", "continued"]
    assert rec.wall_s > 3.0  # the clock waited for the stopped service
    ref = run_inproc(sc)
    assert rec.ticks == ref.ticks
    s_ref, s_run = build_series(ref.messages), build_series(rec.messages)
    for col in SERIES_COLUMNS:
        assert np.array_equal(s_ref[col], s_run[col], equal_nan=True), col
    err = capsys.readouterr().err
    assert "waiting for localizer" in err  # the progress line named who was slow


@pytest.mark.multiproc
def test_a_service_silent_beyond_the_limit_stops_the_run(out_dir: Path, no_orphans: None) -> None:
    sc = apply_cli(load_scenario("nominal"), "pd", "lockstep", 4, 30.0)
    sc = sc.with_overrides(stall_timeout_s=1.5)
    events: list[str] = []
    pauser = _pause("controller", 0.2, 6.0, events)
    opts = RunOptions(out_dir=out_dir, progress=False, on_ready=lambda _loc: pauser.start())
    with pytest.raises(RunError, match=r"no done from controller within 1.5 s"):
        run_scenario(sc, opts)
    pauser.join(timeout=10)
