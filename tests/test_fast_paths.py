"""Each fast path added for performance (docs/performance.md) gives the same bits as the code
it stands in for, on random and edge-case inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.acquisition.service import AcquisitionService
from services.localizer.core import _row_median
from services.ship.core import BezierPath, BezierPathConfig
from shared.geometry import wrap_angle
from shared.protocol import AuvState, Done, decode
from shared.vehicle import VehicleParams, rk4_step, rk4_stepper


def test_rk4_stepper_is_rk4_step_bit_for_bit() -> None:
    rng = np.random.default_rng(11)
    p = VehicleParams().scaled(1.2, 0.8)
    step = rk4_stepper(p)
    for _ in range(3000):
        x = rng.standard_normal(6) * [10.0, 10.0, 4.0, 1.5, 1.5, 0.8]
        tau = rng.standard_normal(3) * [300.0, 500.0, 150.0]
        w = rng.standard_normal(3) * 100.0
        h = float(rng.choice([0.005, 0.001, 0.05]))
        a = rk4_step(x, tau, h, p, w)
        t1, t2, t3 = (tau + w).tolist()
        b = step(tuple(x.tolist()), t1, t2, t3, h)
        assert np.array_equal(a, np.array(b))


@pytest.mark.parametrize(
    "a",
    [
        0.0,
        -0.0,
        math.pi,
        -math.pi,
        2 * math.pi,
        -2 * math.pi,
        3 * math.pi,
        1e-300,
        -1e-17,
        1e17,
        -1e17,
        math.nextafter(-math.pi, 0.0),
        math.nextafter(-math.pi, -4.0),
        7.5,
        -123.25,
    ],
)
def test_wrap_angle_scalar_path_equals_array_path(a: float) -> None:
    got = wrap_angle(a)
    want = float(wrap_angle(np.array([a]))[0])
    assert type(got) is float
    assert got == want and math.copysign(1.0, got) == math.copysign(1.0, want)


def test_wrap_angle_scalar_path_random() -> None:
    vals = np.random.default_rng(3).uniform(-60.0, 60.0, 20000)
    arr = wrap_angle(vals)
    assert all(wrap_angle(float(v)) == w for v, w in zip(vals, arr, strict=True))
    assert math.isnan(wrap_angle(float("nan"))) and math.isnan(wrap_angle(float("inf")))


@pytest.mark.parametrize("m", [5, 6, 243, 244])
def test_row_median_equals_np_median(m: int) -> None:
    a = np.random.default_rng(m).exponential(size=(4, m))
    assert np.array_equal(_row_median(a), np.median(a, axis=1))


def _append_rowwise(rows: list[np.ndarray], track: np.ndarray, t_s: float) -> list[np.ndarray]:
    """The acquisition's former row-by-row history update (the reference)."""
    rows = list(rows)
    for row in track:
        if not rows or row[0] > rows[-1][0]:
            rows.append(np.array(row))
    while rows and rows[0][0] < t_s - 0.5:
        rows.pop(0)
    return rows


def test_acquisition_history_equals_row_by_row_update() -> None:
    rng = np.random.default_rng(5)
    ref: list[np.ndarray] = []
    got = np.zeros((0, 3))
    t = 0.0
    for _ in range(300):
        n = int(rng.integers(0, 12))
        times = t + np.sort(rng.uniform(-0.06, 0.06, n))  # overlaps, repeats and gaps
        if n > 2:
            times[1] = times[0]
        track = np.column_stack([times, rng.standard_normal((n, 2))])
        t += 0.05
        ref = _append_rowwise(ref, track, t)
        got = AcquisitionService._append(got, track, t)
        assert np.array_equal(np.array(ref).reshape(-1, 3), got)


def test_bezier_inside_path_equals_general_path() -> None:
    for pts in (((0.0, 0.0), (10.0, 15.0), (25.0, -5.0), (40.0, 10.0)), ((0, 0), (0, 0), (10, 0))):
        path = BezierPath(BezierPathConfig(control_points_m=pts))
        for t0 in np.linspace(0.0, 99.95, 400):
            t = np.linspace(t0, t0 + 0.05, 11)
            fast = path.states(t)
            general = path.states(np.append(t, -1.0))[:-1]  # one time outside: general path
            assert np.array_equal(fast, general)


def test_decode_fast_paths_round_trip() -> None:
    done = Done(
        seq=3,
        t_s=0.15,
        tick=3,
        n_topics=2,
        topic_ids=np.array([5, 6], np.uint32),
        put_counts=np.array([4, 4], np.uint32),
    )
    assert decode(done.encode(), Done) == done
    track = np.random.default_rng(1).standard_normal((11, 7))
    auv = AuvState(seq=9, t_s=1.0, depth_m=3.8, n_track=11, track=track)
    got = decode(auv.encode(), AuvState)
    assert got == auv and got.with_seq(10).seq == 10 and got.with_seq(10).track is got.track
    assert auv.with_seq(4) == auv.replace(seq=4)
