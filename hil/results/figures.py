"""The figures of a run in the shape of the paper's Figs 11-16: trajectories, link length,
bit rate and pointing error against time, with the faults marked (:func:`plot_runs`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from hil.harness.scenario import Scenario
from hil.results.series import Series
from services.modem.core import solve_cone
from shared.protocol import ControlMode

Arr = npt.NDArray[np.float64]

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
    With ``data`` (metrics.json ``data`` and its series, hil/results/offload.py) a third row shows
    the optical data offload.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if data is not None:
        fig, ax = plt.subplots(3, 2, figsize=(11, 12.5))
        from hil.results.offload import panel_data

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
