"""A plant SIGKILLed from outside in a lockstep run with ``restart: on-failure`` is restarted
and the run completes (issue 12: it used to stall after the restart, "plant not alive").

The restarted plant starts integrating at its rejoining tick from the last recorded pose; it
used to integrate from t = 0 and publish one track of every sub-step since the start, a message
too big for the decoder that blocked the process in its first put.
"""

from __future__ import annotations

import os
import signal
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh

from hil.harness.launcher import run_scenario
from hil.harness.options import RunOptions
from hil.results.document import metrics_document
from shared.bus import BusConfig, query_json, zenoh_config
from shared.faults import FaultSpec, ServiceFault
from shared.protocol import TOPICS, ClockTick, decode, status_key
from tests.conftest import scenario

pytestmark = pytest.mark.multiproc


def test_plant_killed_from_outside_is_restarted_and_the_run_completes(
    tmp_path: Path, no_orphans: None
) -> None:
    faults = FaultSpec(services={"plant": ServiceFault(restart="on-failure", restart_delay_s=0.2)})
    sc = scenario("nominal", duration_s=8.0, faults=faults)
    killed: list[int] = []
    state: dict[str, zenoh.Session] = {}

    def kill_plant(session: zenoh.Session) -> None:
        st = query_json(session, status_key("hil", "auv1", "plant"), 5.0)
        pid = int(st[0]["pid"])
        os.kill(pid, signal.SIGKILL)
        killed.append(pid)

    def on_tick(sample: zenoh.Sample) -> None:
        k = decode(sample.payload.to_bytes(), ClockTick).tick
        # At 6.5 s: 1300 sub-steps since t = 0. Killed from another thread (the status
        # query needs Zenoh's thread).
        if k == 130 and not killed:
            threading.Thread(target=kill_plant, args=(state["s"],), daemon=True).start()

    def on_ready(locator: str) -> None:
        cfg = BusConfig(mode="client", connect=(locator,))
        state["s"] = s = zenoh.open(zenoh_config(cfg))
        state["sub"] = s.declare_subscriber(TOPICS["tick"].key("hil", "auv1"), on_tick)

    try:
        rec = run_scenario(
            sc, RunOptions(out_dir=tmp_path / "run", progress=False, on_ready=on_ready)
        )
    finally:
        if "s" in state:
            state["s"].close()
    assert killed, "the plant was never killed"
    assert rec.restarts == {"plant": 1}
    events = [(e["service"], e["event"]) for e in rec.service_events]
    assert events == [("plant", "down"), ("plant", "restarted")]
    doc, series = metrics_document(sc, rec)
    assert doc["complete"] is True
    # It resumed where the vehicle was, not at the start pose: no jump in the AUV's track
    # (over the rows with a state: those of the gap while it was down are NaN).
    x = series["auv_x_m"][series["gap"] < 0.5]
    step = abs(x[1:] - x[:-1]).max()
    assert step < 0.2, step
    # The periods it was down are rows of a named gap, not missing rows (issue 20, item 8).
    assert np.allclose(np.diff(series.t), sc.dt_s)
    (gap,) = doc["gaps"]
    assert gap["service"] == "plant" and gap["rows"] == series["gap"].sum() >= 1
    assert "plant down" in gap["reason"] and "restarted at" in gap["reason"]
    assert rec.statuses["plant"]["pid"] != killed[0]
