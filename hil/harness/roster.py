"""Who takes part in a run: one member per service of each vehicle, and the shared ship.

A one-vehicle run's members are the seven services under their bare names, all under the
vehicle's id (``hil/auv1/...``). A fleet's (docs/fleet.md) are the ship, once, under the
fleet's shared id (``hil/fleet/ship/truth``, and the tick ``hil/fleet/clock/tick``), and the
other six services of every vehicle under the vehicle's id, named ``service@vehicle``
(``plant@auv2``: its config file, its log, its progress lines). The harness keys its
bookkeeping (dones, liveliness, statuses, processes) by member name; :class:`Roster` turns a
name into the key chunk and the service behind it.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.names import SERVICES, SHARED_SERVICES, member_id, split_member


@dataclass(frozen=True)
class Member:
    """One service of one vehicle: its run-wide ``name``, its ``service`` and the key chunk
    ``vehicle`` it lives under (the fleet's shared id for the ship)."""

    name: str
    service: str
    vehicle: str


@dataclass(frozen=True)
class Roster:
    """The members of a run, in start order (the ship first, then vehicle by vehicle).

    Parameters
    ----------
    shared_id : str
        The key chunk of the shared ship and tick: the vehicle's id in a one-vehicle run.
    vehicles : tuple of str
        The vehicles' ids, in the scenario's order (one for a one-vehicle run).
    """

    shared_id: str
    vehicles: tuple[str, ...]

    @classmethod
    def single(cls, vehicle: str) -> Roster:
        return cls(shared_id=vehicle, vehicles=(vehicle,))

    @property
    def is_fleet(self) -> bool:
        return self.vehicles != (self.shared_id,)

    @property
    def members(self) -> tuple[Member, ...]:
        out = [Member(s, s, self.shared_id) for s in SERVICES if s in SHARED_SERVICES]
        for v in self.vehicles:
            for s in SERVICES:
                if s not in SHARED_SERVICES:
                    out.append(Member(member_id(s, v, self.shared_id), s, v))
        return tuple(out)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.members)

    def member(self, name: str) -> Member:
        """The member called ``name`` (KeyError naming it if there is none)."""
        service, vehicle = split_member(name, self.shared_id)
        if service not in SERVICES or (vehicle not in self.vehicles and vehicle != self.shared_id):
            raise KeyError(f"no member {name!r} in this run")
        return Member(name, service, vehicle)

    def name_of(self, vehicle: str, service: str) -> str:
        """The member name of ``service`` under key chunk ``vehicle``."""
        return member_id(service, vehicle, self.shared_id)

    def of_vehicle(self, vehicle: str) -> tuple[Member, ...]:
        """The members whose messages make up ``vehicle``'s record: its own and the ship."""
        return tuple(
            m for m in self.members if m.vehicle == vehicle or m.service in SHARED_SERVICES
        )

    def same_tick(self, name: str, upstreams: tuple[str, ...]) -> tuple[str, ...]:
        """The member names of ``name``'s upstream services (as the runtime keys them)."""
        m = self.member(name)
        return tuple(
            self.name_of(self.shared_id if s in SHARED_SERVICES else m.vehicle, s)
            for s in upstreams
        )

    def expand(self, refs: tuple[str, ...]) -> tuple[str, ...]:
        """Member names of ``refs`` (``--external``): a member name, a vehicle id (all its
        services) or, in a one-vehicle run, a service. Raises ValueError naming a reference
        that is none of these (a bare service name in a fleet: which vehicle's?)."""
        out: list[str] = []
        for ref in refs:
            if ref in self.vehicles and self.is_fleet:
                out += [m.name for m in self.members if m.vehicle == ref]
            elif ref in self.names:
                out.append(ref)
            else:
                hint = (
                    f"; name the vehicle: {ref}@{self.vehicles[0]}, ..."
                    if self.is_fleet and ref in SERVICES
                    else ""
                )
                raise ValueError(f"{ref!r} is not a service of this run{hint}")
        return tuple(dict.fromkeys(out))

