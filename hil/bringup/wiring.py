"""How a device's four channels are wired to the hydrophones of the contract, and what a wrong
wiring does to every fix (the acquisition check's search, :mod:`hil.bringup.acq_meaning`).

A swap of the two channels of a pair reverses the sign of that pair's phase difference, the
same as the device's axis reversed (its hydrophone positions or its body frame mirrored); a
channel whose polarity is reversed adds half a period to its phase (the path difference is then
off by half a wavelength, 7.5 m, more than the 2 m baseline: such fixes are mostly invalid).

Pure.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Wiring:
    """How a device's channels map to the hydrophones of the contract.

    ``perm[j]`` is the hydrophone (0-based) whose signal the device puts in channel ``j + 1``;
    channels in ``inverted`` (0-based) carry it with the opposite polarity.
    """

    perm: tuple[int, ...] = (0, 1, 2, 3)
    inverted: frozenset[int] = frozenset()

    @property
    def identity(self) -> bool:
        return self.perm == tuple(range(len(self.perm))) and not self.inverted

    @property
    def complexity(self) -> int:
        """Swaps (transpositions) needed for ``perm``, plus one per inverted channel."""
        seen, cycles = set(), 0
        for i in range(len(self.perm)):
            if i not in seen:
                cycles += 1
                j = i
                while j not in seen:
                    seen.add(j)
                    j = self.perm[j]
        return len(self.perm) - cycles + len(self.inverted)

    def correct(self, x: NDArray[Any]) -> NDArray[Any]:
        """The channels in contract order (undo this wiring), a new array; rows of ``x``."""
        out = np.empty_like(x)
        for j, h in enumerate(self.perm):
            out[h] = -x[j] if j in self.inverted else x[j]
        return out

    def describe(self, hydrophones_xy: NDArray[np.float64]) -> str:
        """E.g. ``channels 1 and 2 swapped: bearings mirrored in x (fore/aft)``."""
        parts = []
        seen: set[int] = set()
        for i in range(len(self.perm)):
            if i in seen or self.perm[i] == i:
                continue
            cyc, j = [], i
            while j not in seen:
                seen.add(j)
                cyc.append(j)
                j = self.perm[j]
            if len(cyc) == 2:
                parts.append(f"channels {cyc[0] + 1} and {cyc[1] + 1} swapped")
            else:
                carry = ", ".join(f"{c + 1} has hydrophone {self.perm[c] + 1}" for c in cyc)
                parts.append(f"channels rotated ({carry})")
        perm_text = " and ".join(parts)
        effect = permutation_effect(self.perm, hydrophones_xy)
        if perm_text and effect:
            perm_text += f": {effect}"
        inv = [f"channel {j + 1} inverted (polarity)" for j in sorted(self.inverted)]
        return "; ".join([p for p in [perm_text, *inv] if p]) or "as the contract"


def permutation_matrix(
    perm: Sequence[int], hydrophones_xy: NDArray[np.float64]
) -> NDArray[np.float64] | None:
    """The 2 x 2 map M with ``e_measured = M e_true`` of a channel permutation, or None.

    If channel j carries hydrophone ``perm[j]`` and ``p[perm[j]] = G p[j]`` for an orthogonal G
    (a symmetry of the array, positions ``p`` (4, 2) in the body frame), a source in direction
    ``s`` shows in direction ``G^T s``: M = G^T. Otherwise None (no rigid map of the fixes).
    """
    p = np.asarray(hydrophones_xy, dtype=np.float64)
    gt, *_ = np.linalg.lstsq(p, p[list(perm)], rcond=None)  # p @ X = p[perm] gives X = G^T
    if not np.allclose(p @ gt, p[list(perm)], atol=1e-6) or not np.allclose(
        gt.T @ gt, np.eye(2), atol=1e-6
    ):
        return None
    return np.asarray(gt, dtype=np.float64)


def permutation_effect(perm: Sequence[int], hydrophones_xy: NDArray[np.float64]) -> str:
    """What a channel permutation does to every fix, in words ("" when not rigid or none)."""
    m = permutation_matrix(perm, hydrophones_xy)
    if m is None:
        return ""
    if np.linalg.det(m) > 0:
        ang = round(math.degrees(math.atan2(m[1, 0], m[0, 0])))
        if ang == 0:
            return ""
        if abs(ang) == 180:
            return "bearings turned by 180 degrees (half turn)"
        return f"bearings turned by {ang:+d} degrees (quarter turn)"
    axis = round(math.degrees(math.atan2(m[1, 0], m[0, 0])) / 2.0) % 180
    return {
        0: "bearings mirrored in y (port/starboard)",
        90: "bearings mirrored in x (fore/aft)",
        45: "x and y exchanged (bearings mirrored about the +45 degree line)",
        135: "x and y exchanged with signs flipped (mirrored about the -45 degree line)",
    }.get(axis, f"bearings mirrored about the {axis} degree line")


def candidate_wirings(n: int = 4) -> list[Wiring]:
    """Every channel order, each with no inverted channel or one per pair (1/2, 3/4).

    Inverting both channels of a pair changes no phase difference, so those are left out.
    """
    pair_flips = [(), (0,), (1,)]
    out = []
    for perm in itertools.permutations(range(n)):
        for a, b in itertools.product(pair_flips, pair_flips):
            inv = frozenset([*a, *(2 + i for i in b)])
            out.append(Wiring(tuple(perm), inv))
    return out


HALF_TURN = Wiring((1, 0, 3, 2))
"""Channels 1/2 and 3/4 both swapped: every path difference negated, every bearing turned by
180 degrees; what a time-reversed delay (``t + d / c``) does to the phase differences too."""
