"""Tests of the 3-DOF AUV model (eqs 11-13, Table III) and its RK4 integrator."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from shared.config import from_mapping
from shared.geometry import rotation_2d, rotation_matrix, wrap_angle
from shared.vehicle import (
    VehicleParams,
    coriolis_matrix,
    damping_matrix,
    integrate,
    mass_matrix,
    nu_dot,
    rk4_step,
    state_derivative,
)

DT_S = 0.005
P = VehicleParams()


def kinetic_energy(nu: np.ndarray, p: VehicleParams) -> float:
    return float(0.5 * nu @ mass_matrix(p) @ nu)


def test_wrap_angle_range_and_types() -> None:
    rng = np.random.default_rng(1)
    a = rng.uniform(-50.0, 50.0, size=(4, 250))
    w = wrap_angle(a)
    assert isinstance(w, np.ndarray)
    assert w.shape == a.shape
    assert np.all(w > -math.pi)
    assert np.all(w <= math.pi)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(-1e-300) == -1e-300
    assert isinstance(wrap_angle(7.0), float)
    assert wrap_angle(math.radians(350.0)) == pytest.approx(math.radians(-10.0))


def test_rotations_eq_13() -> None:
    psi = 0.7
    r3 = rotation_matrix(psi)
    np.testing.assert_allclose(r3 @ r3.T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(r3[:2, :2], rotation_2d(psi))
    np.testing.assert_allclose(r3[2], [0.0, 0.0, 1.0])
    # Body surge at yaw 90 deg points along world +y.
    np.testing.assert_allclose(rotation_2d(math.pi / 2) @ [1.0, 0.0], [0.0, 1.0], atol=1e-15)


def test_defaults_are_table_iii() -> None:
    assert (P.m11_kg, P.m22_kg, P.m33_kgm2) == (120.0, 300.0, 96.0)
    assert (P.d11_lin, P.d11_quad, P.d22_lin, P.d22_quad, P.d33_lin, P.d33_quad) == (
        70.0,
        100.0,
        100.0,
        200.0,
        50.0,
        100.0,
    )


@pytest.mark.parametrize(
    ("field", "value"),
    [("m11_kg", 0.0), ("m22_kg", -1.0), ("m33_kgm2", math.nan), ("d22_quad", -0.1)],
)
def test_params_validation_names_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        VehicleParams(**{field: value})


def test_params_zero_damping_allowed_and_loadable() -> None:
    p = from_mapping(VehicleParams, {"d11_lin": 0, "m11_kg": 150})
    assert p.d11_lin == 0.0
    assert p.m11_kg == 150.0


def test_scaled() -> None:
    q = P.scaled(1.2, 0.5)
    assert q.m11_kg == pytest.approx(144.0)
    assert q.m33_kgm2 == pytest.approx(115.2)
    assert q.d22_quad == pytest.approx(100.0)
    assert q.d33_lin == pytest.approx(25.0)
    assert P.m11_kg == 120.0  # original unchanged
    with pytest.raises(ValueError, match="mass_factor"):
        P.scaled(0.0, 1.0)
    with pytest.raises(ValueError, match="damping_factor"):
        P.scaled(1.0, -1.0)


def test_matrices_match_paper() -> None:
    nu = np.array([0.7, -0.3, 0.2])
    np.testing.assert_array_equal(mass_matrix(P), np.diag([120.0, 300.0, 96.0]))
    c = coriolis_matrix(nu, P)
    expected_c = np.array(
        [[0.0, 0.0, -300.0 * -0.3], [0.0, 0.0, 120.0 * 0.7], [300.0 * -0.3, -120.0 * 0.7, 0.0]]
    )
    np.testing.assert_allclose(c, expected_c, rtol=0, atol=1e-12)
    np.testing.assert_allclose(c, -c.T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        damping_matrix(nu, P), np.diag([70 + 100 * 0.7, 100 + 200 * 0.3, 50 + 100 * 0.2])
    )


def test_nu_dot_equals_matrix_form_of_eq_11() -> None:
    rng = np.random.default_rng(11)
    p = P.scaled(1.3, 0.7)
    for _ in range(20):
        nu = rng.normal(scale=1.0, size=3)
        tau = rng.normal(scale=300.0, size=3)
        tau_w = rng.normal(scale=100.0, size=3)
        m = mass_matrix(p)
        rhs = tau + tau_w - coriolis_matrix(nu, p) @ nu - damping_matrix(nu, p) @ nu
        np.testing.assert_allclose(nu_dot(nu, tau, p, tau_w), np.linalg.solve(m, rhs), rtol=1e-12)
        np.testing.assert_allclose(
            nu_dot(nu, tau + tau_w, p), nu_dot(nu, tau, p, tau_w), rtol=1e-12, atol=1e-12
        )


def test_state_derivative_kinematics_eq_12() -> None:
    x = np.array([1.0, 2.0, 4.0, 0.5, -0.2, 0.1])  # yaw beyond pi on purpose
    tau = np.array([10.0, -20.0, 3.0])
    xd = state_derivative(x, tau, P)
    np.testing.assert_allclose(xd[:3], rotation_matrix(4.0) @ x[3:], rtol=1e-14)
    np.testing.assert_allclose(xd[3:], nu_dot(x[3:], tau, P), rtol=1e-14)


def test_rest_stays_at_rest() -> None:
    x0 = np.array([3.0, -2.0, 0.4, 0.0, 0.0, 0.0])
    traj = integrate(x0, np.zeros(3), DT_S, 2000, P)
    assert traj.shape == (2001, 6)
    np.testing.assert_array_equal(traj, np.tile(x0, (2001, 1)))


@pytest.mark.parametrize("force_n", [20.0, 100.0, 300.0, 1000.0, -250.0])
def test_constant_surge_force_settles_at_damping_balance(force_n: float) -> None:
    # 70 u + 100 u |u| = F; solve it independently of the model code.
    u_expected = brentq(lambda u: 70.0 * u + 100.0 * u * abs(u) - force_n, -10.0, 10.0)
    traj = integrate(np.zeros(6), [force_n, 0.0, 0.0], DT_S, 6000, P)  # 30 s
    final = traj[-1]
    assert final[3] == pytest.approx(u_expected, rel=1e-6)
    # Pure surge from rest on heading 0: no sway, no yaw, straight line along x.
    np.testing.assert_array_equal(traj[:, [1, 2, 4, 5]], 0.0)
    assert np.all(np.diff(traj[:, 3]) * math.copysign(1.0, force_n) >= 0.0)


def test_kinetic_energy_decays_monotonically_without_input() -> None:
    x0 = np.array([0.0, 0.0, 0.3, 1.2, -0.6, 0.5])
    traj = integrate(x0, np.zeros(3), DT_S, 4000, P)
    energy = np.array([kinetic_energy(row[3:], P) for row in traj])
    assert energy[0] > 0.0
    assert np.all(np.diff(energy) < 0.0)
    assert energy[-1] < 1e-3 * energy[0]


def test_coriolis_does_no_work() -> None:
    rng = np.random.default_rng(5)
    for _ in range(50):
        nu = rng.normal(size=3)
        assert float(nu @ coriolis_matrix(nu, P) @ nu) == pytest.approx(0.0, abs=1e-10)


def test_rk4_matches_solve_ivp_under_zoh_input() -> None:
    rng = np.random.default_rng(2024)
    n_periods, sub = 200, 10  # 10 s of 50 ms periods, ten 5 ms sub-steps each
    taus = rng.uniform(-400.0, 400.0, size=(n_periods, 3))
    taus[:, 2] *= 0.25
    tau_ws = np.zeros((n_periods, 3))
    tau_ws[60:80] = [350.0, 350.0, 350.0]  # a 1 s impulse, as in Section IV-D
    x_rk = np.array([5.0, -5.0, 0.0, 0.0, 0.0, 0.0])
    x_ref = x_rk.copy()
    max_err = 0.0
    for k in range(n_periods):
        x_rk = integrate(x_rk, taus[k], DT_S, sub, P, tau_ws[k])[-1]
        # The reference restarts at each hold boundary, where the input is discontinuous.
        sol = solve_ivp(
            lambda _t, y, k=k: state_derivative(y, taus[k], P, tau_ws[k]),
            (0.0, sub * DT_S),
            x_ref,
            method="DOP853",
            rtol=1e-10,
            atol=1e-12,
        )
        assert sol.success
        x_ref = sol.y[:, -1]
        max_err = max(max_err, float(np.max(np.abs(x_rk - x_ref))))
    # 1e-3 is the requirement; RK4 at 5 ms measures about 3e-8, so guard that margin too.
    assert max_err < 1e-6, max_err
    # The run must have gone somewhere for the comparison to mean anything.
    assert np.max(np.abs(x_ref[3:])) > 0.1


def test_integrate_equals_repeated_steps_and_keeps_yaw_unwrapped() -> None:
    x = np.array([0.0, 0.0, 3.0, 0.0, 0.0, 0.0])
    tau = np.array([0.0, 0.0, 200.0])  # r settles near 1.2 rad/s
    traj = integrate(x, tau, DT_S, 400, P)
    step = x.copy()
    for k in range(1, 401):
        step = rk4_step(step, tau, DT_S, P)
        np.testing.assert_array_equal(traj[k], step)
    assert traj[-1, 2] > math.pi + 1.0  # grew past pi without wrapping
    np.testing.assert_array_equal(integrate(x, tau, DT_S, 0, P), x[np.newaxis, :])


def test_inputs_not_mutated() -> None:
    x = np.array([1.0, 2.0, 0.5, 0.3, -0.1, 0.05])
    nu = x[3:].copy()
    tau = np.array([100.0, -50.0, 10.0])
    tau_w = np.array([5.0, 5.0, 5.0])
    copies = (x.copy(), nu.copy(), tau.copy(), tau_w.copy())
    coriolis_matrix(nu, P)
    damping_matrix(nu, P)
    nu_dot(nu, tau, P, tau_w)
    state_derivative(x, tau, P, tau_w)
    out = rk4_step(x, tau, DT_S, P, tau_w)
    traj = integrate(x, tau, DT_S, 5, P, tau_w)
    for original, copy in zip((x, nu, tau, tau_w), copies, strict=True):
        np.testing.assert_array_equal(original, copy)
    assert out is not x
    assert not np.shares_memory(traj, x)


@pytest.mark.parametrize(
    "call",
    [
        lambda: rk4_step(np.zeros(5), np.zeros(3), DT_S, P),
        lambda: rk4_step(np.zeros(6), np.zeros(2), DT_S, P),
        lambda: rk4_step(np.zeros(6), np.zeros(3), 0.0, P),
        lambda: integrate(np.zeros(6), np.zeros(3), DT_S, -1, P),
        lambda: nu_dot(np.zeros(3), np.zeros(3), P, np.zeros(4)),
    ],
)
def test_bad_shapes_and_steps_raise(call: Callable[[], object]) -> None:
    with pytest.raises(ValueError):
        call()
