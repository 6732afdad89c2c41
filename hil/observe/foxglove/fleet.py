"""The decoded view of a fleet (docs/fleet.md): every vehicle in one 3-D scene (pure, no I/O).

:class:`FleetViewBuilder` holds one builder per vehicle (a :class:`ViewBuilder` that names its
entities, frame and channels after the vehicle) and one for the shared ship, and routes each
message by its key's vehicle chunk (``hil/auv2/auv/truth`` -> ``auv2``; the fleet's shared id,
``hil/fleet/ship/truth`` -> the ship). What comes out:

* ``/scene`` (one channel for all): the ship's hull and the connectivity cone once (``ship``,
  ``cone``); per vehicle ``V/auv`` (its own colour, labelled with its id), ``V/cone`` (the cone's
  cross-section at the vehicle's depth, green while the vehicle is inside), ``V/optical_line``,
  ``V/hydrophones`` and ``V/fix`` (in the vehicle's frame); each vehicle's update carries only
  its own entities (an entity replaces the one of the same id, the others stay);
* ``/tf``: ``enu`` -> ``ned`` -> ``ship`` and ``ned`` -> ``V/base_link`` for every vehicle;
* ``/ship/state``, ``/ship/pose``, ``/ship/telemetry`` once, and ``/events`` for the ship;
* per vehicle, the one-vehicle channels under its id: ``/V/auv/state``, ``/V/auv/pose``,
  ``/V/auv/nav``, ``/V/fix``, ``/V/fix/ship_estimate`` (in ``V/base_link``), ``/V/thrust``,
  ``/V/link``, ``/V/acoustic/buffer``, ``/V/events``.

:func:`view_builder_for` picks the builder of a scenario (one vehicle: today's
:class:`ViewBuilder`, whose output is unchanged); :func:`view_builder_for_run` that of a
recording's ``run`` metadata.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from foxglove.messages import CylinderPrimitive, PoseInFrame, SceneEntity, SceneUpdate, Vector3

from hil.observe.foxglove.channels import (
    CH_AUV,
    CH_AUV_POSE,
    CH_BUFFER,
    CH_EVENTS,
    CH_FIX,
    CH_FIX_POSE,
    CH_LINK,
    CH_NAV,
    CH_SCENE,
    CH_SHIP,
    CH_SHIP_POSE,
    CH_TELEMETRY,
    CH_TF,
    CH_THRUST,
    ViewChannel,
    ViewMessage,
)
from hil.observe.foxglove.convert import View, ViewBuilder
from hil.observe.foxglove.events import PlannedEvent, planned_events
from hil.observe.foxglove.scene import (
    _AUV_COLOR,
    FRAME_WORLD,
    ViewGeometry,
    _auv_entity,
    _fix_entity,
    _hydrophones,
    _optical_line,
    _pose,
    _rgba,
    _ship_entities,
    geometry_from_scenario,
    stamp,
    transforms,
)
from hil.observe.wire import split_key
from shared.names import split_member
from shared.protocol import Fix, Message, ShipState

if TYPE_CHECKING:
    from foxglove.messages import Timestamp

    from hil.harness.scenario import Scenario

VEHICLE_COLORS: tuple[tuple[float, float, float], ...] = (
    _AUV_COLOR,  # the first vehicle keeps the one-vehicle scene's yellow
    (0.2, 0.8, 1.0),
    (1.0, 0.35, 0.7),
    (0.5, 1.0, 0.3),
    (1.0, 0.5, 0.1),
    (0.7, 0.5, 1.0),
)
"""The AUVs' hull colours, in the fleet's vehicle order (repeating after six)."""

SHARED_CHANNELS: tuple[ViewChannel, ...] = (
    CH_SCENE, CH_TF, CH_SHIP_POSE, CH_EVENTS, CH_SHIP, CH_TELEMETRY,
)  # fmt: skip
"""The channels a fleet's view has once: the scene and frames of all, the ship's."""

VEHICLE_CHANNELS: tuple[ViewChannel, ...] = (
    CH_AUV_POSE, CH_FIX_POSE, CH_EVENTS, CH_AUV, CH_NAV, CH_FIX, CH_THRUST, CH_LINK, CH_BUFFER,
)  # fmt: skip
"""The one-vehicle channels a fleet's view has per vehicle, under ``/VEHICLE``."""

_COMMON = frozenset({CH_SCENE.topic, CH_TF.topic})  # every vehicle writes to the one channel


def vehicle_frame(vehicle: str) -> str:
    """The body frame of fleet member ``vehicle`` (``auv2/base_link``)."""
    return f"{vehicle}/base_link"


def vehicle_channel(channel: ViewChannel, vehicle: str) -> ViewChannel:
    """``channel`` under the vehicle's namespace (``/auv/state`` -> ``/auv2/auv/state``)."""
    return replace(channel, topic=f"/{vehicle}{channel.topic}")


def cone_radius_at(g: ViewGeometry, depth_m: float) -> float:
    """The connectivity cone's radius at ``depth_m`` below the ship's transceiver, m: its side
    (``h tan Psi_C``) down to ``h_C``, below that its spherical cap (``sqrt(d_C^2 - h^2)``),
    0 outside (docs/fleet.md, section 2)."""
    if not depth_m > 0.0:
        return 0.0
    side = depth_m * math.tan(g.cone_half_angle_rad)
    cap = math.sqrt(max(g.cone_d_c_m**2 - depth_m**2, 0.0))
    return min(side, cap)


@dataclass
class _VehicleView(ViewBuilder):
    """One vehicle's builder in a fleet: its entities, frame and events named after it; the
    shared ship's state is handed in by :meth:`take_ship` (the ship's channels are the
    fleet's, once)."""

    vehicle: str = "auv1"
    color: tuple[float, float, float] = _AUV_COLOR

    @property
    def frame(self) -> str:
        return vehicle_frame(self.vehicle)

    def take_ship(self, msg: ShipState) -> list[ViewMessage]:
        """Keep the ship's state (the optical line, the cone's section); returns the planned
        events that came due."""
        self.ship = msg
        t = float(msg.t_s)
        if math.isfinite(t):
            self.t_last_s = max(self.t_last_s, t)
        return self.events.due(self.t_last_s)

    def _transforms(self, t_s: float) -> ViewMessage:
        return transforms(t_s, None, self.auv, self.frame)

    def _fix(self, msg: Fix) -> list[ViewMessage]:
        # The fix's ship position is in the vehicle's own body frame, not in ``auv``.
        out = super()._fix(msg)
        pose = PoseInFrame(
            timestamp=stamp(float(msg.t_s)),
            frame_id=self.frame,
            pose=_pose(msg.e_x_m, msg.e_y_m, 0.0),
        )
        return [
            ViewMessage(CH_FIX_POSE, vm.t_s, pose.encode()) if vm.channel is CH_FIX_POSE else vm
            for vm in out
        ]

    def entities(self, ts: Timestamp) -> list[SceneEntity]:
        """This vehicle's entities of ``/scene`` from its last states."""
        v = self.vehicle
        ents = [_hydrophones(ts, self.geometry, self.frame, f"{v}/hydrophones")]
        if self.auv is not None:
            ents.append(_auv_entity(ts, self.auv, f"{v}/auv", v, self.color))
            if self.ship is not None:
                ents.append(self._cone_section(ts, self.ship, self.auv.depth_m))
                ents.append(
                    _optical_line(ts, self.ship, self.auv, self.link, self.geometry,
                                  f"{v}/optical_line")
                )  # fmt: skip
        if self.fix is not None and self.fix.valid:
            ents.append(_fix_entity(ts, self.fix, self.frame, f"{v}/fix"))
        return ents

    def _cone_section(self, ts: Timestamp, ship: ShipState, depth_m: float) -> SceneEntity:
        """The disc of the cone at the vehicle's depth: where it can be linked in its layer."""
        r = cone_radius_at(self.geometry, depth_m)
        inside = self.link is not None and bool(self.link.in_cone)
        return SceneEntity(
            timestamp=ts,
            frame_id=FRAME_WORLD,
            id=f"{self.vehicle}/cone",
            cylinders=[
                CylinderPrimitive(
                    pose=_pose(ship.x_m, ship.y_m, depth_m),
                    size=Vector3(x=2 * r, y=2 * r, z=0.05),
                    bottom_scale=1.0,
                    top_scale=1.0,
                    color=_rgba(0.1, 0.8, 0.2, 0.35) if inside else _rgba(*self.color, 0.2),
                )
            ],
        )

    def scene(self, t_s: float) -> ViewMessage:
        """``/scene`` at ``t_s`` with this vehicle's entities only (the others' stay)."""
        ents = self.entities(stamp(t_s))
        return ViewMessage(CH_SCENE, t_s, SceneUpdate(entities=ents).encode())


class FleetViewBuilder:
    """The decoded view of a fleet: one builder per vehicle and one for the ship, each
    message routed by its key's vehicle chunk (see the module docstring).

    Parameters
    ----------
    vehicles : sequence of str
        The vehicles' ids, in the fleet's order (their colours follow it).
    shared_id : str, optional
        The key chunk of the ship's keys (``hil/fleet/ship/truth``).
    geometries : mapping, optional
        Each vehicle's scene geometry (default: the paper's); the ship's cone is drawn with
        the first vehicle's.
    planned : mapping, optional
        Each vehicle's planned faults, announced on its ``/VEHICLE/events``.
    """

    def __init__(
        self,
        vehicles: Sequence[str],
        shared_id: str = "fleet",
        geometries: Mapping[str, ViewGeometry] | None = None,
        planned: Mapping[str, Sequence[PlannedEvent]] | None = None,
    ) -> None:
        if not vehicles:
            raise ValueError("a fleet's view needs at least one vehicle")
        self.vehicles = tuple(vehicles)
        self.shared_id = shared_id
        geometries = geometries or {}
        planned = planned or {}
        self.builders: dict[str, _VehicleView] = {
            v: _VehicleView(
                geometry=geometries.get(v, ViewGeometry()),
                planned=tuple(planned.get(v, ())),
                vehicle=v,
                color=VEHICLE_COLORS[i % len(VEHICLE_COLORS)],
            )
            for i, v in enumerate(self.vehicles)
        }
        self.ship_view = ViewBuilder(self.builders[self.vehicles[0]].geometry)
        """The ship's builder: its channels once, and the ship's events on ``/events``."""
        self._renamed = {
            v: {ch.topic: vehicle_channel(ch, v) for ch in VEHICLE_CHANNELS} for v in self.vehicles
        }

    @property
    def channels(self) -> tuple[ViewChannel, ...]:
        """Every channel this builder may write: the shared ones, then each vehicle's."""
        per = tuple(ch for v in self.vehicles for ch in self._renamed[v].values())
        return SHARED_CHANNELS + per

    def _named(self, vehicle: str, msgs: Sequence[ViewMessage]) -> list[ViewMessage]:
        """A vehicle's view messages on the fleet's channels: its own under ``/VEHICLE``."""
        names = self._renamed[vehicle]
        out = []
        for vm in msgs:
            topic = vm.channel.topic
            if topic in _COMMON:
                out.append(vm)
            elif topic in names:
                out.append(replace(vm, channel=names[topic]))
            # else: a ship's message under a vehicle's key (injected, foreign): the fleet's
            # ship channels are the shared ship's alone, and a live client was offered no other
        return out

    def on_keyed(self, key: str, msg: Message) -> list[ViewMessage]:
        """The view messages of ``msg`` received on ``key``; a key under none of the fleet's
        chunks gives none."""
        chunk = split_key(key)[1]
        if chunk == self.shared_id:
            return self._shared(msg)
        vb = self.builders.get(chunk)
        return [] if vb is None else self._named(chunk, vb.on_message(msg))

    def _shared(self, msg: Message) -> list[ViewMessage]:
        out = self.ship_view.on_message(msg)  # the ship's state, pose, telemetry and frame
        if isinstance(msg, ShipState):
            t = float(msg.t_s)
            ents = _ship_entities(stamp(t), msg, self.ship_view.geometry, None)
            out.append(ViewMessage(CH_SCENE, t, SceneUpdate(entities=ents).encode()))
            for v, vb in self.builders.items():
                out += self._named(v, vb.take_ship(msg))
        return out

    def on_service(self, name: str, alive: bool, expected: bool = False) -> list[ViewMessage]:
        """A member's liveliness token (``plant@auv2``, or ``ship``) came or went."""
        service, vehicle = split_member(name, self.shared_id)
        vb = self.builders.get(vehicle)
        if vb is None:
            return self.ship_view.on_service(name, alive, expected)
        return self._named(vehicle, vb.on_service(service, alive, expected))

    def on_undecodable(self, key: str, reason: str, t_s: float | None = None) -> list[ViewMessage]:
        """A payload on ``key`` did not decode: on its vehicle's events (else the ship's)."""
        chunk = split_key(key)[1]
        vb = self.builders.get(chunk)
        if vb is None:
            return self.ship_view.on_undecodable(key, reason, t_s)
        return self._named(chunk, vb.on_undecodable(key, reason, t_s))

    def scene(self, t_s: float) -> ViewMessage:
        """The whole ``/scene`` at ``t_s``: the ship and cone once, every vehicle's entities."""
        ts = stamp(t_s)
        ship = self.ship_view.ship
        ents = [] if ship is None else _ship_entities(ts, ship, self.ship_view.geometry, None)
        for vb in self.builders.values():
            ents += vb.entities(ts)
        return ViewMessage(CH_SCENE, t_s, SceneUpdate(entities=ents).encode())


def view_builder_for(sc: Scenario) -> View:
    """The view builder of scenario ``sc``: one vehicle's :class:`ViewBuilder` (its geometry
    and planned faults, as always), or for a fleet a :class:`FleetViewBuilder` with each
    vehicle's own."""
    if not sc.is_fleet:
        return ViewBuilder(geometry_from_scenario(sc), planned_events(sc))
    members = {v: sc.for_vehicle(v) for v in sc.vehicle_ids}
    return FleetViewBuilder(
        sc.vehicle_ids,
        sc.fleet.shared_id,
        {v: geometry_from_scenario(m) for v, m in members.items()},
        {v: planned_events(m) for v, m in members.items()},
    )


def view_builder_for_run(meta: Mapping[str, str]) -> View:
    """The view builder of a recording's ``run`` metadata: its scenario's when it has one
    (``hil run --record``), else a fleet's of its ``vehicles`` (comma-separated) under its
    ``shared_id``, else the paper's geometry."""
    from hil.harness.scenario import Scenario
    from shared.config import ConfigError, from_mapping

    text = meta.get("scenario")
    if text:
        try:
            return view_builder_for(from_mapping(Scenario, json.loads(text), where="scenario"))
        except (ConfigError, ValueError):
            pass  # an older or foreign recording: go by its vehicles
    vehicles = [v for v in meta.get("vehicles", "").split(",") if v]
    if vehicles:
        return FleetViewBuilder(vehicles, meta.get("shared_id") or meta.get("vehicle", "fleet"))
    return ViewBuilder()
