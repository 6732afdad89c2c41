"""The project's frames and ROS's, converted once (REP-103, REP-105).

The project follows the paper and Fossen: the world frame is NED-like (x north, y east, z down,
heading ``psi`` from north, positive turning to starboard) and the body frame is FRD (x forward,
y starboard, z down). ROS uses ENU for the world (x east, y north, z up, yaw from east,
positive counter-clockwise seen from above; REP-103) and FLU for the body (x forward, y left,
z up). Each conversion below is its own inverse, so the same function goes both ways; the
tests check that a round trip is the identity and that a point keeps its meaning.

Pure numpy and math: no ROS import, so the bridge, the rosbag2 export and their tests share
these without rclpy.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from shared.geometry import wrap_angle

FloatArray = npt.NDArray[np.float64]

_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_FRD_FLU = np.diag([1.0, -1.0, -1.0])


def ned_enu(v: npt.ArrayLike) -> FloatArray:
    """A world vector NED -> ENU, or ENU -> NED (the same permutation and sign).

    Parameters
    ----------
    v : array_like, shape (3,) or (n, 3)
        Positions or velocities in one world frame (m, m/s). Not modified.

    Returns
    -------
    ndarray, same shape
        ``[y, x, -z]``: north/east swapped, down <-> up.
    """
    return np.asarray(v, dtype=float) @ _NED_ENU.T


def frd_flu(v: npt.ArrayLike) -> FloatArray:
    """A body vector FRD -> FLU, or FLU -> FRD: ``[x, -y, -z]``.

    Parameters
    ----------
    v : array_like, shape (3,) or (n, 3)
        Positions, velocities, forces or angular rates/moments in the body frame. For an axial
        vector (an angular rate, a moment) the same map holds: a reflection of two axes is a
        rotation by pi about x, which keeps handedness.

    Returns
    -------
    ndarray, same shape
    """
    return np.asarray(v, dtype=float) @ _FRD_FLU.T


def heading_yaw(angle_rad: float) -> float:
    """NED heading ``psi`` -> ENU yaw, or ENU yaw -> NED heading: ``pi/2 - angle``, wrapped
    into (-pi, pi].

    Heading 0 (north) is ENU yaw pi/2; heading pi/2 (east) is yaw 0.
    """
    return float(wrap_angle(math.pi / 2.0 - angle_rad))


def yaw_quaternion(yaw_rad: float) -> tuple[float, float, float, float]:
    """The quaternion ``(x, y, z, w)`` of a rotation by ``yaw_rad`` about z (ENU, roll and
    pitch zero: the paper's planar vehicle)."""
    half = 0.5 * yaw_rad
    return (0.0, 0.0, math.sin(half), math.cos(half))


def quaternion_yaw(x: float, y: float, z: float, w: float) -> float:
    """The yaw (rad, about z) of a quaternion ``(x, y, z, w)``, in (-pi, pi] (ZYX Euler)."""
    return float(wrap_angle(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))))


def cov2_reflect(cxx: float, cxy: float, cyy: float) -> tuple[float, float, float]:
    """A horizontal covariance FRD <-> FLU (y changes sign): ``(cxx, -cxy, cyy)`` (m^2)."""
    return (cxx, -cxy, cyy)


__all__ = [
    "cov2_reflect",
    "frd_flu",
    "heading_yaw",
    "ned_enu",
    "quaternion_yaw",
    "yaw_quaternion",
]
