"""The ROS 2 bridge's frames (NED/FRD <-> ENU/FLU, REP-103) and message conversions, both ways.

No processes: the builders of services/ros2/convert.py on hand-made messages, checked against
the frames' meaning (north, starboard, down) rather than against the code's own formulas.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import services.ros2.convert as ros  # the ros2 extra: `make test` installs it, never skipped
from services.ros2.frames import (
    cov2_reflect,
    frd_flu,
    heading_yaw,
    ned_enu,
    quaternion_yaw,
    yaw_quaternion,
)

finite = st.floats(-1e4, 1e4, allow_nan=False)
angle = st.floats(-3 * math.pi, 3 * math.pi, allow_nan=False)


@given(finite, finite, finite)
def test_world_and_body_maps_are_their_own_inverse(x: float, y: float, z: float) -> None:
    v = np.array([x, y, z])
    assert np.array_equal(ned_enu(ned_enu(v)), v)
    assert np.array_equal(frd_flu(frd_flu(v)), v)


@given(angle)
def test_heading_and_yaw_round_trip(psi: float) -> None:
    back = heading_yaw(heading_yaw(psi))
    assert math.isclose(math.cos(back), math.cos(psi), abs_tol=1e-12)
    assert math.isclose(math.sin(back), math.sin(psi), abs_tol=1e-12)
    q = yaw_quaternion(heading_yaw(psi))
    assert math.isclose(math.hypot(*q), 1.0, rel_tol=1e-12)
    assert math.isclose(quaternion_yaw(*q), heading_yaw(psi), abs_tol=1e-9)


def test_frames_keep_their_meaning() -> None:
    # A point 3 m north, 2 m east and 5 m down is 2 m east, 3 m north and -5 m up in ENU.
    assert ned_enu([3.0, 2.0, 5.0]).tolist() == [2.0, 3.0, -5.0]
    # Starboard (FRD +y) is right, so FLU -y; a turn to starboard (FRD +r) is FLU -r.
    assert frd_flu([1.0, 2.0, 0.5]).tolist() == [1.0, -2.0, -0.5]
    # Heading north is ENU yaw +90 deg; heading east is yaw 0; heading west is yaw 180.
    assert heading_yaw(0.0) == pytest.approx(math.pi / 2)
    assert heading_yaw(math.pi / 2) == pytest.approx(0.0)
    assert abs(heading_yaw(-math.pi / 2)) == pytest.approx(math.pi)
    # A covariance with x and starboard y correlated is anti-correlated with left y.
    assert cov2_reflect(1.0, 0.3, 2.0) == (1.0, -0.3, 2.0)


def test_nav_odometry_in_ros_frames() -> None:
    from shared.protocol import NavSensors

    names = ros.Names("auv7")
    nav = NavSensors(seq=1, t_s=2.5, heading_rad=math.pi / 2, yaw_rate_rps=0.1, u_mps=0.4,
                     v_mps=0.2, depth_m=3.8)  # fmt: skip
    m = ros.nav_odometry(nav, names)
    assert (m.header.frame_id, m.child_frame_id) == ("auv7/odom", "auv7/base_link")
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (2, 500_000_000)
    assert m.pose.pose.position.z == pytest.approx(-3.8)
    q = m.pose.pose.orientation
    assert quaternion_yaw(q.x, q.y, q.z, q.w) == pytest.approx(0.0, abs=1e-12)  # east
    tw = m.twist.twist
    assert (tw.linear.x, tw.linear.y, tw.angular.z) == pytest.approx((0.4, -0.2, -0.1))
    cov = np.asarray(m.pose.covariance).reshape(6, 6)
    assert cov[0, 0] == cov[1, 1] == ros.UNOBSERVED_VAR  # x, y not measured


def test_fix_pose_velocity_and_validity() -> None:
    from shared.protocol import Fix

    names = ros.Names()
    fix = Fix(seq=3, t_s=1.025, buffer_seq=3, valid=1, smoothed=1, e_x_m=1.5, e_y_m=-0.5,
              cov_xx=0.04, cov_xy=0.01, cov_yy=0.09, vx_w_mps=0.3, vy_w_mps=-0.2)  # fmt: skip
    p = ros.fix_pose(fix, names)
    assert p.header.frame_id == "auv1/base_link"
    assert (p.pose.pose.position.x, p.pose.pose.position.y) == (1.5, 0.5)  # port is +y
    cov = np.asarray(p.pose.covariance).reshape(6, 6)
    assert (cov[0, 0], cov[0, 1], cov[1, 0], cov[1, 1]) == (0.04, -0.01, -0.01, 0.09)
    v = ros.fix_velocity(fix, names)
    assert (v.twist.twist.linear.x, v.twist.twist.linear.y) == (-0.2, 0.3)  # east, north
    by_topic = {s.topic: s for s in ros.STREAMS}
    assert by_topic["fix"].build(fix.replace(valid=0), names, 0.0) is None
    assert by_topic["fix/velocity"].build(fix.replace(smoothed=0), names, 0.0) is None


def test_wrench_and_thrust_both_ways() -> None:
    from shared.protocol import ControlMode, ThrustCommand

    cmd = ThrustCommand(seq=1, t_s=0.05, fix_seq=1, mode=0, tau_surge_n=120.0,
                        tau_sway_n=-40.0, tau_yaw_nm=7.5)  # fmt: skip
    w = ros.thrust_wrench(cmd, ros.Names())
    assert (w.wrench.force.x, w.wrench.force.y, w.wrench.torque.z) == (120.0, 40.0, -7.5)
    back = ros.wrench_thrust(w, 0.05, 9)
    assert back.tau.tolist() == cmd.tau.tolist()
    assert (back.mode, back.fix_seq, back.t_s) == (ControlMode.EXTERNAL, 9, 0.05)
    back.validate()  # a valid ThrustCommand on the wire


@pytest.mark.parametrize("value", [math.nan, math.inf, 2e5])
def test_wrench_out_of_range_is_refused_by_name(value: float) -> None:
    from geometry_msgs.msg import WrenchStamped

    w = WrenchStamped()
    w.wrench.torque.z = value
    with pytest.raises(ros.WrenchError, match=r"torque\.z"):
        ros.wrench_thrust(w, 0.0, 0)


def test_hydrophones_image_holds_physical_values() -> None:
    from shared.protocol import AcqBuffer, SampleType

    counts = np.arange(4 * 500, dtype=np.int16).reshape(4, 500)
    buf = AcqBuffer(seq=1, t_s=0.05, t0_s=0.0, gain=100.0, sample_type=int(SampleType.INT16),
                    samples=counts)  # fmt: skip
    img = ros.hydrophones(buf, ros.Names())
    assert (img.height, img.width, img.encoding, img.step) == (4, 500, "32FC1", 2000)
    values = np.frombuffer(bytes(img.data), "<f4").reshape(4, 500)
    assert np.allclose(values, counts / 100.0)
    assert (img.header.stamp.sec, img.header.stamp.nanosec) == (0, 0)  # the first sample


def test_link_diagnostics_and_stamps() -> None:
    from diagnostic_msgs.msg import DiagnosticStatus

    from shared.protocol import LinkStatus

    link = LinkStatus(seq=1, t_s=3.0, d_m=5.0, psi_rad=0.2, p_r_w=1e-6, bitrate_bps=1e7,
                      bits_delivered=2e7, in_cone=1, link_up=0)  # fmt: skip
    d = ros.link_diagnostics(link, ros.Names())
    st = d.status[0]
    assert st.level == DiagnosticStatus.WARN and "outside" not in st.message
    values = {kv.key: kv.value for kv in st.values}
    assert float(values["bitrate_bps"]) == 1e7 and values["link_up"] == "0"
    # A realtime stamp: the run's t plus the Unix time of its t = 0, to the nanosecond.
    t = ros.stamp(1.25, 1_700_000_000.5)
    assert (t.sec, t.nanosec) == (1_700_000_001, 750_000_000)
    assert ros.stamp_s(t, 1_700_000_000.5) == pytest.approx(1.25)


def test_bridge_config_refuses_bad_values_by_name() -> None:
    from services.ros2.config import Ros2Config
    from shared.config import ConfigError, from_mapping

    with pytest.raises(ConfigError, match="namespace"):
        from_mapping(Ros2Config, {"namespace": "auv1"}, "ros2.json", "service")
    with pytest.raises(ConfigError, match="command_timeout_s"):
        from_mapping(Ros2Config, {"command_timeout_s": 0}, "ros2.json", "service")
    with pytest.raises(ConfigError, match="no_such_key"):
        from_mapping(Ros2Config, {"no_such_key": 1}, "ros2.json", "service")
