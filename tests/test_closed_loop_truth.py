"""Closed loop of plant, ship and PD with TRUE relative feedback (no acoustics, no messaging).

This is the reference the distributed emulator must reproduce when localisation is perfect:
every 50 ms the PD of eq (14) gets the true ship position relative to the AUV in the AUV body
frame, the relative velocity and the heading error; the plant then integrates ten 5 ms RK4
sub-steps with the command held. The AUV starts at [5, -5, 0] with zero velocity at 3.8 m
depth (Section IV-B).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from services.controller.pd import PDGains, pd_control
from services.ship.core import BezierPath, BezierPathConfig
from shared.geometry import rotation_2d
from shared.vehicle import VehicleParams, integrate

DT_S = 0.005
SUB_STEPS = 10
DEPTH_M = 3.8
PSI_C_RAD = math.radians(30.0)
D_C_M = 7.9680
CONE_RADIUS_M = DEPTH_M * math.tan(PSI_C_RAD)  # 2.194 m at this depth
X0 = (5.0, -5.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Run:
    t_s: np.ndarray  # (n,) every 5 ms sub-step, from 0
    x: np.ndarray  # (n, 6) AUV truth
    ship: np.ndarray  # (n, 7) ship truth
    horizontal_m: np.ndarray  # (n,)
    slant_m: np.ndarray  # (n,)


def simulate(path: BezierPath, t_end_s: float) -> Run:
    p = VehicleParams()
    gains = PDGains()
    x = np.array(X0)
    n_periods = round(t_end_s / (SUB_STEPS * DT_S))
    rows = [x]
    for k in range(n_periods):
        s = path.state(k * SUB_STEPS * DT_S)
        r_t = rotation_2d(float(x[2])).T
        e_body = r_t @ np.array([s.x_m - x[0], s.y_m - x[1]])
        v_rel_body = r_t @ np.array([s.vx_mps, s.vy_mps]) - x[3:5]
        eta_err = [e_body[0], e_body[1], s.heading_rad - x[2]]
        nu_err = [v_rel_body[0], v_rel_body[1], -x[5]]
        tau = pd_control(eta_err, nu_err, gains)
        traj = integrate(x, tau, DT_S, SUB_STEPS, p)
        rows.extend(traj[1:])
        x = traj[-1]
    xs = np.array(rows)
    t = np.arange(xs.shape[0]) * DT_S
    ship = path.states(t)
    horizontal = np.hypot(ship[:, 0] - xs[:, 0], ship[:, 1] - xs[:, 1])
    return Run(t, xs, ship, horizontal, np.hypot(horizontal, DEPTH_M))


def first_entry_index(run: Run) -> int:
    inside = run.horizontal_m < CONE_RADIUS_M
    assert inside.any(), "never entered the cone"
    return int(np.argmax(inside))


def test_initial_geometry_matches_paper() -> None:
    # Section IV-B: about 8.03 m at the start, which is what fixes the depth at 3.8 m.
    assert math.hypot(5.0, -5.0, DEPTH_M) == pytest.approx(8.03, abs=0.01)
    assert abs(CONE_RADIUS_M - 2.194) < 1e-3
    # Inside the horizontal radius the slant range is automatically within d_C.
    assert math.hypot(CONE_RADIUS_M, DEPTH_M) < D_C_M


def test_stationary_ship_cone_entry_and_hold() -> None:
    path = BezierPath(BezierPathConfig(control_points_m=((0.0, 0.0),), heading_rad=0.0))
    run = simulate(path, 20.0)
    i = first_entry_index(run)
    t_a = run.t_s[i]
    # Measured t_a = 4.315 s (the paper's PD: 5.216 s with acoustic localisation).
    assert 3.0 <= t_a <= 6.0
    inside_after = run.horizontal_m[i:] < CONE_RADIUS_M
    assert inside_after.all(), "left the cone after entering"
    assert np.all(run.slant_m[i:] <= D_C_M)
    # It also settles under the ship, heading 0 (measured 2 mm and 4 mrad at 20 s).
    assert run.horizontal_m[-1] < 0.05
    assert abs(run.x[-1, 2]) < 0.02
    assert run.horizontal_m[run.t_s >= 10.0].max() < 0.5


def test_bezier_ship_is_followed() -> None:
    path = BezierPath(BezierPathConfig())
    run = simulate(path, 100.0)
    i = first_entry_index(run)
    t_a = run.t_s[i]
    # Measured: t_a = 4.99 s; after entering it never leaves (share 1.0); the horizontal
    # offset after 10 s peaks at 1.29 m, at the end where the ship is fastest (0.64 m/s).
    assert 3.0 <= t_a <= 7.0
    share = float(np.mean(run.horizontal_m[i:] < CONE_RADIUS_M))
    assert share >= 0.99
    assert run.horizontal_m[run.t_s >= 10.0].max() < 1.6
    assert np.all(run.slant_m[i:] <= D_C_M)
    # The AUV really travelled with the ship (about 41 m), not sat near the start.
    assert math.hypot(run.x[-1, 0] - X0[0], run.x[-1, 1] - X0[1]) > 30.0


def test_bezier_ship_metrics_report_t_a_and_t_b() -> None:
    """The Section IV metrics on this loop, with the cone of the optical model itself."""
    from hil.results.metrics import cone_arrival_time, established_time, time_in_cone_fraction
    from services.modem.core import OpticalLinkConfig, solve_cone

    cone = solve_cone(OpticalLinkConfig())
    run = simulate(BezierPath(BezierPathConfig()), 100.0)
    dx = run.ship[:, 0] - run.x[:, 0]
    dy = run.ship[:, 1] - run.x[:, 1]
    inside = cone.contains(dx, dy, np.full_like(dx, DEPTH_M))
    t_a = cone_arrival_time(run.t_s, inside)
    t_b = established_time(run.t_s, inside)
    assert t_a is not None and t_b is not None
    # Measured 4.99 s for both: once inside it never leaves.
    assert 3.0 <= t_a <= 7.0
    assert t_b == t_a
    assert time_in_cone_fraction(run.t_s, inside) == pytest.approx(1.0 - t_a / 100.0, abs=0.01)
