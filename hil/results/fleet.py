"""Results of a fleet run: several AUVs (ids such as ``"auv1"`` .. ``"auv4"``) around one ship.

Each vehicle keeps today's per-run results: its own :class:`~hil.results.series.Series` and its
own metrics block (``t_a_s``, ``t_b_s``, ``time_in_cone_frac``, the RMSEs, ``bits_delivered``
and, for an offload run, ``data``). This module adds what only a fleet has (all functions pure,
except :func:`fleet_figure`, which writes a file):

- :func:`jain_fairness`: Jain's index of the vehicles' goodput;
- :func:`separation_series`: the minimum pairwise 3-D distance between vehicles over time;
- :func:`fleet_block`: metrics.json's ``fleet`` block (goodput, fairness, separation);
- :func:`fleet_figure`: one PNG of the fleet (tracks and cones, separation, in-cone lanes);
- :func:`fleet_summary`: the terminal table, one row per vehicle and a fleet line.

Geometry
--------
Vehicles sit in depth layers (each with a constant ``depth_m``; a per-sample depth is accepted
too), so a separation is 3-D: the plant's truth north ``x`` and east ``y`` (m) and the depth
(m, positive down). The ship is at the surface; the connectivity cone's horizontal radius at a
vehicle's depth is :meth:`services.modem.core.Cone.radius_at_depth` of the link's
:func:`~services.modem.core.solve_cone` (``depth tan Psi_C`` down to ``h_C``, then the spherical
cap of slant height ``d_C``), the same test the modem applies.

Time alignment
--------------
Vehicles' records may have different sample times: in realtime each plant keeps its own phase,
and a record may have gap rows with NaN positions. :func:`separation_series` does not
interpolate: on the *common grid* (every vehicle's time stamps, rounded to 1e-6 s, while every
vehicle has a sample) each vehicle stands at its last sample, as long as that is at most
:data:`HOLD_STEPS` of its own median steps old; in lockstep every vehicle is stamped on the
same ticks and the grid is those ticks. Time weights on that grid are a zero-order hold, as in
:mod:`hil.results.metrics`: the value at ``t[i]`` holds on ``[t[i], t[i+1])`` (left-rectangle
weights, the last sample carries none). A hole in the common grid (a vehicle silent for longer)
is therefore bridged by the sample before it; :func:`fleet_block` says so in its ``notes``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
import numpy.typing as npt

from hil.results.series import Series
from hil.results.summary import fmt as _fmt
from services.modem.core import OpticalLinkConfig, solve_cone

Arr = npt.NDArray[np.float64]

Track: TypeAlias = tuple[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike, npt.ArrayLike]
"""One vehicle's track: ``(t_s (n,), x_m (n,), y_m (n,), depth_m float or (n,))``, s and m."""

Separation: TypeAlias = tuple[Arr, Arr, list[tuple[str, str]]]
"""What :func:`separation_series` returns: ``(t (m,), d_min (m,), pair_names (m))``."""

HOLD_STEPS = 3
"""A vehicle's last sample stands for it on the common grid while it is at most this many of
its median sample steps old (a realtime step may be late under load; as hil/results/series.py
allows 3 periods); beyond it, the times are left out (a hole)."""

TIME_RESOLUTION_S = 1e-6
"""Time stamps of different vehicles are the same instant when they agree to this, s."""

FLEET_KEYS = (
    "goodput_bps",
    "jain_fairness",
    "min_separation_m",
    "separation_limit_m",
    "time_below_limit_s",
    "closest_pair",
    "t_min_separation_s",
    "vehicles_in_cone",
    "goodput_bps_by_vehicle",
    "notes",
)
"""The keys of :func:`fleet_block`'s result (metrics.json ``fleet``), in order."""


# --------------------------------------------------------------------------------------------
# Fairness
# --------------------------------------------------------------------------------------------


def jain_fairness(x: npt.ArrayLike) -> float | None:
    """Jain's fairness index of non-negative shares (e.g. the vehicles' goodput).

    Parameters
    ----------
    x : array_like, shape (n,)
        Non-negative, finite values, any unit (the index is scale-free).

    Returns
    -------
    float or None
        ``(sum x)**2 / (n sum x**2)``, in ``[1/n, 1]``: 1.0 when all shares are equal, ``1/n``
        when one takes everything. ``None`` for an empty input, and for all zeros (nothing was
        shared, so its fairness is undefined).

    Raises
    ------
    ValueError
        If ``x`` is not 1-D, or holds a negative, NaN or infinite value.
    """
    v = np.asarray(x, dtype=float)
    if v.ndim != 1:
        raise ValueError(f"x: must be 1-D, got shape {v.shape}")
    if np.any(np.isnan(v)):
        raise ValueError("x: holds NaN; Jain's index needs a value for every share")
    if np.any(np.isinf(v)):
        raise ValueError("x: holds an infinite value")
    if np.any(v < 0.0):
        raise ValueError(f"x: must be non-negative, got {float(v.min())!r}")
    if v.size == 0:
        return None
    sq = float(np.sum(v**2))
    if sq == 0.0:
        return None
    return float(np.sum(v) ** 2 / (v.size * sq))


# --------------------------------------------------------------------------------------------
# Separation
# --------------------------------------------------------------------------------------------


def _track_arrays(vid: str, track: Track) -> tuple[npt.NDArray[np.int64], Arr]:
    """(rounded time keys (k,), positions (k, 3)) of a track's finite samples, one per key."""
    t_s, x_m, y_m, depth_m = track
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"tracks[{vid!r}]: t_s must be 1-D, got shape {t.shape}")
    n = t.size
    cols = []
    for name, v in (("x_m", x_m), ("y_m", y_m)):
        a = np.asarray(v, dtype=float)
        if a.shape != (n,):
            raise ValueError(
                f"tracks[{vid!r}]: {name} must have shape ({n},) like t_s, got {a.shape}"
            )
        cols.append(a)
    z = np.asarray(depth_m, dtype=float)
    if z.ndim == 0:
        z = np.full(n, float(z))
    elif z.shape != (n,):
        raise ValueError(
            f"tracks[{vid!r}]: depth_m must be a float or have shape ({n},), got {z.shape}"
        )
    pos = np.column_stack([*cols, z])
    ok = np.isfinite(t) & np.all(np.isfinite(pos), axis=1)
    keys = np.round(t[ok] / TIME_RESOLUTION_S).astype(np.int64)
    keys, first = np.unique(keys, return_index=True)  # sorted; the first sample of a repeat
    return keys, pos[ok][first]


def separation_series(tracks: Mapping[str, Track]) -> Separation:
    """Minimum pairwise 3-D distance between the vehicles at each common time stamp.

    Parameters
    ----------
    tracks : mapping of str to tuple
        Vehicle id to ``(t_s, x_m, y_m, depth_m)``: times, s, shape (n,); truth north and east
        position, m, shape (n,); depth, m (positive down), a float or shape (n,). The vehicles'
        ``n`` and times may differ. Samples with a non-finite time or position (a series' gap
        rows) are left out.

    Returns
    -------
    t : ndarray, shape (m,)
        The common grid, s, increasing: every vehicle's time stamps (rounded to 1e-6 s) from
        the latest first sample to the earliest last one, at which every vehicle's latest
        sample (zero-order hold, no interpolation) is fresh: at most :data:`HOLD_STEPS` of
        its own median sample step old. In lockstep every vehicle is stamped on the same
        ticks and this is their common stamps; in realtime each plant keeps its own phase.
    d_min : ndarray, shape (m,)
        The smallest 3-D distance between two vehicles at each ``t``, m.
    pair_names : list of (str, str), length m
        The pair with that distance, ids in sorted order; on a tie the first pair in sorted
        order.

    With fewer than two vehicles, or no common time stamp, all three are empty.

    Raises
    ------
    ValueError
        If a track's arrays do not have the shape of its ``t_s``.
    """
    ids = sorted(tracks)
    parsed = {vid: _track_arrays(vid, tracks[vid]) for vid in ids}
    empty: Separation = (np.zeros(0), np.zeros(0), [])
    if len(ids) < 2:
        return empty
    if any(k.size == 0 for k, _ in parsed.values()):
        return empty
    lo = max(int(k[0]) for k, _ in parsed.values())
    hi = min(int(k[-1]) for k, _ in parsed.values())
    union = np.unique(np.concatenate([k for k, _ in parsed.values()]))
    grid = union[(union >= lo) & (union <= hi)]
    fresh = np.ones(grid.size, dtype=bool)
    held = []
    for k, p in (parsed[v] for v in ids):
        i = np.searchsorted(k, grid, side="right") - 1  # its last sample at or before t
        step = int(np.median(np.diff(k))) if k.size > 1 else 0
        fresh &= grid - k[i] <= HOLD_STEPS * step
        held.append(p[i])
    common = grid[fresh]
    if common.size == 0:
        return empty
    # Positions of every vehicle on the common grid, shape (v, m, 3).
    pos = np.stack([h[fresh] for h in held])
    pairs = [(a, b) for a in range(len(ids)) for b in range(a + 1, len(ids))]
    dist = np.stack([np.linalg.norm(pos[a] - pos[b], axis=1) for a, b in pairs])  # (p, m)
    which = np.argmin(dist, axis=0)
    d_min = dist[which, np.arange(common.size)]
    names = [(ids[pairs[i][0]], ids[pairs[i][1]]) for i in which]
    return common.astype(float) * TIME_RESOLUTION_S, d_min, names


def _median_step_s(tracks: Mapping[str, Track]) -> float:
    """The largest of the vehicles' median sample steps, s (0 without two samples)."""
    steps = [
        float(np.median(np.diff(np.asarray(tr[0], dtype=float))))
        for tr in tracks.values()
        if np.asarray(tr[0]).size > 1
    ]
    return max(steps, default=0.0)


def _weights(t: Arr) -> Arr:
    """Left-rectangle weights ``t[i+1] - t[i]``, 0 for the last sample (s)."""
    w = np.zeros_like(t)
    w[:-1] = np.diff(t)
    return w


def time_below_limit(t: npt.ArrayLike, d_min: npt.ArrayLike, limit_m: float) -> float:
    """Time the minimum separation is under a limit, zero-order hold.

    Parameters
    ----------
    t : array_like, shape (m,)
        Sample times, s, non-decreasing (:func:`separation_series`'s common grid).
    d_min : array_like, shape (m,)
        Minimum pairwise separation at each sample, m.
    limit_m : float
        Separation limit, m.

    Returns
    -------
    float
        ``sum(dt_i [d_min_i < limit_m])`` with ``dt_i = t[i+1] - t[i]`` (the last sample only
        closes the record), s; 0.0 for fewer than two samples.
    """
    ts = np.asarray(t, dtype=float)
    d = np.asarray(d_min, dtype=float)
    if ts.ndim != 1 or d.shape != ts.shape:
        raise ValueError(f"t, d_min: must be 1-D of one shape, got {ts.shape} and {d.shape}")
    if ts.size > 1 and np.any(np.diff(ts) < 0.0):
        raise ValueError("t: must be non-decreasing")
    return float(np.sum(_weights(ts)[d < limit_m]))


def tracks_from_series(
    series_by_vehicle: Mapping[str, Series], depth_m_by_vehicle: Mapping[str, float]
) -> dict[str, Track]:
    """The tracks :func:`separation_series` takes, from each vehicle's series and depth.

    Parameters
    ----------
    series_by_vehicle : mapping of str to Series
        Vehicle id to its series (``t_s``, ``auv_x_m``, ``auv_y_m``: s, m, m; NaN on gap rows).
    depth_m_by_vehicle : mapping of str to float
        Vehicle id to its constant depth, m.

    Returns
    -------
    dict of str to tuple
        ``(t_s (n,), x_m (n,), y_m (n,), depth_m)`` per vehicle of ``series_by_vehicle``.

    Raises
    ------
    ValueError
        If a vehicle's depth is not given.
    """
    missing = sorted(set(series_by_vehicle) - set(depth_m_by_vehicle))
    if missing:
        raise ValueError(f"depth_m_by_vehicle: no depth for {', '.join(missing)}")
    return {
        vid: (s.t, s["auv_x_m"], s["auv_y_m"], float(depth_m_by_vehicle[vid]))
        for vid, s in series_by_vehicle.items()
    }


# --------------------------------------------------------------------------------------------
# metrics.json "fleet"
# --------------------------------------------------------------------------------------------


def _bits(doc: Mapping[str, Any]) -> float | None:
    v = doc.get("bits_delivered")
    if v is None:
        return None
    b = float(v)
    return b if math.isfinite(b) else None


def fleet_block(
    vehicle_docs: Mapping[str, Mapping[str, Any]],
    tracks: Mapping[str, Track],
    separation_limit_m: float,
    duration_s: float,
) -> dict[str, Any]:
    """metrics.json's ``fleet`` block: the fleet's goodput, its fairness and its separation.

    Parameters
    ----------
    vehicle_docs : mapping of str to mapping
        Vehicle id to its metrics block (``bits_delivered``: bit, may be None when the link
        data is missing; ``t_a_s``: s or None).
    tracks : mapping of str to tuple
        Vehicle id to ``(t_s, x_m, y_m, depth_m)``, as :func:`separation_series` takes.
    separation_limit_m : float
        The separation below which two vehicles are too close, m, > 0.
    duration_s : float
        The run's duration, s, > 0 (the goodputs' denominator).

    Returns
    -------
    dict
        Keys :data:`FLEET_KEYS`:

        - ``goodput_bps``: total ``bits_delivered`` of all vehicles / ``duration_s``, bit/s (a
          vehicle whose count is None counts 0 here, and is named in ``notes``);
        - ``jain_fairness``: :func:`jain_fairness` of the goodputs of the vehicles whose count
          is known (a missing count is not a zero delivery); None if none is, or all are 0;
        - ``min_separation_m``: the smallest separation of the run, m; None with fewer than two
          tracks or no common sample;
        - ``separation_limit_m``: as given, m;
        - ``time_below_limit_s``: :func:`time_below_limit` of the separation series, s (None
          when ``min_separation_m`` is);
        - ``closest_pair``: ``[id, id]`` of the smallest separation, or None;
        - ``t_min_separation_s``: when it was (the first such time), s, or None;
        - ``vehicles_in_cone``: how many vehicles' ``t_a_s`` is not None;
        - ``goodput_bps_by_vehicle``: id to ``bits_delivered / duration_s`` (None when the
          count is), bit/s;
        - ``notes``: list of str, what the figures above leave out or assume (empty if nothing).

    Raises
    ------
    ValueError
        If ``duration_s`` or ``separation_limit_m`` is not positive and finite.
    """
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ValueError(f"duration_s: must be > 0 s, got {duration_s!r}")
    if not (math.isfinite(separation_limit_m) and separation_limit_m > 0.0):
        raise ValueError(f"separation_limit_m: must be > 0 m, got {separation_limit_m!r}")
    notes: list[str] = []
    ids = sorted(vehicle_docs)
    bits = {vid: _bits(vehicle_docs[vid]) for vid in ids}
    unknown = [vid for vid in ids if bits[vid] is None]
    if unknown:
        notes.append(
            f"bits_delivered missing for {', '.join(unknown)}: counted as 0 in goodput_bps, "
            "left out of jain_fairness"
        )
    by_vehicle = {vid: (None if b is None else b / duration_s) for vid, b in bits.items()}
    known = [g for g in by_vehicle.values() if g is not None]
    total = sum(b for b in bits.values() if b is not None)

    t, d_min, names = separation_series(tracks)
    min_sep = t_min = below = pair = None
    if len(tracks) < 2:
        notes.append(f"{len(tracks)} vehicle track(s): no separation to measure")
    elif t.size == 0:
        notes.append("the vehicles' tracks share no time stamp: no separation measured")
    else:
        i = int(np.argmin(d_min))
        min_sep, t_min, pair = float(d_min[i]), float(t[i]), list(names[i])
        below = time_below_limit(t, d_min, separation_limit_m)
        if t.size > 2:
            step = np.diff(t)
            long = step > HOLD_STEPS * _median_step_s(tracks)
            if np.any(long):
                notes.append(
                    f"the common time grid has {int(long.sum())} hole(s), "
                    f"{float(step[long].sum()):.3f} s in all, bridged by zero-order hold"
                )
    no_track = sorted(set(ids) - set(tracks))
    if no_track:
        notes.append(f"no track for {', '.join(no_track)}: left out of the separation")
    return {
        "goodput_bps": total / duration_s,
        "jain_fairness": jain_fairness(known),
        "min_separation_m": min_sep,
        "separation_limit_m": float(separation_limit_m),
        "time_below_limit_s": below,
        "closest_pair": pair,
        "t_min_separation_s": t_min,
        "vehicles_in_cone": sum(1 for vid in ids if vehicle_docs[vid].get("t_a_s") is not None),
        "goodput_bps_by_vehicle": by_vehicle,
        "notes": notes,
    }


# --------------------------------------------------------------------------------------------
# Figure
# --------------------------------------------------------------------------------------------


def estimated_depth_m(series: Series) -> float | None:
    """A vehicle's depth from its series: the median of ``sqrt(d_m**2 - r**2)``, m.

    ``d_m`` is the modem's link length ``hypot(r, depth)`` and ``r`` the horizontal offset from
    the ship (:func:`services.modem.core.link_budget`); rows without a link report (``d_m`` 0)
    or without a position are left out. None when no row has both.
    """
    d = series["d_m"]
    r = np.hypot(series["auv_x_m"] - series["ship_x_m"], series["auv_y_m"] - series["ship_y_m"])
    ok = np.isfinite(d) & np.isfinite(r) & (d > 0.0) & (d >= r)
    if not np.any(ok):
        return None
    return float(np.median(np.sqrt(d[ok] ** 2 - r[ok] ** 2)))


def fleet_figure(
    path: Path,
    series_by_vehicle: Mapping[str, Series],
    ship_xy: npt.ArrayLike,
    limit_m: float,
    sep: Separation,
    *,
    depth_m_by_vehicle: Mapping[str, float] | None = None,
    optical: OpticalLinkConfig | None = None,
    title: str = "",
) -> None:
    """One PNG of a fleet run (matplotlib Agg, the style of :mod:`hil.results.figures`).

    Panels: left, the x-y tracks of every vehicle (a colour each; legend: id and depth) and of
    the ship, with the connectivity cone's horizontal radius at each vehicle's depth drawn
    around the ship's final position; right-top, the minimum pairwise separation against time
    with ``limit_m`` dashed; right-bottom, each vehicle's in-cone state against time (one lane
    each, filled while inside).

    Parameters
    ----------
    path : Path
        The PNG to write.
    series_by_vehicle : mapping of str to Series
        Vehicle id to its series (``t_s``, ``auv_x_m``, ``auv_y_m``, ``in_cone`` used).
    ship_xy : array_like, shape (k, 2)
        The ship's track, north and east, m.
    limit_m : float
        Separation limit, m.
    sep : tuple
        :func:`separation_series`'s ``(t (m,), d_min (m,), pair_names)``.
    depth_m_by_vehicle : mapping of str to float, optional
        Vehicle id to its depth, m. A vehicle not in it gets :func:`estimated_depth_m` (marked
        ``≈`` in the legend), or no cone circle if that is None too.
    optical : OpticalLinkConfig, optional
        The link whose cone is drawn (:func:`~services.modem.core.solve_cone`); default Table I.
    title : str
        Figure title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ship = np.asarray(ship_xy, dtype=float).reshape(-1, 2)
    cone = solve_cone(optical if optical is not None else OpticalLinkConfig())
    depths = dict(depth_m_by_vehicle or {})
    ids = sorted(series_by_vehicle)
    colors = plt.get_cmap("tab10")

    fig = plt.figure(figsize=(13, 8.5))
    gs = fig.add_gridspec(2, 2, width_ratios=(1.1, 1.0))
    a_xy = fig.add_subplot(gs[:, 0])
    a_sep = fig.add_subplot(gs[0, 1])
    a_cone = fig.add_subplot(gs[1, 1], sharex=a_sep)

    if len(ship):
        a_xy.plot(ship[:, 0], ship[:, 1], "g--", label="ship (receiver)")
        a_xy.plot(ship[-1:, 0], ship[-1:, 1], "gs")
    phi = np.linspace(0.0, 2.0 * math.pi, 181)
    for i, vid in enumerate(ids):
        s, col = series_by_vehicle[vid], colors(i % 10)
        depth: float | None = depths.get(vid)
        tag = "" if depth is None else f"depth {depth:g} m"
        if depth is None:
            depth = estimated_depth_m(s)
            tag = "depth ?" if depth is None else f"depth ≈ {depth:.2f} m"
        a_xy.plot(s["auv_x_m"], s["auv_y_m"], color=col, label=f"{vid}, {tag}")
        a_xy.plot(s["auv_x_m"][:1], s["auv_y_m"][:1], "o", color=col)
        if depth is not None and len(ship):
            r = float(cone.radius_at_depth(depth))
            if r > 0.0:
                a_xy.plot(
                    ship[-1, 0] + r * np.cos(phi),
                    ship[-1, 1] + r * np.sin(phi),
                    color=col,
                    ls=":",
                    lw=1.0,
                )
    a_xy.set_xlabel("x (m)")
    a_xy.set_ylabel("y (m)")
    a_xy.axis("equal")
    a_xy.grid(alpha=0.3)
    a_xy.legend(loc="best", fontsize=8)
    a_xy.set_title("trajectories (x-y), cone radius at each depth (dotted)")

    t, d_min, _ = sep
    a_sep.plot(t, d_min, color="k", label="min pairwise separation")
    a_sep.axhline(limit_m, color="tab:red", ls="--", label=f"limit {limit_m:g} m")
    a_sep.set_ylabel("separation (m)")
    a_sep.grid(alpha=0.3)
    a_sep.legend(loc="best", fontsize=8)
    a_sep.set_title("minimum 3-D separation")

    for i, vid in enumerate(ids):
        s, col = series_by_vehicle[vid], colors(i % 10)
        inside = np.asarray(s["in_cone"] > 0.5, dtype=float)
        a_cone.fill_between(s.t, i, i + 0.8 * inside, step="post", color=col, alpha=0.6, lw=0)
        a_cone.plot(s.t, i + 0.8 * inside, drawstyle="steps-post", color=col, lw=1.0)
    a_cone.set_yticks([i + 0.4 for i in range(len(ids))], ids)
    a_cone.set_ylim(-0.2, max(len(ids), 1))
    a_cone.set_xlabel("t (s)")
    a_cone.grid(alpha=0.3, axis="x")
    a_cone.set_title("in the cone (filled)")

    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# Terminal summary
# --------------------------------------------------------------------------------------------




def _scaled(v: Any, k: float) -> float | None:
    return None if v is None else float(v) * k


def fleet_summary(doc: Mapping[str, Any]) -> str:
    """The fleet's end-of-run table: one row per vehicle, then the fleet's lines.

    Parameters
    ----------
    doc : mapping
        A metrics document with ``vehicles`` (id to its metrics block: ``t_a_s``, ``t_b_s``,
        ``time_in_cone_frac``, ``rmse_x_m``, ``rmse_y_m``, ``bits_delivered``, optionally
        ``depth_m``) and ``fleet`` (:func:`fleet_block`'s result).

    Returns
    -------
    str
        Lines indented by two spaces: a header, a row per vehicle in id order (``-`` for an
        unknown value), then goodput, fairness, minimum separation against the limit, time
        below it, and the notes.
    """
    vehicles: Mapping[str, Mapping[str, Any]] = doc.get("vehicles") or {}
    fleet: Mapping[str, Any] = doc.get("fleet") or {}
    head = ("vehicle", "depth m", "t_a s", "t_b s", "in cone", "RMSE x m", "RMSE y m", "Mbit")
    rows = [head]
    for vid in sorted(vehicles):
        b = vehicles[vid]
        rows.append(
            (
                str(vid),
                _fmt(b.get("depth_m")),
                _fmt(b.get("t_a_s")),
                _fmt(b.get("t_b_s")),
                _fmt(_scaled(b.get("time_in_cone_frac"), 100.0), " %"),
                _fmt(b.get("rmse_x_m")),
                _fmt(b.get("rmse_y_m")),
                _fmt(_scaled(b.get("bits_delivered"), 1e-6)),
            )
        )
    widths = [max(len(r[c]) for r in rows) for c in range(len(head))]
    lines = []
    for r in rows:  # the id left-aligned, the numbers right-aligned
        nums = (f"{c:>{w}}" for c, w in zip(r[1:], widths[1:], strict=True))
        cells = [f"{r[0]:<{widths[0]}}", *nums]
        lines.append(("  " + "  ".join(cells)).rstrip())
    pair = fleet.get("closest_pair")
    sep = _fmt(fleet.get("min_separation_m"), " m")
    if pair:
        sep += f" ({pair[0]}-{pair[1]} at t = {_fmt(fleet.get('t_min_separation_s'), ' s')})"
    sep += f" vs limit {_fmt(fleet.get('separation_limit_m'), ' m')}"
    n_in = fleet.get("vehicles_in_cone")
    summary = [
        ("fleet goodput", _fmt(_scaled(fleet.get("goodput_bps"), 1e-6), " Mbit/s")),
        ("Jain fairness", _fmt(fleet.get("jain_fairness"))),
        ("vehicles in the cone", f"{_fmt(n_in)} of {len(vehicles)}"),
        ("min separation", sep),
        ("time below limit", _fmt(fleet.get("time_below_limit_s"), " s")),
    ]
    for i, note in enumerate(fleet.get("notes") or []):
        summary.append(("note" if i == 0 else "", str(note)))
    w = max(len(k) for k, _ in summary)
    lines += [f"  {k:<{w}}  {v}" for k, v in summary]
    return "\n".join(lines)


__all__ = [
    "FLEET_KEYS",
    "estimated_depth_m",
    "fleet_block",
    "fleet_figure",
    "fleet_summary",
    "jain_fairness",
    "separation_series",
    "time_below_limit",
    "tracks_from_series",
]
