"""Proportional-derivative tracking law, eq (14), and a symmetric thrust saturation.

The law acts in the AUV body frame {B}: the localizer gives the ship's position relative to
the AUV in {B}, so ``tau = Kp eta_err + Kv nu_err`` is directly a body-frame force/moment
``[surge N, sway N, yaw N m]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from shared.config import require
from shared.geometry import FloatArray, wrap_angle


@dataclass(frozen=True)
class PDGains:
    """Diagonal gains of eq (14); defaults are Section IV-B's empirical tuning.

    Attributes
    ----------
    kp : tuple of 3 float
        ``diag(Kp)``: surge N/m, sway N/m, yaw N m/rad; each finite and >= 0.
    kv : tuple of 3 float
        ``diag(Kv)``: surge N s/m, sway N s/m, yaw N m s/rad; each finite and >= 0.
    """

    kp: tuple[float, float, float] = (60.0, 100.0, 50.0)
    kv: tuple[float, float, float] = (30.0, 20.0, 1.0)

    def __post_init__(self) -> None:
        for name in ("kp", "kv"):
            gains = getattr(self, name)
            require(len(gains) == 3, name, f"must have 3 items, got {len(gains)}")
            require(
                all(math.isfinite(g) and g >= 0.0 for g in gains),
                name,
                f"each gain must be finite and >= 0, got {gains!r}",
            )


def _vec3(a: npt.ArrayLike, name: str) -> FloatArray:
    arr = np.array(a, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{name}: expected shape (3,), got {arr.shape}")
    return arr


def pd_control(eta_err: npt.ArrayLike, nu_err: npt.ArrayLike, gains: PDGains) -> FloatArray:
    """PD tracking command, eq (14): ``tau = Kp eta_err + Kv nu_err``.

    Parameters
    ----------
    eta_err : array_like, shape (3,)
        ``[e_x m, e_y m, e_psi rad]``: the ship's position relative to the AUV in the AUV
        body frame, and the heading error ``heading_ref - yaw``. The angle is wrapped to
        (-pi, pi] here, so any representation of it works (350 deg acts as -10 deg). Not
        modified.
    nu_err : array_like, shape (3,)
        ``[e_u m/s, e_v m/s, e_r rad/s]``: the ship's velocity relative to the AUV in the
        body frame (``R(psi)^T v_ship - [u, v]``) and ``-r`` (the reference's rate is taken
        as zero over a control period, as in Section III-B). Not modified.
    gains : PDGains

    Returns
    -------
    numpy.ndarray, shape (3,)
        ``tau = [surge N, sway N, yaw N m]``, unsaturated (see :func:`tau_clip`).
    """
    e = _vec3(eta_err, "eta_err")
    e[2] = wrap_angle(float(e[2]))
    de = _vec3(nu_err, "nu_err")
    # eq (14) with diagonal Kp, Kv.
    return np.asarray(gains.kp, dtype=np.float64) * e + np.asarray(gains.kv, dtype=np.float64) * de


def tau_clip(tau: npt.ArrayLike, tau_max: tuple[float, float, float]) -> FloatArray:
    """Saturate each component of ``tau`` symmetrically to ``[-tau_max_i, tau_max_i]``.

    Parameters
    ----------
    tau : array_like, shape (3,)
        ``[surge N, sway N, yaw N m]``. Not modified.
    tau_max : tuple of 3 float
        Per-axis magnitude limits (N, N, N m), each >= 0 (``inf`` means unlimited).

    Returns
    -------
    numpy.ndarray, shape (3,)
        The clipped command (a new array).
    """
    t = _vec3(tau, "tau")
    lim = _vec3(tau_max, "tau_max")
    if np.any(np.isnan(lim)) or np.any(lim < 0.0):
        raise ValueError(f"tau_max: each limit must be >= 0, got {tau_max!r}")
    return np.clip(t, -lim, lim)


__all__ = ["PDGains", "pd_control", "tau_clip"]
