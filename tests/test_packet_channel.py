"""The packet-level optical channel (services/modem/core.py) against the closed-form BER."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.modem.core import (
    DEFAULT_LINE_RATES_BPS,
    Q_E_C,
    OpticalLinkConfig,
    best_frame_bytes,
    best_payload_bytes,
    bitrate_bps,
    choose_line_rate,
    expected_goodput_bps,
    frame_error_prob,
    goodput_bound_bps,
    line_ber,
    line_rate_grid,
    link_budget,
    noise_count_rate_per_s,
    q_factor,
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


def test_best_payload_length_is_the_numeric_argmax() -> None:
    lengths = np.arange(16, 70_000, 1.0)
    for ber in (1e-7, 1e-5, 3e-4):
        good = np.exp(8 * (lengths + 32) * np.log1p(-ber)) * lengths / (lengths + 32)
        best = float(lengths[np.argmax(good)])
        assert float(best_payload_bytes(ber, 32, 16, 70_000)) == pytest.approx(best, abs=1.0)
    assert float(best_payload_bytes(1e-12, 32)) == 65536  # clipped to the range
    assert float(best_payload_bytes(0.01, 32)) == 256


def test_goodput_bound_is_the_max_over_rates_and_lengths() -> None:
    gaps = np.array([2000.0, 16600.0, 37000.0])  # capacity 0.29, 20 and 99 Mbit/s
    rates = line_rate_grid(1e6, 1e9)
    bound = goodput_bound_bps(gaps, rates, 32)
    lengths = np.arange(256, 65537, 64.0)
    brute = [
        max(float(expected_goodput_bps(g, rates, float(L), 32).max()) for L in lengths)
        for g in gaps
    ]
    np.testing.assert_allclose(bound, brute, rtol=2e-3)
    # scale-free: away from the range's ends the bound is a fixed fraction of the capacity
    cap = gaps[1:] ** 2 / q_factor(1e-4) ** 2
    np.testing.assert_allclose(bound[1:] / cap, 0.724, rtol=5e-3)


def test_frame_length_for_goodput_is_position_free_and_256_bytes() -> None:
    assert best_frame_bytes(32) == 256  # the shortest allowed: the header is small
    assert best_frame_bytes(0) == 256
    assert best_frame_bytes(32, 16, 65536) < 256  # with shorter frames allowed, shorter still
    assert 256 < best_frame_bytes(4096) <= 65536  # a heavy header wants longer frames


def test_rate_choice_keeps_losses_within_what_the_acks_can_name() -> None:
    gap = q_factor(1e-4) * math.sqrt(300e6)
    rates = line_rate_grid(1e6, 1e9)
    bits = 8 * (256 + 32)
    free = choose_line_rate(gap, bits, rates)
    held = choose_line_rate(gap, bits, rates, max_losses_per_s=64.0)
    assert free.frame_error_prob * free.line_rate_bps / bits > 64.0
    assert held.frame_error_prob * held.line_rate_bps / bits <= 64.0
    assert held.line_rate_bps < free.line_rate_bps
    none = choose_line_rate(gap, bits, rates, max_losses_per_s=0.0)
    assert none.frame_error_prob * none.line_rate_bps / bits == 0.0  # underflows to 0
    far = choose_line_rate(1.0, bits, rates, max_losses_per_s=0.0)  # no signal at all
    assert far.line_rate_bps == 0.0  # the slowest rate stays allowed, and is still no use
