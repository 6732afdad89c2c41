"""What the harness recorded, joined into one time series on the AUV-state time grid
(:class:`Series`, the columns of series.csv), and the localisation error of the fixes."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from shared.geometry import wrap_angle
from shared.protocol import AuvState, Fix, LinkStatus, ShipState, ThrustCommand

Arr = npt.NDArray[np.float64]

SERIES_COLUMNS = (
    "t_s",
    "ship_x_m",
    "ship_y_m",
    "ship_heading_rad",
    "auv_x_m",
    "auv_y_m",
    "auv_psi_rad",
    "auv_u_mps",
    "auv_v_mps",
    "auv_r_rps",
    "d_m",
    "psi_rad",
    "bitrate_bps",
    "in_cone",
    "link_up",
    "bits_delivered",
    "fix_valid",
    "fix_ex_m",
    "fix_ey_m",
    "true_ex_m",
    "true_ey_m",
    "tau_surge_n",
    "tau_sway_n",
    "tau_yaw_nm",
    "mode",
)


@dataclass(frozen=True)
class Series:
    """Time series on the AUV-state time grid; columns as :data:`SERIES_COLUMNS`."""

    data: dict[str, Arr]

    def __getitem__(self, key: str) -> Arr:
        return self.data[key]

    @property
    def t(self) -> Arr:
        return self.data["t_s"]


def _last_at_or_before(t_grid: Arr, t_src: Arr, values: Arr, fill: float = 0.0) -> Arr:
    """Sample-and-hold ``values`` (given at ``t_src``) onto ``t_grid``."""
    out = np.full((len(t_grid), *values.shape[1:]), fill, dtype=float)
    if len(t_src) == 0:
        return out
    idx = np.searchsorted(t_src, t_grid + 1e-9, side="right") - 1
    ok = idx >= 0
    out[ok] = values[idx[ok]]
    return out


def _sorted(msgs: Sequence[Any]) -> list[Any]:
    return sorted(msgs, key=lambda m: (m.t_s, m.seq))


def build_series(messages: dict[str, list[Any]]) -> Series:
    """Join the recorded topics on the AUV truth times (sample-and-hold for the others)."""
    auv: list[AuvState] = _sorted(messages.get("auv_truth", []))
    ship: list[ShipState] = _sorted(messages.get("ship_truth", []))
    if ship:
        # In realtime the first AUV states can come before the first ship state: start the
        # series where both exist, so no row holds an unknown ship position.
        auv = [m for m in auv if m.t_s >= ship[0].t_s - 1e-9]
    if not auv:
        raise ValueError("no AUV state was recorded: the run produced nothing to evaluate")
    t = np.array([m.t_s for m in auv])
    d: dict[str, Arr] = {"t_s": t}
    d["auv_x_m"] = np.array([m.x_m for m in auv])
    d["auv_y_m"] = np.array([m.y_m for m in auv])
    d["auv_psi_rad"] = np.array([m.psi_rad for m in auv])
    d["auv_u_mps"] = np.array([m.u_mps for m in auv])
    d["auv_v_mps"] = np.array([m.v_mps for m in auv])
    d["auv_r_rps"] = np.array([m.r_rps for m in auv])

    ts = np.array([m.t_s for m in ship])
    ship_xyh = np.array([[m.x_m, m.y_m, m.heading_rad] for m in ship]).reshape(-1, 3)
    held = _last_at_or_before(t, ts, ship_xyh, math.nan)
    d["ship_x_m"], d["ship_y_m"], d["ship_heading_rad"] = held.T

    link: list[LinkStatus] = _sorted(messages.get("link", []))
    tl = np.array([m.t_s for m in link])
    lv = np.array(
        [[m.d_m, m.psi_rad, m.bitrate_bps, m.in_cone, m.link_up, m.bits_delivered] for m in link]
    ).reshape(-1, 6)
    held = _last_at_or_before(t, tl, lv, 0.0)
    for i, name in enumerate(
        ("d_m", "psi_rad", "bitrate_bps", "in_cone", "link_up", "bits_delivered")
    ):
        d[name] = held[:, i]

    fixes: list[Fix] = _sorted(messages.get("fix", []))
    tf = np.array([m.t_s for m in fixes])
    fv = np.array([[m.valid, m.e_x_m, m.e_y_m] for m in fixes]).reshape(-1, 3)
    held = _last_at_or_before(t, tf, fv, 0.0)
    d["fix_valid"], d["fix_ex_m"], d["fix_ey_m"] = held.T

    # True body-frame position of the ship relative to the AUV (what a fix should say).
    dx, dy = d["ship_x_m"] - d["auv_x_m"], d["ship_y_m"] - d["auv_y_m"]
    c, s = np.cos(d["auv_psi_rad"]), np.sin(d["auv_psi_rad"])
    d["true_ex_m"], d["true_ey_m"] = c * dx + s * dy, -s * dx + c * dy

    thrust: list[ThrustCommand] = _sorted(messages.get("thrust", []))
    tt = np.array([m.t_s for m in thrust])
    tv = np.array([[m.tau_surge_n, m.tau_sway_n, m.tau_yaw_nm, m.mode] for m in thrust]).reshape(
        -1, 4
    )
    held = _last_at_or_before(t, tt, tv, 0.0)
    d["tau_surge_n"], d["tau_sway_n"], d["tau_yaw_nm"], d["mode"] = held.T
    return Series(d)


def localization_rmse(messages: dict[str, list[Any]]) -> float | None:
    """RMS distance between valid fixes and the truth at each fix's time (m)."""
    fixes = [f for f in messages.get("fix", []) if f.valid]
    auv = _sorted(messages.get("auv_truth", []))
    ship = _sorted(messages.get("ship_truth", []))
    if not fixes or not auv or not ship:
        return None
    # Interpolate the full sub-step tracks at each fix's reference time.
    at = np.concatenate([m.track for m in auv])
    at = at[np.unique(at[:, 0], return_index=True)[1]]
    st = np.concatenate([m.track for m in ship])
    st = st[np.unique(st[:, 0], return_index=True)[1]]
    tf = np.array([f.t_s for f in fixes])
    ax, ay = np.interp(tf, at[:, 0], at[:, 1]), np.interp(tf, at[:, 0], at[:, 2])
    apsi = np.interp(tf, at[:, 0], np.unwrap(at[:, 3]))
    sx, sy = np.interp(tf, st[:, 0], st[:, 1]), np.interp(tf, st[:, 0], st[:, 2])
    c, s = np.cos(apsi), np.sin(apsi)
    tx, ty = c * (sx - ax) + s * (sy - ay), -s * (sx - ax) + c * (sy - ay)
    ex = np.array([f.e_x_m for f in fixes]) - tx
    ey = np.array([f.e_y_m for f in fixes]) - ty
    return float(np.sqrt(np.mean(ex**2 + ey**2)))


def write_series_csv(path: Path, series: Series) -> None:
    """Write the joined time series as CSV (one row per AUV state)."""
    cols = [series[c] for c in SERIES_COLUMNS]
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(SERIES_COLUMNS)
        for row in zip(*cols, strict=True):
            w.writerow([f"{v:.9g}" for v in row])


def read_series_csv(path: Path) -> Series:
    """Read a CSV written by :func:`write_series_csv`."""
    with path.open(newline="", encoding="utf-8") as f:
        r = csv.reader(f)
        header = next(r)
        rows = np.array([[float(v) for v in row] for row in r])
    return Series({h: rows[:, i] for i, h in enumerate(header)})


def yaw_error(series: Series) -> Arr:
    """Wrapped ship-minus-AUV heading error (rad)."""
    return np.asarray(wrap_angle(series["ship_heading_rad"] - series["auv_psi_rad"]))
