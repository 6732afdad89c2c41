"""Run metrics of the paper's Section IV (Table IV) over recorded time series.

All functions are pure: they take 1-D time stamps ``t`` (s, non-decreasing) and per-sample
series of the same length, never modify them, and return plain Python values.

Definitions
-----------
Samples are treated as a zero-order hold: the value recorded at ``t[i]`` holds on
``[t[i], t[i+1])``, which is how the modem reports link status (a rate holds until the next
report). Time integrals and time weights are therefore *left-rectangle* sums; the last sample
only marks the end of the record and carries no weight.

- ``t_a``, cone arrival (Section IV): the first sample time at which the AUV is inside the
  connectivity cone.
- ``t_b``, communication established: the first sample time of the final uninterrupted run
  inside the cone that lasts to the end of the record (after ``t_b`` it never leaves again).
- restore time: after a disturbance starting at ``t_d``, the time from the first sample at or
  after ``t_d`` found outside the cone to ``t_b`` (re-entering for good). It is 0.0 if the AUV
  never leaves after ``t_d`` and ``None`` if it is still outside at the end.
- RMSE_x, RMSE_y, RMSE_theta: root mean square over the samples in a stated window of the
  tracking error ``eta_RX - eta_TX`` (ship minus AUV), with the yaw error wrapped to
  ``[-pi, pi)``. As in the paper this is a per-sample RMSE (the runs are uniformly sampled).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt


def _times(t: npt.ArrayLike) -> npt.NDArray[np.float64]:
    ts = np.asarray(t, dtype=float)
    if ts.ndim != 1:
        raise ValueError(f"t: must be 1-D, got shape {ts.shape}")
    if ts.size > 1 and np.any(np.diff(ts) < 0.0):
        raise ValueError("t: must be non-decreasing")
    return ts


def _check_len(name: str, shape: tuple[int, ...], n: int) -> None:
    if shape != (n,):
        raise ValueError(f"{name}: must have shape ({n},) like t, got {shape}")


def _bools(name: str, x: npt.ArrayLike, n: int) -> npt.NDArray[np.bool_]:
    xs = np.asarray(x, dtype=bool)
    _check_len(name, xs.shape, n)
    return xs


def _floats(name: str, x: npt.ArrayLike, n: int) -> npt.NDArray[np.float64]:
    xs = np.asarray(x, dtype=float)
    _check_len(name, xs.shape, n)
    return xs


def _weights(ts: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Left-rectangle weights: ``dt_i = t[i+1] - t[i]``, 0 for the last sample."""
    w = np.zeros_like(ts)
    w[:-1] = np.diff(ts)
    return w


def cone_arrival_time(t: npt.ArrayLike, in_cone: npt.ArrayLike) -> float | None:
    """Cone arrival time ``t_a``: first time the AUV is inside the cone (Section IV).

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times, s, non-decreasing.
    in_cone : array_like of bool, shape (n,)
        Inside the connectivity cone at each sample.

    Returns
    -------
    float or None
        ``t[i]`` of the first inside sample, or ``None`` if it never enters.
    """
    ts = _times(t)
    inside = _bools("in_cone", in_cone, ts.size)
    idx = np.flatnonzero(inside)
    return float(ts[idx[0]]) if idx.size else None


def _final_run_start(inside: npt.NDArray[np.bool_]) -> int | None:
    """Index where the final all-inside run begins, or None if the last sample is outside."""
    if inside.size == 0 or not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    return int(outside[-1]) + 1 if outside.size else 0


def established_time(t: npt.ArrayLike, in_cone: npt.ArrayLike) -> float | None:
    """Communication-established time ``t_b``: after it the AUV stays inside to the end.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times, s, non-decreasing.
    in_cone : array_like of bool, shape (n,)

    Returns
    -------
    float or None
        First sample time of the final inside run that reaches the last sample, or ``None``
        if the last sample is outside (communication not established at the end of the run).
    """
    ts = _times(t)
    inside = _bools("in_cone", in_cone, ts.size)
    start = _final_run_start(inside)
    return None if start is None else float(ts[start])


def restore_time(t: npt.ArrayLike, in_cone: npt.ArrayLike, disturbance_t_s: float) -> float | None:
    """Time to restore the link after a disturbance pushes the AUV out of the cone.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times, s, non-decreasing.
    in_cone : array_like of bool, shape (n,)
    disturbance_t_s : float
        Start of the disturbance, s.

    Returns
    -------
    float or None
        ``t_b - t_leave``, s, where ``t_leave`` is the first sample at or after
        ``disturbance_t_s`` that is outside and ``t_b`` is :func:`established_time` (so
        leaving, returning and leaving again counts until the final re-entry). 0.0 if it
        never leaves after the disturbance starts; ``None`` if it never comes back.
    """
    ts = _times(t)
    inside = _bools("in_cone", in_cone, ts.size)
    out_after = np.flatnonzero((ts >= disturbance_t_s) & ~inside)
    if out_after.size == 0:
        return 0.0
    start = _final_run_start(inside)
    if start is None:
        return None
    return float(ts[start] - ts[out_after[0]])


def rmse(err: npt.ArrayLike) -> float:
    """Root mean square of an error series.

    Parameters
    ----------
    err : array_like, shape (n,) or any
        Errors (any unit); all elements count equally.

    Returns
    -------
    float
        ``sqrt(mean(err**2))``, same unit as ``err``.
    """
    e = np.asarray(err, dtype=float)
    if e.size == 0:
        raise ValueError("err: empty series has no RMSE")
    return float(np.sqrt(np.mean(e**2)))


def wrap_angle(a_rad: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Wrap angles to ``[-pi, pi)``, rad (shape preserved)."""
    a = np.asarray(a_rad, dtype=float)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def tracking_rmse(
    t: npt.ArrayLike,
    ship_xyyaw: npt.ArrayLike,
    auv_xyyaw: npt.ArrayLike,
    t_from_s: float | None = None,
    t_to_s: float | None = None,
) -> dict[str, float]:
    """Tracking RMSE of x, y and yaw over a window (Table IV).

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times, s, non-decreasing.
    ship_xyyaw : array_like, shape (n, 3)
        Ship transceiver pose ``eta_RX = (x m, y m, yaw rad)``.
    auv_xyyaw : array_like, shape (n, 3)
        AUV transceiver pose ``eta_TX = (x m, y m, yaw rad)``.
    t_from_s, t_to_s : float, optional
        Window, s, inclusive at both ends; default the whole record.

    Returns
    -------
    dict
        ``{"x": m, "y": m, "theta": rad}``: per-sample RMSE of ``eta_RX - eta_TX`` over the
        window, the yaw error wrapped to ``[-pi, pi)`` (359 deg vs 1 deg is a 2 deg error).
    """
    ts = _times(t)
    ship = np.asarray(ship_xyyaw, dtype=float)
    auv = np.asarray(auv_xyyaw, dtype=float)
    for name, arr in (("ship_xyyaw", ship), ("auv_xyyaw", auv)):
        if arr.shape != (ts.size, 3):
            raise ValueError(f"{name}: must have shape ({ts.size}, 3), got {arr.shape}")
    lo = -math.inf if t_from_s is None else t_from_s
    hi = math.inf if t_to_s is None else t_to_s
    sel = (ts >= lo) & (ts <= hi)
    if not np.any(sel):
        raise ValueError(f"window [{t_from_s}, {t_to_s}] s holds no samples")
    err = ship[sel] - auv[sel]
    return {
        "x": rmse(err[:, 0]),
        "y": rmse(err[:, 1]),
        "theta": rmse(wrap_angle(err[:, 2])),
    }


def time_in_cone_fraction(
    t: npt.ArrayLike, in_cone: npt.ArrayLike, known: npt.ArrayLike | None = None
) -> float:
    """Share of the record's duration spent inside the cone (time-weighted).

    Parameters
    ----------
    t : array_like, shape (n,), n >= 2
        Sample times, s, non-decreasing, spanning a positive duration.
    in_cone : array_like of bool, shape (n,)
    known : array_like of bool, shape (n,), optional
        Samples whose state is known (False: a gap row of the series, no AUV state). An
        unknown sample's interval counts neither inside nor outside: it leaves the duration
        too. Default: all known.

    Returns
    -------
    float
        ``sum(dt_i [in_cone_i]) / (t[-1] - t[0])`` with left-rectangle weights
        ``dt_i = t[i+1] - t[i]`` (zero-order hold), in [0, 1]; with ``known``,
        ``sum(dt_i [in_cone_i and known_i]) / sum(dt_i [known_i])``.
    """
    ts = _times(t)
    inside = _bools("in_cone", in_cone, ts.size)
    if known is not None:
        k = _bools("known", known, ts.size)
        w = _weights(ts)
        span = float(np.sum(w[k]))
        if span <= 0.0:
            raise ValueError("known: the known samples must span a positive duration")
        return float(np.sum(w[inside & k]) / span)
    span = float(ts[-1] - ts[0]) if ts.size else 0.0
    if span <= 0.0:
        raise ValueError("t: must span a positive duration")
    return float(np.sum(_weights(ts)[inside]) / span)


def bits_delivered(
    t: npt.ArrayLike, bitrate_bps: npt.ArrayLike, link_up: npt.ArrayLike | None = None
) -> float:
    """Bits delivered over the record: left-rectangle integral of the bit rate.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times, s, non-decreasing.
    bitrate_bps : array_like, shape (n,)
        Achievable bit rate at each sample, bit/s.
    link_up : array_like of bool, shape (n,), optional
        Whether the link carries data at each sample (rate counted only when up); default all
        up.

    Returns
    -------
    float
        ``sum(B_i dt_i [link_up_i])`` with ``dt_i = t[i+1] - t[i]`` (zero-order hold: the rate
        reported at ``t[i]`` holds until ``t[i+1]``), bits.
    """
    ts = _times(t)
    b = _floats("bitrate_bps", bitrate_bps, ts.size)
    if link_up is not None:
        up = _bools("link_up", link_up, ts.size)
        b = np.where(up, b, 0.0)
    return float(np.sum(b * _weights(ts)))


def mean_bitrate(
    t: npt.ArrayLike, bitrate_bps: npt.ArrayLike, link_up: npt.ArrayLike | None = None
) -> float:
    """Time-weighted mean bit rate over the record, bit/s.

    Parameters
    ----------
    t, bitrate_bps, link_up
        As in :func:`bits_delivered`; with ``link_up`` the rate is 0 while the link is down
        (mean delivered rate), without it the mean achievable rate.

    Returns
    -------
    float
        ``bits_delivered(t, bitrate_bps, link_up) / (t[-1] - t[0])``, bit/s.
    """
    ts = _times(t)
    span = float(ts[-1] - ts[0]) if ts.size else 0.0
    if span <= 0.0:
        raise ValueError("t: must span a positive duration")
    return bits_delivered(ts, bitrate_bps, link_up) / span


__all__ = [
    "bits_delivered",
    "cone_arrival_time",
    "established_time",
    "mean_bitrate",
    "restore_time",
    "rmse",
    "time_in_cone_fraction",
    "tracking_rmse",
    "wrap_angle",
]
