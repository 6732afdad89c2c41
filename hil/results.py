"""Turn what the harness recorded into time series, the metrics of Section IV, and figures."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from hil import metrics
from hil.scenario import Scenario
from services.modem.core import solve_cone
from shared.geometry import wrap_angle
from shared.protocol import AuvState, ControlMode, Fix, LinkStatus, ShipState, ThrustCommand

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


def compute_metrics(sc: Scenario, series: Series, messages: dict[str, list[Any]]) -> dict[str, Any]:
    """The Section IV metrics (t_a, t_b, restore, RMSE, time in cone, bits, localisation)."""
    t = series.t
    in_cone = series["in_cone"] > 0.5
    m = sc.metrics
    rm = metrics.tracking_rmse(
        t,
        np.column_stack([series["ship_x_m"], series["ship_y_m"], series["ship_heading_rad"]]),
        np.column_stack([series["auv_x_m"], series["auv_y_m"], series["auv_psi_rad"]]),
        t_from_s=m.rmse_from_s,
        t_to_s=m.rmse_to_s,
    )
    dist_t = sc.disturbance_t_s
    link_up = series["link_up"] > 0.5
    bits = float(series["bits_delivered"][-1]) if len(t) else 0.0
    duration = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    return {
        "t_a_s": metrics.cone_arrival_time(t, in_cone),
        "t_b_s": metrics.established_time(t, in_cone),
        "restore_s": None if dist_t is None else metrics.restore_time(t, in_cone, dist_t),
        "rmse_x_m": rm["x"],
        "rmse_y_m": rm["y"],
        "rmse_theta_rad": rm["theta"],
        "time_in_cone_frac": metrics.time_in_cone_fraction(t, in_cone),
        "bits_delivered": bits,
        "mean_bitrate_bps": bits / duration if duration > 0 else 0.0,
        "loc_rmse_m": localization_rmse(messages),
        "link_up_frac": metrics.time_in_cone_fraction(t, link_up),
    }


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


LAW_LABELS = {"pd": "PD", "mpc": "Adaptive MPC"}
LAW_COLORS = {"pd": "tab:red", "mpc": "tab:blue"}


def _label(name: str) -> str:
    return LAW_LABELS.get(name, name)


def mark_disturbance(a: Any, sc: Scenario) -> None:
    """Shade the disturbance impulse(s) of ``sc`` on a time axis."""
    for imp in sc.plant.disturbances:
        a.axvspan(imp.t_s, imp.t_s + imp.duration_s, color="0.85", lw=0)


def fault_marks(
    sc: Scenario, runs: dict[str, Series], events: Sequence[dict[str, Any]] = ()
) -> dict[str, list[tuple[float, float]]]:
    """What :func:`mark_faults` draws, as time windows per kind (pure; for tests and plots).

    ``blackout``: the scenario's blackout windows (any topic); ``kill`` and ``restart``:
    the launcher's service events (instants, t0 == t1; planned kills when no events are
    given); ``watchdog``: the spans in which a run's controller was in SAFE mode.
    """
    out: dict[str, list[tuple[float, float]]] = {
        "blackout": [],
        "kill": [],
        "restart": [],
        "watchdog": [],
    }
    for imps in sc.faults.rules_by_topic().values():
        for imp in imps:
            out["blackout"] += [(float(t0), float(t1)) for t0, t1 in imp.blackouts]
    if events:
        for ev in events:
            t = float(ev.get("t_s", 0.0))
            kind = "restart" if ev.get("event") == "restarted" else "kill"
            out[kind].append((t, t))
    else:
        for sf in sc.faults.services.values():
            out["kill"] += [(float(t), float(t)) for t in sf.kill_at_s]
    for s in runs.values():
        out["watchdog"] += _spans(s.t, s["mode"] == float(ControlMode.SAFE))
    return out


def _spans(t: Arr, on: npt.NDArray[np.bool_]) -> list[tuple[float, float]]:
    """``[t0, t1]`` of each run of True in ``on`` (``t`` increasing, same length)."""
    if not len(t):
        return []
    edges = np.diff(np.concatenate(([0], on.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [(float(t[i]), float(t[j])) for i, j in zip(starts, ends, strict=True)]


_FAULT_STYLE = {
    "blackout": {"color": "tab:purple", "alpha": 0.15},
    "watchdog": {"color": "tab:orange", "alpha": 0.25},
    "kill": {"color": "tab:red", "ls": "--", "lw": 1.0},
    "restart": {"color": "tab:green", "ls": "--", "lw": 1.0},
}
_FAULT_LABEL = {
    "blackout": "blackout",
    "watchdog": "watchdog (SAFE)",
    "kill": "service killed",
    "restart": "service restarted",
}


def mark_faults(
    a: Any, sc: Scenario, runs: dict[str, Series], events: Sequence[dict[str, Any]] = ()
) -> None:
    """Mark blackouts, kills, restarts and watchdog trips on a time axis (one legend entry
    per kind)."""
    for kind, spans in fault_marks(sc, runs, events).items():
        style = _FAULT_STYLE[kind]
        for i, (t0, t1) in enumerate(spans):
            label = _FAULT_LABEL[kind] if i == 0 else None
            if kind in ("kill", "restart"):
                a.axvline(t0, label=label, **style)
            else:
                a.axvspan(t0, max(t1, t0 + sc.dt_s), lw=0, label=label, **style)


def panel_xy(a: Any, runs: dict[str, Series]) -> None:
    """x-y trajectories of the ship and of each run's AUV (Figs 11b, 14b)."""
    first = next(iter(runs.values()))
    a.plot(first["ship_x_m"], first["ship_y_m"], "g--", label="ship (receiver)")
    for name, s in runs.items():
        col = LAW_COLORS.get(name)
        a.plot(s["auv_x_m"], s["auv_y_m"], color=col, label=f"AUV, {_label(name)}")
        a.plot(s["auv_x_m"][:1], s["auv_y_m"][:1], "o", color=col)
    a.set_xlabel("x (m)")
    a.set_ylabel("y (m)")
    a.axis("equal")
    a.grid(alpha=0.3)
    a.legend(loc="best", fontsize=8)


def panel_link_length(
    a: Any, runs: dict[str, Series], sc: Scenario, events: Sequence[dict[str, Any]] = ()
) -> None:
    """Link length d against the cone's slant height d_C and the depth (Figs 12a, 15a)."""
    cone = solve_cone(sc.modem.optical)
    mark_disturbance(a, sc)
    mark_faults(a, sc, runs, events)
    for name, s in runs.items():
        a.plot(s.t, s["d_m"], color=LAW_COLORS.get(name), label=_label(name))
    a.axhline(cone.d_c_m, color="k", ls=":", label=f"d_C = {cone.d_c_m:.3f} m")
    a.axhline(sc.plant.depth_m, color="0.5", ls="--", label=f"d_B = h = {sc.plant.depth_m:g} m")
    a.set_xlabel("t (s)")
    a.set_ylabel("d (m)")
    a.grid(alpha=0.3)
    a.legend(loc="best", fontsize=8)


def panel_bitrate(
    a: Any, runs: dict[str, Series], sc: Scenario, events: Sequence[dict[str, Any]] = ()
) -> None:
    """log10 of the bit rate with the target line (Figs 12b, 15b); 0 bit/s is not drawn."""
    mark_disturbance(a, sc)
    mark_faults(a, sc, runs, events)
    for name, s in runs.items():
        b = np.where(s["bitrate_bps"] > 0, s["bitrate_bps"], np.nan)
        a.plot(s.t, np.log10(b), color=LAW_COLORS.get(name), label=_label(name))
    target = sc.modem.optical.target_bitrate_bps
    a.axhline(math.log10(target), color="k", ls=":", label=f"{target / 1e6:g} Mbps")
    a.set_xlabel("t (s)")
    a.set_ylabel("log10 B (bit/s)")
    a.grid(alpha=0.3)
    a.legend(loc="best", fontsize=8)


def panel_pointing(
    a: Any, runs: dict[str, Series], sc: Scenario, events: Sequence[dict[str, Any]] = ()
) -> None:
    """Receiver pointing error psi against the field of view Psi_C (Figs 13, 16)."""
    mark_disturbance(a, sc)
    mark_faults(a, sc, runs, events)
    for name, s in runs.items():
        a.plot(s.t, np.degrees(s["psi_rad"]), color=LAW_COLORS.get(name), label=_label(name))
    psi_c = sc.modem.optical.psi_c_deg
    a.axhline(psi_c, color="k", ls=":", label=f"Ψ_C = {psi_c:g}°")
    a.set_xlabel("t (s)")
    a.set_ylabel("ψ (deg)")
    a.grid(alpha=0.3)
    a.legend(loc="best", fontsize=8)


def plot_runs(
    path: Path,
    runs: dict[str, Series],
    sc: Scenario,
    title: str = "",
    events: Sequence[dict[str, Any]] = (),
    data: tuple[dict[str, Any], dict[str, Any]] | None = None,
) -> None:
    """Figure in the shape of the paper's Figs 11-13 (one colour per run in ``runs``).

    Panels: x-y trajectories of the ship and the AUV(s); link length d with the cone's slant
    height d_C; log10 of the bit rate with the 10 Mbps line; pointing error psi with Psi_C.
    Every time axis marks the faults (:func:`mark_faults`; ``events``: the launcher's
    service events of a single run).
    With ``data`` (metrics.json ``data`` and its series, hil/offload.py) a third row shows
    the optical data offload.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if data is not None:
        fig, ax = plt.subplots(3, 2, figsize=(11, 12.5))
        from hil.offload import panel_data

        gs = ax[2, 0].get_gridspec()
        ax[2, 0].remove()
        ax[2, 1].remove()
        wide = fig.add_subplot(gs[2, :])
        panel_data(wide, data[1], data[0])
        wide.set_title("optical data offload")
    else:
        fig, ax = plt.subplots(2, 2, figsize=(11, 8.5))
    panel_xy(ax[0, 0], runs)
    ax[0, 0].set_title("trajectories (x-y)")
    panel_link_length(ax[0, 1], runs, sc, events)
    ax[0, 1].set_title("link length")
    panel_bitrate(ax[1, 0], runs, sc, events)
    ax[1, 0].set_title("bit rate")
    panel_pointing(ax[1, 1], runs, sc, events)
    ax[1, 1].set_title("receiver pointing error")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def yaw_error(series: Series) -> Arr:
    """Wrapped ship-minus-AUV heading error (rad)."""
    return np.asarray(wrap_angle(series["ship_heading_rad"] - series["auv_psi_rad"]))
