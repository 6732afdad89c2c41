"""Optical link model (eqs 5-10, Table I), bit-rate calibration and connectivity cone."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from services.modem.core import (
    Cone,
    OpticalLinkConfig,
    bitrate_at,
    bitrate_bps,
    calibrate_background_radiance,
    channel_loss,
    concentrator_gain,
    effective_area,
    lambert_order,
    link_budget,
    link_budget_arrays,
    q_factor,
    radiant_intensity,
    received_power_dbw,
    received_power_w,
    solve_cone,
)
from shared.config import ConfigError, from_mapping

CFG = OpticalLinkConfig()

# DESIGN.md: log10 B(d) on axis with the calibrated background radiance.
EXPECTED_LOG10_B = {3.0: 9.34, 3.8: 8.83, 5.0: 8.20, 8.0: 6.99, 10.0: 6.34}


def test_lambert_order_eq6() -> None:
    assert lambert_order(math.radians(20.0)) == pytest.approx(11.14, abs=0.01)
    # m = 1 is the ideal Lambertian source: Phi_1/2 = 60 deg.
    assert lambert_order(math.radians(60.0)) == pytest.approx(1.0, abs=1e-12)


def test_concentrator_gain_eq8() -> None:
    assert concentrator_gain(1.52, math.radians(30.0)) == pytest.approx(9.2416, abs=1e-3)


def test_config_radians_and_validation() -> None:
    assert CFG.psi_c_rad == pytest.approx(math.pi / 6)
    assert CFG.phi_half_rad == pytest.approx(math.pi / 9)
    with pytest.raises(ValueError, match="psi_c_deg"):
        OpticalLinkConfig(psi_c_deg=95.0)
    with pytest.raises(ValueError, match="ber"):
        OpticalLinkConfig(ber=0.7)
    with pytest.raises(ConfigError, match="p_tx_w"):
        from_mapping(OpticalLinkConfig, {"p_tx_w": -1.0})
    cfg = from_mapping(OpticalLinkConfig, {"background_radiance": 2.0})
    assert cfg.background_radiance == 2.0


def test_q_factor() -> None:
    assert q_factor(1e-4) == pytest.approx(3.719, abs=1e-3)


def test_received_power_is_product_of_eqs_5_7_9() -> None:
    d = np.array([3.0, 5.0, 8.0])
    psi = np.array([0.0, 0.2, 0.4])
    expected = radiant_intensity(d, psi, CFG) * effective_area(psi, CFG) * channel_loss(d, CFG)
    np.testing.assert_allclose(received_power_w(d, psi, CFG), expected, rtol=1e-14)
    # Hand value on axis at 1 m: P (m+1)/(2 pi) * gain * A_r * exp(-K_a).
    m = lambert_order(CFG.phi_half_rad)
    hand = 0.25 * (m + 1) / (2 * math.pi) * 9.2416 * 1e-4 * math.exp(-0.15)
    assert float(received_power_w(1.0, 0.0, CFG)) == pytest.approx(hand, rel=1e-4)
    np.testing.assert_allclose(
        received_power_dbw(d, psi, CFG, xi_db=-3.0),
        10 * np.log10(expected) - 3.0,
        rtol=1e-12,
    )


def test_inputs_not_mutated() -> None:
    d = np.array([3.0, 5.0])
    psi = np.array([0.1, 0.2])
    d0, psi0 = d.copy(), psi.copy()
    bitrate_at(d, psi, CFG)
    link_budget_arrays(np.zeros((2, 2)), np.ones((2, 2)), np.array([3.8, 3.8]), CFG)
    np.testing.assert_array_equal(d, d0)
    np.testing.assert_array_equal(psi, psi0)


def test_calibrated_background_radiance_near_1_50() -> None:
    l_bg = calibrate_background_radiance(CFG)
    assert l_bg == pytest.approx(1.50, abs=0.01)
    # It really puts B = 10 Mbps at d_c_target on axis.
    pinned = dataclasses.replace(CFG, background_radiance=l_bg)
    assert float(bitrate_at(CFG.d_c_target_m, 0.0, pinned)) == pytest.approx(1e7, rel=1e-9)
    # The field being solved for does not influence the calibration.
    assert calibrate_background_radiance(pinned) == l_bg


def test_calibration_unreachable_target_raises() -> None:
    with pytest.raises(ValueError, match="target_bitrate_bps"):
        calibrate_background_radiance(OpticalLinkConfig(target_bitrate_bps=1e12))


def test_background_slows_link() -> None:
    brighter = dataclasses.replace(CFG, background_radiance=2 * calibrate_background_radiance(CFG))
    assert float(bitrate_at(5.0, 0.0, brighter)) < float(bitrate_at(5.0, 0.0, CFG))


@pytest.mark.parametrize("d_m,expected", sorted(EXPECTED_LOG10_B.items()))
def test_log10_bitrate_on_axis(d_m: float, expected: float) -> None:
    assert float(np.log10(bitrate_at(d_m, 0.0, CFG))) == pytest.approx(expected, abs=0.02)


def test_bitrate_grows_as_power_squared() -> None:
    p = np.array([1e-7, 2e-7])
    b = bitrate_bps(p, CFG)
    assert b[1] / b[0] == pytest.approx(4.0, rel=1e-3)
    assert float(bitrate_bps(0.0, CFG)) == 0.0


def test_bitrate_zero_outside_fov() -> None:
    psi = np.array([math.radians(29.9), math.radians(30.1), math.radians(60.0), -0.6])
    b = bitrate_at(np.full(4, 4.0), psi, CFG)
    assert b[0] > 0.0
    np.testing.assert_array_equal(b[1:], 0.0)
    assert np.all(received_power_w(4.0, psi[1:], CFG) == 0.0)
    # Explicit psi masks even a positive power.
    assert float(bitrate_bps(1e-6, CFG, psi_rad=0.6)) == 0.0


def test_bitrate_monotonic_in_distance_and_angle() -> None:
    d = np.linspace(0.5, 20.0, 400)
    b = bitrate_at(d, 0.0, CFG)
    assert np.all(np.diff(b) < 0.0)
    psi = np.linspace(0.0, CFG.psi_c_rad, 100)
    b_psi = bitrate_at(4.0, psi, CFG)
    assert np.all(np.diff(b_psi) < 0.0)


def test_nonpositive_distance_rejected() -> None:
    with pytest.raises(ValueError, match="d_m"):
        received_power_w(np.array([1.0, 0.0]), 0.0, CFG)


def test_solve_cone_matches_paper() -> None:
    cone = solve_cone(CFG)
    assert cone.d_c_m == pytest.approx(7.968, abs=0.01)
    assert cone.h_c_m == pytest.approx(6.9005, abs=0.005)
    assert cone.half_angle_rad == pytest.approx(math.radians(30.0))
    assert float(cone.radius_at_depth(3.8)) == pytest.approx(2.194, abs=1e-3)


def test_solve_cone_follows_pinned_background() -> None:
    l_bg = calibrate_background_radiance(CFG)
    dimmer = dataclasses.replace(CFG, background_radiance=l_bg / 4)
    # B ~ 1/n_n, so less background light lengthens the cone.
    assert solve_cone(dimmer).d_c_m > solve_cone(CFG).d_c_m + 0.5


def test_cone_radius_profile() -> None:
    cone = Cone(d_c_m=7.968, half_angle_rad=math.radians(30.0))
    h = np.array([-1.0, 0.0, 3.8, cone.h_c_m, 7.5, 7.968, 8.5])
    r = cone.radius_at_depth(h)
    tan30 = math.tan(math.radians(30.0))
    np.testing.assert_allclose(r[:4], [0.0, 0.0, 3.8 * tan30, cone.h_c_m * tan30], atol=1e-12)
    assert r[4] == pytest.approx(math.sqrt(7.968**2 - 7.5**2))
    assert r[5] == pytest.approx(0.0, abs=1e-12)
    assert r[6] == 0.0
    # Widest at h_c, where lateral surface meets the spherical cap.
    fine = np.linspace(0.0, 8.0, 8001)
    assert fine[np.argmax(cone.radius_at_depth(fine))] == pytest.approx(cone.h_c_m, abs=1e-3)


def test_cone_contains_boundaries() -> None:
    cone = Cone(d_c_m=7.968, half_angle_rad=math.radians(30.0))
    r_edge = 3.8 * math.tan(math.radians(30.0))
    eps = 1e-9
    dx = np.array([0.0, r_edge * (1 - eps), r_edge * (1 + eps), 0.0, 0.0])
    dy = np.zeros(5)
    h = np.array([3.8, 3.8, 3.8, 7.968 * (1 - eps), 7.968 * (1 + eps)])
    np.testing.assert_array_equal(cone.contains(dx, dy, h), [True, True, False, True, False])
    # Diagonal offsets use the horizontal distance, not each axis.
    c = r_edge / math.sqrt(2)
    assert bool(cone.contains(c * (1 - eps), c * (1 - eps), 3.8))
    assert not bool(cone.contains(c * (1 + eps), c * (1 + eps), 3.8))
    # Spherical cap below h_c: inside the lateral surface but beyond the slant height.
    assert not bool(cone.contains(2.0, 0.0, 7.8))
    assert bool(cone.contains(1.0, 0.0, 7.8))
    # At or above the apex: outside.
    assert not bool(cone.contains(0.0, 0.0, 0.0))
    assert not bool(cone.contains(0.0, 0.0, -1.0))


def test_cone_contains_randomised_against_angles() -> None:
    rng = np.random.default_rng(20240611)
    cone = solve_cone(CFG)
    dx = rng.uniform(-6.0, 6.0, 5000)
    dy = rng.uniform(-6.0, 6.0, 5000)
    h = rng.uniform(0.1, 9.0, 5000)
    d = np.sqrt(dx**2 + dy**2 + h**2)
    psi = np.arccos(h / d)
    expected = (psi <= cone.half_angle_rad) & (d <= cone.d_c_m)
    np.testing.assert_array_equal(cone.contains(dx, dy, h), expected)


def test_link_budget_geometry() -> None:
    # Start of Section IV-B: AUV at (5, -5), ship at the origin, depth 3.8 m -> 8.03 m, outside.
    s = link_budget([0.0, 0.0], [5.0, -5.0], 3.8, CFG)
    assert s.d_m == pytest.approx(8.03, abs=0.005)
    assert s.psi_rad == pytest.approx(math.atan2(math.hypot(5, 5), 3.8))
    assert s.p_r_w == 0.0 and s.bitrate_bps == 0.0
    assert not s.in_cone and not s.link_up
    # Directly above: psi = 0, d = depth, link up with ~674 Mbps (log10 8.83).
    s = link_budget([1.0, 2.0], [1.0, 2.0], 3.8, CFG)
    assert s.psi_rad == 0.0 and s.d_m == pytest.approx(3.8)
    assert math.log10(s.bitrate_bps) == pytest.approx(8.83, abs=0.02)
    assert s.in_cone and s.link_up
    assert isinstance(s.in_cone, bool) and isinstance(s.bitrate_bps, float)


def test_link_budget_arrays_matches_scalar() -> None:
    rng = np.random.default_rng(7)
    ship = rng.uniform(-3.0, 3.0, (50, 2))
    auv = ship + rng.uniform(-3.0, 3.0, (50, 2))
    depth = rng.uniform(2.0, 8.0, 50)
    a = link_budget_arrays(ship, auv, depth, CFG)
    assert a.d_m.shape == (50,) and a.in_cone.dtype == bool
    assert a.in_cone.any() and not a.in_cone.all()
    for i in range(0, 50, 7):
        s = link_budget(ship[i], auv[i], float(depth[i]), CFG)
        assert s.d_m == pytest.approx(a.d_m[i])
        assert s.bitrate_bps == pytest.approx(a.bitrate_bps[i])
        assert s.in_cone == bool(a.in_cone[i])
        assert s.link_up == bool(a.link_up[i])
    np.testing.assert_array_equal(a.link_up, a.bitrate_bps >= 1e7)
    # Scalar depth broadcasts.
    b = link_budget_arrays(ship, auv, 3.8, CFG)
    assert b.d_m.shape == (50,)


def test_link_budget_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match="ship_xy"):
        link_budget([0.0, 0.0, 0.0], [1.0, 1.0], 3.8, CFG)
    with pytest.raises(ValueError, match="depth_m"):
        link_budget([0.0, 0.0], [1.0, 1.0], 0.0, CFG)
