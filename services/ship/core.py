"""Ship trajectory: a Bezier curve in time, heading along the tangent (Section IV-B).

The ship moves on the sea surface along a single Bezier curve of any degree whose control
points are in the earth-fixed frame {W} (metres), traversed uniformly in the curve parameter
over ``duration_s``: ``p(t) = B(t / duration_s)``. Its heading is the direction of its
velocity (the tangent). Before ``t = 0`` it waits at the first control point and after
``duration_s`` it stays at the last one, with zero velocity and the end tangent's heading.
A single control point gives a stationary ship with heading ``heading_rad``.

The curve is represented exactly by :class:`scipy.interpolate.BPoly`, whose coefficients are
the Bernstein (Bezier) coefficients, so the control points are used as given and the
derivatives are exact polynomials.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from shared.config import require
from shared.geometry import FloatArray, wrap_angle

KINEMATICS_FIELDS = (
    "x_m",
    "y_m",
    "heading_rad",
    "vx_mps",
    "vy_mps",
    "speed_mps",
    "yaw_rate_rps",
)
"""Column order of :meth:`BezierPath.states` (same as :class:`ShipKinematics`)."""

_SPEED_EPS_MPS = 1e-9
"""Below this speed the velocity direction is numerically meaningless; see ``state``."""


@dataclass(frozen=True)
class BezierPathConfig:
    """Configuration of the ship's Bezier trajectory.

    Attributes
    ----------
    control_points_m : tuple of (float, float)
        Control points ``(x_m, y_m)`` in {W}; ``n + 1`` points give a degree-``n`` curve. At
        least one; a single point means a stationary ship. The default is the cubic of
        DESIGN.md (0.4-0.65 m/s over 100 s).
    duration_s : float
        Time to traverse the curve from the first to the last control point, > 0 (s).
    heading_rad : float
        Heading of a stationary ship (one control point, or all points equal), rad.
    """

    control_points_m: tuple[tuple[float, float], ...] = (
        (0.0, 0.0),
        (10.0, 15.0),
        (25.0, -5.0),
        (40.0, 10.0),
    )
    duration_s: float = 100.0
    heading_rad: float = 0.0

    def __post_init__(self) -> None:
        pts = self.control_points_m
        require(len(pts) >= 1, "control_points_m", "needs at least one point")
        for i, pt in enumerate(pts):
            require(
                len(pt) == 2,
                f"control_points_m[{i}]",
                f"must be an (x_m, y_m) pair, got {pt!r}",
            )
            require(
                all(math.isfinite(c) for c in pt),
                f"control_points_m[{i}]",
                f"must be finite, got {pt!r}",
            )
        require(
            math.isfinite(self.duration_s) and self.duration_s > 0.0,
            "duration_s",
            f"must be finite and > 0, got {self.duration_s!r}",
        )
        require(
            math.isfinite(self.heading_rad),
            "heading_rad",
            f"must be finite, got {self.heading_rad!r}",
        )


@dataclass(frozen=True)
class ShipKinematics:
    """Ship state at one instant, all in the earth-fixed frame {W}.

    Attributes
    ----------
    x_m, y_m : float
        Position (m).
    heading_rad : float
        Tangent heading ``atan2(vy, vx)``, wrapped to (-pi, pi] (rad).
    vx_mps, vy_mps : float
        Velocity (m/s).
    speed_mps : float
        ``hypot(vx, vy)`` (m/s).
    yaw_rate_rps : float
        Rate of change of the heading (rad/s); 0 where the ship is stationary.
    """

    x_m: float
    y_m: float
    heading_rad: float
    vx_mps: float
    vy_mps: float
    speed_mps: float
    yaw_rate_rps: float

    def as_array(self) -> FloatArray:
        """Return the fields as a shape (7,) array in :data:`KINEMATICS_FIELDS` order."""
        return np.array([getattr(self, f) for f in KINEMATICS_FIELDS])


class BezierPath:
    """Time-parametrised Bezier trajectory of the ship (pure; holds no mutable state).

    Parameters
    ----------
    config : BezierPathConfig
    """

    def __init__(self, config: BezierPathConfig) -> None:
        self._config = config
        self._duration_s = float(config.duration_s)
        pts = np.array(config.control_points_m, dtype=np.float64).reshape(-1, 2)
        self._points = pts
        self._start = pts[0].copy()
        self._end = pts[-1].copy()
        self._degree = pts.shape[0] - 1
        # Bernstein coefficients on the single interval [0, T] of time: shape (n + 1, 1, 2).
        from scipy.interpolate import BPoly  # ~0.4 s of start-up: only when a path is made

        self._pos = BPoly(pts[:, np.newaxis, :], np.array([0.0, self._duration_s]))
        # Derivatives up to the degree, for the limit tangent where the velocity vanishes.
        self._derivs = [self._pos.derivative(k) for k in range(1, max(self._degree, 1) + 1)]
        self._start_heading = self._limit_heading(0.0, from_left=False)
        self._end_heading = self._limit_heading(self._duration_s, from_left=True)

    @property
    def config(self) -> BezierPathConfig:
        """The configuration this path was built from."""
        return self._config

    @property
    def degree(self) -> int:
        """Polynomial degree of the curve (number of control points - 1)."""
        return self._degree

    @property
    def duration_s(self) -> float:
        """Traversal time (s)."""
        return self._duration_s

    def _limit_heading(self, t_s: float, from_left: bool) -> float:
        """Tangent heading at ``t_s`` as the one-sided limit of the velocity direction.

        Where the first ``k - 1`` derivatives vanish and the ``k``-th does not, the velocity
        near ``t_s`` is ``B^(k)(t_s) (t - t_s)^(k - 1) / (k - 1)!``: its direction from the
        right is that of ``B^(k)``, and from the left that times ``(-1)^(k - 1)``. Taking the
        left limit inside the curve keeps "the last well-defined tangent" through a stop or
        a cusp. A curve with no non-zero derivative is a point: use the configured heading.
        """
        if self._degree >= 1:
            for k, deriv in enumerate(self._derivs, start=1):
                d = np.asarray(deriv(t_s), dtype=np.float64)
                # Scale the threshold so that it means the same as a speed of _SPEED_EPS_MPS.
                if float(np.hypot(d[0], d[1])) * self._duration_s ** (k - 1) > _SPEED_EPS_MPS:
                    sign = -1.0 if (from_left and k % 2 == 0) else 1.0
                    return float(wrap_angle(math.atan2(sign * d[1], sign * d[0])))
        return float(wrap_angle(self._config.heading_rad))

    def states(self, t_s: npt.ArrayLike) -> FloatArray:
        """Vectorised ship kinematics at many times.

        Parameters
        ----------
        t_s : array_like, shape (n,) or scalar
            Times in seconds (any order; values outside ``[0, duration_s]`` are allowed).
            Not modified.

        Returns
        -------
        numpy.ndarray, shape (n, 7)
            Columns in :data:`KINEMATICS_FIELDS` order: ``x_m, y_m, heading_rad, vx_mps,
            vy_mps, speed_mps, yaw_rate_rps``. Before 0 the ship is at the first control
            point, after ``duration_s`` at the last, both with zero velocity and the end
            tangent's heading.
        """
        t = np.atleast_1d(np.array(t_s, dtype=np.float64))
        if t.ndim != 1:
            raise ValueError(f"t_s: expected a scalar or shape (n,), got {t.shape}")
        if not np.all(np.isfinite(t)):
            raise ValueError("t_s: must be finite")
        n = t.shape[0]
        if n and self._degree > 0 and t.min() >= 0.0 and t.max() <= self._duration_s:
            return self._states_inside(t)
        out = np.zeros((n, len(KINEMATICS_FIELDS)))
        before = t < 0.0
        after = t > self._duration_s
        inside = ~(before | after)
        out[before, 0:2] = self._start
        out[before, 2] = self._start_heading
        out[after, 0:2] = self._end
        out[after, 2] = self._end_heading
        if self._degree == 0 or not np.any(inside):
            out[inside, 0:2] = self._start
            out[inside, 2] = self._start_heading
            return out

        ti = t[inside]
        pos = self._pos(ti)
        vel = self._derivs[0](ti)
        acc = self._derivs[1](ti) if self._degree >= 2 else np.zeros_like(vel)
        speed = np.hypot(vel[:, 0], vel[:, 1])
        heading = np.arctan2(vel[:, 1], vel[:, 0])
        # Heading rate of a planar curve: (v x a) / |v|^2.
        cross = vel[:, 0] * acc[:, 1] - vel[:, 1] * acc[:, 0]
        moving = speed > _SPEED_EPS_MPS
        yaw_rate = np.zeros_like(speed)
        yaw_rate[moving] = cross[moving] / speed[moving] ** 2
        for j in np.flatnonzero(~moving):
            # At t = 0 there is no earlier tangent: use the start tangent (right limit).
            left = bool(ti[j] > 0.0)
            heading[j] = self._limit_heading(float(ti[j]), from_left=left)
        out[inside, 0:2] = pos
        out[inside, 2] = wrap_angle(heading)
        out[inside, 3:5] = vel
        out[inside, 5] = speed
        out[inside, 6] = yaw_rate
        return out

    def _states_inside(self, t: FloatArray) -> FloatArray:
        """:meth:`states` when every time is in ``[0, duration_s]`` (the service's case, every
        period): the same operations on all rows, without the masked assignments that cost
        half of the general path."""
        pos = self._pos(t)
        vel = self._derivs[0](t)
        acc = self._derivs[1](t) if self._degree >= 2 else np.zeros_like(vel)
        speed = np.hypot(vel[:, 0], vel[:, 1])
        heading = np.arctan2(vel[:, 1], vel[:, 0])
        cross = vel[:, 0] * acc[:, 1] - vel[:, 1] * acc[:, 0]
        moving = speed > _SPEED_EPS_MPS
        if moving.all():
            yaw_rate = cross / speed**2
        else:
            yaw_rate = np.zeros_like(speed)
            yaw_rate[moving] = cross[moving] / speed[moving] ** 2
            for j in np.flatnonzero(~moving):
                heading[j] = self._limit_heading(float(t[j]), from_left=bool(t[j] > 0.0))
        out = np.empty((t.shape[0], len(KINEMATICS_FIELDS)))
        out[:, 0:2] = pos
        out[:, 2] = wrap_angle(heading)
        out[:, 3:5] = vel
        out[:, 5] = speed
        out[:, 6] = yaw_rate
        return out

    def state(self, t_s: float) -> ShipKinematics:
        """Ship kinematics at one time.

        Parameters
        ----------
        t_s : float
            Time in seconds.

        Returns
        -------
        ShipKinematics
            See :meth:`states` for the behaviour outside ``[0, duration_s]``.
        """
        row = self.states(np.array([t_s], dtype=np.float64))[0]
        return ShipKinematics(*(float(v) for v in row))


__all__ = [
    "KINEMATICS_FIELDS",
    "BezierPath",
    "BezierPathConfig",
    "ShipKinematics",
]
