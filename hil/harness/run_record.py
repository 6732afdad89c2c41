"""What one run leaves to its results: the recorded messages, the services' last status and the
service events (:class:`RunRecord`).

``hil run`` fills it from what its launcher collected (:mod:`hil.harness.launcher`),
``hil report`` from a recording (:mod:`hil.results.report`); the results room turns either into
metrics.json, series.csv and figure.png by the same functions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

PARTIAL_ATTR = "hil_partial_record"
"""The attribute of an exception that cut a run short holding what the run had counted."""

RECORDED = ("ship_truth", "auv_truth", "nav", "fix", "thrust", "link", "telemetry")
"""Topics the harness records for the metrics (truth, navigation, fixes, commands, link)."""


@dataclass
class RunRecord:
    """What the harness collected: decoded messages per recorded topic, and service status."""

    messages: dict[str, list[Any]]
    statuses: dict[str, dict[str, Any]]
    pids: dict[str, int]
    wall_s: float
    sim_s: float
    ticks: int
    router_locator: str
    rejected_by_harness: int = 0
    # Implausible messages the harness refused (recorded topics, dones), per topic.
    untrusted_by_harness: dict[str, int] = field(default_factory=dict)
    # Messages the harness accepted without a MAC from an external device without a key.
    unauthenticated_by_harness: dict[str, int] = field(default_factory=dict)
    # Service faults (docs/faults.md): restarts per service, kill/death/restart events, and
    # the last status of each incarnation that was killed (its counters are not lost).
    restarts: dict[str, int] = field(default_factory=dict)
    service_events: list[dict[str, Any]] = field(default_factory=list)
    retired_statuses: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    # What the launcher's own session took in and sent: recorded messages, dones, ticks.
    harness_messages: dict[str, int] = field(default_factory=dict)
    # A fleet (docs/fleet.md): each vehicle's recorded messages (its own topics and the
    # shared ship's), in place of ``messages``; statuses are then keyed by member name
    # (``plant@auv2``, hil/harness/roster.py). Empty for a one-vehicle run.
    vehicle_messages: dict[str, dict[str, list[Any]]] = field(default_factory=dict)


def attach_partial(exc: BaseException, rec: RunRecord) -> None:
    """Keep ``rec``, what a run cut short by ``exc`` had counted, on the exception: the
    caller that writes metrics.json reads it back with :func:`partial_of`."""
    setattr(exc, PARTIAL_ATTR, rec)


def partial_of(exc: BaseException) -> RunRecord | None:
    """The :class:`RunRecord` :func:`attach_partial` kept on ``exc``, if any."""
    rec = getattr(exc, PARTIAL_ATTR, None)
    return rec if isinstance(rec, RunRecord) else None
