"""The 3D scene of a run (pure): frames, transforms and the entities of ``/scene``.

Frames: ``enu`` (z up, the frame to display) -> ``ned`` (the simulation's earth frame {W}:
x north, y east, z down) -> ``ship`` and ``auv`` (body frames: x forward, y starboard, z down,
eq 13). The scene draws the ship, the AUV, the connectivity cone under the ship (apex at the
transceiver, axis down, height ``h_C``), the optical line from the ship to the AUV coloured by
bit rate (red 0 -> green at the target rate; grey while the link is down), the hydrophone
array in the AUV's frame, and the fix's 2-sigma covariance ellipse.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from foxglove.messages import (
    Color,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from hil.observe.foxglove.channels import CH_SCENE, CH_TF, ViewMessage
from shared.protocol import AuvState, Fix, LinkStatus, ShipState

if TYPE_CHECKING:
    from hil.harness.scenario import Scenario

FRAME_DISPLAY = "enu"
FRAME_WORLD = "ned"
FRAME_SHIP = "ship"
FRAME_AUV = "auv"

# enu <- ned: a half turn about (1, 1, 0)/sqrt(2) swaps x and y and flips z (north-east-down to
# east-north-up), so Foxglove's z-up 3D panel shows the ship on top and the AUV below.
_NED_IN_ENU = Quaternion(x=math.sqrt(0.5), y=math.sqrt(0.5), z=0.0, w=0.0)


@dataclass(frozen=True)
class ViewGeometry:
    """What the scene draws besides the messages: the cone, the hydrophones, the colour scale.

    ``cone_d_c_m`` and ``cone_half_angle_rad``: the connectivity cone (Section II-C);
    ``hydrophones_m``: body-frame positions (x fwd, y stbd, z down), m; ``target_bitrate_bps``:
    the rate at which the optical line turns fully green.
    """

    cone_d_c_m: float = 7.97
    cone_half_angle_rad: float = math.radians(30.0)
    hydrophones_m: tuple[tuple[float, float, float], ...] = (
        (-1.0, 0.0, 0.0),
        (1.0, 0.0, 0.0),
        (0.0, -1.0, 0.0),
        (0.0, 1.0, 0.0),
    )
    target_bitrate_bps: float = 10e6

    @property
    def cone_h_c_m(self) -> float:
        return self.cone_d_c_m * math.cos(self.cone_half_angle_rad)


def geometry_from_scenario(sc: Scenario) -> ViewGeometry:
    """The scene geometry of a scenario: its modem's cone and its hydrophone array."""
    from services.modem.core import solve_cone

    cone = solve_cone(sc.modem.optical)
    return ViewGeometry(
        cone_d_c_m=cone.d_c_m,
        cone_half_angle_rad=cone.half_angle_rad,
        hydrophones_m=tuple(_xyz(p) for p in sc.acquisition.channel.hydrophones_m),
        target_bitrate_bps=sc.modem.optical.target_bitrate_bps,
    )


def _xyz(p: Sequence[float]) -> tuple[float, float, float]:
    return float(p[0]), float(p[1]), float(p[2])


def stamp(t_s: float) -> Timestamp:
    """A Foxglove timestamp of simulated time ``t_s`` (>= 0)."""
    ns = max(round(t_s * 1e9), 0)
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def yaw_quaternion(psi_rad: float) -> Quaternion:
    """Rotation about z by ``psi_rad`` (body -> ``ned``, eq 13)."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(psi_rad / 2), w=math.cos(psi_rad / 2))


def _pose(x: float, y: float, z: float, psi_rad: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=yaw_quaternion(psi_rad))


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> Color:
    return Color(r=r, g=g, b=b, a=a)


def bitrate_color(bitrate_bps: float, link_up: bool, target_bps: float) -> Color:
    """Red (0 bit/s) to green (the target rate or more); grey while the link is down."""
    if not link_up:
        return _rgba(0.5, 0.5, 0.5, 0.6)
    f = min(max(bitrate_bps / max(target_bps, 1.0), 0.0), 1.0)
    return _rgba(1.0 - f, f, 0.0, 1.0)


def covariance_ellipse(cov_xx: float, cov_xy: float, cov_yy: float) -> tuple[float, float, float]:
    """1-sigma semi-axes (major, minor), m, and the major axis' angle from x, rad."""
    P = np.array([[cov_xx, cov_xy], [cov_xy, cov_yy]], dtype=np.float64)
    if not np.isfinite(P).all():
        return 0.0, 0.0, 0.0
    w, V = np.linalg.eigh(P)
    w = np.clip(w, 0.0, None)
    return float(math.sqrt(w[1])), float(math.sqrt(w[0])), float(math.atan2(V[1, 1], V[0, 1]))




# ---------------------------------------------------------------------------------------------
# Transforms and the scene's entities


def transforms(
    t_s: float, ship: ShipState | None, auv: AuvState | None, auv_frame: str = FRAME_AUV
) -> ViewMessage:
    """``/tf`` at ``t_s``: ``enu`` -> ``ned``, and ``ned`` -> each body seen so far (the AUV's
    body frame is ``auv_frame``: a fleet names each vehicle's, ``auv2/base_link``)."""
    ts = stamp(t_s)
    tfs = [
        FrameTransform(
            timestamp=ts,
            parent_frame_id=FRAME_DISPLAY,
            child_frame_id=FRAME_WORLD,
            translation=Vector3(x=0.0, y=0.0, z=0.0),
            rotation=_NED_IN_ENU,
        )
    ]
    if ship is not None:
        tfs.append(_body_tf(ts, FRAME_SHIP, ship.x_m, ship.y_m, 0.0, ship.heading_rad))
    if auv is not None:
        tfs.append(_body_tf(ts, auv_frame, auv.x_m, auv.y_m, auv.depth_m, auv.psi_rad))
    return ViewMessage(CH_TF, t_s, FrameTransforms(transforms=tfs).encode())


def _body_tf(ts: Timestamp, child: str, x: float, y: float, z: float, psi: float) -> FrameTransform:
    return FrameTransform(
        timestamp=ts,
        parent_frame_id=FRAME_WORLD,
        child_frame_id=child,
        translation=Vector3(x=x, y=y, z=z),
        rotation=yaw_quaternion(psi),
    )


def scene_update(
    t_s: float,
    geometry: ViewGeometry,
    ship: ShipState | None,
    auv: AuvState | None,
    link: LinkStatus | None,
    fix: Fix | None,
) -> ViewMessage:
    """``/scene`` at ``t_s`` from the last states (entities replace those of the same id)."""
    ts = stamp(t_s)
    ents = [_hydrophones(ts, geometry)]
    if ship is not None:
        ents += _ship_entities(ts, ship, geometry, link)
    if auv is not None:
        ents.append(_auv_entity(ts, auv))
    if ship is not None and auv is not None:
        ents.append(_optical_line(ts, ship, auv, link, geometry))
    if fix is not None and fix.valid:
        ents.append(_fix_entity(ts, fix))
    return ViewMessage(CH_SCENE, t_s, SceneUpdate(entities=ents).encode())


def _ship_entities(
    ts: Timestamp, ship: ShipState, g: ViewGeometry, link: LinkStatus | None
) -> list[SceneEntity]:
    hull = SceneEntity(
        timestamp=ts,
        frame_id=FRAME_WORLD,
        id="ship",
        cubes=[],
        spheres=[],
        cylinders=[
            CylinderPrimitive(
                pose=Pose(
                    position=Vector3(x=ship.x_m, y=ship.y_m, z=-0.5),
                    orientation=_hull_orientation(ship.heading_rad),
                ),
                size=Vector3(x=2.0, y=2.0, z=8.0),
                bottom_scale=1.0,
                top_scale=0.4,
                color=_rgba(0.85, 0.85, 0.9, 1.0),
            )
        ],
        texts=[_label(ship.x_m, ship.y_m, -2.5, "ship")],
    )
    h = g.cone_h_c_m
    r = h * math.tan(g.cone_half_angle_rad)
    inside = link is not None and bool(link.in_cone)
    cone = SceneEntity(
        timestamp=ts,
        frame_id=FRAME_WORLD,
        id="cone",
        # The cylinder's bottom (-z, up in ned) is the apex at the transceiver, its top
        # (+z, down) the base at h_C: a cone of half-angle Psi_C (Section II-C).
        cylinders=[
            CylinderPrimitive(
                pose=_pose(ship.x_m, ship.y_m, h / 2),
                size=Vector3(x=2 * r, y=2 * r, z=h),
                bottom_scale=0.0,
                top_scale=1.0,
                color=_rgba(0.1, 0.8, 0.2, 0.25) if inside else _rgba(0.2, 0.5, 1.0, 0.2),
            )
        ],
    )
    return [hull, cone]


_AUV_COLOR = (1.0, 0.8, 0.0)


def _auv_entity(
    ts: Timestamp,
    auv: AuvState,
    entity_id: str = "auv",
    label: str = "AUV",
    color: tuple[float, float, float] = _AUV_COLOR,
) -> SceneEntity:
    return SceneEntity(
        timestamp=ts,
        frame_id=FRAME_WORLD,
        id=entity_id,
        cylinders=[
            CylinderPrimitive(
                pose=Pose(
                    position=Vector3(x=auv.x_m, y=auv.y_m, z=auv.depth_m),
                    orientation=_hull_orientation(auv.psi_rad),
                ),
                size=Vector3(x=0.6, y=0.6, z=2.5),
                bottom_scale=1.0,
                top_scale=1.0,
                color=_rgba(*color, 1.0),
            )
        ],
        texts=[_label(auv.x_m, auv.y_m, auv.depth_m + 1.0, label)],
    )


def _optical_line(
    ts: Timestamp,
    ship: ShipState,
    auv: AuvState,
    link: LinkStatus | None,
    g: ViewGeometry,
    entity_id: str = "optical_line",
) -> SceneEntity:
    up = link is not None and bool(link.link_up)
    rate = 0.0 if link is None else link.bitrate_bps
    text = f"{rate / 1e6:.1f} Mbit/s" if up else "link down"
    return SceneEntity(
        timestamp=ts,
        frame_id=FRAME_WORLD,
        id=entity_id,
        lines=[
            LinePrimitive(
                thickness=0.15,
                points=[
                    Point3(x=ship.x_m, y=ship.y_m, z=0.0),
                    Point3(x=auv.x_m, y=auv.y_m, z=auv.depth_m),
                ],
                color=bitrate_color(rate, up, g.target_bitrate_bps),
            )
        ],
        texts=[_label((ship.x_m + auv.x_m) / 2, (ship.y_m + auv.y_m) / 2, auv.depth_m / 2, text)],
    )


def _hydrophones(
    ts: Timestamp, g: ViewGeometry, frame: str = FRAME_AUV, entity_id: str = "hydrophones"
) -> SceneEntity:
    return SceneEntity(
        timestamp=ts,
        frame_id=frame,
        id=entity_id,
        frame_locked=True,
        spheres=[
            SpherePrimitive(
                pose=_pose(x, y, z),
                size=Vector3(x=0.25, y=0.25, z=0.25),
                color=_rgba(0.9, 0.2, 0.9, 1.0),
            )
            for x, y, z in g.hydrophones_m
        ],
    )


def _fix_entity(
    ts: Timestamp, fix: Fix, frame: str = FRAME_AUV, entity_id: str = "fix"
) -> SceneEntity:
    major, minor, angle = covariance_ellipse(fix.cov_xx, fix.cov_xy, fix.cov_yy)
    return SceneEntity(
        timestamp=ts,
        frame_id=frame,
        id=entity_id,
        frame_locked=True,
        spheres=[
            SpherePrimitive(
                pose=_pose(fix.e_x_m, fix.e_y_m, 0.0, angle),
                # 2-sigma ellipse, at least 0.2 m across so that it stays visible
                size=Vector3(x=max(4 * major, 0.2), y=max(4 * minor, 0.2), z=0.1),
                color=_rgba(1.0, 0.3, 0.1, 0.5),
            )
        ],
    )
def _hull_orientation(psi_rad: float) -> Quaternion:
    """A cylinder's axis (z) laid along the body's x axis, then yawed by ``psi_rad``."""
    # q = yaw(psi) * rot_y(pi/2)
    c, s = math.cos(psi_rad / 2), math.sin(psi_rad / 2)
    h = math.sqrt(0.5)
    return Quaternion(x=-s * h, y=c * h, z=s * h, w=c * h)


def _label(x: float, y: float, z: float, text: str) -> TextPrimitive:
    return TextPrimitive(
        pose=_pose(x, y, z),
        billboard=True,
        font_size=14.0,
        scale_invariant=True,
        color=_rgba(1.0, 1.0, 1.0, 1.0),
        text=text,
    )



