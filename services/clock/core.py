"""The realtime clock master's rules, without I/O (docs/protocol.md, "The run's epoch").

* t = 0 (the epoch) is chosen once: by the first master to start when no service holds an
  epoch yet, at the moment every expected service has announced itself (so a run's services
  all start at t = 0, whatever order they came up in).
* A master that (re)starts while services hold an epoch continues it: it asks them for their
  time and takes the median of ``t_recv - t_now_s`` over their answers. Each answer left its
  service before it arrived here, so each estimate is late by that answer's delay, never
  early: its beacons then say a time a little behind the services' own, which the services'
  minimum-delay filter ignores. A restart does not move the epoch.
* Beacons say "the run's time is t_s now" every ``beacon_period_s``; ``tick`` counts periods.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass

from shared.config import require
from shared.names import SERVICES
from shared.protocol import ClockTick


@dataclass(frozen=True)
class ClockConfig:
    """The clock master's settings.

    ``wait_for``: the services (liveliness names) that must be alive before a fresh epoch is
    chosen; empty chooses it at once. ``recover_s``: how long a starting master asks the
    network for an epoch that services already hold. ``beacon_period_s``: time between
    beacons; ``dt_s``: the control period carried in each beacon.
    """

    wait_for: tuple[str, ...] = SERVICES
    recover_s: float = 1.5
    beacon_period_s: float = 1.0
    dt_s: float = 0.05

    def __post_init__(self) -> None:
        require(0.0 <= self.recover_s <= 60.0, "recover_s", "must be in [0, 60] s")
        require(0.05 <= self.beacon_period_s <= 10.0, "beacon_period_s", "must be in [0.05, 10] s")
        require(0 < self.dt_s <= 1.0, "dt_s", "must be in (0, 1] s")
        for name in self.wait_for:
            require(bool(name) and "/" not in name, "wait_for", f"{name!r} is not a service name")


def epoch_from_answers(answers: Sequence[tuple[float, float]]) -> tuple[float, float] | None:
    """The epoch services already hold, from their status answers.

    Parameters
    ----------
    answers : sequence of (t_recv, t_now_s)
        ``t_recv``: this process's ``time.monotonic()`` when an answer arrived (s);
        ``t_now_s``: the run's time that service reported in it (s).

    Returns
    -------
    (epoch, spread_s) or None
        The median of ``t_recv - t_now_s`` (this process's monotonic time of t = 0) and the
        spread (max - min) of the estimates; None when nobody holds an epoch.
    """
    est = [t_recv - t_now for t_recv, t_now in answers]
    if not est:
        return None
    return float(statistics.median(est)), float(max(est) - min(est))


class BeaconClock:
    """When the next beacon is due, and what it says (``hil run`` embeds this too)."""

    def __init__(self, epoch: float, cfg: ClockConfig) -> None:
        self.epoch = epoch
        self.cfg = cfg
        self._next = epoch  # a restarted master beacons at once, then on the period grid

    def due_in(self, now: float) -> float:
        """Seconds until the next beacon (0 when it is due)."""
        return max(self._next - now, 0.0)

    def beacon(self, now: float) -> ClockTick:
        """The beacon for ``now`` (monotonic s); moves the schedule to the next period."""
        t_s = now - self.epoch
        k = max(int(t_s // self.cfg.beacon_period_s), 0)
        period = self.cfg.beacon_period_s
        self._next = self.epoch + (k + 1) * period
        return ClockTick(seq=0, t_s=t_s, tick=k, dt_s=self.cfg.dt_s)
