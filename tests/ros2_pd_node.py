"""A user's own ROS 2 controller, written from docs/ros2.md alone: the PD of eq (14) on the
bridge's fix and odometry, in ROS frames (ENU world, FLU body), with use_sim_time.

``python -m tests.ros2_pd_node NAMESPACE [realtime|nan|now]`` runs it until SIGTERM
(tests/test_ros2.py): reliable readers and sim time in lockstep, the sensor-data profile and the
system clock in realtime; ``nan``: a broken node whose surge force is not a number; ``now``: it
stamps its wrench with its sim clock's now() instead of the fix's stamp.
"""

import contextlib
import math
import sys

import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped, TwistWithCovarianceStamped, WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from rclpy.qos import ReliabilityPolicy as Reliability

KP, KV, TAU_MAX = (60.0, 100.0, 50.0), (30.0, 20.0, 1.0), (1000.0, 1000.0, 500.0)


def yaw(q):  # ENU yaw of a planar orientation
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


class PD(Node):
    def __init__(self, ns, realtime, broken=False, stamp_now=False):
        sim = Parameter("use_sim_time", value=not realtime)
        super().__init__("pd", namespace=ns, parameter_overrides=[sim])
        reliable = QoSProfile(depth=10, reliability=Reliability.RELIABLE)
        qos = qos_profile_sensor_data if realtime else reliable
        self.odom = self.ship_yaw = self.v_rel = None
        self.broken, self.stamp_now = broken, stamp_now
        # The inputs first, the fix (the trigger) last: the bridge delivers a tick in that order.
        sub = self.create_subscription
        sub(Odometry, "ship/telemetry", lambda m: setattr(self, "ship_yaw", yaw(m.pose.pose.orientation)), qos)  # noqa: E501
        sub(Odometry, "nav/odom", lambda m: setattr(self, "odom", m), qos)
        sub(TwistWithCovarianceStamped, "fix/velocity", lambda m: setattr(self, "v_rel", m), qos)
        sub(PoseWithCovarianceStamped, "fix", self.on_fix, qos)
        self.pub = self.create_publisher(WrenchStamped, "cmd/wrench", qos)

    def on_fix(self, fix):
        if self.odom is None:
            return
        psi, tw = yaw(self.odom.pose.pose.orientation), self.odom.twist.twist
        c, s = math.cos(psi), math.sin(psi)
        v = self.v_rel
        if v is not None and v.header.stamp == fix.header.stamp:  # smoothed: world -> body
            vw = v.twist.twist.linear
            vb = (c * vw.x + s * vw.y, -s * vw.x + c * vw.y)
        else:  # the ship taken as still over the period
            vb = (-tw.linear.x, -tw.linear.y)
        e_yaw = 0.0 if self.ship_yaw is None else self.ship_yaw - psi
        e_yaw = math.atan2(math.sin(e_yaw), math.cos(e_yaw))
        p = fix.pose.pose.position
        err = (p.x, p.y, e_yaw)
        derr = (vb[0], vb[1], -tw.angular.z)
        tau = [max(-m, min(m, kp * e + kv * d)) for kp, kv, e, d, m in zip(KP, KV, err, derr, TAU_MAX, strict=True)]  # noqa: E501
        w = WrenchStamped()
        w.header.stamp, w.header.frame_id = fix.header.stamp, fix.header.frame_id
        w.wrench.force.x, w.wrench.force.y, w.wrench.torque.z = tau
        if self.broken:
            w.wrench.force.x = math.nan
        if self.stamp_now:
            w.header.stamp = self.get_clock().now().to_msg()
        self.pub.publish(w)


def main():
    rclpy.init()
    mode = sys.argv[2:]
    ns = sys.argv[1] if len(sys.argv) > 1 else "/auv1"
    node = PD(ns, mode == ["realtime"], mode == ["nan"], mode == ["now"])
    with contextlib.suppress(KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        rclpy.spin(node)
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
