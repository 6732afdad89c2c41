"""Phase-difference localiser (Algorithm 1, eqs 18-21) against the synthesised channel."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from services.acquisition.core import AcousticChannelConfig, BeaconParams, synthesize_buffer
from services.localizer.core import (
    Fix,
    FixReason,
    LocalizerConfig,
    localize,
    phase_crb_std_rad,
    window_mid_time_s,
)

DEPTH_M = 3.8
FS_HZ = 10_000.0
N = 500
C_MPS = 1500.0
F_HZ = 100.0
BASELINE_M = 2.0


def _truth_eb(ship_xy: np.ndarray, auv_xy: np.ndarray, psi: float) -> np.ndarray:
    d = np.asarray(ship_xy, dtype=float) - np.asarray(auv_xy, dtype=float)
    c, s = math.cos(psi), math.sin(psi)
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])  # R(psi)^T d


def _static(
    ship_xy: tuple[float, float], auv: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray]:
    return np.array([[0.0, *ship_xy]]), np.array([[0.0, *auv]])


def _assert_all_finite(fix: Fix) -> None:
    for f in dataclasses.fields(fix):
        v = getattr(fix, f.name)
        if isinstance(v, np.ndarray | float):
            assert np.all(np.isfinite(v)), f.name


def _noise_free_grid() -> list[tuple[float, float, float]]:
    cases = []
    for slant in (3.8, 4.0, 5.0, 6.5, 8.0, 10.0, 12.0):
        for bearing_deg in range(0, 360, 30):
            for yaw_deg in (0.0, 45.0, 137.0, -90.0):
                cases.append((slant, float(bearing_deg), yaw_deg))
    return cases


def _grid_errors(cfg_loc: LocalizerConfig) -> tuple[np.ndarray, np.ndarray]:
    cfg = AcousticChannelConfig(add_noise=False)
    errors, horizontal = [], []
    for slant, bearing_deg, yaw_deg in _noise_free_grid():
        hor = math.sqrt(max(slant**2 - DEPTH_M**2, 0.0))
        b, yaw = math.radians(bearing_deg), math.radians(yaw_deg)
        auv_xy = np.array([2.0, -1.0])
        ship_xy = auv_xy + hor * np.array([math.cos(b), math.sin(b)])
        ship, auv = _static((ship_xy[0], ship_xy[1]), (auv_xy[0], auv_xy[1], yaw))
        buf = synthesize_buffer(
            0.0, ship, auv, DEPTH_M, BeaconParams(), cfg, np.random.default_rng(0)
        )
        fix = localize(buf.samples, DEPTH_M, cfg_loc)
        assert fix.valid and fix.reason is FixReason.OK
        truth = _truth_eb(ship_xy, auv_xy, yaw)
        errors.append(float(np.linalg.norm(fix.e_b_m - truth)))
        horizontal.append(hor)
        assert fix.range_m == pytest.approx(math.hypot(hor, DEPTH_M), rel=0.04)
    return np.array(errors), np.array(horizontal)


def test_noise_free_grid_within_1_cm() -> None:
    errors, _ = _grid_errors(LocalizerConfig())
    assert errors.max() < 0.01  # measured: below 1e-6 m


def test_plane_wave_model_has_bounded_far_field_bias() -> None:
    # eq (18) alone (the paper's Algorithm 1): a few per cent of the horizontal range at 3.8 m
    # depth, which is why the spherical refinement is the default.
    errors, horizontal = _grid_errors(LocalizerConfig(wave_model="plane"))
    assert errors.max() < 0.05 * horizontal.max()
    assert errors.max() > 0.05  # the bias is real, the refinement is not cosmetic
    assert np.all(errors <= 0.04 * horizontal + 0.005)


@pytest.mark.parametrize("yaw_rate", [0.0, 0.5])
def test_moving_vehicles_fix_refers_to_mid_window(yaw_rate: float) -> None:
    # AUV at 1 m/s (and turning), ship at 0.6 m/s inside the 50 ms window.
    cfg = AcousticChannelConfig(add_noise=False)
    t0 = 3.0
    ts = np.array([t0 - 0.5, t0 + 0.5])
    auv_v, ship_v = np.array([0.8, 0.6]), np.array([-0.36, 0.48])
    auv_p0, ship_p0, psi0 = np.array([1.0, -2.0]), np.array([5.0, 1.0]), 0.9
    auv = np.column_stack(
        [
            ts,
            auv_p0[0] + auv_v[0] * (ts - t0),
            auv_p0[1] + auv_v[1] * (ts - t0),
            psi0 + yaw_rate * (ts - t0),
        ]
    )
    ship = np.column_stack(
        [ts, ship_p0[0] + ship_v[0] * (ts - t0), ship_p0[1] + ship_v[1] * (ts - t0)]
    )
    buf = synthesize_buffer(t0, ship, auv, DEPTH_M, BeaconParams(), cfg, np.random.default_rng(0))
    fix = localize(buf.samples, DEPTH_M, LocalizerConfig())
    assert fix.valid
    tm = window_mid_time_s(t0, N, FS_HZ) - t0
    truth_mid = _truth_eb(ship_p0 + ship_v * tm, auv_p0 + auv_v * tm, psi0 + yaw_rate * tm)
    truth_start = _truth_eb(ship_p0, auv_p0, psi0)
    err_mid = float(np.linalg.norm(fix.e_b_m - truth_mid))
    # Measured 4.6 mm: the ~1 m/s closing speed shifts the tone by 0.05 Hz (0.003 bin); the
    # negative-frequency image then leaks into each channel's bin with a different phase
    # (about 0.2 mrad of dphi). The fix at the window start would be off by ~3 cm.
    assert err_mid < 0.01
    assert float(np.linalg.norm(fix.e_b_m - truth_start)) > 3 * err_mid


def test_phase_crb_formula() -> None:
    assert phase_crb_std_rad(10.0, 500) == pytest.approx(math.sqrt(1 / 5000))
    np.testing.assert_allclose(phase_crb_std_rad(np.array([1.0, 100.0]), 100), [0.1, 0.01])


@pytest.mark.parametrize("snr_db", [5.0, 10.0, 20.0, 30.0])
def test_aoa_std_near_crb_and_snr_estimate(snr_db: float) -> None:
    cfg = AcousticChannelConfig(snr_db=snr_db)
    ship_xy, auv_xy, psi = np.array([4.0, 3.0]), np.array([0.0, 0.0]), 0.3
    ship, auv = _static((4.0, 3.0), (0.0, 0.0, psi))
    eb = _truth_eb(ship_xy, auv_xy, psi)
    r = math.sqrt(eb @ eb + DEPTH_M**2)
    alpha, beta = math.acos(eb[0] / r), math.acos(eb[1] / r)
    rng = np.random.default_rng(int(snr_db * 10))
    fixes = [
        localize(
            synthesize_buffer(0.0, ship, auv, DEPTH_M, BeaconParams(), cfg, rng).samples,
            DEPTH_M,
            LocalizerConfig(),
        )
        for _ in range(400)
    ]
    assert all(f.valid for f in fixes)
    da = np.array([f.alpha_rad - alpha for f in fixes])
    db = np.array([f.beta_rad - beta for f in fixes])
    # CRB: per-channel phase sqrt(1 / (N SNR)), difference of two channels 2x the variance,
    # through eq (19): std_theta = std_dphi * c / (2 pi f d sin theta)
    snr = 10 ** (snr_db / 10)
    std_dphi = math.sqrt(2.0 / (N * snr))
    lam = C_MPS / F_HZ
    crb_a = std_dphi * lam / (2 * math.pi * BASELINE_M * math.sin(alpha))
    crb_b = std_dphi * lam / (2 * math.pi * BASELINE_M * math.sin(beta))
    for err, crb in ((da, crb_a), (db, crb_b)):
        ratio = float(np.std(err)) / crb
        assert 0.8 < ratio < 1.5, ratio
        assert abs(float(np.mean(err))) < 0.25 * crb  # unbiased
    # predicted std equals the bound at the measured SNR
    pred = np.mean([f.aoa_std_rad for f in fixes], axis=0)
    np.testing.assert_allclose(pred, [crb_a, crb_b], rtol=0.1)
    # SNR estimator tracks the truth
    snrs = np.array([f.snr_db for f in fixes])
    assert abs(float(snrs.mean()) - snr_db) < 0.5
    assert float(np.max(np.abs(snrs - snr_db))) < 2.0
    # predicted covariance of e_b matches the scatter (first-order, so only at moderate SNR)
    if snr_db >= 10.0:
        e = np.array([f.e_b_m for f in fixes])
        emp = np.cov(e.T)
        pred_cov = np.mean([f.cov_e_m2 for f in fixes], axis=0)
        np.testing.assert_allclose(np.diag(emp), np.diag(pred_cov), rtol=0.25)
        for f in fixes[:20]:
            np.testing.assert_allclose(f.cov_e_m2, f.cov_e_m2.T)
            assert np.all(np.linalg.eigvalsh(f.cov_e_m2) >= 0.0)


def test_low_snr_is_invalid_and_finite() -> None:
    cfg = AcousticChannelConfig(snr_db=-20.0)
    ship, auv = _static((4.0, 3.0), (0.0, 0.0, 0.3))
    rng = np.random.default_rng(11)
    for _ in range(30):
        fix = localize(
            synthesize_buffer(0.0, ship, auv, DEPTH_M, BeaconParams(), cfg, rng).samples,
            DEPTH_M,
            LocalizerConfig(),
        )
        assert not fix.valid
        assert fix.reason is FixReason.LOW_SNR
        _assert_all_finite(fix)
        assert fix.snr_db < 3.0
        np.testing.assert_array_equal(fix.e_b_m, [0.0, 0.0])


def test_whole_spectrum_search_when_no_expected_frequency() -> None:
    cfg = AcousticChannelConfig(add_noise=False)
    ship, auv = _static((4.0, 3.0), (0.0, 0.0, 0.3))
    beacon = BeaconParams(freq_hz=300.0)
    buf = synthesize_buffer(0.0, ship, auv, DEPTH_M, beacon, cfg, np.random.default_rng(0))
    fix = localize(buf.samples, DEPTH_M, LocalizerConfig(expected_freq_hz=None))
    assert fix.valid and fix.freq_hz == 300.0
    np.testing.assert_allclose(
        fix.e_b_m, _truth_eb(np.array([4.0, 3.0]), np.zeros(2), 0.3), atol=0.01
    )
    # restricted to 100 +- 20 Hz the 300 Hz tone is not there: only noise-level bins remain
    noisy = synthesize_buffer(
        0.0,
        ship,
        auv,
        DEPTH_M,
        beacon,
        AcousticChannelConfig(snr_db=30.0),
        np.random.default_rng(1),
    )
    assert localize(noisy.samples, DEPTH_M, LocalizerConfig(expected_freq_hz=None)).valid
    restricted = localize(noisy.samples, DEPTH_M, LocalizerConfig())
    assert not restricted.valid and restricted.reason is FixReason.LOW_SNR


def _tone(dphi_12: float, dphi_34: float, amp: float = 0.3) -> np.ndarray:
    n = np.arange(N)
    base = 2 * np.pi * F_HZ * n / FS_HZ
    ph = np.array([0.0, dphi_12, 0.5, 0.5 + dphi_34])  # Phi_2 - Phi_1, Phi_4 - Phi_3
    rng = np.random.default_rng(0)
    return amp * np.sin(base[None, :] + ph[:, None]) + 1e-6 * rng.standard_normal((4, N))


def test_impossible_geometry_reasons_and_no_nan() -> None:
    k = 2 * math.pi * BASELINE_M * F_HZ / C_MPS  # dphi for cos(theta) = 1
    arccos = localize(_tone(1.3 * k, 0.1), DEPTH_M, LocalizerConfig())
    assert arccos.reason is FixReason.ARCCOS_DOMAIN and not arccos.valid
    _assert_all_finite(arccos)
    horizon = localize(_tone(0.8 * k, 0.8 * k), DEPTH_M, LocalizerConfig())
    assert horizon.reason is FixReason.BELOW_HORIZON and not horizon.valid
    _assert_all_finite(horizon)
    assert horizon.alpha_rad == pytest.approx(math.acos(0.8), abs=1e-3)
    ok = localize(_tone(0.5 * k, -0.3 * k), DEPTH_M, LocalizerConfig(wave_model="plane"))
    assert ok.valid
    u, v = 0.5, -0.3
    den = math.sqrt(1 - u * u - v * v)
    np.testing.assert_allclose(ok.e_b_m, [DEPTH_M * u / den, DEPTH_M * v / den], rtol=1e-4)


def test_nonfinite_and_bad_depth_inputs() -> None:
    x = _tone(0.2, 0.1)
    x[2, 17] = np.nan
    fix = localize(x, DEPTH_M, LocalizerConfig())
    assert fix.reason is FixReason.NONFINITE_INPUT
    _assert_all_finite(fix)
    fix = localize(_tone(0.2, 0.1), float("nan"), LocalizerConfig())
    assert fix.reason is FixReason.NONFINITE_INPUT
    fix = localize(_tone(0.2, 0.1), -1.0, LocalizerConfig())
    assert fix.reason is FixReason.INVALID_DEPTH
    _assert_all_finite(fix)
    huge = localize(np.full((4, N), 1e300), DEPTH_M, LocalizerConfig())
    assert huge.reason is FixReason.NONFINITE_INPUT
    zeros = localize(np.zeros((4, N)), DEPTH_M, LocalizerConfig())
    assert zeros.reason is FixReason.LOW_SNR
    _assert_all_finite(zeros)
    with pytest.raises(ValueError, match="samples"):
        localize(np.zeros((3, N)), DEPTH_M, LocalizerConfig())


def test_int16_quantised_path_and_clipping() -> None:
    ship, auv = _static((4.0, 3.0), (0.0, 0.0, 0.3))
    truth = _truth_eb(np.array([4.0, 3.0]), np.zeros(2), 0.3)
    cfg_q = AcousticChannelConfig(snr_db=40.0, quantize=True)
    cfg_f = AcousticChannelConfig(snr_db=40.0)
    q = synthesize_buffer(0.0, ship, auv, DEPTH_M, BeaconParams(), cfg_q, np.random.default_rng(2))
    f = synthesize_buffer(0.0, ship, auv, DEPTH_M, BeaconParams(), cfg_f, np.random.default_rng(2))
    fq = localize(q.samples, DEPTH_M, LocalizerConfig(), gain=q.gain, clipped=q.clipped)
    ff = localize(f.samples, DEPTH_M, LocalizerConfig())
    assert fq.valid and ff.valid
    np.testing.assert_allclose(fq.e_b_m, ff.e_b_m, atol=2e-3)
    np.testing.assert_allclose(fq.e_b_m, truth, atol=0.05)
    assert fq.snr_db == pytest.approx(ff.snr_db, abs=0.3)
    # without the gain the counts are read as huge volts: same angles, same fix
    assert localize(q.samples, DEPTH_M, LocalizerConfig()).alpha_rad == pytest.approx(
        fq.alpha_rad, abs=1e-9
    )
    # overdriven: the DAQ flags clipping; symmetric clipping keeps the fundamental's phase
    loud = synthesize_buffer(
        0.0, ship, auv, DEPTH_M, BeaconParams(amplitude=8.0), cfg_q, np.random.default_rng(2)
    )
    assert loud.clipped
    kept = localize(loud.samples, DEPTH_M, LocalizerConfig(), gain=loud.gain, clipped=True)
    assert kept.valid
    np.testing.assert_allclose(kept.e_b_m, truth, atol=0.05)
    rejected = localize(
        loud.samples, DEPTH_M, LocalizerConfig(reject_clipped=True), gain=loud.gain, clipped=True
    )
    assert rejected.reason is FixReason.CLIPPED
    _assert_all_finite(rejected)


def test_localize_does_not_mutate_and_outputs_are_read_only() -> None:
    x = _tone(0.3, -0.2)
    x_copy = x.copy()
    fix = localize(x, DEPTH_M, LocalizerConfig())
    np.testing.assert_array_equal(x, x_copy)
    assert fix.valid
    for arr in (fix.e_b_m, fix.cov_e_m2, fix.aoa_std_rad, fix.channel_snr_db, fix.dphi_rad):
        assert not arr.flags.writeable
    q = (x * 1000).astype(np.int16)
    q_copy = q.copy()
    localize(q, DEPTH_M, LocalizerConfig(), gain=1000.0)
    np.testing.assert_array_equal(q, q_copy)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="expected_freq_hz"):
        LocalizerConfig(expected_freq_hz=6000.0)
    with pytest.raises(ValueError, match="baseline_12_m"):
        LocalizerConfig(baseline_12_m=0.0)
    assert window_mid_time_s(1.0, 500, 10_000.0) == pytest.approx(1.02495)


@pytest.mark.parametrize("horizontal_m", [20.0, 60.0, 150.0])
def test_spherical_refinement_converges_far_out(horizontal_m: float) -> None:
    cfg = AcousticChannelConfig(add_noise=False)
    ship_xy = horizontal_m * np.array([0.6, -0.8])
    ship, auv = _static((ship_xy[0], ship_xy[1]), (0.0, 0.0, 0.0))
    buf = synthesize_buffer(0.0, ship, auv, DEPTH_M, BeaconParams(), cfg, np.random.default_rng(0))
    fix = localize(buf.samples, DEPTH_M, LocalizerConfig())
    assert fix.valid
    # limited by the float32 samples, not by the solver
    assert np.linalg.norm(fix.e_b_m - ship_xy) < 1e-4 * horizontal_m


def test_max_range_marks_near_horizon_fixes() -> None:
    k = 2 * math.pi * BASELINE_M * F_HZ / C_MPS
    u = v = math.sqrt(0.999 / 2)  # eq (21) range: 3.8 / sqrt(0.001) = 120 m
    x = _tone(u * k, v * k)
    assert localize(x, DEPTH_M, LocalizerConfig()).valid
    far = localize(x, DEPTH_M, LocalizerConfig(max_range_m=100.0))
    assert far.reason is FixReason.BELOW_HORIZON
    _assert_all_finite(far)
