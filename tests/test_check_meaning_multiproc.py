"""`hil check acquisition --recording`: the example device's wiring faults, found offline.

Real processes over real Zenoh on 127.0.0.1: a short lockstep run with examples/external_daq.py
as the acquisition device (truth geometry), recorded to MCAP and shadowed by the emulated twin
(``--shadow``); then ``hil check acquisition --recording FILE.mcap``. The correct device passes
(exit 0) and its twin never parts from it; each fault fails (exit 1) on a line that names it.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.record import read_mcap
from shared.protocol import Done, decode
from tests.bringup_util import device, run_hil, start_hil, stop, wait_run_json

pytestmark = pytest.mark.multiproc

FAULTS = [
    ((), None, None),
    (("--swap", "1,2"), "FAIL  acq wiring", "channels 1 and 2 swapped"),
]
"""The issue's acceptance pair; the other switches are diagnosed at unit level, on the
device's own publishing code (tests/test_external_daq_faults.py)."""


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
