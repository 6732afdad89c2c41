"""Run metrics (Section IV, Table IV) on hand-made series with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.results.metrics import (
    bits_delivered,
    cone_arrival_time,
    established_time,
    mean_bitrate,
    restore_time,
    rmse,
    time_in_cone_fraction,
    tracking_rmse,
    wrap_angle,
)

T = np.arange(0.0, 10.0, 1.0)  # 0..9 s
#                     0  1  2  3  4  5  6  7  8  9
ENTER_AND_STAY = np.array([0, 0, 0, 1, 1, 1, 1, 1, 1, 1], dtype=bool)
# Enters at 2, pushed out at 4, back at 5, out again at 7, back for good at 8.
LEAVE_RETURN_LEAVE = np.array([0, 0, 1, 1, 0, 1, 1, 0, 1, 1], dtype=bool)
NEVER = np.zeros(10, dtype=bool)
ENDS_OUTSIDE = np.array([0, 1, 1, 1, 1, 0, 0, 0, 0, 0], dtype=bool)


def test_cone_arrival_time() -> None:
    assert cone_arrival_time(T, ENTER_AND_STAY) == 3.0
    assert cone_arrival_time(T, LEAVE_RETURN_LEAVE) == 2.0
    assert cone_arrival_time(T, NEVER) is None
    assert cone_arrival_time(T, np.ones(10, dtype=bool)) == 0.0


def test_established_time() -> None:
    assert established_time(T, ENTER_AND_STAY) == 3.0
    assert established_time(T, LEAVE_RETURN_LEAVE) == 8.0
    assert established_time(T, NEVER) is None
    assert established_time(T, ENDS_OUTSIDE) is None
    assert established_time(T, np.ones(10, dtype=bool)) == 0.0


def test_restore_time_cases() -> None:
    # Never leaves after the disturbance at 4 s.
    assert restore_time(T, ENTER_AND_STAY, 4.0) == 0.0
    # Leaves at 4, returns at 5, leaves again at 7, back for good at 8: 8 - 4.
    assert restore_time(T, LEAVE_RETURN_LEAVE, 4.0) == 4.0
    # Disturbance at 6: first exit at/after 6 is at 7, back for good at 8.
    assert restore_time(T, LEAVE_RETURN_LEAVE, 6.0) == 1.0
    # Disturbance after the last exit: never leaves afterwards.
    assert restore_time(T, LEAVE_RETURN_LEAVE, 8.0) == 0.0
    # Pushed out and never comes back.
    assert restore_time(T, ENDS_OUTSIDE, 2.0) is None
    assert restore_time(T, NEVER, 0.0) is None


def test_metrics_do_not_mutate_and_check_shapes() -> None:
    inside = LEAVE_RETURN_LEAVE.copy()
    t = T.copy()
    restore_time(t, inside, 4.0)
    time_in_cone_fraction(t, inside)
    np.testing.assert_array_equal(inside, LEAVE_RETURN_LEAVE)
    np.testing.assert_array_equal(t, T)
    with pytest.raises(ValueError, match="in_cone"):
        cone_arrival_time(T, inside[:-1])
    with pytest.raises(ValueError, match="non-decreasing"):
        cone_arrival_time(T[::-1], inside)


def test_rmse() -> None:
    assert rmse([3.0, -3.0, 3.0, -3.0]) == pytest.approx(3.0)
    assert rmse([1.0, 7.0]) == pytest.approx(5.0)
    with pytest.raises(ValueError):
        rmse([])


def test_wrap_angle() -> None:
    a = wrap_angle(np.radians([359.0, -359.0, 180.0, 721.0]))
    np.testing.assert_allclose(a, np.radians([-1.0, 1.0, -180.0, 1.0]), atol=1e-12)


def test_tracking_rmse_yaw_wrap() -> None:
    t = np.array([0.0, 1.0])
    ship = np.array([[0.0, 0.0, math.radians(359.0)], [0.0, 0.0, math.radians(359.0)]])
    auv = np.array([[0.0, 0.0, math.radians(1.0)], [0.0, 0.0, math.radians(1.0)]])
    r = tracking_rmse(t, ship, auv)
    assert set(r) == {"x", "y", "theta"}
    assert r["theta"] == pytest.approx(math.radians(2.0), abs=1e-12)


def test_tracking_rmse_window() -> None:
    rng = np.random.default_rng(42)
    t = np.linspace(0.0, 10.0, 101)
    auv = rng.normal(size=(101, 3))
    ship = auv.copy()
    ship[:, 0] += np.where(t < 5.0, 10.0, 3.0)  # big error early, 3 m late
    ship[:, 1] -= 4.0
    r_all = tracking_rmse(t, ship, auv)
    r_late = tracking_rmse(t, ship, auv, t_from_s=5.0)
    assert r_late["x"] == pytest.approx(3.0)
    assert r_late["y"] == pytest.approx(4.0)
    assert r_late["theta"] == pytest.approx(0.0, abs=1e-12)
    assert r_all["x"] > 5.0
    r_early = tracking_rmse(t, ship, auv, t_from_s=0.0, t_to_s=4.9)
    assert r_early["x"] == pytest.approx(10.0)
    with pytest.raises(ValueError, match="window"):
        tracking_rmse(t, ship, auv, t_from_s=20.0)


def test_time_in_cone_fraction_non_uniform() -> None:
    # Holds: inside on [0, 1), outside on [1, 4), inside on [4, 10); last sample no weight.
    t = np.array([0.0, 1.0, 4.0, 10.0])
    inside = np.array([True, False, True, False])
    assert time_in_cone_fraction(t, inside) == pytest.approx(7.0 / 10.0)
    # A per-sample average would say 0.5; the time weighting must not.
    assert time_in_cone_fraction(t, inside) != pytest.approx(0.5)
    assert time_in_cone_fraction(T, np.ones(10, dtype=bool)) == pytest.approx(1.0)


def test_bits_delivered_left_rectangle() -> None:
    t = np.array([0.0, 1.0, 3.0, 4.0])
    b = np.array([1e7, 2e7, 5e7, 9e9])
    up = np.array([True, False, True, True])
    # 1e7 * 1 + 0 * 2 + 5e7 * 1; the last sample carries no time.
    assert bits_delivered(t, b, up) == pytest.approx(6e7)
    assert bits_delivered(t, b) == pytest.approx(1e7 + 4e7 + 5e7)
    assert mean_bitrate(t, b, up) == pytest.approx(6e7 / 4.0)
    assert mean_bitrate(t, b) == pytest.approx(1e8 / 4.0)
