"""A restarted service leaves no silent hole (issue 20, item 8).

While a killed plant is being restarted there is no AUV state. The series used to skip those
periods (20 rows missing, ``complete: true``); now each missing period is a row with NaN in the
AUV's columns and ``gap`` 1, metrics.json lists the gap (start, end, rows, service, reason),
the summary names it, and the metrics leave the gap's rows out (docs/results.md, "Gaps").
A series without a hole is written as before, without the ``gap`` column.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.harness.run_record import RunRecord
from hil.results import metrics
from hil.results.document import compute_metrics, metrics_document
from hil.results.series import (
    AUV_COLUMNS,
    GAP_COLUMN,
    SERIES_COLUMNS,
    build_series,
    find_holes,
    read_series_csv,
    write_series_csv,
)
from hil.results.summary import summary_table
from shared.protocol import AuvState, LinkStatus, ShipState
from tests.bringup_util import run_hil
from tests.conftest import scenario

DT = 0.05
DOWN = [
    {"t_s": 1.0, "service": "plant", "event": "down", "cause": "killed (SIGKILL)",
     "restart_at_s": 1.5},
    {"t_s": 1.5, "service": "plant", "event": "restarted", "tick": 30},
]  # fmt: skip


def messages(n: int = 61, missing: range = range(20, 30), jitter_s: float = 0.0) -> dict:
    """A lockstep run's messages: the AUV closes on a still ship, in the cone from 0.5 s; no
    AUV state for the ticks in ``missing`` (the plant was down)."""
    rng = np.random.default_rng(7)
    dts = rng.uniform(-jitter_s, jitter_s, n)
    auv = [
        AuvState(seq=k, t_s=k * DT + dts[k], x_m=3.0 - k * 0.04, y_m=0.5)
        for k in range(n)
        if k not in missing
    ]
    ship = [ShipState(seq=k, t_s=k * DT) for k in range(n)]
    link = [
        LinkStatus(seq=k, t_s=k * DT, in_cone=int(k >= 10), link_up=int(k >= 10 and k != 40))
        for k in range(n)
    ]
    return {"auv_truth": auv, "ship_truth": ship, "link": link}


def record(msgs: dict, events: list[dict[str, Any]]) -> RunRecord:
    return RunRecord(
        messages=msgs, statuses={}, pids={}, wall_s=1.0, sim_s=3.0, ticks=61,
        router_locator="tcp/127.0.0.1:1", service_events=events,
    )  # fmt: skip


def test_a_hole_is_filled_with_nan_rows_and_named() -> None:
    s = build_series(messages(), DT, 1.5 * DT, DOWN)
    assert len(s.t) == 61 and np.allclose(np.diff(s.t), DT)
    gap = s[GAP_COLUMN]
    assert gap.sum() == 10 and np.all(gap[20:30] == 1.0)
    for col in (*AUV_COLUMNS, "true_ex_m", "true_ey_m"):
        assert np.isnan(s[col][20:30]).all() and not np.isnan(s[col][gap == 0]).any(), col
    # The other topics' values are held as on any row: the ship went on.
    assert not np.isnan(s["ship_x_m"]).any() and s["in_cone"][25] == 1.0
    (g,) = s.gaps
    assert (g.start_s, g.end_s, g.rows, g.service) == (pytest.approx(1.0), pytest.approx(1.45),
                                                       10, "plant")  # fmt: skip
    assert g.reason == "plant down (killed (SIGKILL)) at 1.00 s, restarted at 1.50 s"


def test_a_hole_without_a_service_event_is_named_too() -> None:
    (g,) = build_series(messages(missing=range(40, 43)), DT, 1.5 * DT, ()).gaps
    assert g.rows == 3 and g.service == "plant" and "no AUV state recorded" in g.reason


def test_no_hole_no_gap_column_and_the_same_bytes(tmp_path: Path) -> None:
    msgs = messages(missing=range(0))
    with_grid, without = build_series(msgs, DT, 1.5 * DT, DOWN), build_series(msgs)
    assert with_grid.gaps == () and with_grid.known() is None
    assert with_grid.columns == SERIES_COLUMNS
    write_series_csv(tmp_path / "a.csv", with_grid)
    write_series_csv(tmp_path / "b.csv", without)
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()


def test_realtime_jitter_is_not_a_gap_but_a_long_hole_is() -> None:
    assert find_holes(np.array([0.0, 0.05, 0.17, 0.2]), DT, 3 * DT) == []
    assert find_holes(np.array([0.0, 0.05, 0.17, 0.2]), DT, 1.5 * DT) == [(1, 1)]
    s = build_series(messages(jitter_s=0.01), DT, 3 * DT, DOWN)
    assert [g.rows for g in s.gaps] == [10]


def test_metrics_leave_the_gap_out() -> None:
    sc = scenario("nominal", duration_s=3.0)
    msgs = messages()
    s = build_series(msgs, DT, 1.5 * DT, DOWN)
    m = compute_metrics(sc, s, msgs)
    known = s.known()
    assert known is not None
    holey = build_series(msgs)  # the rows that exist, as before
    ship = np.column_stack([holey["ship_x_m"], holey["ship_y_m"], holey["ship_heading_rad"]])
    auv = np.column_stack([holey["auv_x_m"], holey["auv_y_m"], holey["auv_psi_rad"]])
    rm = metrics.tracking_rmse(holey.t, ship, auv)
    assert m["rmse_x_m"] == pytest.approx(rm["x"]) and math.isfinite(m["rmse_x_m"])
    assert m["t_a_s"] == pytest.approx(0.5)
    # In the cone from 0.5 s to the end, 3.0 s; the gap's 0.5 s counts neither in nor out.
    assert m["time_in_cone_frac"] == pytest.approx(2.0 / 2.5, rel=1e-9)
    doc, _ = metrics_document(sc, record(msgs, DOWN))
    assert doc["complete"] is True
    assert doc["gaps"] == [g.as_dict() for g in s.gaps]
    assert doc["link_outage_s"] == pytest.approx(DT)  # the one tick with the link down
    text = summary_table(doc)
    assert "gap in the series" in text and "t = 1.00 - 1.45 s, 10 rows" in text


def test_time_in_cone_weights_unknown_samples_nothing() -> None:
    t = np.arange(6) * 1.0
    inside = np.array([1, 1, 0, 0, 1, 1], bool)
    known = np.array([1, 1, 0, 0, 1, 1], bool)
    assert metrics.time_in_cone_fraction(t, inside, known) == pytest.approx(1.0)
    assert metrics.time_in_cone_fraction(t, inside) == pytest.approx(3 / 5)
    with pytest.raises(ValueError, match="known"):
        metrics.time_in_cone_fraction(t, inside, np.zeros(6, bool))


# -- a real run: the plant killed at 2 s and restarted 0.5 s later -----------------------------
PLANT_RESTART = """
name: plant_restart_gap
description: plant killed at 2 s, restarted 0.5 s later
duration_s: 4.0
seed: 1
faults:
  services:
    plant: {kill_at_s: [2.0], restart: on-failure, restart_delay_s: 0.5}
"""


@pytest.mark.multiproc
def test_a_killed_and_restarted_plant_leaves_a_named_gap(tmp_path: Path, no_orphans: None) -> None:
    path = tmp_path / "plant_restart_gap.yaml"
    path.write_text(PLANT_RESTART, encoding="utf-8")
    res = run_hil("run", str(path), "--out", str(tmp_path / "run"), timeout=300)
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert doc["complete"] is True and doc["restarts"] == 1
    (g,) = doc["gaps"]
    assert g["service"] == "plant" and g["rows"] == 10, g
    assert g["start_s"] == pytest.approx(2.0) and g["end_s"] == pytest.approx(2.45)
    assert g["reason"] == "plant down (killed (SIGKILL)) at 2.00 s, restarted at 2.50 s"
    for k in ("rmse_x_m", "rmse_y_m", "rmse_theta_rad", "time_in_cone_frac"):
        assert math.isfinite(doc[k]), doc
    with open(tmp_path / "run" / "series.csv", newline="", encoding="utf-8") as f:
        header = next(csv.reader(f))
    assert header == [*SERIES_COLUMNS, GAP_COLUMN]
    s = read_series_csv(tmp_path / "run" / "series.csv")
    # Every period has its row: 0 .. 4 s, none missing.
    assert len(s.t) == 81 and np.allclose(np.diff(s.t), DT)
    hole = s[GAP_COLUMN] == 1.0
    assert hole.sum() == 10 and np.allclose(s.t[hole], 2.0 + DT * np.arange(10))
    assert np.isnan(s["auv_x_m"][hole]).all() and not np.isnan(s["auv_x_m"][~hole]).any()
    assert not np.isnan(s["ship_x_m"]).any()
    assert "gap in the series" in res.stdout and "plant down (killed (SIGKILL))" in res.stdout
