"""The media a fleet of AUVs shares around one ship: a fixed, deterministic slot schedule.

Several vehicles (``auv1`` .. ``auvN``) offload to one ship. Each runs its own ``modem`` and
its own ``ship_modem`` instance; the schedule here, a pure function of time and the vehicle's
slot index, is the only coupling between them (``../shared/DESIGN.md``, "Third wave: a
fleet"):

* **Optical TDMA at the ship's single receiver.** The ship has one downward-looking
  photodetector, which sees every transmitter in its field of view at once, so it cannot
  separate two vehicles that send together; the vehicles take turns in round-robin slots of
  ``optical_slot_s``. Vehicle ``index`` of ``count`` owns the optical medium at ``t`` iff
  ``floor(t / optical_slot_s) % count == index``.
* **The acoustic return channel takes turns.** The ship's one acoustic transmitter sends one
  ack packet per ``ack_interval_s`` slot, round-robin: vehicle ``index`` gets the acoustic
  slots ``j`` with ``j % count == index``, i.e. an ack every ``count * ack_interval_s`` at
  phase ``index * ack_interval_s``; the acoustic delay is unchanged.

With ``count == 1`` the media are the vehicle's alone and the services take exactly their
one-vehicle code path (the behaviour digests of ``tests/test_behaviour_digests.py`` hold).

Lockstep periods are ticks of ``dt_s`` (0.05 s); a slot boundary that falls on the grid
(0.5 s, 1 s) is computed in float (``30 * 0.05 = 1.5000000000000002``), so times within
:data:`GRID_TOL` slot lengths of a boundary are snapped onto it: a period never owns a
sliver of the next slot by rounding error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from shared.config import require

#: Relative tolerance, in slot lengths, within which a time is snapped onto a slot boundary.
GRID_TOL = 1e-9


@dataclass(frozen=True)
class MediumSlots:
    """This vehicle's place in the fleet's slot schedule.

    Attributes
    ----------
    count : int
        Vehicles sharing the media; 1 (the default): the media are this vehicle's alone and
        nothing is gated.
    index : int
        This vehicle's slot, ``0 <= index < count`` (``auv1`` is 0, by the harness's
        convention).
    optical_slot_s : float
        Length of one optical TDMA slot at the ship's receiver, s.
    """

    count: int = 1
    index: int = 0
    optical_slot_s: float = 0.5

    def __post_init__(self) -> None:
        require(self.count >= 1, "count", "must be >= 1")
        require(0 <= self.index < self.count, "index", f"must be in [0, count) = [0, {self.count})")
        require(
            math.isfinite(self.optical_slot_s) and self.optical_slot_s > 0,
            "optical_slot_s",
            "must be > 0 s",
        )


def _slot_units(t_s: float, slot_s: float) -> float:
    """``t_s / slot_s``, snapped onto the nearest integer when within :data:`GRID_TOL`."""
    x = t_s / slot_s
    r = round(x)
    return float(r) if abs(x - r) <= GRID_TOL * max(1.0, abs(x)) else x


def _slot_index(t_s: float, slot_s: float) -> int:
    """The slot ``t_s`` falls in (slot ``j`` is ``[j, j + 1) * slot_s``, boundaries snapped)."""
    return math.floor(_slot_units(t_s, slot_s))


def owns_optical(t_s: float, slots: MediumSlots) -> bool:
    """Whether this vehicle owns the ship's optical receiver at the instant ``t_s``.

    Parameters
    ----------
    t_s : float
        Time, s (any sign).
    slots : MediumSlots
        The schedule and this vehicle's index.

    Returns
    -------
    bool
        ``floor(t_s / optical_slot_s) % count == index``; at every instant exactly one of the
        ``count`` vehicles owns the receiver. Always True when ``count == 1``.
    """
    return _slot_index(t_s, slots.optical_slot_s) % slots.count == slots.index


def _owned_upto(x: float, slots: MediumSlots) -> float:
    """Measure, in slot lengths, of this vehicle's slots in ``[0, x)`` (negative for x < 0)."""
    full = math.floor(x)
    cycles, rem = divmod(full, slots.count)
    partial = x - full if rem == slots.index else 0.0
    return cycles + (1.0 if rem > slots.index else 0.0) + partial


def owned_fraction(t0_s: float, t1_s: float, slots: MediumSlots) -> float:
    """Fraction of the period ``(t0_s, t1_s]`` in which this vehicle owns the optical medium.

    Parameters
    ----------
    t0_s, t1_s : float
        Start and end of the period, s.
    slots : MediumSlots
        The schedule and this vehicle's index.

    Returns
    -------
    float
        In [0, 1]; 1.0 when ``count == 1``; 0.0 for an empty period (``t1_s <= t0_s``).
        Boundaries within :data:`GRID_TOL` slot lengths of the ``dt_s`` grid are snapped, so a
        0.05 s period of a 0.5 s schedule gives exactly 0 or 1. Over whole cycles of
        ``count`` slots it is ``1 / count``.
    """
    if slots.count == 1:
        return 1.0
    a = _slot_units(t0_s, slots.optical_slot_s)
    b = _slot_units(t1_s, slots.optical_slot_s)
    if b <= a:
        return 0.0
    frac = (_owned_upto(b, slots) - _owned_upto(a, slots)) / (b - a)
    return min(max(frac, 0.0), 1.0)


def acoustic_ack_period_s(ack_interval_s: float, slots: MediumSlots) -> float:
    """Time between two acks of this vehicle on the shared acoustic return, s.

    Parameters
    ----------
    ack_interval_s : float
        The ship's acoustic slot: one ack packet per slot, s (``OffloadConfig.ack_interval_s``).
    slots : MediumSlots
        The schedule and this vehicle's index.

    Returns
    -------
    float
        ``count * ack_interval_s``.
    """
    return slots.count * ack_interval_s


def acoustic_ack_slot(t_s: float, ack_interval_s: float, slots: MediumSlots) -> int | None:
    """The acoustic slot ``j`` at ``t_s`` when it carries this vehicle's ack, else None.

    Parameters
    ----------
    t_s : float
        Time, s.
    ack_interval_s : float
        Length of one acoustic slot, s.
    slots : MediumSlots
        The schedule and this vehicle's index.

    Returns
    -------
    int or None
        ``j = floor(t_s / ack_interval_s)`` if ``j % count == index`` (slot ``j`` starts at
        ``j * ack_interval_s``: phase ``index * ack_interval_s``, period
        ``count * ack_interval_s``), None in the other vehicles' slots.
    """
    j = _slot_index(t_s, ack_interval_s)
    return j if j % slots.count == slots.index else None
