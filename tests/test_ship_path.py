"""Tests of the ship's Bezier trajectory (Section IV-B)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.ship.core import (
    KINEMATICS_FIELDS,
    BezierPath,
    BezierPathConfig,
    ShipKinematics,
)
from shared.config import from_mapping
from shared.geometry import wrap_angle

DEFAULT = BezierPath(BezierPathConfig())


def de_casteljau(points: np.ndarray, s: float) -> np.ndarray:
    """Evaluate a Bezier curve at parameter ``s`` in [0, 1] by repeated interpolation."""
    pts = np.array(points, dtype=np.float64)
    while pts.shape[0] > 1:
        pts = (1.0 - s) * pts[:-1] + s * pts[1:]
    return pts[0]


def test_default_config_is_design_cubic() -> None:
    cfg = BezierPathConfig()
    assert cfg.control_points_m == ((0, 0), (10, 15), (25, -5), (40, 10))
    assert cfg.duration_s == 100.0
    assert DEFAULT.degree == 3


def test_endpoints_and_outside_the_time_window() -> None:
    s0 = DEFAULT.state(0.0)
    s1 = DEFAULT.state(100.0)
    assert (s0.x_m, s0.y_m) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert (s1.x_m, s1.y_m) == pytest.approx((40.0, 10.0), abs=1e-12)
    # End tangents point along the first and last control polygon legs.
    assert s0.heading_rad == pytest.approx(math.atan2(15.0, 10.0), abs=1e-12)
    assert s1.heading_rad == pytest.approx(math.atan2(15.0, 15.0), abs=1e-12)
    assert s0.speed_mps > 0.3
    for t, ref in ((-5.0, s0), (-1e-9, s0), (100.001, s1), (1e4, s1)):
        s = DEFAULT.state(t)
        assert (s.x_m, s.y_m, s.heading_rad) == pytest.approx((ref.x_m, ref.y_m, ref.heading_rad))
        assert (s.vx_mps, s.vy_mps, s.speed_mps, s.yaw_rate_rps) == (0.0, 0.0, 0.0, 0.0)


def test_heading_is_tangent_of_finite_difference_velocity() -> None:
    h = 1e-4
    t = np.linspace(0.5, 99.5, 199)
    fwd = DEFAULT.states(t + h)
    bwd = DEFAULT.states(t - h)
    mid = DEFAULT.states(t)
    vel_fd = (fwd[:, 0:2] - bwd[:, 0:2]) / (2.0 * h)
    heading_fd = np.arctan2(vel_fd[:, 1], vel_fd[:, 0])
    np.testing.assert_allclose(wrap_angle(mid[:, 2] - heading_fd), 0.0, atol=1e-7)
    np.testing.assert_allclose(mid[:, 3:5], vel_fd, atol=1e-7)
    np.testing.assert_allclose(mid[:, 5], np.hypot(vel_fd[:, 0], vel_fd[:, 1]), atol=1e-7)
    yaw_rate_fd = wrap_angle(fwd[:, 2] - bwd[:, 2]) / (2.0 * h)
    np.testing.assert_allclose(mid[:, 6], yaw_rate_fd, atol=1e-6)
    # The default curve turns both ways (it has an inflection).
    assert mid[:, 6].min() < -0.01
    assert mid[:, 6].max() > 0.01


def test_default_speed_range() -> None:
    # DESIGN.md quotes 0.4-0.65 m/s; the measured range is 0.369-0.636 m/s (minimum near
    # t = 23.3 s, maximum at the end, 15 sqrt(2) * 3 / 100).
    speed = DEFAULT.states(np.linspace(0.0, 100.0, 20001))[:, 5]
    assert 0.36 < speed.min() < 0.38
    assert speed.max() == pytest.approx(0.45 * math.sqrt(2.0), rel=1e-9)


@pytest.mark.parametrize("degree", [1, 2, 3, 5])
def test_matches_de_casteljau(degree: int) -> None:
    rng = np.random.default_rng(100 + degree)
    pts = rng.uniform(-30.0, 30.0, size=(degree + 1, 2))
    cfg = BezierPathConfig(
        control_points_m=tuple((float(a), float(b)) for a, b in pts), duration_s=37.0
    )
    path = BezierPath(cfg)
    assert path.degree == degree
    t = np.sort(rng.uniform(0.0, 37.0, size=50))
    got = path.states(t)
    expected = np.array([de_casteljau(pts, ti / 37.0) for ti in t])
    np.testing.assert_allclose(got[:, 0:2], expected, rtol=0, atol=1e-10)


def test_state_and_states_agree() -> None:
    t = np.array([-3.0, 0.0, 12.5, 50.0, 99.0, 100.0, 130.0])
    t_copy = t.copy()
    rows = DEFAULT.states(t)
    assert rows.shape == (7, len(KINEMATICS_FIELDS))
    np.testing.assert_array_equal(t, t_copy)  # input untouched
    for ti, row in zip(t, rows, strict=True):
        s = DEFAULT.state(float(ti))
        assert isinstance(s, ShipKinematics)
        np.testing.assert_allclose(s.as_array(), row, rtol=0, atol=1e-12)
        assert [getattr(s, f) for f in KINEMATICS_FIELDS] == pytest.approx(list(row), abs=1e-12)


def test_single_point_is_stationary_with_configured_heading() -> None:
    path = BezierPath(BezierPathConfig(control_points_m=((2.0, -1.0),), heading_rad=4.0))
    rows = path.states(np.array([-1.0, 0.0, 30.0, 500.0]))
    np.testing.assert_allclose(rows[:, 0:2], [[2.0, -1.0]] * 4)
    np.testing.assert_allclose(rows[:, 2], wrap_angle(4.0))
    np.testing.assert_array_equal(rows[:, 3:], 0.0)


def test_heading_kept_through_stops() -> None:
    # Repeated end points: the ship starts and ends at rest, yet its heading is the leg's.
    ramp = BezierPath(BezierPathConfig(control_points_m=((1, 2), (1, 2), (1, 5), (1, 5))))
    for t in (-1.0, 0.0, 50.0, 100.0, 200.0):
        assert ramp.state(t).heading_rad == pytest.approx(math.pi / 2.0, abs=1e-12)
    assert ramp.state(0.0).speed_mps == 0.0
    # A cusp: out and back along x. At the turning point the last tangent (outbound) is kept.
    cusp = BezierPath(BezierPathConfig(control_points_m=((0, 0), (1, 0), (0, 0))))
    assert cusp.state(49.0).heading_rad == pytest.approx(0.0, abs=1e-12)
    assert cusp.state(50.0).speed_mps == pytest.approx(0.0, abs=1e-15)
    assert cusp.state(50.0).heading_rad == pytest.approx(0.0, abs=1e-12)
    assert cusp.state(51.0).heading_rad == pytest.approx(math.pi, abs=1e-12)
    # All points equal: no tangent anywhere, fall back to the configured heading.
    still = BezierPath(BezierPathConfig(control_points_m=((3, 3), (3, 3)), heading_rad=-1.0))
    assert still.state(10.0).heading_rad == pytest.approx(-1.0)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"control_points_m": ()}, "control_points_m"),
        ({"control_points_m": ((0.0, math.inf), (1.0, 1.0))}, "control_points_m"),
        ({"duration_s": 0.0}, "duration_s"),
        ({"duration_s": -3.0}, "duration_s"),
        ({"heading_rad": math.nan}, "heading_rad"),
    ],
)
def test_config_validation(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        BezierPathConfig(**kwargs)  # type: ignore[arg-type]


def test_config_loads_from_mapping() -> None:
    cfg = from_mapping(BezierPathConfig, {"control_points_m": [[0, 0], [5, 5]], "duration_s": 10})
    assert cfg.control_points_m == ((0.0, 0.0), (5.0, 5.0))
    assert BezierPath(cfg).state(5.0).x_m == pytest.approx(2.5)
