"""`hil report`: the figures of `hil run`, recomputed from a recording."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from hil.observe.mcap import write_messages
from hil.results.report import ReportError, report
from hil.studies.run import execute
from tests.bringup_util import run_hil
from tests.conftest import scenario

REPRODUCED = ("t_a_s", "t_b_s", "time_in_cone_frac", "rmse_x_m", "rmse_y_m", "rmse_theta_rad",
              "loc_rmse_m", "bits_delivered", "mean_bitrate_bps", "link_outage_s")


@pytest.mark.multiproc
def test_report_of_a_runs_recording_reproduces_its_metrics(
    tmp_path: Path, no_orphans: None
) -> None:
    sc = scenario("nominal", duration_s=8.0, seed=5)
    rec = tmp_path / "run.mcap"
    doc = execute(sc, tmp_path / "run", progress=False, record=rec)
    assert doc["t_a_s"] is not None  # the run reached the cone, so t_a is a real number

    res = run_hil("report", str(rec), "--out", str(tmp_path / "report"))
    assert res.returncode == 0, res.stderr
    assert "the scenario stored in the recording" in res.stdout
    got = json.loads((tmp_path / "report" / "metrics.json").read_text())
    print("report vs run:", {k: (doc[k], got[k]) for k in REPRODUCED})
    for key in REPRODUCED:
        a, b = doc[key], got[key]
        if a is None:
            assert b is None, key
        else:
            assert math.isclose(a, b, rel_tol=0.0, abs_tol=1e-9), (key, a, b)
    assert got["sim_s"] == doc["sim_s"] and got["clock"] == "lockstep"
    for f in ("series.csv", "figure.png"):
        assert (tmp_path / "report" / f).stat().st_size > 0
    assert (tmp_path / "report" / "series.csv").read_bytes() == (
        tmp_path / "run" / "series.csv"
    ).read_bytes()
    # Per service, what the recording holds of its outputs is what its status counted.
    pub = {s["name"]: s["published"] for s in got["services"]}
    for s in doc["services"]:
        assert pub[s["name"]] == s["published"], s
    assert "late_start_notes" not in got  # the run's own recording starts with the run

    # The same recording joined 3 s late (as `hil record` joining a running run): the report
    # says so, and what that does to each metric.
    from hil.observe.mcap import read_mcap
    from hil.observe.wire import header_time_s

    full = read_mcap(rec)
    late = tmp_path / "late.mcap"
    items = [(m.key, m.data, m.log_time_ns) for m in full.messages
             if (header_time_s(m.data) or 0.0) >= 3.0]  # fmt: skip
    write_messages(late, items, dict(full.run))
    res = run_hil("report", str(late), "--out", str(tmp_path / "late"))
    assert res.returncode == 0, res.stderr
    assert "NOTE: the recording starts at t = 3.00 s, not t = 0" in res.stdout, res.stdout
    late_doc = json.loads((tmp_path / "late" / "metrics.json").read_text())
    assert late_doc["recording_starts_s"] == 3.0
    notes = " | ".join(late_doc["late_start_notes"])
    assert "t_a is the first time inside the cone after t = 3.00 s" in notes
    assert "RMSE (and the localisation RMSE) over [3.00 s, the end] instead of [0 s" in notes
    assert "bits are counted from t = 3.00 s" in notes


def test_report_names_what_is_missing(tmp_path: Path) -> None:
    empty = tmp_path / "empty.mcap"
    write_messages(empty, [], {"prefix": "hil", "vehicle": "auv1"})
    with pytest.raises(ReportError, match="no auv/truth message was recorded"):
        report(empty, tmp_path / "out")
    with pytest.raises(ReportError, match="no such file"):
        report(tmp_path / "nope.mcap", tmp_path / "out")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    with pytest.raises(ReportError, match="not a readable MCAP"):
        report(tmp_path / "junk.mcap", tmp_path / "out")


def test_clock_of_a_recording_without_metadata_is_inferred(tmp_path: Path) -> None:
    from hil.observe.mcap import read_mcap
    from hil.results.report import recorded_clock, scenario_for
    from shared.protocol import ClockTick, Done

    path = tmp_path / "rt.mcap"
    tick = ClockTick(seq=1, t_s=1.0, tick=1).encode()
    write_messages(path, [("hil/auv1/clock/tick", tick, 1)], {"prefix": "hil"})
    rec = read_mcap(path)
    assert recorded_clock(rec) == "realtime"
    sc, where = scenario_for(rec, path, None)
    assert sc.clock == "realtime" and "nominal" in where
    done = Done(seq=1, t_s=0.0, tick=0).encode()
    write_messages(path, [("hil/auv1/clock/done/ship", done, 1)], {"prefix": "hil"})
    assert recorded_clock(read_mcap(path)) == "lockstep"


def test_late_start_notes_name_each_metric() -> None:
    from hil.results.report import late_start_notes

    sc = scenario("disturbance")
    assert late_start_notes(sc, 0.05) == []
    dist = sc.disturbance_t_s
    assert dist is not None
    before = " | ".join(late_start_notes(sc, dist + 5.0))
    assert "came before the recording: the restore time" in before and "is unknown" in before
    after = " | ".join(late_start_notes(sc, dist - 5.0))
    assert "restore time is unaffected" in after
    assert "t_b (inside to the end)" in after and "bits are counted from" in after
