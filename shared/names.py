"""Names that every layer needs without importing numpy: the services of one vehicle.

Kept apart from :mod:`shared.protocol` so that the command line can offer them as choices (and
answer ``--help``) without loading the wire codec.
"""

from __future__ import annotations

SERVICES: tuple[str, ...] = (
    "ship",
    "plant",
    "acquisition",
    "localizer",
    "controller",
    "modem",
    "ship_modem",
)
"""``modem`` is the AUV's optical modem (link budget, ARQ sender); ``ship_modem`` the ship's
(ARQ receiver, acknowledgements on the return channel)."""


SHARED_TOPICS: frozenset[str] = frozenset({"tick", "ship_truth", "beacon", "telemetry"})
"""Topics a fleet shares (docs/fleet.md): the lockstep tick and what the one ship puts. Every
vehicle's services read them under the fleet's shared id (``PREFIX/FLEET/ship/truth``); with
one vehicle the shared id is the vehicle's own, so nothing changes."""

SHARED_SERVICES: tuple[str, ...] = ("ship",)
"""Services a fleet runs once, under its shared id, for every vehicle."""


def member_id(service: str, vehicle: str, fleet: str) -> str:
    """The name of one service of one vehicle in a run: the bare service name under the shared
    id (every service of a one-vehicle run, the ship of a fleet), else ``service@vehicle``
    (``plant@auv2``); file names, logs and progress lines use it."""
    return service if vehicle == fleet else f"{service}@{vehicle}"


def split_member(member: str, fleet: str) -> tuple[str, str]:
    """``(service, vehicle)`` of a :func:`member_id`."""
    service, sep, vehicle = member.partition("@")
    return (service, vehicle) if sep else (service, fleet)
