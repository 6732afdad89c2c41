"""Tests of the adaptive MPC (eqs 15-17): model, QP plumbing, bounds, failures, closed loop."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from services.controller.mpc import AdaptiveMPC, MPCConfig
from services.controller.pd import PDGains, pd_control
from shared.config import ConfigError, from_mapping
from shared.geometry import FloatArray, rotation_2d, wrap_angle
from shared.vehicle import VehicleParams, nu_dot, rk4_step

DEPTH_M = 3.8
CONE_RADIUS_M = DEPTH_M * math.tan(math.radians(30.0))  # 2.194 m
TS_S = 0.05
SUBSTEPS = 10
DT_PLANT_S = 0.005
X0 = (5.0, -5.0, 0.0, 0.0, 0.0, 0.0)

Ship = Callable[[float], tuple[float, float, float, float, float]]
"""t -> (x, y, heading, vx, vy) of the ship."""


def stationary_ship(t_s: float) -> tuple[float, float, float, float, float]:
    return 0.0, 0.0, 0.0, 0.0, 0.0


def straight_ship(t_s: float) -> tuple[float, float, float, float, float]:
    return 0.5 * t_s, 0.0, 0.0, 0.5, 0.0


def closed_loop(
    controller: AdaptiveMPC | str,
    duration_s: float = 20.0,
    ship: Ship = stationary_ship,
    plant: VehicleParams | None = None,
    tau_w: Callable[[float], FloatArray | None] | None = None,
    feed_forward: bool = False,
    noise_rng: np.random.Generator | None = None,
) -> dict[str, FloatArray]:
    """One-process loop with TRUE relative position: 50 ms control, 10 x 5 ms RK4 plant."""
    p = VehicleParams() if plant is None else plant
    x = np.array(X0)
    n = round(duration_s / TS_S)
    dist = np.empty(n)
    taus = np.empty((n, 3))
    for k in range(n):
        t = k * TS_S
        sx, sy, sh, svx, svy = ship(t)
        psi = float(x[2])
        e_w = np.array([sx - x[0], sy - x[1]])
        dist[k] = math.hypot(*e_w)
        e_b = rotation_2d(psi).T @ e_w  # what the localizer gives
        if noise_rng is not None:
            e_b = e_b + noise_rng.normal(0.0, 0.05, 2)
        yaw_err = wrap_angle(sh - psi)
        nu = x[3:].copy()
        if controller == "pd":
            # eq (14) in the body frame, stationary-ship velocity error
            tau = pd_control(np.array([e_b[0], e_b[1], yaw_err]), -nu, PDGains())
        else:
            assert isinstance(controller, AdaptiveMPC)
            eta_err = np.array([*(rotation_2d(psi) @ e_b), yaw_err])
            rel = None
            if feed_forward:
                rel = np.array([svx, svy, 0.0]) - np.array([*(rotation_2d(psi) @ nu[:2]), nu[2]])
            tau = controller.step(eta_err, nu, psi, rel).tau
        taus[k] = tau
        for i in range(SUBSTEPS):
            tw = None if tau_w is None else tau_w(t + i * DT_PLANT_S)
            x = rk4_step(x, tau, DT_PLANT_S, p, tw)
    return {"dist": dist, "tau": taus}


def first_entry(dist: FloatArray) -> int:
    inside = dist < CONE_RADIUS_M
    assert inside.any(), f"never entered the cone (min distance {dist.min():.3f} m)"
    return int(np.argmax(inside))


def new_mpc(**kw: Any) -> AdaptiveMPC:
    return AdaptiveMPC(dataclasses.replace(MPCConfig(), **kw), VehicleParams())


def assert_within_bounds(taus: FloatArray, cfg: MPCConfig, tau0: FloatArray | None = None) -> None:
    u_max = np.asarray(cfg.u_max)
    du_max = np.asarray(cfg.du_max)
    prev = np.vstack([np.zeros((1, 3)) if tau0 is None else tau0[None, :], taus[:-1]])
    assert np.all(np.isfinite(taus))
    assert np.all(np.abs(taus) <= u_max + 1e-9), np.abs(taus).max(axis=0)
    assert np.all(np.abs(taus - prev) <= du_max + 1e-9), np.abs(taus - prev).max(axis=0)


# ------------------------------------------------------------------------------- config
def test_defaults_are_valid_and_loadable() -> None:
    cfg = from_mapping(MPCConfig, {"horizon_np": 30, "discretisation": "zoh"})
    assert cfg.horizon_np == 30 and cfg.discretisation == "zoh"
    assert MPCConfig().horizon_nc <= MPCConfig().horizon_np


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"horizon_np": 0}, "horizon_np"),
        ({"horizon_np": 4, "horizon_nc": 5}, "horizon_nc"),
        ({"ts_s": 0.0}, "ts_s"),
        ({"q_diag": (1.0, 1.0, 1.0, 1.0, 1.0, -1.0)}, "q_diag"),
        ({"p_diag": (1.0, 1.0)}, "p_diag"),
        ({"u_max": (300.0, 0.0, 150.0)}, "u_max"),
        ({"du_max": (60.0, math.inf, 30.0)}, "du_max"),
        ({"discretisation": "rk4"}, "discretisation"),
        ({"max_iter": 0}, "max_iter"),
        ({"eps_abs": 0.0}, "eps_abs"),
        ({"time_limit_s": -1.0}, "time_limit_s"),
        ({"warm_start_mode": "zero"}, "warm_start_mode"),
    ],
)
def test_config_rejects_bad_values(kw: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(MPCConfig(), **kw)


def test_from_mapping_rejects_unknown_key() -> None:
    with pytest.raises(ConfigError, match="horizon"):
        from_mapping(MPCConfig, {"horizon": 10})


# ------------------------------------------------------------------------------- model
def _error_model(s: FloatArray, tau: FloatArray, psi_ref: float, p: VehicleParams) -> FloatArray:
    """Nonlinear s_dot for s = [eta_err, nu] with a stationary ship (eqs 11-13)."""
    psi = psi_ref - s[2]
    e_dot = -np.array([*(rotation_2d(psi) @ s[3:5]), s[5]])
    return np.concatenate([e_dot, nu_dot(s[3:], tau, p)])


def test_linearisation_is_the_exact_jacobian() -> None:
    rng = np.random.default_rng(1)
    p = VehicleParams()
    mpc = AdaptiveMPC(MPCConfig(), p)
    for _ in range(20):
        eta = np.array([*rng.uniform(-5.0, 5.0, 2), rng.uniform(-1.0, 1.0)])
        nu = rng.uniform([-1.0, -0.8, -0.5], [1.0, 0.8, 0.5])
        psi = float(rng.uniform(-math.pi, math.pi))
        psi_ref = psi + eta[2]
        lm = mpc.linearise(eta, nu, psi)
        jac = (lm.a_d - np.eye(6)) / TS_S  # Euler: A_d = I + Ts J
        bmat = lm.b_d / TS_S
        c = lm.c_d / TS_S
        s0 = np.concatenate([eta, nu])
        # exact at the operating point (affine term included) for any tau
        tau = rng.uniform(-300.0, 300.0, 3)
        np.testing.assert_allclose(jac @ s0 + bmat @ tau + c, _error_model(s0, tau, psi_ref, p))
        # Jacobian against central differences of the nonlinear model
        h = 1e-6
        fd = np.empty((6, 6))
        for i in range(6):
            d = np.zeros(6)
            d[i] = h
            fd[:, i] = (
                _error_model(s0 + d, tau, psi_ref, p) - _error_model(s0 - d, tau, psi_ref, p)
            ) / (2 * h)
        np.testing.assert_allclose(jac, fd, atol=1e-6)
        np.testing.assert_allclose(bmat, np.diag([0.0] * 3 + [1 / 120, 1 / 300, 1 / 96])[:, 3:])


def test_zoh_predicts_the_plant_better_than_euler_over_one_step() -> None:
    rng = np.random.default_rng(3)
    p = VehicleParams()
    models = {d: AdaptiveMPC(MPCConfig(discretisation=d), p) for d in ("euler", "zoh")}
    one_step: dict[str, list[float]] = {"euler": [], "zoh": []}
    horizon: dict[str, list[float]] = {"euler": [], "zoh": []}
    for _ in range(200):
        psi0 = float(rng.uniform(-math.pi, math.pi))
        nu0 = rng.uniform([-1.0, -0.8, -0.5], [1.0, 0.8, 0.5])
        pos0 = rng.uniform(-5.0, 5.0, 2)
        psi_ref = psi0 + float(rng.uniform(-1.0, 1.0))
        tau = rng.uniform(-1.0, 1.0, 3) * np.array([300.0, 500.0, 150.0])
        eta = np.array([-pos0[0], -pos0[1], psi_ref - psi0])  # ship at the origin
        x = np.array([*pos0, psi0, *nu0])
        truth = []
        for _k in range(20):
            for _i in range(SUBSTEPS):
                x = rk4_step(x, tau, DT_PLANT_S, p)
            truth.append([-x[0], -x[1], psi_ref - x[2], *x[3:]])
        for name, mpc in models.items():
            lm = mpc.linearise(eta, nu0, psi0)
            s = np.concatenate([eta, nu0])
            err = []
            for k in range(20):
                s = lm.a_d @ s + lm.b_d @ tau + lm.c_d
                err.append(float(np.linalg.norm(s - truth[k])))
            one_step[name].append(err[0])
            horizon[name].append(float(np.sqrt(np.mean(np.square(err)))))
    e1 = np.array(one_step["euler"])
    z1 = np.array(one_step["zoh"])
    assert np.all(z1 < e1)
    assert z1.mean() < 0.1 * e1.mean()
    # Over the whole 1 s horizon the linearisation error dominates: on par, within 5 %.
    assert np.mean(horizon["zoh"]) < 1.05 * np.mean(horizon["euler"])


def test_qp_plan_obeys_the_new_linear_model_after_pattern_updates() -> None:
    """Values written into the fixed pattern reach OSQP, including entries 0 at setup."""
    mpc = new_mpc(eps_abs=1e-7, eps_rel=1e-7)
    # setup point is rest at psi = 0 where sin(psi), v r, u v ... are all zero
    for _ in range(3):
        assert mpc.step(np.array([-3.0, 2.0, 0.0]), np.zeros(3), 0.0).ok
    eta = np.array([1.5, -2.5, 0.4])
    nu = np.array([0.6, -0.4, 0.3])
    psi = 1.1
    res = mpc.step(eta, nu, psi)
    assert res.ok
    plan = mpc.last_plan()
    assert plan is not None
    states, taus = plan
    lm = mpc.linearise(eta, nu, psi)
    np.testing.assert_allclose(states[0], np.concatenate([eta, nu]), atol=1e-6)
    for k in range(mpc.cfg.horizon_np):
        pred = lm.a_d @ states[k] + lm.b_d @ taus[k] + lm.c_d
        np.testing.assert_allclose(states[k + 1], pred, atol=1e-5)
    # the plan's inputs respect the box and the move blocking (held after Nc)
    assert np.all(np.abs(taus) <= np.asarray(mpc.cfg.u_max) * (1 + 1e-6))
    nc = mpc.cfg.horizon_nc
    np.testing.assert_array_equal(
        taus[nc - 1 :], np.broadcast_to(taus[nc - 1], taus[nc - 1 :].shape)
    )


@pytest.mark.parametrize(("n_p", "n_c"), [(1, 1), (5, 1), (8, 8), (30, 5)])
def test_other_horizons_build_and_solve(n_p: int, n_c: int) -> None:
    mpc = new_mpc(horizon_np=n_p, horizon_nc=n_c)
    for _ in range(5):
        res = mpc.step(np.array([-4.0, 3.0, 0.2]), np.array([0.2, 0.1, 0.0]), 0.3)
        assert res.ok, res.status
    plan = mpc.last_plan()
    assert plan is not None
    assert plan[0].shape == (n_p + 1, 6) and plan[1].shape == (n_p, 3)
    assert np.all(np.abs(res.tau) > 0.0)
    assert mpc.setup_count == 1


def test_zoh_pattern_also_updates_correctly() -> None:
    mpc = new_mpc(discretisation="zoh", eps_abs=1e-7, eps_rel=1e-7)
    mpc.step(np.array([-3.0, 2.0, 0.0]), np.zeros(3), 0.0)
    eta, nu, psi = np.array([2.0, 1.0, -0.3]), np.array([-0.3, 0.5, -0.2]), -2.0
    assert mpc.step(eta, nu, psi).ok
    plan = mpc.last_plan()
    assert plan is not None
    states, taus = plan
    lm = mpc.linearise(eta, nu, psi)
    for k in range(mpc.cfg.horizon_np):
        np.testing.assert_allclose(
            states[k + 1], lm.a_d @ states[k] + lm.b_d @ taus[k] + lm.c_d, atol=1e-5
        )


# ------------------------------------------------------------------------------- QP plumbing
def test_setup_once_over_many_varying_operating_points() -> None:
    rng = np.random.default_rng(7)
    mpc = new_mpc()
    for _ in range(300):
        eta = np.array([*rng.uniform(-6.0, 6.0, 2), rng.uniform(-math.pi, math.pi)])
        nu = rng.uniform([-1.5, -1.0, -1.0], [1.5, 1.0, 1.0])
        psi = float(rng.uniform(-math.pi, math.pi))
        rel = rng.uniform(-0.5, 0.5, 3) if rng.uniform() < 0.5 else None
        res = mpc.step(eta, nu, psi, rel)
        assert res.ok, res.status
        assert res.iterations >= 1 and res.solve_time_s > 0.0
        assert res.step_time_s >= res.solve_time_s
    assert mpc.setup_count == 1
    assert mpc.failure_count == 0
    assert mpc.step_count == 300
    info = mpc.last_info
    assert info is not None and info.status == "solved" and info.iterations >= 1
    assert info.run_time_s >= info.solve_time_s > 0.0


def test_deterministic_for_the_same_inputs() -> None:
    rng = np.random.default_rng(11)
    seq = [
        (rng.uniform(-5, 5, 3), rng.uniform(-1, 1, 3), float(rng.uniform(-3, 3))) for _ in range(50)
    ]
    a, b = new_mpc(), new_mpc()
    for eta, nu, psi in seq:
        np.testing.assert_array_equal(a.step(eta, nu, psi).tau, b.step(eta, nu, psi).tau)


def test_inputs_not_mutated() -> None:
    mpc = new_mpc()
    eta = np.array([-3.0, 2.0, 0.5])
    nu = np.array([0.2, -0.1, 0.05])
    rel = np.array([0.1, 0.2, 0.0])
    copies = (eta.copy(), nu.copy(), rel.copy())
    for _ in range(3):
        mpc.step(eta, nu, 0.7, rel)
        mpc.linearise(eta, nu, 0.7, rel)
    bad = np.array([np.nan, 1.0, 0.0])
    bad_copy = bad.copy()
    mpc.step(bad, nu, 0.7, rel)
    np.testing.assert_array_equal(eta, copies[0])
    np.testing.assert_array_equal(nu, copies[1])
    np.testing.assert_array_equal(rel, copies[2])
    np.testing.assert_array_equal(bad, bad_copy)
    # and the returned command is the caller's to keep
    res = mpc.step(eta, nu, 0.7)
    res.tau[:] = 1e9
    assert np.all(np.abs(mpc.tau_prev) <= np.asarray(mpc.cfg.u_max))


def test_wrong_shapes_raise() -> None:
    mpc = new_mpc()
    with pytest.raises(ValueError, match="eta_err"):
        mpc.step(np.zeros(2), np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="rel_vel_world"):
        mpc.step(np.zeros(3), np.zeros(3), 0.0, np.zeros(4))


# ------------------------------------------------------------------------------- bounds
def test_every_command_respects_thrust_and_rate_bounds_in_closed_loop() -> None:
    rng = np.random.default_rng(5)
    cfg = MPCConfig()
    mpc = AdaptiveMPC(cfg, VehicleParams())
    out = closed_loop(mpc, duration_s=20.0, ship=straight_ship, noise_rng=rng)
    taus = out["tau"]
    assert_within_bounds(taus, cfg)
    # the bounds are actually exercised: saturation and rate limit both active
    assert np.any(np.isclose(np.abs(taus[:, 1]), cfg.u_max[1]))
    assert np.any(np.isclose(np.abs(np.diff(taus[:, 0])), cfg.du_max[0]))


def test_bounds_hold_through_failures_and_tight_limits() -> None:
    rng = np.random.default_rng(9)
    cfg = dataclasses.replace(MPCConfig(), u_max=(50.0, 80.0, 20.0), du_max=(5.0, 8.0, 2.0))
    mpc = AdaptiveMPC(cfg, VehicleParams())
    taus = []
    for k in range(200):
        eta = np.array([*rng.uniform(-8.0, 8.0, 2), rng.uniform(-3.0, 3.0)])
        nu = rng.uniform(-1.0, 1.0, 3)
        if k % 17 == 3:
            eta[rng.integers(3)] = np.nan
        taus.append(mpc.step(eta, nu, float(rng.uniform(-3.0, 3.0))).tau)
    assert mpc.failure_count == len([k for k in range(200) if k % 17 == 3])
    assert_within_bounds(np.array(taus), cfg)


# ------------------------------------------------------------------------------- failures
@pytest.mark.parametrize(
    ("eta", "nu", "psi", "rel"),
    [
        ((np.nan, 1.0, 0.0), (0.1, 0.0, 0.0), 0.2, None),
        ((1.0, 1.0, 0.0), (np.inf, 0.0, 0.0), 0.2, None),
        ((1.0, 1.0, 0.0), (0.1, 0.0, 0.0), math.nan, None),
        ((1.0, 1.0, 0.0), (0.1, 0.0, 0.0), 0.2, (0.0, -np.inf, 0.0)),
    ],
)
def test_non_finite_input_takes_the_safe_path(
    eta: tuple[float, ...],
    nu: tuple[float, ...],
    psi: float,
    rel: tuple[float, ...] | None,
) -> None:
    mpc = new_mpc()
    good = mpc.step(np.array([-3.0, 3.0, 0.0]), np.zeros(3), 0.0)
    assert good.ok
    info_before = mpc.last_info
    bad = mpc.step(np.array(eta), np.array(nu), psi, None if rel is None else np.array(rel))
    assert not bad.ok
    assert bad.status == "non-finite input"
    assert bad.iterations == 0
    assert mpc.failure_count == 1
    assert mpc.last_info is info_before  # OSQP was not touched
    assert np.all(np.isfinite(bad.tau))
    assert_within_bounds(np.array([good.tau, bad.tau]), mpc.cfg)
    again = mpc.step(np.array([-3.0, 3.0, 0.0]), np.zeros(3), 0.0)
    assert again.ok and mpc.failure_count == 1
    assert np.all(np.abs(again.tau - bad.tau) <= np.asarray(mpc.cfg.du_max) + 1e-9)


def test_iteration_cap_forces_the_clipped_pd_fallback_then_recovers() -> None:
    mpc = new_mpc(max_iter=1)
    eta = np.array([-5.0, 5.0, 0.3])  # the paper's start, world-aligned
    nu = np.array([0.1, -0.2, 0.0])
    psi = 0.4
    res = mpc.step(eta, nu, psi)
    assert not res.ok
    assert res.status == "maximum iterations reached"
    assert res.iterations == 1
    assert mpc.failure_count == 1
    assert mpc.last_plan() is None
    e_b = rotation_2d(psi).T @ eta[:2]
    pd = pd_control(np.array([*e_b, eta[2]]), -nu, PDGains())
    du = np.asarray(mpc.cfg.du_max)
    np.testing.assert_allclose(res.tau, np.clip(pd, -du, du))  # from tau_prev = 0
    mpc.set_limits(max_iter=4000)
    res2 = mpc.step(eta, nu, psi)
    assert res2.ok, res2.status
    assert mpc.failure_count == 1
    assert mpc.setup_count == 1
    assert_within_bounds(np.array([res.tau, res2.tau]), mpc.cfg)


def test_reset_clears_previous_command_and_warm_start() -> None:
    mpc = new_mpc()
    for _ in range(20):
        mpc.step(np.array([-5.0, 5.0, 0.0]), np.zeros(3), 0.0)
    assert np.any(np.abs(mpc.tau_prev) > np.asarray(mpc.cfg.du_max))
    mpc.reset()
    np.testing.assert_array_equal(mpc.tau_prev, np.zeros(3))
    assert mpc.last_plan() is None
    res = mpc.step(np.array([-5.0, 5.0, 0.0]), np.zeros(3), 0.0)
    assert res.ok
    assert np.all(np.abs(res.tau) <= np.asarray(mpc.cfg.du_max) + 1e-9)


# ------------------------------------------------------------------------------- closed loop
def test_mpc_reaches_the_cone_no_later_than_pd_and_stays() -> None:
    pd_out = closed_loop("pd")
    mpc = new_mpc()
    mpc_out = closed_loop(mpc)
    k_pd = first_entry(pd_out["dist"])
    k_mpc = first_entry(mpc_out["dist"])
    assert k_mpc <= k_pd, (k_mpc * TS_S, k_pd * TS_S)
    assert np.all(mpc_out["dist"][k_mpc:] < CONE_RADIUS_M)
    # no overshoot: the distance to the ship never grows again (settles to the ship)
    assert np.all(np.diff(mpc_out["dist"]) <= 1e-6)
    assert mpc_out["dist"][-1] < 0.05
    assert mpc.failure_count == 0 and mpc.setup_count == 1


def test_moving_ship_stays_inside_after_entry() -> None:
    mpc = new_mpc()
    out = closed_loop(mpc, duration_s=20.0, ship=straight_ship)
    k = first_entry(out["dist"])
    assert np.all(out["dist"][k:] < CONE_RADIUS_M)
    assert mpc.failure_count == 0
    # with the relative-velocity feed-forward the steady lag shrinks
    ff = closed_loop(new_mpc(), duration_s=20.0, ship=straight_ship, feed_forward=True)
    k_ff = first_entry(ff["dist"])
    assert np.all(ff["dist"][k_ff:] < CONE_RADIUS_M)
    assert ff["dist"][-40:].max() < 0.5 * out["dist"][-40:].max()


def test_model_error_and_current_impulse_returns_to_the_cone() -> None:
    plant = VehicleParams().scaled(1.2, 0.8)
    t_on, t_off = 10.0, 11.0

    def impulse(t: float) -> FloatArray | None:
        return np.array([350.0, 350.0, 350.0]) if t_on <= t < t_off else None

    mpc = new_mpc()
    out = closed_loop(mpc, duration_s=25.0, plant=plant, tau_w=impulse)
    pd_out = closed_loop("pd", duration_s=25.0, plant=plant, tau_w=impulse)
    dist = out["dist"]
    k_on, k_off = round(t_on / TS_S), round(t_off / TS_S)
    assert dist[k_on] < 0.1  # settled at the ship before the impulse despite model error
    # pushed away by the impulse ...
    assert dist[k_on : k_off + 20].max() > 5 * dist[k_on]
    # ... back inside the cone after it, for good, and back at the ship
    assert np.all(dist[k_off:] < CONE_RADIUS_M)
    assert dist[-1] < 0.1
    # and less disturbed than the PD under the same impulse
    assert dist[k_on:].max() < pd_out["dist"][k_on:].max()
    assert mpc.failure_count == 0
    assert_within_bounds(out["tau"], mpc.cfg)
