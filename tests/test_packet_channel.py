"""The packet-level optical channel (services/modem/core.py) against the closed-form BER."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.modem.core import (
    DEFAULT_LINE_RATES_BPS,
    Q_E_C,
    OpticalLinkConfig,
    bitrate_bps,
    choose_line_rate,
    frame_error_prob,
    line_ber,
    link_budget,
    noise_count_rate_per_s,
    resolved_background_radiance,
    root_gap_per_s,
)

CFG = OpticalLinkConfig()


def _closed_form_ber(p_r_w: float, rate_bps: float) -> float:
    """DESIGN.md: Q(B) = (sqrt(n_s + n_n) - sqrt(n_n)) / sqrt(B), BER = erfc(Q / sqrt 2) / 2."""
    n_s = CFG.responsivity_a_per_w * p_r_w / Q_E_C
    n_n = noise_count_rate_per_s(resolved_background_radiance(CFG), CFG)
    q = (math.sqrt(n_s + n_n) - math.sqrt(n_n)) / math.sqrt(rate_bps)
    return 0.5 * math.erfc(q / math.sqrt(2.0))


@pytest.mark.parametrize("r_m", [0.0, 0.8, 1.6, 2.1])
def test_ber_at_the_capacity_is_the_target_ber(r_m: float) -> None:
    link = link_budget((0.0, 0.0), (r_m, 0.0), 3.8, CFG)
    gap = float(root_gap_per_s(link.p_r_w, CFG))
    assert float(line_ber(gap, link.bitrate_bps)) == pytest.approx(CFG.ber, rel=1e-9)
    for rate in (1e6, 1e7, 1e8, link.bitrate_bps * 0.5):
        assert float(line_ber(gap, rate)) == pytest.approx(
            _closed_form_ber(link.p_r_w, rate), rel=1e-6, abs=1e-300
        )


def test_root_gap_matches_the_bit_rate_model() -> None:
    p = np.array([1e-9, 1e-8, 1e-7])
    gap = root_gap_per_s(p, CFG)
    q = math.sqrt(2.0) * 3.719016485455709  # Q for BER 1e-4 is 3.719; B = gap^2 / Q^2
    np.testing.assert_allclose(gap**2 / (q / math.sqrt(2.0)) ** 2, bitrate_bps(p, CFG), rtol=1e-6)


def test_frame_error_probability_closed_form_and_monte_carlo() -> None:
    for ber in (1e-9, 1e-6, 1e-4, 1e-2):
        for bits in (100, 8 * 1024, 8 * 16416):
            expect = 1.0 - (1.0 - ber) ** bits
            assert float(frame_error_prob(ber, bits)) == pytest.approx(expect, rel=1e-6)
    assert float(frame_error_prob(1e-15, 1000)) == pytest.approx(1e-12, rel=1e-6)
    rng = np.random.default_rng(4)
    ber, bits = 2e-4, 4000
    errors = rng.random((4000, bits)) < ber
    empirical = errors.any(axis=1).mean()
    assert empirical == pytest.approx(float(frame_error_prob(ber, bits)), abs=0.02)


def test_rate_choice_maximises_goodput_and_falls_smoothly_to_the_edge() -> None:
    frame_bits = 8 * (16384 + 32)
    rates, losses = [], []
    for r_m in np.linspace(0.0, 2.19, 12):
        link = link_budget((0.0, 0.0), (float(r_m), 0.0), 3.8, CFG)
        gap = float(root_gap_per_s(link.p_r_w, CFG))
        c = choose_line_rate(gap, frame_bits)
        good = [b * (1 - float(frame_error_prob(line_ber(gap, b), frame_bits)))
                for b in DEFAULT_LINE_RATES_BPS]
        assert c.line_rate_bps * (1 - c.frame_error_prob) == pytest.approx(max(good))
        assert c.line_rate_bps <= link.bitrate_bps  # never above the capacity at BER 1e-4
        rates.append(c.line_rate_bps)
        losses.append(c.frame_error_prob)
    assert rates == sorted(rates, reverse=True) and rates[-1] > 0
    # outside the field of view there is no signal: the modem keeps quiet
    dark = link_budget((0.0, 0.0), (3.0, 0.0), 3.8, CFG)
    assert choose_line_rate(float(root_gap_per_s(dark.p_r_w, CFG)), frame_bits).line_rate_bps == 0
