"""The project's messages as standard ROS 2 messages, and a ROS wrench as a ThrustCommand.

Written once for the live bridge (:mod:`services.ros2.service`) and the rosbag2 export
(``hil export --rosbag2``). Every builder is pure: it reads a decoded project message and
returns a new rclpy message; frames are converted by :mod:`services.ros2.frames` (NED/FRD ->
ENU/FLU). The table of topics, types and frames is docs/ros2.md.

Importing this module needs the ROS 2 message packages (the ``ros2`` extra).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseWithCovarianceStamped, TwistWithCovarianceStamped, WrenchStamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image

from services.ros2.frames import (
    cov2_reflect,
    frd_flu,
    heading_yaw,
    ned_enu,
    yaw_quaternion,
)
from shared.protocol import (
    AcqBuffer,
    AuvState,
    ControlMode,
    Fix,
    LinkStatus,
    Message,
    NavSensors,
    ShipState,
    ShipTelemetry,
    ThrustCommand,
)

UNOBSERVED_VAR = 1.0e6
"""Variance (m^2 or rad^2) given to a component a message does not measure (a nav Odometry's
x and y: the vehicle has no absolute position sensor; a fix's orientation). A measured
component's variance is 0 where the project does not know it (ROS: "unknown")."""

WORLD_FRAME = "map"
"""REP-105's world-fixed frame, ENU, shared by the ship and every vehicle: the project's world
origin with its axes converted."""


@dataclass(frozen=True)
class Names:
    """Frame ids of one vehicle (REP-105: ``VEHICLE/odom``, ``VEHICLE/base_link``)."""

    vehicle: str = "auv1"

    @property
    def odom(self) -> str:
        return f"{self.vehicle}/odom"

    @property
    def base_link(self) -> str:
        return f"{self.vehicle}/base_link"

    @property
    def hydrophones(self) -> str:
        return f"{self.vehicle}/hydrophones"

    ship_base_link: str = "ship/base_link"


def stamp(t_s: float, offset_s: float = 0.0) -> Time:
    """A ROS time from a project time: ``t_s + offset_s`` seconds, to the nanosecond.

    ``offset_s`` is 0 in lockstep (sim time: ``/clock`` carries the project's t) and the Unix
    time of the run's t = 0 in realtime (ROS nodes there use the system clock).
    """
    # The whole seconds of a Unix offset apart: (t + 1.7e9) * 1e9 in one double would lose
    # ~100 ns.
    whole = math.floor(offset_s)
    ns = round((t_s + (offset_s - whole)) * 1e9)
    sec, nanosec = divmod(ns, 1_000_000_000)
    return Time(sec=int(whole + sec), nanosec=int(nanosec))


def stamp_s(t: Time, offset_s: float = 0.0) -> float:
    """The project time of a ROS time (inverse of :func:`stamp`)."""
    return float(t.sec) + float(t.nanosec) * 1e-9 - offset_s


def clock(t_s: float) -> Clock:
    """``/clock`` (rosgraph_msgs/Clock) for simulated time ``t_s``."""
    return Clock(clock=stamp(t_s))


def _cov6(diag: tuple[float, ...], xy: tuple[float, float, float] | None = None) -> np.ndarray:
    """A 6x6 row-major covariance (x, y, z, rot x, rot y, rot z) from its diagonal, with an
    optional horizontal block ``(cxx, cxy, cyy)``."""
    c = np.diag(np.asarray(diag, dtype=float))
    if xy is not None:
        c[0, 0], c[0, 1], c[1, 0], c[1, 1] = xy[0], xy[1], xy[1], xy[2]
    return c.reshape(36)


def _planar_odometry(
    t_s: float,
    offset_s: float,
    frame: str,
    child: str,
    xyz_enu: tuple[float, float, float],
    psi_rad: float,
    uvr_frd: tuple[float, float, float],
) -> Odometry:
    """An Odometry of a planar vehicle: position (ENU), heading ``psi_rad`` (NED) and body
    velocity ``[u, v, r]`` (FRD) converted to FLU."""
    m = Odometry()
    m.header.stamp = stamp(t_s, offset_s)
    m.header.frame_id = frame
    m.child_frame_id = child
    p = m.pose.pose.position
    p.x, p.y, p.z = xyz_enu
    q = m.pose.pose.orientation
    q.x, q.y, q.z, q.w = yaw_quaternion(heading_yaw(psi_rad))
    u, v, r = uvr_frd
    lin = frd_flu([u, v, 0.0])
    ang = frd_flu([0.0, 0.0, r])
    tw = m.twist.twist
    tw.linear.x, tw.linear.y, tw.linear.z = (float(x) for x in lin)
    tw.angular.x, tw.angular.y, tw.angular.z = (float(x) for x in ang)
    return m


def nav_odometry(msg: NavSensors, names: Names, offset_s: float = 0.0) -> Odometry:
    """The AUV's navigation sensors (compass, gyro, DVL, depth) as nav_msgs/Odometry in
    ``VEHICLE/odom``: orientation from the heading, z = -depth, twist in FLU. x and y are not
    measured (0, variance :data:`UNOBSERVED_VAR`)."""
    m = _planar_odometry(
        msg.t_s, offset_s, names.odom, names.base_link,
        (0.0, 0.0, -msg.depth_m), msg.heading_rad, (msg.u_mps, msg.v_mps, msg.yaw_rate_rps),
    )  # fmt: skip
    m.pose.covariance = _cov6((UNOBSERVED_VAR, UNOBSERVED_VAR, 0.0, 0.0, 0.0, 0.0))
    return m


def auv_truth_odometry(msg: AuvState, names: Names, offset_s: float = 0.0) -> Odometry:
    """The AUV's truth (pose and body velocity) as nav_msgs/Odometry in ``map``."""
    x, y, z = ned_enu([msg.x_m, msg.y_m, msg.depth_m])
    return _planar_odometry(
        msg.t_s, offset_s, WORLD_FRAME, names.base_link,
        (float(x), float(y), float(z)), msg.psi_rad, (msg.u_mps, msg.v_mps, msg.r_rps),
    )  # fmt: skip


def ship_truth_odometry(msg: ShipState, names: Names, offset_s: float = 0.0) -> Odometry:
    """The ship's truth as nav_msgs/Odometry in ``map``: its velocity over ground (given in
    the world frame) is turned into its body frame (FLU)."""
    x, y, _ = ned_enu([msg.x_m, msg.y_m, 0.0])
    c, s = math.cos(msg.heading_rad), math.sin(msg.heading_rad)
    u = c * msg.vx_mps + s * msg.vy_mps  # the world velocity in the ship's FRD body frame
    v = -s * msg.vx_mps + c * msg.vy_mps
    return _planar_odometry(
        msg.t_s, offset_s, WORLD_FRAME, names.ship_base_link,
        (float(x), float(y), 0.0), msg.heading_rad, (u, v, msg.yaw_rate_rps),
    )  # fmt: skip


def ship_telemetry(msg: ShipTelemetry, names: Names, offset_s: float = 0.0) -> Odometry:
    """The ship's acoustic telemetry (heading and speed through water, as the AUV receives
    them) as nav_msgs/Odometry in ``map``, stamped with the time the ship sent it
    (``t_sent_s``): orientation from the heading, twist.linear.x = speed; the position is not
    sent (variance :data:`UNOBSERVED_VAR`)."""
    m = _planar_odometry(
        msg.t_sent_s, offset_s, WORLD_FRAME, names.ship_base_link,
        (0.0, 0.0, 0.0), msg.heading_rad, (msg.speed_mps, 0.0, 0.0),
    )  # fmt: skip
    m.pose.covariance = _cov6((UNOBSERVED_VAR, UNOBSERVED_VAR, UNOBSERVED_VAR, 0.0, 0.0, 0.0))
    return m


def fix_pose(msg: Fix, names: Names, offset_s: float = 0.0) -> PoseWithCovarianceStamped:
    """The localizer's fix (the ship's horizontal position relative to the AUV, Algorithm 1)
    as geometry_msgs/PoseWithCovarianceStamped in ``VEHICLE/base_link`` (FLU), stamped at
    the window's middle like the fix. z is 0 (the fix is horizontal, eq 21); the orientation
    is not measured (identity, variance :data:`UNOBSERVED_VAR`)."""
    m = PoseWithCovarianceStamped()
    m.header.stamp = stamp(msg.t_s, offset_s)
    m.header.frame_id = names.base_link
    x, y, _ = frd_flu([msg.e_x_m, msg.e_y_m, 0.0])
    p = m.pose.pose.position
    p.x, p.y, p.z = float(x), float(y), 0.0
    m.pose.pose.orientation.w = 1.0
    big = UNOBSERVED_VAR
    m.pose.covariance = _cov6(
        (0.0, 0.0, big, big, big, big), cov2_reflect(msg.cov_xx, msg.cov_xy, msg.cov_yy)
    )
    return m


def fix_velocity(msg: Fix, names: Names, offset_s: float = 0.0) -> TwistWithCovarianceStamped:
    """The Kalman smoother's relative velocity of the ship with respect to the AUV
    (world-aligned axes, ENU) as geometry_msgs/TwistWithCovarianceStamped in ``map``.
    Published only for smoothed fixes (``Fix.smoothed``)."""
    m = TwistWithCovarianceStamped()
    m.header.stamp = stamp(msg.t_s, offset_s)
    m.header.frame_id = WORLD_FRAME
    vx, vy, _ = ned_enu([msg.vx_w_mps, msg.vy_w_mps, 0.0])
    m.twist.twist.linear.x, m.twist.twist.linear.y = float(vx), float(vy)
    return m


def link_diagnostics(msg: LinkStatus, names: Names, offset_s: float = 0.0) -> DiagnosticArray:
    """The optical link's state (eqs 5-10) as diagnostic_msgs/DiagnosticArray: one status
    ``VEHICLE/optical_link``, level OK while the link is up (else WARN), with the values
    ``d_m``, ``psi_rad``, ``p_r_w``, ``bitrate_bps``, ``bits_delivered``, ``in_cone``,
    ``link_up``."""
    m = DiagnosticArray()
    m.header.stamp = stamp(msg.t_s, offset_s)
    st = DiagnosticStatus()
    st.level = DiagnosticStatus.OK if msg.link_up else DiagnosticStatus.WARN
    st.name = f"{names.vehicle}/optical_link"
    st.hardware_id = f"{names.vehicle}/optical_modem"
    st.message = ("link up" if msg.link_up else "link down") + (
        ", in the cone" if msg.in_cone else ", outside the cone"
    )
    values = {
        "d_m": msg.d_m,
        "psi_rad": msg.psi_rad,
        "p_r_w": msg.p_r_w,
        "bitrate_bps": msg.bitrate_bps,
        "bits_delivered": msg.bits_delivered,
    }
    st.values = [KeyValue(key=k, value=repr(float(v))) for k, v in values.items()] + [
        KeyValue(key="in_cone", value=str(int(msg.in_cone))),
        KeyValue(key="link_up", value=str(int(msg.link_up))),
    ]
    m.status = [st]
    return m


def hydrophones(msg: AcqBuffer, names: Names, offset_s: float = 0.0) -> Image:
    """An acquisition buffer as sensor_msgs/Image, encoding ``32FC1``: one row per hydrophone
    (``height`` = channels), one column per sample (``width`` = samples), physical values
    (sample / gain) as little-endian float32; stamped at the first sample (``t0_s``), frame
    ``VEHICLE/hydrophones``. The sample rate is the buffer's (10 kHz in the paper)."""
    m = Image()
    m.header.stamp = stamp(msg.t0_s, offset_s)
    m.header.frame_id = names.hydrophones
    values = np.ascontiguousarray(np.asarray(msg.samples, dtype=np.float64) / msg.gain, "<f4")
    m.height, m.width = int(values.shape[0]), int(values.shape[1])
    m.encoding = "32FC1"
    m.is_bigendian = 0
    m.step = 4 * m.width
    m.data = values.tobytes()
    return m


def thrust_wrench(msg: ThrustCommand, names: Names, offset_s: float = 0.0) -> WrenchStamped:
    """A thrust command tau = [surge, sway, yaw] (FRD) as geometry_msgs/WrenchStamped in
    ``VEHICLE/base_link`` (FLU)."""
    m = WrenchStamped()
    m.header.stamp = stamp(msg.t_s, offset_s)
    m.header.frame_id = names.base_link
    fx, fy, _ = frd_flu([msg.tau_surge_n, msg.tau_sway_n, 0.0])
    _, _, mz = frd_flu([0.0, 0.0, msg.tau_yaw_nm])
    m.wrench.force.x, m.wrench.force.y = float(fx), float(fy)
    m.wrench.torque.z = float(mz)
    return m


class WrenchError(ValueError):
    """A ROS wrench that cannot be a thrust command (the message says which field)."""


TAU_LIMIT = 1e5
"""Largest |force| (N) or |moment| (N m) a ThrustCommand carries (``ThrustCommand.validate``)."""


def wrench_thrust(msg: WrenchStamped, t_s: float, fix_seq: int) -> ThrustCommand:
    """A ROS node's wrench (FLU) as the project's ThrustCommand (FRD), dated ``t_s``.

    Only surge force, sway force and yaw moment act on the paper's planar vehicle; the
    other three components are ignored. Mode :attr:`ControlMode.EXTERNAL`.

    Raises
    ------
    WrenchError
        A component that is not finite or beyond :data:`TAU_LIMIT`.
    """
    w = msg.wrench
    for name, v in (("force.x", w.force.x), ("force.y", w.force.y), ("torque.z", w.torque.z)):
        if not math.isfinite(v) or abs(v) > TAU_LIMIT:
            raise WrenchError(f"wrench {name}={float(v)!r} is not a finite value within 1e5")
    surge, sway, _ = frd_flu([w.force.x, w.force.y, 0.0])
    _, _, yaw = frd_flu([0.0, 0.0, w.torque.z])
    return ThrustCommand(
        seq=0,
        t_s=t_s,
        fix_seq=fix_seq,
        mode=int(ControlMode.EXTERNAL),
        tau_surge_n=float(surge),
        tau_sway_n=float(sway),
        tau_yaw_nm=float(yaw),
    )


Builder = Callable[[Message, Names, float], object]


@dataclass(frozen=True)
class Stream:
    """One ROS topic made from one project topic: its name under the vehicle's namespace,
    its type (``package/msg/Name``), whether it carries truth, and its builder (None from a
    builder means "nothing to publish for this message")."""

    topic: str
    source: str
    ros_type: str
    build: Callable[..., object]
    truth: bool = False


def _fix_velocity_or_none(msg: Fix, names: Names, offset_s: float = 0.0) -> object:
    return fix_velocity(msg, names, offset_s) if msg.smoothed else None


def _valid_fix_or_none(msg: Fix, names: Names, offset_s: float = 0.0) -> object:
    return fix_pose(msg, names, offset_s) if msg.valid else None


STREAMS: tuple[Stream, ...] = (
    Stream("ship/telemetry", "telemetry", "nav_msgs/msg/Odometry", ship_telemetry),
    Stream("nav/odom", "nav", "nav_msgs/msg/Odometry", nav_odometry),
    Stream("fix/velocity", "fix", "geometry_msgs/msg/TwistWithCovarianceStamped",
           _fix_velocity_or_none),
    Stream("fix", "fix", "geometry_msgs/msg/PoseWithCovarianceStamped", _valid_fix_or_none),
    Stream("hydrophones", "buffer", "sensor_msgs/msg/Image", hydrophones),
    Stream("optical/link", "link", "diagnostic_msgs/msg/DiagnosticArray", link_diagnostics,
           truth=True),
    Stream("thrust", "thrust", "geometry_msgs/msg/WrenchStamped", thrust_wrench),
    Stream("ground_truth/odom", "auv_truth", "nav_msgs/msg/Odometry", auv_truth_odometry,
           truth=True),
    Stream("ship/ground_truth/odom", "ship_truth", "nav_msgs/msg/Odometry",
           ship_truth_odometry, truth=True),
)  # fmt: skip
"""Every stream, in the order the bridge delivers a tick's messages: the inputs a controller
reads first, the fix (what it reacts to) after them, then the rest. A fix that is not valid is
not published (a ROS pose has no validity flag); ``fix/velocity`` only for smoothed fixes."""

CLOCK_TOPIC = "/clock"
COMMAND_TOPIC = "cmd/wrench"
"""The wrench a ROS controller publishes (under the vehicle's namespace)."""


def ros_class(ros_type: str) -> type:
    """The rclpy message class of ``package/msg/Name``."""
    import importlib

    pkg, _, name = ros_type.split("/")
    cls: type = getattr(importlib.import_module(f"{pkg}.msg"), name)
    return cls
