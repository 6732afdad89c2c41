"""`hil run` end to end: real service processes over real Zenoh on loopback.

Every test here starts the launcher (an embedded Zenoh router plus six service processes) and
checks, through the `no_orphans` fixture, that no service process outlives it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from hil.harness.launcher import run_scenario
from hil.harness.options import RunError, RunOptions
from hil.results.document import METRIC_KEYS
from hil.results.series import read_series_csv
from hil.studies.run import execute
from shared.bus import BusConfig, zenoh_config
from shared.names import SERVICES
from shared.protocol import TOPICS, AcqBuffer, Fix
from tests.conftest import CliRun, FakeBus, scenario, service_pids

pytestmark = pytest.mark.multiproc


def test_hil_run_nominal_pd_reaches_cone_and_stays(
    nominal_cli_run: tuple[CliRun, Path], no_orphans: None
) -> None:
    run, out = nominal_cli_run  # `hil run nominal --controller pd --out OUT` (conftest.py)
    proc = run.completed()
    assert proc.returncode == 0, proc.stderr
    assert "cone arrival t_a" in proc.stdout  # the summary table
    m = json.loads((out / "metrics.json").read_text())
    assert set(METRIC_KEYS) <= set(m)
    assert m["controller"] == "pd" and m["clock"] == "lockstep" and m["sim_s"] == 100.0
    assert m["t_a_s"] is not None and 3.0 <= m["t_a_s"] <= 8.0
    assert m["t_b_s"] is not None and m["t_b_s"] <= 10.0  # stays inside after entering
    assert m["time_in_cone_frac"] > 0.85
    assert m["restore_s"] is None  # no disturbance in nominal
    assert m["loc_rmse_m"] is not None and m["loc_rmse_m"] < 0.1
    assert m["bits_delivered"] > 1e9
    names = [s["name"] for s in m["services"]]
    assert names == list(SERVICES)
    for s in m["services"]:
        idle = s["name"] == "ship_modem"  # nothing to receive or ack without an offload
        assert s["pid"] > 0 and (idle or (s["published"] > 0 and s["received"] > 0)), s
        assert s["rejected"] == 0, s
    for f in ("series.csv", "figure.png", "scenario.json"):
        assert (out / f).stat().st_size > 0
    series = read_series_csv(out / "series.csv")
    assert len(series.t) == 2001  # one row per tick, t = 0 .. 100 s


def _run(tmp: Path, name: str, **changes: Any) -> tuple[dict[str, Any], Path]:
    sc = scenario("nominal", **changes)
    out = tmp / name
    doc = execute(sc, out, progress=False)
    return doc, out


def test_lockstep_is_deterministic_and_seed_matters(tmp_path: Path, no_orphans: None) -> None:
    a, out_a = _run(tmp_path, "a", duration_s=6.0, seed=11)
    b, out_b = _run(tmp_path, "b", duration_s=6.0, seed=11)
    c, out_c = _run(tmp_path, "c", duration_s=6.0, seed=12)

    def strip(d: dict[str, Any]) -> dict[str, Any]:
        d = dict(d)
        d.pop("wall_s")
        d["services"] = [{k: v for k, v in s.items() if k != "pid"} for s in d["services"]]
        return d

    assert strip(a) == strip(b)
    assert (out_a / "series.csv").read_bytes() == (out_b / "series.csv").read_bytes()
    sa, sc_ = read_series_csv(out_a / "series.csv"), read_series_csv(out_c / "series.csv")
    # A different seed changes the acoustic noise, hence the fixes and the path.
    assert not np.array_equal(sa["fix_ex_m"], sc_["fix_ex_m"])
    assert strip(a) != strip(c)


def test_realtime_run_is_sane(tmp_path: Path, no_orphans: None) -> None:
    doc, out = _run(tmp_path, "rt", duration_s=10.0, clock="realtime")
    assert doc["clock"] == "realtime"
    assert 9.0 <= doc["wall_s"] <= 14.0
    assert doc["t_a_s"] is not None and 3.0 <= doc["t_a_s"] <= 9.0
    assert doc["loc_rmse_m"] is not None and doc["loc_rmse_m"] < 0.3
    assert all(np.isfinite(doc[k]) for k in ("rmse_x_m", "rmse_y_m", "rmse_theta_rad"))
    series = read_series_csv(out / "series.csv")
    assert 150 <= len(series.t) <= 210  # about 20 AUV states per second
    for s in doc["services"]:
        idle = s["name"] == "ship_modem"  # nothing to ack without an offload
        assert (idle or s["published"] > 0) and s["rejected"] == 0, s


def _wait_for(pred: Any, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return False


def test_sigint_to_launcher_stops_everything(tmp_path: Path, no_orphans: None) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", "nominal", "--out", str(tmp_path / "int")],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert _wait_for(lambda: len(service_pids()) == len(SERVICES), 30), "not started"
        assert _wait_for(lambda: (tmp_path / "int" / "logs").exists(), 5)
        time.sleep(1.5)  # mid-run
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130
    assert "interrupted" in err and "stopped" in err
    assert _wait_for(lambda: not service_pids(), 10)


def test_service_sigkill_ends_run_with_clear_message(tmp_path: Path, no_orphans: None) -> None:
    sc = scenario("nominal", duration_s=100.0)
    errors: list[str] = []

    def kill_localizer(_locator: str) -> None:
        def later() -> None:
            time.sleep(1.0)
            for pid in service_pids():
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    if b"services.localizer" in f.read():
                        os.kill(pid, signal.SIGKILL)

        threading.Thread(target=later, daemon=True).start()

    try:
        run_scenario(sc, RunOptions(out_dir=tmp_path / "kill", progress=False,
                                    on_ready=kill_localizer))
    except RunError as exc:
        errors.append(str(exc))
    assert errors, "the run should fail when a service dies"
    assert "localizer" in errors[0] and "exit code -9" in errors[0]
    assert _wait_for(lambda: not service_pids(), 10)


def test_subscribers_reject_malformed_messages_and_go_on(tmp_path: Path,
                                                         no_orphans: None) -> None:
    sc = scenario("nominal", duration_s=4.0)
    good_buf = AcqBuffer(seq=1, t_s=0.05).encode()
    good_fix = Fix(seq=1, t_s=0.05, alpha_rad=1.0, beta_rad=1.0).encode()
    nan_fix = bytearray(good_fix)
    nan_fix[55:63] = np.float64(np.nan).tobytes()
    bad_version = bytearray(good_buf)
    bad_version[2] = 9
    bad_shape = bytearray(good_buf)
    bad_shape[42:44] = (499).to_bytes(2, "little")
    payloads = [good_buf[:10], bytes(bad_version), bytes(bad_shape), bytes(nan_fix)]
    sent: dict[str, int] = {}

    def inject(locator: str) -> None:
        session = zenoh.open(zenoh_config(BusConfig(mode="client", connect=(locator,))))
        names = ("ship_truth", "auv_truth", "beacon", "nav", "buffer", "fix", "thrust",
                 "telemetry", "frames", "transfer", "ack")
        # BLOCK, and only once every key has a subscriber: a put dropped under congestion, or
        # sent before the session has learnt the routes, would never reach the service.
        pubs = {n: session.declare_publisher(TOPICS[n].key("hil", "auv1"),
                                             congestion_control=zenoh.CongestionControl.BLOCK)
                for n in names}
        try:
            assert _wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 60)
            for name, pub in pubs.items():
                for p in payloads:
                    pub.put(p)
                sent[name] = len(payloads)
            time.sleep(0.5)  # let the transmit queue drain before the session closes
        finally:
            for pub in pubs.values():
                pub.undeclare()
            session.close()

    rec = run_scenario(sc, RunOptions(out_dir=tmp_path / "bad", progress=False,
                                      on_ready=inject))
    assert rec.ticks == 81  # the run went on to the end
    from hil.harness.dones import SERVICE_CLASSES

    for name, cls in SERVICE_CLASSES.items():
        st = rec.statuses[name]
        for topic in cls.INPUTS:
            if topic in sent:
                assert st["rejected_by_topic"].get(topic) == sent[topic], (name, topic, st)
        assert st["last_reject"] or not cls.INPUTS


def test_localizer_and_controller_never_subscribe_to_truth(monkeypatch: pytest.MonkeyPatch) -> None:
    """The declared inputs, and the keys the runtime really subscribes to, exclude truth."""
    from services.controller.service import ControllerService
    from services.localizer.service import LocalizerService
    from shared import runtime

    truth_keys = {t.key("hil", "auv1") for t in TOPICS.values() if t.truth}
    monkeypatch.setattr(runtime, "Bus", FakeBus)
    for cls in (LocalizerService, ControllerService):
        assert not [n for n in cls.INPUTS if TOPICS[n].truth], cls.NAME
        runtime.Runner(cls, cls.CONFIG(), BusConfig(), runtime.RuntimeConfig())
        subscribed = FakeBus.instances[-1].subscribed
        assert subscribed, cls.NAME
        assert not set(subscribed) & truth_keys, (cls.NAME, subscribed)
