"""Fault scenarios end to end: real service processes over real Zenoh on loopback.

The runs are shortened (``duration_s``) to what each claim needs; the example scenarios in
``hil/scenarios/faults_*.yaml`` are used as they are otherwise.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.commands.common import tool_auth_of
from hil.harness.launcher import run_scenario
from hil.harness.options import RunOptions
from hil.harness.scenario import Scenario, load_scenario
from hil.observe.fault import request
from hil.results.document import metrics_document
from hil.results.series import Series, read_series_csv
from hil.studies.run import execute
from services.modem.core import solve_cone
from shared.faults import parse_spec
from shared.names import SERVICES
from shared.protocol import ControlMode
from tests.conftest import scenario

pytestmark = pytest.mark.multiproc

SCENARIOS = Path(__file__).parents[1] / "hil" / "scenarios"


def fault_scenario(name: str, **changes: Any) -> Scenario:
    return replace(load_scenario(str(SCENARIOS / f"faults_{name}.yaml")), **changes)


def run(sc: Scenario, out: Path) -> tuple[dict[str, Any], Series]:
    doc = execute(sc, out, progress=False)
    return doc, read_series_csv(out / "series.csv")


def window(s: Series, col: str, t0: float, t1: float) -> np.ndarray:
    sel = (s.t >= t0) & (s.t < t1)
    return np.asarray(s[col][sel])


def test_30pct_buffer_drop_still_reaches_the_cone_and_stays(
    tmp_path: Path, no_orphans: None
) -> None:
    doc, s = run(fault_scenario("drop", duration_s=40.0), tmp_path / "drop")
    f = doc["faults"]["buffer"]
    assert f["sent"] == 800 and f["dropped"] + f["put"] == f["sent"]
    assert 0.25 < f["dropped"] / f["sent"] < 0.35
    loc = next(x for x in doc["services"] if x["name"] == "localizer")
    assert loc["rejected"] == 0
    assert doc["t_a_s"] is not None and doc["t_a_s"] < 10.0
    assert doc["t_b_s"] is not None and doc["t_b_s"] < 12.0  # reaches the cone and stays
    assert window(s, "in_cone", doc["t_b_s"], 40.0).all()
    assert doc["time_in_cone_frac"] > 0.7


def test_200ms_fix_latency_is_stable_but_costs_time_in_cone(
    tmp_path: Path, no_orphans: None
) -> None:
    nominal, _ = run(scenario("nominal", duration_s=40.0), tmp_path / "nominal")
    late, s_late = run(fault_scenario("latency", duration_s=40.0), tmp_path / "latency")
    assert late["faults"]["fix"]["delayed"] == late["faults"]["fix"]["sent"] > 700
    # stable: it arrives, stays inside, and the link length stays well under d_C
    d_c = solve_cone(load_scenario("nominal").modem.optical).d_c_m
    assert late["t_b_s"] is not None and late["t_b_s"] < 10.0
    assert window(s_late, "d_m", late["t_b_s"], 40.0).max() < 0.6 * d_c
    assert late["watchdog_trips"] == 0  # late fixes still come every period
    # ...but measurably worse than nominal with the same seed. After arrival the share in
    # the cone is saturated (both stay inside), so the difference is the later arrival,
    # and the tracking error is larger.
    assert late["t_a_s"] > nominal["t_a_s"]
    assert late["time_in_cone_frac"] < nominal["time_in_cone_frac"]
    rmse = lambda m: np.hypot(m["rmse_x_m"], m["rmse_y_m"])  # noqa: E731
    assert rmse(late) > rmse(nominal)


def test_bursts_and_blackout_on_fixes_trip_the_watchdog_then_recover(
    tmp_path: Path, no_orphans: None
) -> None:
    doc, s = run(fault_scenario("bursts", duration_s=30.0), tmp_path / "bursts")
    f = doc["faults"]["fix"]
    assert f["blackout_dropped"] == 40 and f["burst_dropped"] > 0
    assert doc["watchdog_trips"] >= 1
    # the controller goes SAFE in the blackout [20, 22) s (after watchdog_s = 0.5 s) ...
    assert (window(s, "mode", 20.6, 22.0) == ControlMode.SAFE).all()
    # ... and tracks again once fixes come back; the link is up at the end
    assert (window(s, "mode", 22.5, 30.0) != ControlMode.SAFE).mean() > 0.9
    assert window(s, "link_up", 25.0, 30.0).all()
    assert doc["link_outage_s"] is not None and doc["link_outage_s"] < 5.0


def test_localizer_killed_at_40s_and_restarted_rejoins_the_run(
    tmp_path: Path, no_orphans: None
) -> None:
    doc, s = run(fault_scenario("restart", duration_s=50.0), tmp_path / "restart")
    assert doc["restarts"] == 1 and doc["restarts_by_service"] == {"localizer": 1}
    assert [(e["service"], e["event"], e["t_s"]) for e in doc["service_events"]] == [
        ("localizer", "down", 40.0),
        ("localizer", "restarted", 41.0),
    ]
    # 1 s without the localizer: 20 fixes fewer, summed over both incarnations
    assert doc["faults"]["fix"]["sent"] == doc["faults"]["buffer"]["sent"] - 20
    assert doc["watchdog_trips"] == 1
    assert (window(s, "mode", 40.6, 41.0) == ControlMode.SAFE).all()
    assert (window(s, "mode", 41.1, 50.0) == ControlMode.PD).all()  # the new one's fixes
    assert window(s, "fix_valid", 41.1, 50.0).all()
    assert window(s, "link_up", 42.0, 50.0).all()  # the link is restored
    # the run completed every tick
    assert s.t[-1] == pytest.approx(50.0)


def test_same_fault_scenario_and_seed_give_the_same_run(tmp_path: Path, no_orphans: None) -> None:
    sc = fault_scenario("mixed", duration_s=20.0)
    # and a restart of the controller: the plant waits for its done of the previous tick
    kill = parse_spec({"services": {"controller": {"kill_at_s": [12.0], "restart_delay_s": 0.5}}})
    sc = replace(sc, faults=replace(sc.faults, services=kill.services))
    a, _ = run(sc, tmp_path / "a")
    b, _ = run(sc, tmp_path / "b")
    varying = {"wall_s", "services"}
    assert {k: v for k, v in a.items() if k not in varying} == {
        k: v for k, v in b.items() if k not in varying
    }
    assert (tmp_path / "a" / "series.csv").read_bytes() == (
        tmp_path / "b" / "series.csv"
    ).read_bytes()
    f = a["faults"]
    assert f["buffer"]["reordered"] > 0 and f["buffer"]["corrupted"] > 0
    assert f["nav"]["duplicated"] > 0 and f["telemetry"]["dropped"] > 0
    # truncated buffers are put and counted, and rejected by the localizer's decoder
    loc = next(x for x in a["services"] if x["name"] == "localizer")
    assert loc["rejected"] == f["buffer"]["corrupted"]
    assert a["restarts_by_service"] == {"controller": 1}


def test_hil_fault_changes_a_running_emulation(tmp_path: Path, no_orphans: None) -> None:
    sc = scenario("nominal", duration_s=30.0)
    out = tmp_path / "live"
    replies: dict[str, list[dict[str, Any]]] = {}

    def fix_counts(locator: str) -> dict[str, Any]:
        listing = request(locator, "hil", "auv1", {"op": "list"}, own=own[0])
        replies["list"] = listing
        loc = [r for r in listing if r.get("service") == "localizer"]
        return loc[0]["topics"]["fix"]["counts"] if loc else {}

    own: list[tuple[str, bytes] | None] = []

    def on_ready(locator: str) -> None:
        info = json.loads((out / "run.json").read_text())
        assert info["locator"] == locator
        own.append(tool_auth_of(info))  # the run's control answers only its own tools
        # Before the clock starts, so the loss begins at t = 5 s of simulated time.
        replies["set"] = request(
            locator,
            "hil",
            "auv1",
            {"op": "set", "topic": "fix", "impairment": {"t_from_s": 5.0, "drop_p": 1.0}},
            own=own[0],
        )

        def later() -> None:
            deadline = time.monotonic() + 60.0
            while fix_counts(locator).get("dropped", 0) < 20 and time.monotonic() < deadline:
                time.sleep(0.1)  # at least 1 s of lost fixes: longer than the watchdog
            replies["clear"] = request(
                locator, "hil", "auv1", {"op": "clear", "topic": "fix"}, own=own[0]
            )

        threading.Thread(target=later, daemon=True).start()

    rec = run_scenario(sc, RunOptions(out_dir=out, progress=False, on_ready=on_ready))
    doc, _ = metrics_document(sc, rec)
    assert len(replies["set"]) == len(SERVICES)  # every service answered ...
    assert [r["service"] for r in replies["set"] if r.get("applied")] == ["localizer"]  # one did
    listing = {r["service"]: r for r in replies["list"]}
    assert listing["localizer"]["topics"]["fix"]["rules"][0]["drop_p"] == 1.0
    assert [r["service"] for r in replies["clear"] if r.get("applied")] == ["localizer"]
    events = [e for e in doc["fault_events"] if e["service"] == "localizer"]
    assert [e["op"] for e in events] == ["set", "clear"]
    assert events[0]["t_sim_s"] is None  # set before the first step
    assert events[1]["t_sim_s"] >= 5.95 and events[1]["wall_time"] > events[0]["wall_time"]
    f = doc["faults"]["fix"]
    assert f["dropped"] >= 20 and f["put"] > 100  # lost in between, flowing before and after
    assert f["put"] + f["dropped"] == f["sent"]
    assert doc["watchdog_trips"] >= 1


def test_realtime_blackout_trips_the_watchdog_in_wall_time(
    tmp_path: Path, no_orphans: None
) -> None:
    faults = parse_spec(
        {
            "topics": {
                "fix": {"blackouts": [[7.0, 9.0]]},
                "nav": {"latency_ms": 30.0, "jitter_ms": 10.0},
            }
        }
    )
    sc = scenario("nominal", duration_s=12.0, clock="realtime", faults=faults)
    doc, s = run(sc, tmp_path / "rt")
    f = doc["faults"]
    assert 35 <= f["fix"]["blackout_dropped"] <= 45  # 2 s of 20 Hz fixes, wall clock
    assert f["nav"]["delayed"] == f["nav"]["sent"] > 150
    assert doc["watchdog_trips"] >= 1  # the controller's idle step sees time pass
    assert (window(s, "mode", 7.7, 8.9) == ControlMode.SAFE).mean() > 0.9
    assert (window(s, "mode", 9.6, 12.0) == ControlMode.SAFE).mean() < 0.1
