"""Kalman smoothing of relative fixes (world-aligned constant-velocity model)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.localizer.kalman import (
    KalmanConfig,
    RelativeKalman,
    UpdateOutcome,
    body_to_world,
    world_to_body,
)

DT_S = 0.05
SIGMA_M = 0.15


def _track(n: int = 600) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(n) * DT_S
    v = np.array([0.4, -0.25])
    truth = np.array([6.0, -3.0]) + t[:, None] * v
    return t, truth, v


def test_smoothing_lowers_rmse_and_estimates_velocity() -> None:
    rng = np.random.default_rng(42)
    t, truth, v = _track()
    R = np.eye(2) * SIGMA_M**2
    z = truth + rng.standard_normal(truth.shape) * SIGMA_M
    kf = RelativeKalman(KalmanConfig(accel_std_mps2=0.05))
    est = []
    vel = []
    for ti, zi in zip(t, z, strict=True):
        res = kf.update(float(ti), zi, R)
        est.append(res.x[:2])
        vel.append(res.x[2:])
    est_arr, vel_arr = np.array(est), np.array(vel)
    settle = 100  # skip the first 5 s
    rmse_raw = math.sqrt(np.mean(np.sum((z[settle:] - truth[settle:]) ** 2, axis=1)))
    rmse_kf = math.sqrt(np.mean(np.sum((est_arr[settle:] - truth[settle:]) ** 2, axis=1)))
    assert rmse_kf < 0.5 * rmse_raw, (rmse_kf, rmse_raw)
    np.testing.assert_allclose(vel_arr[-100:].mean(axis=0), v, atol=0.03)
    # the 99.9 % gate drops about 0.1 % of good fixes (0.6 expected here)
    assert kf.n_rejected <= 3 and kf.n_accepted + kf.n_rejected == len(t)


def test_outlier_is_rejected_and_counted() -> None:
    rng = np.random.default_rng(7)
    t, truth, _ = _track(200)
    R = np.eye(2) * SIGMA_M**2
    kf = RelativeKalman(KalmanConfig())
    for i, ti in enumerate(t):
        z = truth[i] + rng.standard_normal(2) * SIGMA_M
        if i == 120:
            z = z + np.array([20.0, 0.0])
            res = kf.update(float(ti), z, R)
            assert not res.accepted
            assert res.outcome is UpdateOutcome.GATED
            assert res.nis > 13.82
            assert np.linalg.norm(res.x[:2] - truth[i]) < 0.5  # prediction kept, not the 20 m
        else:
            assert kf.update(float(ti), z, R).accepted
    assert kf.n_rejected == 1 and kf.n_resets == 0


def test_reset_after_consecutive_rejects() -> None:
    cfg = KalmanConfig(max_consecutive_rejects=3)
    kf = RelativeKalman(cfg)
    R = np.eye(2) * 0.01
    for i in range(40):
        kf.update(i * DT_S, np.array([5.0, 0.0]), R)
    # the target "jumps" (e.g. a wrong lock before): 3 rejections then a reset onto the data
    outcomes = [kf.update((40 + i) * DT_S, np.array([15.0, 0.0]), R).outcome for i in range(5)]
    assert outcomes[:3] == [UpdateOutcome.GATED] * 3
    assert outcomes[3] is UpdateOutcome.RESET
    assert outcomes[4] is UpdateOutcome.ACCEPTED
    assert kf.n_rejected == 3 and kf.n_resets == 1
    state = kf.predict_to(44 * DT_S)
    assert state is not None
    np.testing.assert_allclose(state.x[:2], [15.0, 0.0], atol=0.05)


def test_stale_invalid_and_gap_handling() -> None:
    kf = RelativeKalman(KalmanConfig(max_gap_s=1.0))
    R = np.eye(2) * 0.01
    assert kf.predict_to(0.0) is None
    assert kf.update(1.0, np.array([1.0, 2.0]), R).outcome is UpdateOutcome.INIT
    assert kf.update(0.9, np.array([1.0, 2.0]), R).outcome is UpdateOutcome.STALE
    bad = kf.update(1.1, np.array([np.nan, 2.0]), R)
    assert bad.outcome is UpdateOutcome.INVALID_INPUT and np.all(np.isfinite(bad.x))
    assert kf.update(5.0, np.array([3.0, 2.0]), R).outcome is UpdateOutcome.RESET
    assert (kf.n_stale, kf.n_invalid, kf.n_resets) == (1, 1, 1)
    with pytest.raises(ValueError):
        kf.update(5.1, np.zeros(3), R)


def test_r_floor_and_predict_is_pure() -> None:
    kf = RelativeKalman(KalmanConfig(r_floor_m2=0.04))
    res = kf.update(0.0, np.array([1.0, 1.0]), np.zeros((2, 2)))
    np.testing.assert_allclose(res.P[:2, :2], np.eye(2) * 0.04)
    kf.update(0.05, np.array([1.02, 1.0]), np.eye(2) * 0.04)
    a = kf.predict_to(1.0)
    b = kf.predict_to(1.0)
    assert a is not None and b is not None
    np.testing.assert_array_equal(a.x, b.x)
    assert kf.t_s == pytest.approx(0.05)
    assert np.all(np.linalg.eigvalsh(a.P) > 0)
    assert a.P[0, 0] > res.P[0, 0] * 0.5  # uncertainty grows when extrapolating


def test_inputs_not_mutated_and_outputs_frozen() -> None:
    kf = RelativeKalman(KalmanConfig())
    z = np.array([3.0, 4.0])
    R = np.array([[0.02, 0.005], [0.005, 0.03]])
    z_copy, R_copy = z.copy(), R.copy()
    r1 = kf.update(0.0, z, R)
    r2 = kf.update(0.05, z, R)
    np.testing.assert_array_equal(z, z_copy)
    np.testing.assert_array_equal(R, R_copy)
    assert not r1.x.flags.writeable and not r2.P.flags.writeable
    np.testing.assert_array_equal(r1.x, [3.0, 4.0, 0.0, 0.0])  # r1 did not follow the filter


def test_body_world_rotation_and_heading_noise() -> None:
    psi = math.radians(30.0)
    e_b = np.array([2.0, 0.0])
    cov_b = np.diag([0.01, 0.04])
    e_w, cov_w = body_to_world(e_b, cov_b, psi)
    np.testing.assert_allclose(e_w, [2 * math.cos(psi), 2 * math.sin(psi)])
    np.testing.assert_allclose(world_to_body(e_w, psi), e_b, atol=1e-12)
    np.testing.assert_allclose(np.linalg.eigvalsh(cov_w), [0.01, 0.04])
    _, cov_wn = body_to_world(e_b, cov_b, psi, heading_std_rad=0.1)
    # compass noise adds (r sigma_psi)^2 across the line of sight
    across = np.array([-math.sin(psi), math.cos(psi)])
    assert across @ cov_wn @ across == pytest.approx(0.04 + (2 * 0.1) ** 2)
    assert e_b.tolist() == [2.0, 0.0]


def test_world_frame_filter_is_blind_to_auv_rotation() -> None:
    # a stationary target seen from an AUV spinning at 0.5 rad/s: in body axes the fix rotates,
    # after body_to_world the filter sees a fixed point and estimates ~zero velocity
    rng = np.random.default_rng(3)
    target_w = np.array([4.0, 2.0])
    kf = RelativeKalman(KalmanConfig())
    for i in range(200):
        psi = 0.5 * i * DT_S
        e_b = world_to_body(target_w, psi) + rng.standard_normal(2) * 0.05
        e_w, R_w = body_to_world(e_b, np.eye(2) * 0.05**2, psi)
        res = kf.update(i * DT_S, e_w, R_w)
        assert res.accepted
    assert np.linalg.norm(res.x[2:]) < 0.05
    np.testing.assert_allclose(res.x[:2], target_w, atol=0.05)
