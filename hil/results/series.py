"""What the harness recorded, joined into one time series on the AUV-state time grid
(:class:`Series`, the columns of series.csv), and the localisation error of the fixes.

A hole in the AUV states (a killed plant being restarted) is not skipped: given the control
period, :func:`build_series` writes one row per missing period, NaN in the AUV's columns and
:data:`GAP_COLUMN` 1, and names each hole (:class:`Gap`); a series without one has no ``gap``
column and is written byte for byte as before (docs/results.md, "Gaps")."""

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
from shared.protocol import TOPICS, AuvState, Fix, LinkStatus, ShipState, ThrustCommand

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


GAP_COLUMN = "gap"
"""1.0 on a row written for a period without an AUV state (a hole in ``auv/truth``, e.g. while a
killed plant was restarted), else 0.0; the column exists only in a series with such rows."""

AUV_COLUMNS = ("auv_x_m", "auv_y_m", "auv_psi_rad", "auv_u_mps", "auv_v_mps", "auv_r_rps")
"""The columns of the AUV's own state: NaN on a gap row (as ``true_ex_m``, ``true_ey_m``)."""


@dataclass(frozen=True)
class Gap:
    """A hole in the AUV states that the series fills with NaN rows (:data:`GAP_COLUMN`).

    ``start_s`` and ``end_s`` are the times of the first and the last row written for it
    (``rows`` of them, one per control period); ``service`` is the one whose absence it is
    (the plant, which publishes ``auv/truth``) and ``reason`` says what happened.
    """

    start_s: float
    end_s: float
    rows: int
    service: str
    reason: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "start_s": self.start_s,
            "end_s": self.end_s,
            "rows": self.rows,
            "service": self.service,
            "reason": self.reason,
        }


@dataclass(frozen=True)
class Series:
    """Time series on the AUV-state time grid; columns as :data:`SERIES_COLUMNS`, plus
    :data:`GAP_COLUMN` when ``gaps`` is not empty."""

    data: dict[str, Arr]
    gaps: tuple[Gap, ...] = ()

    def __getitem__(self, key: str) -> Arr:
        return self.data[key]

    @property
    def t(self) -> Arr:
        return self.data["t_s"]

    @property
    def columns(self) -> tuple[str, ...]:
        """The columns series.csv holds: :data:`SERIES_COLUMNS`, and ``gap`` after them if
        the series has gap rows (a series without them is written as it always was)."""
        return (*SERIES_COLUMNS, GAP_COLUMN) if GAP_COLUMN in self.data else SERIES_COLUMNS

    def known(self) -> npt.NDArray[np.bool_] | None:
        """True on the rows with an AUV state; None when every row has one (no gaps)."""
        if GAP_COLUMN not in self.data:
            return None
        return np.asarray(self.data[GAP_COLUMN] < 0.5)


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


def find_holes(t: Arr, dt_s: float, max_step_s: float) -> list[tuple[int, int]]:
    """Where consecutive AUV-state times are more than ``max_step_s`` apart.

    Parameters
    ----------
    t : ndarray, shape (n,)
        AUV-state times, s, increasing.
    dt_s : float
        The control period, s (one AUV state a period).
    max_step_s : float
        The longest step between two states that is not a hole, s.

    Returns
    -------
    list of (int, int)
        ``(i, m)``: ``m >= 1`` periods have no state between ``t[i]`` and ``t[i + 1]``.
    """
    out = []
    for i in np.flatnonzero(np.diff(t) > max_step_s):
        m = round(float(t[i + 1] - t[i]) / dt_s) - 1
        if m >= 1:
            out.append((int(i), m))
    return out


def _gap_cause(
    t0: float, t1: float, events: Sequence[dict[str, Any]], producer: str
) -> tuple[str, str]:
    """(service, reason) of a hole between the states at ``t0`` and ``t1``: the producer's
    death in that interval (a supervision event, hil/harness/supervision.py) when there is
    one, else that its states were not recorded."""
    eps = 1e-6
    for i, e in enumerate(events):
        if e.get("service") != producer or e.get("event") != "down":
            continue
        t_down = float(e.get("t_s", math.nan))
        if not t0 - eps <= t_down <= t1 + eps:
            continue
        why = f"{producer} down ({e.get('cause', 'died')}) at {t_down:.2f} s"
        back = next(
            (r for r in events[i + 1 :] if r.get("service") == producer
             and r.get("event") == "restarted"),
            None,
        )  # fmt: skip
        if back is not None:
            why += f", restarted at {float(back.get('t_s', math.nan)):.2f} s"
        return producer, why
    return producer, f"no AUV state recorded ({producer} published none, or none arrived)"


def _grid(
    auv: list[AuvState],
    dt_s: float | None,
    max_step_s: float | None,
    events: Sequence[dict[str, Any]],
) -> tuple[Arr, npt.NDArray[np.bool_] | None, tuple[Gap, ...]]:
    """The series' times: the AUV states', and one per missing period in each hole (when
    ``dt_s`` is given). Returns the times, which rows have a state (None: all) and the gaps."""
    t = np.array([m.t_s for m in auv])
    if dt_s is None:
        return t, None, ()
    holes = find_holes(t, dt_s, 1.5 * dt_s if max_step_s is None else max_step_s)
    if not holes:
        return t, None, ()
    producer = TOPICS["auv_truth"].publisher
    parts, known, gaps = [], [], []
    prev = 0
    for i, m in holes:
        fill = t[i] + dt_s * np.arange(1, m + 1)
        parts += [t[prev : i + 1], fill]
        known += [np.ones(i + 1 - prev, bool), np.zeros(m, bool)]
        service, reason = _gap_cause(float(t[i]), float(t[i + 1]), events, producer)
        gaps.append(Gap(float(fill[0]), float(fill[-1]), m, service, reason))
        prev = i + 1
    parts.append(t[prev:])
    known.append(np.ones(len(t) - prev, bool))
    return np.concatenate(parts), np.concatenate(known), tuple(gaps)


def build_series(
    messages: dict[str, list[Any]],
    dt_s: float | None = None,
    max_step_s: float | None = None,
    events: Sequence[dict[str, Any]] = (),
) -> Series:
    """Join the recorded topics on the AUV truth times (sample-and-hold for the others).

    Parameters
    ----------
    messages : dict
        Decoded messages per recorded topic (:class:`~hil.harness.run_record.RunRecord`).
    dt_s : float, optional
        The control period, s. Given, every hole in the AUV states longer than
        ``max_step_s`` (default 1.5 periods) gets one row per missing period: NaN in the
        AUV's columns, the other topics held as on any row, and ``gap`` 1 (:class:`Gap`).
        Without it the series has the AUV states' rows only (as before gaps were marked).
    events : sequence of dict
        The run's service events (``RunRecord.service_events``), to name a gap's cause.
    """
    auv: list[AuvState] = _sorted(messages.get("auv_truth", []))
    ship: list[ShipState] = _sorted(messages.get("ship_truth", []))
    if ship:
        # In realtime the first AUV states can come before the first ship state: start the
        # series where both exist, so no row holds an unknown ship position.
        auv = [m for m in auv if m.t_s >= ship[0].t_s - 1e-9]
    if not auv:
        raise ValueError("no AUV state was recorded: the run produced nothing to evaluate")
    t, known, gaps = _grid(auv, dt_s, max_step_s, events)
    d: dict[str, Arr] = {"t_s": t}
    auv_values = np.array([[m.x_m, m.y_m, m.psi_rad, m.u_mps, m.v_mps, m.r_rps] for m in auv])
    for i, name in enumerate(AUV_COLUMNS):
        if known is None:
            d[name] = auv_values[:, i].copy()
        else:
            d[name] = np.full(len(t), math.nan)
            d[name][known] = auv_values[:, i]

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
    if known is not None:
        d[GAP_COLUMN] = (~known).astype(float)
    return Series(d, gaps)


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
    """Write the joined time series as CSV (one row per AUV state, and per missing period of
    a gap: :attr:`Series.columns`)."""
    cols = [series[c] for c in series.columns]
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(series.columns)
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
