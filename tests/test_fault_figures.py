"""Figures and summaries show faults: kills, restarts, blackouts and watchdog trips on the time
axes, restarts / watchdog trips / link outage in the run summary, sweep.png from zero, and
`hil compare`'s warning when its duration is not the paper's."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import pytest

from hil.harness.scenario import load_scenario
from hil.results.figures import fault_marks, mark_faults, plot_runs
from hil.results.series import SERIES_COLUMNS, Series
from hil.results.summary import summary_table
from hil.studies.compare import duration_note, summary_text
from hil.studies.sweep import plot_sweep
from shared.protocol import ControlMode

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def _series(n: int = 200, safe: tuple[int, int] | None = (60, 80)) -> Series:
    t = np.arange(1, n + 1) * 0.05
    data = {c: np.zeros(n) for c in SERIES_COLUMNS}
    data["t_s"] = t
    data["d_m"] = np.full(n, 6.0)
    data["bitrate_bps"] = np.full(n, 1e7)
    if safe is not None:
        data["mode"][safe[0] : safe[1]] = float(ControlMode.SAFE)
    return Series(data)


EVENTS = [
    {"t_s": 4.0, "service": "localizer", "event": "down", "cause": "killed"},
    {"t_s": 5.0, "service": "localizer", "event": "restarted", "tick": 100},
]


def test_fault_marks_collects_every_kind() -> None:
    sc = load_scenario("faults_bursts")  # a 2 s blackout on the fixes
    marks = fault_marks(sc, {"pd": _series()}, EVENTS)
    assert marks["blackout"] and all(t1 - t0 == pytest.approx(2.0) for t0, t1 in marks["blackout"])
    assert marks["kill"] == [(4.0, 4.0)] and marks["restart"] == [(5.0, 5.0)]
    assert marks["watchdog"] == [pytest.approx((3.05, 4.0))]
    # Without the launcher's events, the planned kills of the scenario.
    planned = fault_marks(load_scenario("faults_restart"), {"pd": _series(safe=None)})
    assert planned["kill"] == [(40.0, 40.0)] and planned["watchdog"] == []


def test_every_time_axis_gets_the_marks_with_one_legend_entry_each() -> None:
    sc = load_scenario("faults_bursts")
    fig, a = plt.subplots()
    try:
        mark_faults(a, sc, {"pd": _series()}, EVENTS)
        labels = [h.get_label() for h in a.get_legend_handles_labels()[0]]
    finally:
        plt.close(fig)
    assert sorted(labels) == sorted(
        ["blackout", "service killed", "service restarted", "watchdog (SAFE)"]
    )


def test_plot_runs_with_events_writes_the_figure(tmp_path: Path) -> None:
    path = tmp_path / "figure.png"
    plot_runs(path, {"pd": _series()}, load_scenario("faults_restart"), "t", events=EVENTS)
    assert path.stat().st_size > 10_000


def _doc(**extra: Any) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "controller": "pd", "clock": "lockstep", "seed": 1, "t_a_s": 3.0, "t_b_s": 3.5,
        "restore_s": None, "rmse_x_m": 0.1, "rmse_y_m": 0.2, "rmse_theta_rad": 0.01,
        "time_in_cone_frac": 0.9, "bits_delivered": 1e8, "mean_bitrate_bps": 1e7,
        "loc_rmse_m": 0.05, "sim_s": 10.0, "wall_s": 2.0, "services": [],
    }  # fmt: skip
    doc.update(extra)
    return doc


def test_summary_shows_restarts_watchdog_trips_and_link_outage() -> None:
    text = summary_table(_doc(restarts=1, watchdog_trips=3, link_outage_s=1.25))
    assert "restarts / watchdog trips  1 / 3" in text
    assert "link outage after t_a" in text and "1.25 s" in text
    assert "restarts / watchdog trips  - / -" in summary_table(_doc())  # older metrics.json


def test_compare_says_when_the_duration_is_not_the_papers() -> None:
    sc = load_scenario("nominal")
    assert duration_note(sc) is None
    short = sc.with_overrides(duration_s=12.0)
    note = duration_note(short)
    assert note is not None and "12 s" in note and "100 s" in note
    docs = {"pd": _doc(), "mpc": _doc(controller="mpc")}
    assert note in summary_text(short, docs)
    assert "note:" not in summary_text(sc, docs)


def test_sweep_axes_start_at_zero(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    stat = {"mean": 0.495, "min": 0.49, "max": 0.5}
    rows = [
        {"controller": "pd", "values": [("faults.topics.buffer.drop_p", x)], "m": stat}
        for x in (0.0, 0.1, 0.2)
    ]
    figs: list[Any] = []
    monkeypatch.setattr(plt, "close", figs.append)  # keep the figure to look at its axes
    plot_sweep(tmp_path / "sweep.png", rows, ["faults.topics.buffer.drop_p"], ["m"])
    lo, hi = figs[0].axes[0].get_ylim()
    matplotlib.pyplot.close("all")
    assert lo <= 0.0 < 0.5 <= hi
