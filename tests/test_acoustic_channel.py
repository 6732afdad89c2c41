"""Acoustic channel and DAQ synthesis (eqs 1-4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.acquisition.core import (
    AcousticChannelConfig,
    BeaconParams,
    received_amplitude,
    synthesize_buffer,
    thorp_absorption_db_per_km,
    transmission_loss_db,
)
from shared.config import from_mapping

DEPTH_M = 3.8


def _static_tracks(
    ship_xy: tuple[float, float], auv_xyp: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray]:
    ship = np.array([[0.0, ship_xy[0], ship_xy[1]]])
    auv = np.array([[0.0, auv_xyp[0], auv_xyp[1], auv_xyp[2]]])
    return ship, auv


def _hydrophone_distances(
    ship_xy: tuple[float, float], auv_xyp: tuple[float, float, float], cfg: AcousticChannelConfig
) -> np.ndarray:
    c, s = math.cos(auv_xyp[2]), math.sin(auv_xyp[2])
    out = []
    for bx, by, bz in cfg.hydrophones_m:
        px = auv_xyp[0] + c * bx - s * by
        py = auv_xyp[1] + s * bx + c * by
        out.append(math.dist((px, py, DEPTH_M + bz), (ship_xy[0], ship_xy[1], 0.0)))
    return np.array(out)


def _fit_tone(x: np.ndarray, f_hz: float, fs_hz: float, t0_s: float) -> tuple[float, float]:
    """Least-squares amplitude and phase of ``A sin(2 pi f t + phase)``."""
    t = t0_s + np.arange(x.size) / fs_hz
    basis = np.column_stack([np.sin(2 * np.pi * f_hz * t), np.cos(2 * np.pi * f_hz * t)])
    (a_s, a_c), *_ = np.linalg.lstsq(basis, x.astype(np.float64), rcond=None)
    return math.hypot(a_s, a_c), math.atan2(a_c, a_s)


def test_thorp_at_100_hz_matches_eq4() -> None:
    f = 0.1  # kHz
    expected = 0.1 * f**2 / (1 + f**2) + 40 * f**2 / (4100 + f**2) + 2.75e-4 * f**2 + 0.003
    assert thorp_absorption_db_per_km(0.1) == pytest.approx(expected, rel=1e-12)
    assert thorp_absorption_db_per_km(0.1) == pytest.approx(0.0040904, rel=1e-4)
    # textbook magnitude: about 1 dB/km at 10 kHz
    assert thorp_absorption_db_per_km(10.0) == pytest.approx(1.0819, rel=1e-3)


def test_transmission_loss_units_and_monotonic() -> None:
    d = np.linspace(1.0, 5000.0, 400)
    tl = np.asarray(transmission_loss_db(d, 10_000.0, 1.5))
    assert np.all(np.diff(tl) > 0)
    # absorption term is d_km * dB/km: 2 km at 10 kHz adds 2 * 1.0819 dB over spreading
    expected = 1.5 * 10 * math.log10(2000.0) + 2.0 * thorp_absorption_db_per_km(10.0)
    assert transmission_loss_db(2000.0, 10_000.0, 1.5) == pytest.approx(expected, rel=1e-12)
    assert transmission_loss_db(1.0, 100.0, 2.0) == pytest.approx(0.001 * 0.0040904, rel=1e-3)
    a = received_amplitude(2.0, 8.0, 100.0, 1.5)
    assert a == pytest.approx(2.0 * 10 ** (-float(transmission_loss_db(8.0, 100.0, 1.5)) / 20))
    assert a == pytest.approx(2.0 * 8.0**-0.75, rel=1e-4)


def test_config_validation_and_loader() -> None:
    with pytest.raises(ValueError, match="spreading_kappa"):
        AcousticChannelConfig(spreading_kappa=2.5)
    with pytest.raises(ValueError, match="adc_bits"):
        AcousticChannelConfig(adc_bits=24)
    with pytest.raises(ValueError, match="hydrophones_m"):
        AcousticChannelConfig(hydrophones_m=((0.0, 0.0),))  # type: ignore[arg-type]
    cfg = from_mapping(
        AcousticChannelConfig,
        {"snr_db": 12.0, "hydrophones_m": [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0]]},
    )
    assert cfg.snr_db == 12.0
    assert cfg.hydrophones_m == AcousticChannelConfig().hydrophones_m
    assert AcousticChannelConfig().gain_counts_per_unit == pytest.approx(32767.0)


def test_noise_free_amplitude_and_phase_per_hydrophone() -> None:
    cfg = AcousticChannelConfig(add_noise=False)
    beacon = BeaconParams(freq_hz=100.0, amplitude=1.5, phase0_rad=0.4)
    ship_xy, auv_xyp = (4.0, 3.0), (0.5, -1.0, 0.7)
    ship, auv = _static_tracks(ship_xy, auv_xyp)
    t0 = 12.345
    buf = synthesize_buffer(t0, ship, auv, DEPTH_M, beacon, cfg, np.random.default_rng(1))
    assert buf.samples.shape == (4, 500)
    assert buf.samples.dtype == np.float32
    assert buf.gain == 1.0 and not buf.clipped
    assert buf.t0_s == t0 and buf.fs_hz == cfg.fs_hz
    d = _hydrophone_distances(ship_xy, auv_xyp, cfg)
    for i in range(4):
        amp, ph = _fit_tone(buf.samples[i], 100.0, cfg.fs_hz, t0)
        assert amp == pytest.approx(received_amplitude(1.5, d[i], 100.0, 1.5), rel=1e-5)
        expected = 0.4 - 2 * math.pi * 100.0 * d[i] / cfg.sound_speed_mps  # eq (2) phi_i
        assert math.remainder(ph - expected, 2 * math.pi) == pytest.approx(0.0, abs=1e-5)


def test_noise_level_matches_snr() -> None:
    cfg_clean = AcousticChannelConfig(add_noise=False)
    ship, auv = _static_tracks((6.0, -2.0), (0.0, 0.0, 0.0))
    for snr_db in (5.0, 20.0):
        cfg = AcousticChannelConfig(snr_db=snr_db)
        rng = np.random.default_rng(7)
        ratios = []
        for _ in range(40):
            noisy = synthesize_buffer(0.0, ship, auv, DEPTH_M, BeaconParams(), cfg, rng)
            clean = synthesize_buffer(
                0.0, ship, auv, DEPTH_M, BeaconParams(), cfg_clean, np.random.default_rng(0)
            )
            w = noisy.samples.astype(np.float64) - clean.samples
            a = np.array([_fit_tone(c, 100.0, cfg.fs_hz, 0.0)[0] for c in clean.samples])
            ratios.append((a**2 / 2) / np.var(w, axis=1))
        measured_db = 10 * np.log10(np.mean(ratios, axis=0))
        np.testing.assert_allclose(measured_db, snr_db, atol=0.3)


def test_phase_uncertainty_draws_per_buffer() -> None:
    std = 0.2
    cfg = AcousticChannelConfig(add_noise=False, phase_uncertainty_std_rad=std)
    ship, auv = _static_tracks((5.0, 0.0), (0.0, 0.0, 0.0))
    ref = synthesize_buffer(
        0.0,
        ship,
        auv,
        DEPTH_M,
        BeaconParams(),
        AcousticChannelConfig(add_noise=False),
        np.random.default_rng(0),
    )
    ref_ph = np.array([_fit_tone(c, 100.0, cfg.fs_hz, 0.0)[1] for c in ref.samples])
    rng = np.random.default_rng(3)
    offsets = []
    for _ in range(300):
        buf = synthesize_buffer(0.0, ship, auv, DEPTH_M, BeaconParams(), cfg, rng)
        ph = np.array([_fit_tone(c, 100.0, cfg.fs_hz, 0.0)[1] for c in buf.samples])
        offsets.append(np.remainder(ph - ref_ph + np.pi, 2 * np.pi) - np.pi)
    offsets_arr = np.array(offsets)
    np.testing.assert_allclose(offsets_arr.std(axis=0), std, rtol=0.15)
    assert abs(np.corrcoef(offsets_arr[:, 0], offsets_arr[:, 1])[0, 1]) < 0.2


def test_quantized_path_gain_and_clipping() -> None:
    ship, auv = _static_tracks((4.0, 3.0), (0.0, 0.0, 0.0))
    cfg_f = AcousticChannelConfig(add_noise=False)
    cfg_q = AcousticChannelConfig(add_noise=False, quantize=True)
    f = synthesize_buffer(0.0, ship, auv, DEPTH_M, BeaconParams(), cfg_f, np.random.default_rng(0))
    q = synthesize_buffer(0.0, ship, auv, DEPTH_M, BeaconParams(), cfg_q, np.random.default_rng(0))
    assert q.samples.dtype == np.int16
    assert q.gain == pytest.approx(32767.0)
    assert not q.clipped
    # a sensible part of the range at ~6 m: 10-60 % of full scale
    assert 0.1 * 32767 < np.abs(q.samples).max() < 0.6 * 32767
    np.testing.assert_allclose(q.samples / q.gain, f.samples, atol=0.6 / q.gain)
    loud = BeaconParams(amplitude=10.0)
    c = synthesize_buffer(0.0, ship, auv, DEPTH_M, loud, cfg_q, np.random.default_rng(0))
    assert c.clipped
    assert c.samples.max() == 32767 and c.samples.min() == -32768


def test_moving_tracks_are_interpolated_per_sample() -> None:
    cfg = AcousticChannelConfig(add_noise=False)
    t0 = 2.0
    # the AUV moves 1 m/s along x, the ship 0.6 m/s along y; sparse and dense tracks agree
    ts = np.array([t0 - 1.0, t0 + 1.0])
    ship_sparse = np.column_stack([ts, [3.0, 3.0], 4.0 + 0.6 * (ts - t0)])
    auv_sparse = np.column_stack([ts, 1.0 * (ts - t0), [0.0, 0.0], [0.2, 0.2]])
    td = t0 + np.arange(0, 500) / cfg.fs_hz
    ship_dense = np.column_stack([td, np.full_like(td, 3.0), 4.0 + 0.6 * (td - t0)])
    auv_dense = np.column_stack([td, 1.0 * (td - t0), np.zeros_like(td), np.full_like(td, 0.2)])
    a = synthesize_buffer(
        t0, ship_sparse, auv_sparse, DEPTH_M, BeaconParams(), cfg, np.random.default_rng(0)
    )
    b = synthesize_buffer(
        t0, ship_dense, auv_dense, DEPTH_M, BeaconParams(), cfg, np.random.default_rng(0)
    )
    np.testing.assert_allclose(a.samples, b.samples, atol=1e-6)
    # and differ from a frozen geometry at the window start
    frozen = synthesize_buffer(
        t0, ship_dense[:1], auv_dense[:1], DEPTH_M, BeaconParams(), cfg, np.random.default_rng(0)
    )
    assert np.max(np.abs(frozen.samples[:, -50:] - b.samples[:, -50:])) > 1e-4


def test_heading_is_unwrapped_before_interpolation() -> None:
    cfg = AcousticChannelConfig(add_noise=False)
    t0 = 0.0
    ts = np.array([0.0, cfg.n_samples / cfg.fs_hz])
    ship = np.array([[0.0, 3.0, 2.0]])
    wrapped = np.column_stack([ts, [0.0, 0.0], [0.0, 0.0], [3.1, -3.1]])
    unwrapped = np.column_stack([ts, [0.0, 0.0], [0.0, 0.0], [3.1, 2 * math.pi - 3.1]])
    a = synthesize_buffer(t0, ship, wrapped, DEPTH_M, BeaconParams(), cfg, np.random.default_rng(0))
    b = synthesize_buffer(
        t0, ship, unwrapped, DEPTH_M, BeaconParams(), cfg, np.random.default_rng(0)
    )
    np.testing.assert_allclose(a.samples, b.samples, atol=1e-6)


def test_short_track_is_held_flat() -> None:
    cfg = AcousticChannelConfig(add_noise=False)
    ship = np.array([[0.0, 3.0, 2.0], [0.01, 3.5, 2.0]])  # ends 10 ms into the window
    held = np.array([[0.0, 3.0, 2.0], [0.01, 3.5, 2.0], [10.0, 3.5, 2.0]])
    auv = np.array([[0.0, 0.0, 0.0, 0.0]])
    a = synthesize_buffer(0.0, ship, auv, DEPTH_M, BeaconParams(), cfg, np.random.default_rng(0))
    b = synthesize_buffer(0.0, held, auv, DEPTH_M, BeaconParams(), cfg, np.random.default_rng(0))
    np.testing.assert_array_equal(a.samples, b.samples)


def test_seeded_deterministic_and_inputs_not_mutated() -> None:
    cfg = AcousticChannelConfig(snr_db=10.0, phase_uncertainty_std_rad=0.05)
    ship = np.array([[0.0, 3.0, 2.0], [1.0, 3.6, 2.0]])
    auv = np.array([[0.0, 0.0, 0.0, 3.0], [1.0, 1.0, 0.0, -3.0]])
    ship_copy, auv_copy = ship.copy(), auv.copy()
    a = synthesize_buffer(0.1, ship, auv, DEPTH_M, BeaconParams(), cfg, np.random.default_rng(5))
    b = synthesize_buffer(0.1, ship, auv, DEPTH_M, BeaconParams(), cfg, np.random.default_rng(5))
    c = synthesize_buffer(0.1, ship, auv, DEPTH_M, BeaconParams(), cfg, np.random.default_rng(6))
    np.testing.assert_array_equal(a.samples, b.samples)
    assert not np.array_equal(a.samples, c.samples)
    np.testing.assert_array_equal(ship, ship_copy)
    np.testing.assert_array_equal(auv, auv_copy)
    assert not a.samples.flags.writeable


@pytest.mark.parametrize(
    ("ship", "auv", "depth"),
    [
        (np.zeros((0, 3)), np.zeros((1, 4)), DEPTH_M),
        (np.zeros((1, 4)), np.zeros((1, 4)), DEPTH_M),
        (np.array([[0.0, 1.0, 1.0], [0.0, 2.0, 2.0]]), np.zeros((1, 4)), DEPTH_M),
        (np.array([[0.0, np.nan, 1.0]]), np.zeros((1, 4)), DEPTH_M),
        (np.zeros((1, 3)), np.zeros((1, 4)), 0.0),
    ],
)
def test_malformed_inputs_raise(ship: np.ndarray, auv: np.ndarray, depth: float) -> None:
    with pytest.raises(ValueError):
        synthesize_buffer(
            0.0, ship, auv, depth, BeaconParams(), AcousticChannelConfig(), np.random.default_rng(0)
        )
