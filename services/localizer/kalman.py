"""Optional Kalman smoothing of the relative position fixes (filterpy).

The state is the ship's position relative to the AUV and its rate, in a *world-aligned* frame
(axes of the world frame, origin at the AUV): ``x = [ex, ey, vex, vey]`` (m, m/s). Body-frame
fixes are rotated by the compass heading before the update (:func:`body_to_world`), so a turn of
the AUV does not look like motion of the target. The model is constant velocity driven by
piecewise-constant white acceleration of std ``accel_std_mps2``; the measurement is the
position, ``H = [I 0]``, with ``R`` from the fix covariance (eigenvalues floored).

Innovations whose squared Mahalanobis distance ``y^T S^-1 y`` exceeds ``gate_chi2`` (chi-square
with 2 degrees of freedom; 13.82 keeps 99.9 % of good fixes) are rejected and counted. After
``max_consecutive_rejects`` rejections in a row the next gated fix re-initialises the filter,
since then the filter, not the fixes, is the likelier culprit.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.config import require

if TYPE_CHECKING:
    from filterpy.kalman import KalmanFilter


@dataclass(frozen=True)
class KalmanConfig:
    """Parameters of :class:`RelativeKalman`.

    Attributes
    ----------
    accel_std_mps2 : float
        Std of the white (piecewise-constant) relative acceleration, m/s^2.
    gate_chi2 : float
        Gate on the squared Mahalanobis distance of the innovation (chi-square, 2 dof):
        9.21 = 99 %, 13.82 = 99.9 %.
    max_consecutive_rejects : int
        Rejections in a row tolerated; the next gated fix resets the filter onto itself.
    r_floor_m2 : float
        Lower bound on the eigenvalues of R, m^2 (keeps over-confident fixes in check).
    init_vel_std_mps : float
        Std of the relative velocity at (re)initialisation, m/s.
    max_gap_s : float
        A fix arriving more than this after the previous one re-initialises the filter, s.
    """

    accel_std_mps2: float = 0.5
    gate_chi2: float = 13.82
    max_consecutive_rejects: int = 5
    r_floor_m2: float = 1e-4
    init_vel_std_mps: float = 2.0
    max_gap_s: float = 5.0

    def __post_init__(self) -> None:
        require(
            math.isfinite(self.accel_std_mps2) and self.accel_std_mps2 > 0.0,
            "accel_std_mps2",
            "must be > 0",
        )
        require(math.isfinite(self.gate_chi2) and self.gate_chi2 > 0.0, "gate_chi2", "must be > 0")
        require(self.max_consecutive_rejects >= 0, "max_consecutive_rejects", "must be >= 0")
        require(
            math.isfinite(self.r_floor_m2) and self.r_floor_m2 > 0.0, "r_floor_m2", "must be > 0"
        )
        require(
            math.isfinite(self.init_vel_std_mps) and self.init_vel_std_mps > 0.0,
            "init_vel_std_mps",
            "must be > 0",
        )
        require(math.isfinite(self.max_gap_s) and self.max_gap_s > 0.0, "max_gap_s", "must be > 0")


class UpdateOutcome(enum.IntEnum):
    """What :meth:`RelativeKalman.update` did with a fix."""

    INIT = 0
    """First fix: the filter was initialised on it."""
    ACCEPTED = 1
    """Passed the gate and was fused."""
    GATED = 2
    """Failed the Mahalanobis gate; dropped (the filter was predicted to its time)."""
    RESET = 3
    """Failed the gate once too often in a row, or came after a long gap: re-initialised."""
    STALE = 4
    """Older than the filter's time (reordered delivery); dropped."""
    INVALID_INPUT = 5
    """Non-finite time, position or covariance; dropped."""


def _frozen(a: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.array(a, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class KalmanResult:
    """Outcome of one update.

    Attributes
    ----------
    accepted : bool
        The fix was used (INIT, ACCEPTED or RESET).
    outcome : UpdateOutcome
        What happened.
    x : ndarray, shape (4,)
        State ``[ex, ey, vex, vey]`` after the step, world-aligned, m and m/s (zeros before the
        first fix).
    P : ndarray, shape (4, 4)
        Its covariance (zeros before the first fix).
    t_s : float
        Time of the state, s.
    nis : float
        Squared Mahalanobis distance of the innovation (0 when not gated: INIT, STALE, ...).
    """

    accepted: bool
    outcome: UpdateOutcome
    x: NDArray[np.float64]
    P: NDArray[np.float64]
    t_s: float
    nis: float


@dataclass(frozen=True)
class KalmanState:
    """State of the filter extrapolated to ``t_s`` (see :meth:`RelativeKalman.predict_to`).

    Attributes
    ----------
    t_s : float
        Time, s.
    x : ndarray, shape (4,)
        ``[ex, ey, vex, vey]``, world-aligned, m and m/s.
    P : ndarray, shape (4, 4)
        Covariance.
    """

    t_s: float
    x: NDArray[np.float64]
    P: NDArray[np.float64]


def _rot(psi: float) -> NDArray[np.float64]:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s], [s, c]])  # eq (13), upper-left block: body -> world


def body_to_world(
    e_b_m: ArrayLike,
    cov_b_m2: ArrayLike,
    heading_rad: float,
    heading_std_rad: float = 0.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rotate a body-frame relative position and its covariance into world axes.

    ``e_w = R(psi) e_b`` (eq 13) and ``C_w = R C_b R^T + g g^T sigma_psi^2`` with
    ``g = dR/dpsi e_b``, the first-order effect of the compass error.

    Parameters
    ----------
    e_b_m : array_like, shape (2,)
        Relative position in the body frame (x fwd, y stbd), m.
    cov_b_m2 : array_like, shape (2, 2)
        Its covariance, m^2.
    heading_rad : float
        AUV heading psi from the compass, rad.
    heading_std_rad : float
        Std of the heading, rad.

    Returns
    -------
    e_w : ndarray, shape (2,)
        World-aligned relative position, m.
    cov_w : ndarray, shape (2, 2)
        Its covariance, m^2 (symmetric).
    """
    e_b = np.array(e_b_m, dtype=np.float64).reshape(2)
    c_b = np.array(cov_b_m2, dtype=np.float64).reshape(2, 2)
    rot = _rot(heading_rad)
    e_w = rot @ e_b
    g = np.array([-e_w[1], e_w[0]])  # dR/dpsi e_b = R(psi + pi/2) e_b
    c_w = rot @ c_b @ rot.T + np.outer(g, g) * heading_std_rad**2
    return e_w, 0.5 * (c_w + c_w.T)


def world_to_body(v_w: ArrayLike, heading_rad: float) -> NDArray[np.float64]:
    """Rotate a world-aligned 2-vector (position or velocity) into the body frame.

    Parameters
    ----------
    v_w : array_like, shape (2,)
        World-aligned vector.
    heading_rad : float
        AUV heading psi, rad.

    Returns
    -------
    ndarray, shape (2,)
        ``R(psi)^T v_w``.
    """
    return _rot(heading_rad).T @ np.array(v_w, dtype=np.float64).reshape(2)


class RelativeKalman:
    """Constant-velocity Kalman filter of the world-aligned relative position.

    Owns its filterpy ``KalmanFilter``; callers' arrays are copied, never kept or modified.

    Parameters
    ----------
    cfg : KalmanConfig
        Parameters.
    """

    _H = np.hstack([np.eye(2), np.zeros((2, 2))])

    def __init__(self, cfg: KalmanConfig) -> None:
        # Imported here, not at the top: filterpy's package imports scipy.stats (~0.6 s of
        # start-up), which the harness and a localizer without smoothing never need.
        from filterpy.kalman import KalmanFilter

        self._cfg = cfg
        self._kf: KalmanFilter = KalmanFilter(dim_x=4, dim_z=2)
        self._kf.H = self._H.copy()
        self._t_s = 0.0
        self._initialized = False
        self._consecutive_rejects = 0
        self.n_accepted = 0
        self.n_rejected = 0
        self.n_resets = 0
        self.n_stale = 0
        self.n_invalid = 0

    @property
    def initialized(self) -> bool:
        """True once a fix has been accepted."""
        return self._initialized

    @property
    def t_s(self) -> float:
        """Time of the current state, s."""
        return self._t_s

    def _matrices(self, dt_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt_s
        # Q_discrete_white_noise(dim=2, dt=|dt_s|, var, block_size=2, order_by_dim=False),
        # entry for entry (the same products in the same order), without its 4x4 assembly
        # loop, which cost as much as the filter update itself.
        dt = abs(dt_s)
        var = self._cfg.accel_std_mps2**2
        q11, q12, q22 = (0.25 * dt**4) * var, (0.5 * dt**3) * var, (dt**2) * var
        Q = np.array(
            [
                [q11, 0.0, q12, 0.0],
                [0.0, q11, 0.0, q12],
                [q12, 0.0, q22, 0.0],
                [0.0, q12, 0.0, q22],
            ]
        )
        return F, Q

    def _floor_r(self, R: NDArray[np.float64]) -> NDArray[np.float64]:
        w, v = np.linalg.eigh(0.5 * (R + R.T))
        out = (v * np.maximum(w, self._cfg.r_floor_m2)) @ v.T
        return np.asarray(0.5 * (out + out.T), dtype=np.float64)

    def _init(self, t_s: float, z: NDArray[np.float64], R: NDArray[np.float64]) -> None:
        self._kf.x = np.array([z[0], z[1], 0.0, 0.0]).reshape(4, 1)
        P = np.zeros((4, 4))
        P[:2, :2] = R
        P[2, 2] = P[3, 3] = self._cfg.init_vel_std_mps**2
        self._kf.P = P
        self._t_s = t_s
        self._initialized = True
        self._consecutive_rejects = 0

    def _result(self, accepted: bool, outcome: UpdateOutcome, nis: float = 0.0) -> KalmanResult:
        if self._initialized:
            x = np.asarray(self._kf.x, dtype=np.float64).reshape(4)
            P = np.asarray(self._kf.P, dtype=np.float64)
        else:
            x, P = np.zeros(4), np.zeros((4, 4))
        return KalmanResult(
            accepted=accepted,
            outcome=outcome,
            x=_frozen(x),
            P=_frozen(P),
            t_s=self._t_s,
            nis=float(nis),
        )

    def update(self, t_s: float, e_world_m: ArrayLike, R: ArrayLike) -> KalmanResult:
        """Predict to ``t_s`` and fuse one fix, unless it is gated out.

        Parameters
        ----------
        t_s : float
            Time the fix refers to (the buffer's mid time), s.
        e_world_m : array_like, shape (2,)
            World-aligned relative position of the ship, m (see :func:`body_to_world`).
        R : array_like, shape (2, 2)
            Its covariance, m^2.

        Returns
        -------
        KalmanResult
            The outcome and the state after the step.

        Raises
        ------
        ValueError
            When ``e_world_m`` or ``R`` has the wrong shape.
        """
        z = np.array(e_world_m, dtype=np.float64)
        R_in = np.array(R, dtype=np.float64)
        if z.shape != (2,) or R_in.shape != (2, 2):
            raise ValueError(f"e_world_m (2,) and R (2, 2) expected, got {z.shape}, {R_in.shape}")
        if not (math.isfinite(t_s) and np.all(np.isfinite(z)) and np.all(np.isfinite(R_in))):
            self.n_invalid += 1
            return self._result(False, UpdateOutcome.INVALID_INPUT)
        R_f = self._floor_r(R_in)

        if not self._initialized:
            self._init(t_s, z, R_f)
            self.n_accepted += 1
            return self._result(True, UpdateOutcome.INIT)
        dt = t_s - self._t_s
        if dt < 0.0:
            self.n_stale += 1
            return self._result(False, UpdateOutcome.STALE)
        if dt > self._cfg.max_gap_s:
            self._init(t_s, z, R_f)
            self.n_resets += 1
            self.n_accepted += 1
            return self._result(True, UpdateOutcome.RESET)

        F, Q = self._matrices(dt)
        self._kf.predict(F=F, Q=Q)
        self._t_s = t_s
        x_pred = np.asarray(self._kf.x, dtype=np.float64).reshape(4)
        y = z - x_pred[:2]
        S = self._kf.P[:2, :2] + R_f
        nis = float(y @ np.linalg.solve(S, y))
        if nis > self._cfg.gate_chi2:
            if self._consecutive_rejects >= self._cfg.max_consecutive_rejects:
                self._init(t_s, z, R_f)
                self.n_resets += 1
                self.n_accepted += 1
                return self._result(True, UpdateOutcome.RESET, nis)
            self._consecutive_rejects += 1
            self.n_rejected += 1
            return self._result(False, UpdateOutcome.GATED, nis)

        self._kf.update(z.reshape(2, 1), R=R_f)
        self._consecutive_rejects = 0
        self.n_accepted += 1
        return self._result(True, UpdateOutcome.ACCEPTED, nis)

    def predict_to(self, t_s: float) -> KalmanState | None:
        """Extrapolate the state to ``t_s`` without changing the filter.

        Parameters
        ----------
        t_s : float
            Time, s. Earlier than the filter's time is allowed (x is run backwards; P still
            grows, which is conservative).

        Returns
        -------
        KalmanState or None
            None before the first fix.
        """
        if not self._initialized or not math.isfinite(t_s):
            return None
        F, Q = self._matrices(t_s - self._t_s)
        x = F @ np.asarray(self._kf.x, dtype=np.float64).reshape(4)
        P = F @ np.asarray(self._kf.P, dtype=np.float64) @ F.T + Q
        return KalmanState(t_s=float(t_s), x=_frozen(x), P=_frozen(0.5 * (P + P.T)))


__all__ = [
    "KalmanConfig",
    "KalmanResult",
    "KalmanState",
    "RelativeKalman",
    "UpdateOutcome",
    "body_to_world",
    "world_to_body",
]
