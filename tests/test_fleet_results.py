"""Fleet results (hil/results/fleet.py) on hand-made tracks with known answers: Jain's index,
the minimum 3-D separation on a common time grid, time below the separation limit, the
metrics.json ``fleet`` block, the fleet figure and the terminal summary."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hil.results.fleet import (
    FLEET_KEYS,
    estimated_depth_m,
    fleet_block,
    fleet_figure,
    fleet_summary,
    jain_fairness,
    separation_series,
    time_below_limit,
    tracks_from_series,
)
from hil.results.series import SERIES_COLUMNS, Series

# --------------------------------------------------------------------------------------------
# Jain's index
# --------------------------------------------------------------------------------------------


def test_jain_on_known_vectors() -> None:
    assert jain_fairness([1, 1, 1, 1]) == 1.0
    assert jain_fairness([1, 0, 0, 0]) == 0.25
    assert jain_fairness([1.0, 2.0, 3.0]) == pytest.approx(36.0 / 42.0)
    assert jain_fairness([5e6, 5e6]) == 1.0  # scale-free
    assert jain_fairness([7.0]) == 1.0


def test_jain_undefined_cases_are_none() -> None:
    assert jain_fairness([]) is None
    assert jain_fairness([0.0, 0.0, 0.0]) is None


@pytest.mark.parametrize(
    ("x", "why"),
    [
        ([1.0, -1.0], "non-negative"),
        ([1.0, math.nan], "NaN"),
        ([1.0, math.inf], "infinite"),
        ([[1.0, 2.0]], "1-D"),
    ],
)
def test_jain_refuses_bad_input(x: object, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        jain_fairness(x)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# Separation
# --------------------------------------------------------------------------------------------

T = np.arange(11) * 1.0  # 0..10 s


def test_two_vehicles_one_above_the_other_are_their_depth_difference_apart() -> None:
    x, y = np.sin(T), np.cos(T)
    t, d, pairs = separation_series({"auv2": (T, x, y, 5.3), "auv1": (T, x, y, 3.8)})
    np.testing.assert_array_equal(t, T)
    np.testing.assert_allclose(d, 1.5, rtol=0, atol=1e-12)
    assert pairs == [("auv1", "auv2")] * 11


def test_crossing_tracks_meet_at_the_crossing() -> None:
    s = T - 5.0
    zero = np.zeros_like(T)
    t, d, _ = separation_series({"a": (T, s, zero, 4.0), "b": (T, zero, s, 4.0)})
    np.testing.assert_allclose(d, math.sqrt(2.0) * np.abs(s))
    assert d[5] == 0.0 and t[5] == 5.0
    # One metre apart in depth: they pass 1 m apart.
    _, d, _ = separation_series({"a": (T, s, zero, 4.0), "b": (T, zero, s, 5.0)})
    np.testing.assert_allclose(d, np.sqrt(2.0 * s**2 + 1.0))
    assert float(d.min()) == 1.0


def test_the_closest_pair_changes_over_time() -> None:
    zero = np.zeros_like(T)
    tracks = {
        "auv1": (T, zero, zero, 4.0),
        "auv2": (T, zero + 3.0, zero, 4.0),  # 3 m from auv1 all the time
        "auv3": (T, 10.0 - T, zero, 4.0),  # closes on auv2, then on auv1
    }
    _, d, pairs = separation_series(tracks)
    assert pairs[0] == ("auv1", "auv2") and d[0] == 3.0  # auv3 at x = 10: 7 m from auv2
    assert pairs[7] == ("auv2", "auv3") and d[7] == 0.0  # auv3 at x = 3
    assert pairs[10] == ("auv1", "auv3") and d[10] == 0.0  # auv3 at x = 0
    assert pairs[4] == ("auv1", "auv2")  # tie at 3 m (auv3 at 6): the first pair in order


def test_different_sample_grids_meet_by_zero_order_hold() -> None:
    t1 = np.arange(11) * 0.1  # 0.1 * 3 = 0.30000000000000004: equal to 0.3 within 1e-6 s
    t2 = np.array([0.0, 0.2, 0.4, 0.8, 1.0])  # every 0.2 s, 0.6 s missing
    x1 = t1 * 10.0  # 1 m per 0.1 s
    x2 = np.array([0.0, 0.0, 0.0, 0.0, math.nan])  # a gap row: not a sample
    t, d, _ = separation_series({"a": (t1, x1, np.zeros(11), 4.0), "b": (t2, x2, np.zeros(5), 4.0)})
    # Up to b's last sample (0.8 s), every stamp of either; b's 0.4 s sample holds at 0.5 to
    # 0.7 s (at most 3 of its 0.2 s steps old).
    np.testing.assert_allclose(t, np.arange(9) * 0.1, rtol=0, atol=1e-9)
    np.testing.assert_allclose(d, np.arange(9) * 1.0, rtol=0, atol=1e-9)
    # Rounding: 3 * 0.1 and 0.3 are the same instant.
    t, d, _ = separation_series(
        {"a": (np.array([0.1 * 3]), [0.0], [0.0], 1.0), "b": (np.array([0.3]), [0.0], [0.0], 2.0)}
    )
    assert t.tolist() == [pytest.approx(0.3)] and d.tolist() == [1.0]


def test_depth_may_be_a_series() -> None:
    zero = np.zeros_like(T)
    _, d, _ = separation_series({"a": (T, zero, zero, 4.0), "b": (T, zero, zero, 4.0 + T)})
    np.testing.assert_allclose(d, T)


def test_no_separation_without_two_vehicles_or_common_times() -> None:
    one = separation_series({"a": (T, T, T, 4.0)})
    assert one[0].size == 0 and one[1].size == 0 and one[2] == []
    apart = separation_series({"a": (T, T, T, 4.0), "b": (T + 20.0, T, T, 4.0)})
    assert apart[0].size == 0 and apart[2] == []


def test_interleaved_stamps_hold_each_vehicles_last_sample() -> None:
    # Realtime: each plant keeps its own phase; b is stamped half a step after a.
    t, d, _ = separation_series({"a": (T, ZERO, ZERO, 4.0), "b": (T + 0.5, T, ZERO, 4.0)})
    np.testing.assert_allclose(t, np.arange(0.5, 10.01, 0.5))
    # At 1.0 s b still holds its 0.5 s sample (x = 0): 0 m; at 1.5 s its x = 1: 1 m.
    assert d[1] == 0.0 and d[2] == 1.0


def test_a_track_of_the_wrong_shape_is_refused() -> None:
    with pytest.raises(ValueError, match=r"tracks\['b'\]: x_m must have shape \(11,\)"):
        separation_series({"a": (T, T, T, 4.0), "b": (T, T[:5], T, 4.0)})
    with pytest.raises(ValueError, match="depth_m"):
        separation_series({"a": (T, T, T, 4.0), "b": (T, T, T, np.ones(3))})


def test_time_below_limit_is_a_zero_order_hold() -> None:
    t = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    # below on [1, 3) and [4, 5); the last sample (below too) only closes the record
    assert time_below_limit(t, [3.0, 1.0, 1.0, 3.0, 1.0, 1.0], 2.0) == 3.0
    # uneven steps: weights 0.5, 1.5, 1, 0
    assert time_below_limit([0.0, 0.5, 2.0, 3.0], [1.0, 3.0, 1.0, 1.0], 2.0) == 1.5
    assert time_below_limit([0.0, 1.0], [2.0, 2.0], 2.0) == 0.0  # strictly below
    assert time_below_limit([], [], 2.0) == 0.0
    with pytest.raises(ValueError, match="non-decreasing"):
        time_below_limit([1.0, 0.0], [1.0, 1.0], 2.0)


# --------------------------------------------------------------------------------------------
# The fleet block
# --------------------------------------------------------------------------------------------

ZERO = np.zeros_like(T)
APPROACH = {  # auv2 closes on auv1 1 m below it: d = sqrt((10 - t)^2 + 1)
    "auv1": (T, ZERO, ZERO, 4.0),
    "auv2": (T, 10.0 - T, ZERO, 5.0),
}
DOCS = {
    "auv1": {"bits_delivered": 4e8, "t_a_s": 5.0},
    "auv2": {"bits_delivered": 2e8, "t_a_s": None},
}


def test_fleet_block_keys_and_values() -> None:
    block = fleet_block(DOCS, APPROACH, 3.0, 100.0)
    assert tuple(block) == FLEET_KEYS
    assert set(block) == {
        "goodput_bps",
        "jain_fairness",
        "min_separation_m",
        "separation_limit_m",
        "time_below_limit_s",
        "closest_pair",
        "t_min_separation_s",
        "vehicles_in_cone",
        "goodput_bps_by_vehicle",
        "notes",
    }
    assert block["goodput_bps"] == 6e6
    assert block["goodput_bps_by_vehicle"] == {"auv1": 4e6, "auv2": 2e6}
    assert block["jain_fairness"] == pytest.approx(36.0 / 40.0)
    assert block["min_separation_m"] == 1.0
    assert block["closest_pair"] == ["auv1", "auv2"]
    assert block["t_min_separation_s"] == 10.0
    # d < 3 m from t = 8 s (sqrt(5) m) on: [8, 9) and [9, 10), the last sample has no weight
    assert block["time_below_limit_s"] == 2.0
    assert block["separation_limit_m"] == 3.0
    assert block["vehicles_in_cone"] == 1
    assert block["notes"] == []


def test_missing_bits_count_zero_in_the_total_and_are_noted() -> None:
    docs = {**DOCS, "auv3": {"bits_delivered": None, "t_a_s": 2.0}}
    block = fleet_block(docs, APPROACH, 3.0, 100.0)
    assert block["goodput_bps"] == 6e6
    assert block["goodput_bps_by_vehicle"]["auv3"] is None
    assert block["jain_fairness"] == pytest.approx(0.9)  # over the known counts
    assert block["vehicles_in_cone"] == 2
    assert any("bits_delivered missing for auv3" in n for n in block["notes"])
    assert any("no track for auv3" in n for n in block["notes"])


def test_fleet_block_with_one_vehicle_has_no_separation() -> None:
    block = fleet_block({"auv1": DOCS["auv1"]}, {"auv1": APPROACH["auv1"]}, 3.0, 100.0)
    assert block["jain_fairness"] == 1.0
    for key in ("min_separation_m", "time_below_limit_s", "closest_pair", "t_min_separation_s"):
        assert block[key] is None
    assert any("no separation" in n for n in block["notes"])


def test_a_hole_in_the_common_grid_is_noted() -> None:
    # auv2 has no sample from 2 to 8 s: its 1 s sample stands for it up to 4 s (3 steps),
    # then the grid steps 4 -> 9.
    keep = (T < 2.0) | (T > 8.0)
    holed = (T[keep], (10.0 - T)[keep], ZERO[keep], 5.0)
    block = fleet_block(DOCS, {"auv1": APPROACH["auv1"], "auv2": holed}, 3.0, 100.0)
    assert block["notes"] == [
        "the common time grid has 1 hole(s), 5.000 s in all, bridged by zero-order hold"
    ]
    assert block["time_below_limit_s"] == 1.0  # 9 -> 10 s; the held 4 s sample is far


def test_fleet_block_refuses_a_zero_duration() -> None:
    with pytest.raises(ValueError, match="duration_s"):
        fleet_block(DOCS, APPROACH, 3.0, 0.0)
    with pytest.raises(ValueError, match="separation_limit_m"):
        fleet_block(DOCS, APPROACH, -1.0, 10.0)


# --------------------------------------------------------------------------------------------
# Figure and summary
# --------------------------------------------------------------------------------------------


def _series(x: np.ndarray, y: np.ndarray, depth: float, in_cone: np.ndarray) -> Series:
    n = len(T)
    data = {c: np.zeros(n) for c in SERIES_COLUMNS}
    data["t_s"] = T.copy()
    data["auv_x_m"], data["auv_y_m"] = x, y
    data["ship_x_m"] = T * 0.5
    data["in_cone"] = in_cone.astype(float)
    data["d_m"] = np.hypot(np.hypot(x - data["ship_x_m"], y), depth)
    data["bitrate_bps"] = np.where(in_cone, 1e7, 1e5)
    return Series(data)


def test_estimated_depth_from_the_link_length() -> None:
    s = _series(T * 0.5 + 3.0, ZERO, 4.0, T > 4)
    assert estimated_depth_m(s) == pytest.approx(4.0)
    s.data["d_m"][:] = 0.0  # no link report
    assert estimated_depth_m(s) is None


def test_fleet_figure_writes_a_png(tmp_path: Path) -> None:
    runs = {
        "auv1": _series(T * 0.5 + 1.0, ZERO + 1.0, 3.8, T > 3),
        "auv2": _series(T * 0.5 - 1.0, ZERO, 5.3, T > 5),
        "auv3": _series(T * 0.5, ZERO - 1.0, 6.8, T > 2),
    }
    depths = {"auv1": 3.8, "auv2": 5.3}  # auv3's is estimated from its d_m
    tracks = tracks_from_series(runs, {**depths, "auv3": 6.8})
    sep = separation_series(tracks)
    out = tmp_path / "fleet.png"
    ship = np.column_stack([T * 0.5, ZERO])
    fleet_figure(out, runs, ship, 1.0, sep, depth_m_by_vehicle=depths, title="fleet")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_tracks_from_series_needs_every_depth() -> None:
    runs = {"auv1": _series(T, ZERO, 4.0, T > 3)}
    with pytest.raises(ValueError, match="no depth for auv1"):
        tracks_from_series(runs, {})


def test_fleet_summary_has_a_row_per_vehicle() -> None:
    vehicles = {
        "auv1": {
            "depth_m": 3.8,
            "t_a_s": 5.0,
            "t_b_s": 6.5,
            "time_in_cone_frac": 0.5,
            "rmse_x_m": 1.25,
            "rmse_y_m": 0.75,
            "bits_delivered": 4e8,
        },
        "auv2": {
            "t_a_s": None,
            "t_b_s": None,
            "time_in_cone_frac": 0.0,
            "rmse_x_m": 3.0,
            "rmse_y_m": 2.0,
            "bits_delivered": 2e8,
        },
    }
    doc = {"vehicles": vehicles, "fleet": fleet_block(vehicles, APPROACH, 3.0, 100.0)}
    text = fleet_summary(doc)
    lines = text.splitlines()
    assert lines[0].split()[:2] == ["vehicle", "depth"]
    rows = [ln.split() for ln in lines if ln.split()[0] in vehicles]
    assert [r[0] for r in rows] == ["auv1", "auv2"]
    assert rows[0] == ["auv1", "3.8", "5", "6.5", "50", "%", "1.25", "0.75", "400"]
    assert rows[1] == ["auv2", "-", "-", "-", "0", "%", "3", "2", "200"]
    assert "fleet goodput" in text and "6 Mbit/s" in text
    assert "Jain fairness" in text and "0.9" in text
    assert "1 m (auv1-auv2 at t = 10 s) vs limit 3 m" in text
    assert "time below limit      2 s" in text
    assert "1 of 2" in text
