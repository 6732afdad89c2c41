"""How a run is launched (:class:`RunOptions`), and the error a run stops with (:class:`RunError`).

What to simulate is the :class:`~hil.harness.scenario.Scenario`; these options say where the
run's folder is, which services are outside devices, how the processes are laid out and how
the tools around the run (recorder, live view, shadow twins) hook into it.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from services.ros2.config import OBSERVER_NAME
from shared.names import SERVICES


class RunError(RuntimeError):
    """The run could not complete; the message says which service and why."""


@dataclass(frozen=True)
class RunOptions:
    """How to launch (not what to simulate: that is the :class:`Scenario`)."""

    out_dir: Path
    external: tuple[str, ...] = ()
    wait_external_s: float | None = None
    progress: bool = True
    startup_timeout_s: float = 30.0
    prefix: str = "hil"
    vehicle: str = "auv1"
    python: str = sys.executable
    service_env: dict[str, str] = field(default_factory=dict)
    on_ready: Callable[[str], None] | None = None
    # Where the embedded router listens (a lab network adds the host's own lab address).
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    # Called after the services' status is collected, before anything is stopped.
    before_stop: Callable[[], None] | None = None
    # --secure (docs/security.md): mutual TLS and access control on every link; keys_dir is
    # an enrolled key folder (None: an ephemeral set in out_dir/keys).
    secure: bool = False
    keys_dir: Path | None = None
    # Process groups (`hil run --group`): None takes the scenario's `processes.groups`.
    groups: tuple[tuple[str, ...], ...] | None = None
    # The ROS 2 bridge (`hil run --ros2`, docs/ros2.md): the observer publishes every stream
    # to ROS 2; each service in ros2_front is the bridge in front of a ROS 2 node instead of
    # the project's own (only "controller").
    ros2: bool = False
    ros2_front: tuple[str, ...] = ()
    # A fleet run (docs/fleet.md): its vehicles' ids; ``vehicle`` is then the fleet's shared
    # id (the ship's and the tick's key chunk). Empty: one vehicle.
    fleet: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        bad = [n for n in self.ros2_front if n not in ROS2_FRONTS]
        if bad:
            raise ValueError(
                f"the ROS 2 bridge can stand in front of {', '.join(ROS2_FRONTS)}, "
                f"not {', '.join(bad)}"
            )

    @property
    def ros2_observer(self) -> bool:
        """The observer bridge runs (``--ros2`` without a ROS node in front of a service)."""
        return self.ros2 and not self.ros2_front


ROS2_FRONTS = ("controller",)
"""The services a ROS 2 node may replace through the bridge (``--external NAME --ros2``)."""

ROS2_OBSERVER = OBSERVER_NAME
"""The observer bridge's service name (its liveliness token, status, Done and log)."""


def parse_external(text: str | None) -> tuple[str, ...]:
    """``acquisition,modem`` -> ("acquisition", "modem"); raises ValueError on unknown or
    empty names (``,`` or ``a,,b``: a list built from an unset variable, not a choice)."""
    if text is None:
        return ()
    names = tuple(n.strip() for n in text.split(","))
    if not all(names):
        raise ValueError(f"{text!r} has an empty service name; one of {', '.join(SERVICES)}")
    # In a fleet (docs/fleet.md) also ``service@vehicle`` or a vehicle id (all its services):
    # checked against the scenario's vehicles when the run starts (Roster.expand).
    unknown = [n for n in names if n not in SERVICES and not _fleet_ref(n)]
    if unknown:
        raise ValueError(
            f"unknown service {', '.join(unknown)}; one of {', '.join(SERVICES)} (in a fleet "
            "also SERVICE@VEHICLE, or a vehicle id for all of its services)"
        )
    return names


def _fleet_ref(name: str) -> bool:
    """``plant@auv2`` or a bare vehicle id like ``auv2``: a fleet member reference."""
    service, sep, vehicle = name.partition("@")
    if sep:
        return service in SERVICES and _is_id(vehicle)
    return _is_id(name)


def _is_id(text: str) -> bool:
    return bool(text) and all(c.isalnum() or c in "_-" for c in text)


class Progress:
    """The run's progress lines on stderr (silent when ``enabled`` is false)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled

    def __call__(self, text: str) -> None:
        if self.enabled:
            print(text, file=sys.stderr, flush=True)
