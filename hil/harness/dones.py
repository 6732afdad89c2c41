"""The last ``Done`` of each service: where the lockstep clock, the supervisor and the end of
the run read how far each service has gone and how much it has put on the wire."""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

from hil.harness.roster import Roster
from services.registry import service_classes
from shared.protocol import TOPICS, Done
from shared.runtime import Service

SERVICE_CLASSES: dict[str, type[Service[Any]]] = service_classes()
"""Every service's class (topics, upstreams), in :data:`shared.names.SERVICES` order."""


class DoneBoard:
    """The last accepted done of every service; :attr:`lock` guards it and the clock's state
    (done callbacks come on Zenoh's thread)."""

    def __init__(
        self,
        observers: Mapping[str, tuple[str, ...]] | None = None,
        roster: Roster | None = None,
    ) -> None:
        self.lock = threading.Lock()
        # Lockstep participants beyond the services: observers that put nothing but whose
        # Done the clock waits for (the ROS 2 bridge's, services/ros2), name -> SAME_TICK.
        self.observers: dict[str, tuple[str, ...]] = dict(observers or {})
        # The run's members (hil/harness/roster.py): the seven services of one vehicle by
        # default, or a fleet's ship and every vehicle's six.
        self.roster = roster if roster is not None else Roster.single("auv1")
        self.participants: tuple[str, ...] = (*self.roster.names, *self.observers)
        self.dones: dict[str, Done | None] = {s: None for s in self.participants}

    def service_of(self, name: str) -> str:
        """The service behind participant ``name`` (an observer is its own)."""
        return name if name in self.observers else self.roster.member(name).service

    def tick_of(self, name: str) -> int:
        """The tick of ``name``'s last done (-1: none yet)."""
        d = self.dones[name]
        return -1 if d is None else d.tick

    def counts_of(self, name: str) -> Mapping[int, int]:
        """Per topic id, how many messages ``name`` had put by its last done (zeros before
        its first)."""
        d = self.dones[name]
        if d is not None:
            return d.counts()
        if name in self.observers:
            return {}
        return {TOPICS[t].id: 0 for t in SERVICE_CLASSES[self.service_of(name)].OUTPUTS}

    def same_tick(self, name: str) -> tuple[str, ...]:
        """Whose Done(k) ``name`` waits for before it steps tick k."""
        if name in self.observers:
            return self.observers[name]
        return self.roster.same_tick(name, tuple(SERVICE_CLASSES[self.service_of(name)].SAME_TICK))

    def pending(self, k: int) -> list[str]:
        """The participants without a done for tick ``k`` (caller holds :attr:`lock`)."""
        return [s for s in self.participants if self.tick_of(s) < k] if k >= 0 else []
