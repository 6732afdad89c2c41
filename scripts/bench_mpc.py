"""Benchmark the adaptive MPC in a 100 s closed loop with truth feedback; prints one JSON object.

The ship follows the nominal scenario's cubic Bezier curve (control points (0, 0), (10, 15),
(25, -5), (40, 10) m over 100 s, heading = tangent), evaluated here with a small de Casteljau
so the script depends only on the controller and the vehicle model. Every 50 ms the MPC gets
the world-aligned error from truth (``eta_err = [R_2d(psi) e_b, wrap(psi_ref - psi)]`` with
``e_b`` the ship's position in the AUV body frame), ``nu`` and ``psi``; the plant integrates ten
5 ms RK4 steps with the command held.

Usage::

    python scripts/bench_mpc.py [--np 20] [--nc 5] [--duration 100] [--discretisation euler]

Output keys: step_ms_p50, step_ms_p99 (whole ``step``: linearise + update + solve),
osqp_solve_ms_p50, osqp_solve_ms_p99 (OSQP's own solve time), overhead_ratio_p50 (step / solve,
per step), iterations_p50, failures, n_steps, plus osqp_update_ms_p50 (OSQP's ``update``,
which holds the KKT refactorisation since the matrices change every step), python_ms_p50 (the
rest: linearisation, index-map writes, warm start), the configuration and the tracking outcome
(cone arrival time, share of time in the cone after arrival).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import numpy as np

from services.controller.mpc import AdaptiveMPC, MPCConfig
from shared.geometry import FloatArray, rotation_2d, wrap_angle
from shared.vehicle import VehicleParams, rk4_step

CONTROL_POINTS = np.array([[0.0, 0.0], [10.0, 15.0], [25.0, -5.0], [40.0, 10.0]])
DEPTH_M = 3.8
CONE_RADIUS_M = DEPTH_M * math.tan(math.radians(30.0))
SUBSTEPS = 10
DT_PLANT_S = 0.005


def de_casteljau(points: FloatArray, s: float) -> tuple[FloatArray, FloatArray]:
    """Point and derivative (d/ds) of the Bezier curve at ``s`` in [0, 1]."""
    pts = np.array(points, dtype=np.float64)
    n = pts.shape[0] - 1
    while pts.shape[0] > 2:
        pts = (1.0 - s) * pts[:-1] + s * pts[1:]
    # The last two de Casteljau points span the tangent: B'(s) = n (P1 - P0).
    return (1.0 - s) * pts[0] + s * pts[1], n * (pts[1] - pts[0])


def ship_state(t_s: float, duration_s: float) -> tuple[float, float, float]:
    s = min(max(t_s / duration_s, 0.0), 1.0)
    p, dp = de_casteljau(CONTROL_POINTS, s)
    return float(p[0]), float(p[1]), math.atan2(float(dp[1]), float(dp[0]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--np", type=int, default=20, dest="horizon_np")
    ap.add_argument("--nc", type=int, default=5, dest="horizon_nc")
    ap.add_argument("--duration", type=float, default=100.0)
    ap.add_argument("--discretisation", choices=["euler", "zoh"], default="euler")
    args = ap.parse_args()

    cfg = dataclasses.replace(
        MPCConfig(),
        horizon_np=args.horizon_np,
        horizon_nc=min(args.horizon_nc, args.horizon_np),
        discretisation=args.discretisation,
    )
    params = VehicleParams()
    mpc = AdaptiveMPC(cfg, params)
    x = np.array([5.0, -5.0, 0.0, 0.0, 0.0, 0.0])
    n_steps = round(args.duration / cfg.ts_s)
    step_s = np.empty(n_steps)
    solve_s = np.empty(n_steps)
    update_s = np.zeros(n_steps)
    iters = np.empty(n_steps)
    inside = np.empty(n_steps, dtype=bool)
    for k in range(n_steps):
        t = k * cfg.ts_s
        sx, sy, sh = ship_state(t, args.duration)
        psi = float(x[2])
        e_b = rotation_2d(psi).T @ np.array([sx - x[0], sy - x[1]])
        inside[k] = math.hypot(sx - x[0], sy - x[1]) < CONE_RADIUS_M
        eta_err = np.array([*(rotation_2d(psi) @ e_b), wrap_angle(sh - psi)])
        res = mpc.step(eta_err, x[3:], psi)
        step_s[k] = res.step_time_s
        solve_s[k] = res.solve_time_s
        iters[k] = res.iterations
        if res.iterations > 0 and mpc.last_info is not None:
            update_s[k] = mpc.last_info.update_time_s
        for _ in range(SUBSTEPS):
            x = rk4_step(x, res.tau, DT_PLANT_S, params)

    ok = solve_s > 0.0
    ratio = step_s[ok] / solve_s[ok]
    first_in = int(np.argmax(inside)) if bool(inside.any()) else None
    out = {
        "step_ms_p50": float(np.percentile(step_s, 50) * 1e3),
        "step_ms_p99": float(np.percentile(step_s, 99) * 1e3),
        "osqp_solve_ms_p50": float(np.percentile(solve_s, 50) * 1e3),
        "osqp_solve_ms_p99": float(np.percentile(solve_s, 99) * 1e3),
        "overhead_ratio_p50": float(np.percentile(ratio, 50)) if ratio.size else None,
        "osqp_update_ms_p50": float(np.percentile(update_s, 50) * 1e3),
        "python_ms_p50": float(np.percentile(step_s - solve_s - update_s, 50) * 1e3),
        "iterations_p50": float(np.percentile(iters, 50)),
        "iterations_p99": float(np.percentile(iters, 99)),
        "failures": int(mpc.failure_count),
        "n_steps": int(n_steps),
        "setup_count": int(mpc.setup_count),
        "horizon_np": cfg.horizon_np,
        "horizon_nc": cfg.horizon_nc,
        "discretisation": cfg.discretisation,
        "cone_arrival_s": None if first_in is None else first_in * cfg.ts_s,
        "in_cone_share_after_arrival": (
            None if first_in is None else float(inside[first_in:].mean())
        ),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
