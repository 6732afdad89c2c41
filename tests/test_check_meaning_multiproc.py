"""`hil check acquisition --recording`: the example device's wiring faults, found offline.

Real processes over real Zenoh on 127.0.0.1: a short lockstep run with examples/external_daq.py
as the acquisition device (truth geometry), recorded to MCAP and shadowed by the emulated twin
(``--shadow``); then ``hil check acquisition --recording FILE.mcap``. The correct device passes
(exit 0) and its twin never parts from it; each fault fails (exit 1) on a line that names it.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from hil.observe.mcap import read_mcap
from shared.protocol import Done, decode
from tests.bringup_util import REPO, device, run_hil, start_hil, stop, wait_run_json

pytestmark = pytest.mark.multiproc

FAULTS = [
    ((), None, None),
    (("--swap", "1,2"), "FAIL  acq wiring", "channels 1 and 2 swapped"),
]
"""The issue's acceptance pair; the other switches are diagnosed at unit level, on the
device's own publishing code (tests/test_external_daq_faults.py)."""


@contextmanager
def service(name: str, config: Path, log: Path) -> Iterator[subprocess.Popen[bytes]]:
    """An emulated service started by hand (standing for a device), stopped at the end."""
    with open(log, "wb") as f:
        proc = subprocess.Popen(
            [sys.executable, "-m", f"services.{name}", "--config", str(config)],
            cwd=REPO, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )  # fmt: skip
    try:
        yield proc
    finally:
        stop(proc)


def lockstep_run_with_device(tmp_path: Path, fault: tuple[str, ...]) -> tuple[Path, Path]:
    out, mcap = tmp_path / "run", tmp_path / "run.mcap"
    log = tmp_path / "hil.log"
    launcher = start_hil(
        "run", "nominal", "--external", "acquisition", "--clock", "lockstep", "--duration", "3",
        "--out", str(out), "--record", str(mcap), "--shadow", "--wait", "60", log=log,
    )  # fmt: skip
    try:
        locator = wait_run_json(out, launcher)
        with device(
            "--connect", locator, "--lockstep", "--geometry", "truth", *fault,
            log=tmp_path / "device.log",
        ):  # fmt: skip
            assert launcher.wait(timeout=180) == 0, log.read_text()
    finally:
        stop(launcher)
    return out, mcap


@pytest.mark.parametrize("fault,line,words", FAULTS, ids=["correct", "swap12"])
def test_device_faults_are_named_offline(
    tmp_path: Path, no_orphans: None, fault: tuple[str, ...], line: str | None, words: str | None
) -> None:
    out, mcap = lockstep_run_with_device(tmp_path, fault)
    res = run_hil("check", "acquisition", "--recording", str(mcap))
    report = res.stdout
    shadow = json.loads((out / "shadow.json").read_text())
    samples = shadow["services"]["acquisition"]["buffer"]["fields"]["samples"]
    assert (out / "shadow.png").stat().st_size > 0
    assert samples["max_abs"] is not None
    if line is None:
        assert res.returncode == 0, report + res.stderr
        assert "FAIL" not in report
        assert "PASS  acq bearing vs truth" in report and "PASS  acq wiring" in report
        # Judged against the Cramer-Rao bound at the buffers' SNR, not a fixed distance.
        assert "PASS  acq range vs truth" in report and "sigma of the CRB" in report
        assert samples["first_part_s"] is None, samples  # the twin never parts from it
        # The contract's Done rule holds for the emulated services: tick 0 included, header
        # seq = tick, t_s = tick * T_c.
        rec = read_mcap(mcap)
        dones = [decode(m.data, Done) for m in rec.by_suffix("clock/done/plant")]
        assert dones[0].tick == 0
        assert all(d.seq == d.tick and abs(d.t_s - 0.05 * d.tick) < 1e-9 for d in dones)
        assert set(json.loads((out / "run.json").read_text())) >= {"locator", "clock", "pid"}
    else:
        assert res.returncode == 1, report + res.stderr
        hit = [ln for ln in report.splitlines() if ln.startswith(line)]
        assert hit and words in hit[0], report
        assert samples["first_part_s"] is not None, samples  # the twin parts at once


def test_shadow_twin_of_an_emulated_device_never_parts(tmp_path: Path, no_orphans: None) -> None:
    """The emulated controller started by hand as the 'external' device: its twin, fed the same
    inputs, must give exactly its commands (the twin lags and is held to the lockstep rule)."""
    out, log = tmp_path / "run", tmp_path / "hil.log"
    launcher = start_hil(
        "run", "nominal", "--external", "controller", "--clock", "lockstep", "--duration", "4",
        "--out", str(out), "--shadow", "--wait", "60", log=log,
    )  # fmt: skip
    try:
        wait_run_json(out, launcher)
        cfg = out / "config" / "controller.json"
        deadline = time.monotonic() + 30
        while not cfg.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        with service("controller", cfg, tmp_path / "controller.log"):
            assert launcher.wait(timeout=180) == 0, log.read_text()
    finally:
        stop(launcher)
    report = json.loads((out / "shadow.json").read_text())["services"]["controller"]["thrust"]
    assert report["n_paired"] >= 40
    for name, f in report["fields"].items():
        assert f["max_abs"] == 0.0 and f["first_part_s"] is None, (name, f)
    assert "shadow controller  thrust.tau_surge_n" in log.read_text()
