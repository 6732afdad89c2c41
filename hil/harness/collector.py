"""What the harness takes in for the metrics: the recorded topics (:data:`RECORDED`).

Each message is taken in on Zenoh's receive thread (no thread to wake per message) and kept
as it came, unless it is implausible (``shared/plausibility.py``, :class:`HarnessGuard`): a
flood or a forgery can then neither grow the launcher's memory without bound nor enter the
metrics unnoticed. The payloads are decoded once, when the run is over (:meth:`messages`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

from hil.harness.roster import Roster
from hil.harness.run_record import RECORDED
from hil.trust.guard import HarnessGuard
from shared.bus import Bus
from shared.names import SHARED_TOPICS
from shared.protocol import TOPICS, TOPICS_BY_ID, AuvState, DecodeError, Done, decode


class Collector:
    """The recorded payloads of one run, per topic name.

    Parameters
    ----------
    guard : HarnessGuard
        The launcher's plausibility checks and refusal counts.
    present_s : callable
        The run's present, s (None before realtime's epoch), to judge message times by.
    """

    def __init__(self, guard: HarnessGuard, present_s: Callable[[], float | None]) -> None:
        self.guard = guard
        self.present_s = present_s
        self.recorded: dict[str, list[bytes]] = {t: [] for t in RECORDED}
        self.taken = 0
        """Messages taken in, refused ones included (hil bench: messages per tick)."""

    def subscribe(self, bus: Bus, prefix: str, vehicle: str, shared_id: str = "") -> None:
        """Take in every recorded topic of ``vehicle`` on ``bus`` (the router's session): in a
        fleet the ship's topics under the fleet's ``shared_id`` (docs/fleet.md)."""
        for name in RECORDED:
            where = shared_id if shared_id and name in SHARED_TOPICS else vehicle
            bus.subscribe_direct(TOPICS[name].key(prefix, where), name, self._on_recorded)

    def _on_recorded(self, topic: str, payload: bytes) -> None:
        self.taken += 1
        code = self.guard.recorded(topic, payload, self.present_s())
        if code:
            self.guard.refuse(topic, code)
            return
        self.recorded[topic].append(payload)

    def complete(self, dones: Iterable[Done | None]) -> bool:
        """True when every recorded message the services say they put (their last
        ``dones``) has arrived."""
        for d in dones:
            if d is None:
                continue
            for tid, count in d.counts().items():
                name = TOPICS_BY_ID[tid].name
                if name in self.recorded and len(self.recorded[name]) < count:
                    return False
        return True

    def last_auv_state(self) -> AuvState | None:
        """The last plausible AUV state recorded (a restarted plant resumes from it)."""
        for payload in reversed(self.recorded["auv_truth"]):
            try:
                msg = decode(payload, AuvState)
            except DecodeError:
                continue
            if self.guard.decoded(msg) is None:
                return msg
        return None

    def messages(self) -> tuple[dict[str, list[Any]], int]:
        """Every recorded payload decoded, per topic, and how many did not decode. A decoded
        message that cannot be genuine (:meth:`HarnessGuard.decoded`) is left out and
        counted as untrusted, as if refused on arrival."""
        messages: dict[str, list[Any]] = {}
        bad = 0
        for name, payloads in self.recorded.items():
            out = []
            for p in payloads:
                try:
                    msg = decode(p, TOPICS[name].message)
                except DecodeError:
                    bad += 1
                    continue
                code = self.guard.decoded(msg)
                if code:
                    self.guard.refuse(name, code)
                    continue
                out.append(msg)
            messages[name] = out
        return messages, bad


class Collectors:
    """One :class:`Collector` per vehicle of the run (hil/harness/roster.py): each takes in
    its vehicle's recorded topics and, in a fleet, the shared ship's under the shared id."""

    def __init__(
        self, roster: Roster, guard: HarnessGuard, present_s: Callable[[], float | None]
    ) -> None:
        self.roster = roster
        self.by_vehicle = {v: Collector(guard, present_s) for v in roster.vehicles}
        self.first = self.by_vehicle[roster.vehicles[0]]

    def subscribe(self, bus: Bus, prefix: str) -> None:
        shared = self.roster.shared_id if self.roster.is_fleet else ""
        for v, collector in self.by_vehicle.items():
            collector.subscribe(bus, prefix, v, shared)

    @property
    def taken(self) -> int:
        return sum(c.taken for c in self.by_vehicle.values())

    def arrived(self) -> dict[str, int]:
        """Per topic name, the messages taken in over every vehicle."""
        out: dict[str, int] = {}
        for c in self.by_vehicle.values():
            for t, p in c.recorded.items():
                out[t] = out.get(t, 0) + len(p)
        return out

    def complete(self, dones: Mapping[str, Done | None], observers: Iterable[str]) -> bool:
        """Every recorded message the last ``dones`` (by participant) count has arrived, for
        every vehicle (its own members', the ship's and the observers' dones)."""
        extra = list(observers)
        for v, collector in self.by_vehicle.items():
            names = [m.name for m in self.roster.of_vehicle(v)] + extra
            if not collector.complete(dones[n] for n in names):
                return False
        return True

    def messages(self) -> tuple[dict[str, list[Any]], dict[str, dict[str, list[Any]]], int]:
        """The decoded records: one vehicle's (``messages``), or each fleet vehicle's, and
        how many did not decode."""
        if not self.roster.is_fleet:
            messages, bad = self.first.messages()
            return messages, {}, bad
        per: dict[str, dict[str, list[Any]]] = {}
        bad = 0
        for v, collector in self.by_vehicle.items():
            per[v], n_bad = collector.messages()
            bad += n_bad
        return {}, per, bad
