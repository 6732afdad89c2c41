"""Planar geometry helpers: angle wrapping and the yaw rotation of eq (13).

Conventions (Fossen, as in the paper): the earth-fixed frame {W} and the body frame {B} share
the vertical axis; yaw ``psi`` (the paper's varrho) rotates {B} into {W}, so a body-frame
vector ``v_b`` is ``R(psi) @ v_b`` in {W} and a world vector ``v_w`` is ``R(psi).T @ v_w`` in
{B}. All angles are in radians.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, overload

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

_TWO_PI = 2.0 * math.pi


@overload
def wrap_angle(a: float) -> float: ...


@overload
def wrap_angle(a: npt.NDArray[Any] | Sequence[float] | Sequence[Sequence[float]]) -> FloatArray: ...


def wrap_angle(a: npt.ArrayLike) -> FloatArray | float:
    """Wrap an angle (or an array of angles) into the half-open interval (-pi, pi].

    Parameters
    ----------
    a : float or array_like, any shape
        Angle(s) in radians. Not modified.

    Returns
    -------
    float or numpy.ndarray
        A Python ``float`` for a scalar input (Python or NumPy scalar), otherwise a new
        ``float64`` array of the input's shape (a 0-d array stays a 0-d array), each value
        in (-pi, pi]. ``pi`` maps to ``pi`` and ``-pi`` to ``pi``.
    """
    if type(a) is float:  # the common scalar case, in plain floats: the same operations
        if -math.pi < a <= math.pi:
            return a
        w0 = math.pi - (math.pi - a) % _TWO_PI  # Python's float % is numpy's floor mod
        return math.pi if w0 <= -math.pi else w0
    arr = np.asarray(a, dtype=np.float64)
    # pi - mod(pi - a, 2 pi) lands in (-pi, pi] because mod returns [0, 2 pi).
    w = math.pi - np.mod(math.pi - arr, _TWO_PI)
    # mod can round up to exactly 2 pi for tiny negative arguments, giving -pi: fold it back.
    w = np.where(w <= -math.pi, math.pi, w)
    # Values already in range are returned exactly (wrapping is then idempotent and lossless).
    w = np.where((arr > -math.pi) & (arr <= math.pi), arr, w)
    if w.ndim == 0 and not isinstance(a, np.ndarray):
        return float(w)
    return w


def rotation_matrix(psi_rad: float) -> FloatArray:
    """Rotation from body to earth-fixed frame about the vertical axis, eq (13).

    Parameters
    ----------
    psi_rad : float
        Yaw angle in radians (need not be wrapped).

    Returns
    -------
    numpy.ndarray, shape (3, 3)
        ``R(psi)`` acting on ``[x, y, psi]``-ordered vectors, so that ``eta_dot = R(psi) nu``
        (eq 12). Orthogonal: ``R.T`` is its inverse.
    """
    c = math.cos(psi_rad)
    s = math.sin(psi_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_2d(psi_rad: float) -> FloatArray:
    """Planar rotation by ``psi_rad``: the upper-left 2x2 block of eq (13).

    Parameters
    ----------
    psi_rad : float
        Yaw angle in radians.

    Returns
    -------
    numpy.ndarray, shape (2, 2)
        ``[[cos, -sin], [sin, cos]]``; maps body-frame horizontal vectors to the earth frame.
    """
    c = math.cos(psi_rad)
    s = math.sin(psi_rad)
    return np.array([[c, -s], [s, c]])


__all__ = ["FloatArray", "rotation_2d", "rotation_matrix", "wrap_angle"]
