"""`hil run --external`: a service replaced by an outside device (examples/external_daq.py).

Real processes over real Zenoh on 127.0.0.1 (multicast off). The example device runs as a
hardware-in-the-loop acoustic simulator (``--geometry truth``): it subscribes to the run's ship
and AUV truth and synthesises the hydrophone phases of the true geometry, so the loop closes
through it and the AUV can reach the cone.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from shared.names import SERVICES
from tests.bringup_util import (
    REPO,
    device,
    hil_cmd,
    run_hil,
    start_hil,
    stop,
    wait_run_json,
    wait_text,
)

pytestmark = pytest.mark.multiproc


def test_external_acquisition_device_closes_the_loop(tmp_path: Path, no_orphans: None) -> None:
    out = tmp_path / "run"
    launcher_log = tmp_path / "hil.log"
    launcher = start_hil(
        "run",
        "nominal",
        "--external",
        "acquisition",
        "--duration",
        "20",
        "--out",
        str(out),
        log=launcher_log,
    )
    try:
        locator = wait_run_json(out, launcher)
        info = json.loads((out / "run.json").read_text())
        assert info["prefix"] == "hil" and info["vehicle"] == "auv1"
        assert info["clock"] == "realtime"  # the CLI picks realtime for an external piece
        with device(
            "--connect", locator, "--geometry", "truth", log=tmp_path / "device.log"
        ) as dev:
            wait_text(launcher_log, "(realtime)", 60.0, launcher)  # the clock runs
            # The example device and the live run, watched from outside while it runs.
            with (
                open(tmp_path / "check.log", "wb") as clog,
                open(tmp_path / "mon.json", "wb") as mlog,
            ):
                check = subprocess.Popen(
                    hil_cmd("check", "acquisition", "--run", str(out), "--for", "3"),
                    cwd=REPO,
                    stdout=clog,
                    stderr=subprocess.STDOUT,
                )
                mon = subprocess.Popen(
                    hil_cmd("monitor", "--run", str(out), "--once", "3", "--json"),
                    cwd=REPO,
                    stdout=mlog,
                    stderr=subprocess.DEVNULL,
                )
                assert check.wait(timeout=60) == 0, (tmp_path / "check.log").read_text()
                assert mon.wait(timeout=60) == 0
            assert launcher.wait(timeout=120) == 0, launcher_log.read_text()
            # The launcher never stops it: the device leaves when the run token goes away.
            assert dev.wait(timeout=60) == 0, (tmp_path / "device.log").read_text()
    finally:
        stop(launcher)
    assert "(the run is over)" in (tmp_path / "device.log").read_text()
    report = (tmp_path / "check.log").read_text()
    assert "FAIL" not in report
    for what in (
        "acq/buffer decode",
        "acq/buffer rate",
        "acq/buffer shape",
        "acq/buffer seq",
        "acq/buffer windows",
        "acq/buffer clock",
    ):
        assert f"PASS  {what}" in report, report
    snap = json.loads((tmp_path / "mon.json").read_text())
    assert set(snap["alive"]) == set(SERVICES)
    rows = {r["key"]: r for r in snap["topics"]}
    buf = rows["hil/auv1/acq/buffer"]
    assert buf["errors"] == 0 and buf["gaps"] == 0
    assert 15.0 < buf["rate_hz"] < 25.0
    assert rows["hil/auv1/loc/fix"]["count"] > 0  # the localizer works on the device's buffers

    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["clock"] == "realtime"
    assert metrics["t_a_s"] is not None and metrics["t_a_s"] < 15.0, metrics
    acq = next(s for s in metrics["services"] if s["name"] == "acquisition")
    assert acq["external"] is True
    assert acq["published"] > 100  # read from the device's own status answer
    loc = next(s for s in metrics["services"] if s["name"] == "localizer")
    assert loc["external"] is False and loc["received"] > 100


def test_external_missing_is_named_and_wait_gives_up_cleanly(
    tmp_path: Path, no_orphans: None
) -> None:
    res = run_hil(
        "run",
        "nominal",
        "--external",
        "acquisition",
        "--wait",
        "4",
        "--out",
        str(tmp_path),
        timeout=90,
    )
    assert res.returncode == 1, res.stderr
    err = res.stderr
    assert "still waiting for external acquisition" in err  # said every 3 s, by name
    assert "hil/auv1/alive/acquisition" in err
    assert "gave up after 4 s (--wait) waiting for external acquisition" in err
    assert "Traceback" not in err
