"""Tests of the PD law of eq (14) and the thrust saturation helper."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.controller.pd import PDGains, pd_control, tau_clip


def test_default_gains_are_section_iv_b() -> None:
    g = PDGains()
    assert g.kp == (60.0, 100.0, 50.0)
    assert g.kv == (30.0, 20.0, 1.0)


def test_gains_applied_per_axis() -> None:
    g = PDGains(kp=(1.0, 2.0, 3.0), kv=(10.0, 20.0, 30.0))
    for axis in range(3):
        unit = np.zeros(3)
        unit[axis] = 0.5
        np.testing.assert_allclose(pd_control(unit, np.zeros(3), g), np.array(g.kp) * unit)
        np.testing.assert_allclose(pd_control(np.zeros(3), unit, g), np.array(g.kv) * unit)
    tau = pd_control([1.0, -2.0, 0.25], [0.5, 0.1, -0.2], PDGains())
    np.testing.assert_allclose(
        tau, [60 * 1 + 30 * 0.5, 100 * -2 + 20 * 0.1, 50 * 0.25 + 1 * -0.2], rtol=1e-14
    )


@pytest.mark.parametrize(
    ("err_deg", "equiv_deg"), [(350.0, -10.0), (-350.0, 10.0), (190.0, -170.0)]
)
def test_heading_error_is_wrapped(err_deg: float, equiv_deg: float) -> None:
    g = PDGains()
    wrapped = pd_control([0.0, 0.0, math.radians(err_deg)], np.zeros(3), g)
    direct = pd_control([0.0, 0.0, math.radians(equiv_deg)], np.zeros(3), g)
    np.testing.assert_allclose(wrapped, direct, atol=1e-12)
    assert math.copysign(1.0, wrapped[2]) == math.copysign(1.0, equiv_deg)


def test_inputs_not_mutated() -> None:
    eta_err = np.array([1.0, 2.0, math.radians(350.0)])
    nu_err = np.array([0.1, 0.2, 0.3])
    tau = np.array([500.0, -500.0, 10.0])
    copies = (eta_err.copy(), nu_err.copy(), tau.copy())
    pd_control(eta_err, nu_err, PDGains())
    tau_clip(tau, (100.0, 100.0, 100.0))
    for a, b in zip((eta_err, nu_err, tau), copies, strict=True):
        np.testing.assert_array_equal(a, b)


def test_tau_clip_is_symmetric_per_axis() -> None:
    out = tau_clip([500.0, -500.0, 10.0], (100.0, 200.0, 5.0))
    np.testing.assert_array_equal(out, [100.0, -200.0, 5.0])
    np.testing.assert_array_equal(tau_clip([-7.0, 3.0, 1.0], (math.inf,) * 3), [-7.0, 3.0, 1.0])
    with pytest.raises(ValueError, match="tau_max"):
        tau_clip([0.0, 0.0, 0.0], (1.0, -1.0, 1.0))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"kp": (1.0, -1.0, 1.0)}, "kp"),
        ({"kv": (1.0, 1.0, math.nan)}, "kv"),
        ({"kp": (1.0, 1.0)}, "kp"),
    ],
)
def test_gain_validation(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        PDGains(**kwargs)  # type: ignore[arg-type]


def test_bad_shape_raises() -> None:
    with pytest.raises(ValueError, match="eta_err"):
        pd_control([1.0, 2.0], np.zeros(3), PDGains())
