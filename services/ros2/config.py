"""The ROS 2 bridge's configuration (no ROS import: the launcher writes it without rclpy)."""

from __future__ import annotations

from dataclasses import dataclass

from shared.config import require

OBSERVER_NAME = "ros2"
"""The observer bridge's service name (liveliness token, status, Done and log)."""

OBSERVER_INPUTS = ("telemetry", "nav", "fix", "buffer", "link", "thrust", "auv_truth", "ship_truth")
"""The topics the observer publishes to ROS 2: every data stream that has a standard type."""

OBSERVER_SAME_TICK = ("ship", "plant", "acquisition", "localizer", "controller", "modem")
"""Whose Done(k) the observer waits for before it delivers tick k (the producers of its inputs):
in lockstep it is a participant like any service, and the run waits for its Done."""


@dataclass(frozen=True)
class Ros2Config:
    """The bridge's settings.

    ``namespace``: of the node and its topics ("" = ``/VEHICLE``, e.g. ``/auv1``).
    ``command_timeout_s``: lockstep, how long a tick waits for the ROS controller's wrench
    before it counts a deadline miss. ``realtime_command_wait_s``: the same in realtime (a
    command later than this is dropped as stale at the next fix). ``ack_timeout_s``: how long
    a publish waits for its acknowledgements in lockstep. ``qos_depth``: history of the
    reliable publishers. ``publish_truth``: the observer publishes the truth streams
    (``ground_truth/odom``, the ship's, the optical link); the controller role never does.
    """

    namespace: str = ""
    node_name: str = "hil_bridge"
    command_timeout_s: float = 2.0
    realtime_command_wait_s: float = 0.04
    ack_timeout_s: float = 2.0
    qos_depth: int = 10
    publish_truth: bool = True

    def __post_init__(self) -> None:
        require(
            self.namespace == "" or (self.namespace.startswith("/") and " " not in self.namespace),
            "namespace", "must be empty or start with '/' (e.g. /auv1)",
        )  # fmt: skip
        require(self.node_name.isidentifier(), "node_name", "must be a ROS name (letters, _)")
        require(0 < self.command_timeout_s <= 600, "command_timeout_s", "must be in (0, 600] s")
        require(
            0 < self.realtime_command_wait_s <= 1, "realtime_command_wait_s", "must be in (0, 1] s"
        )
        require(0 < self.ack_timeout_s <= 600, "ack_timeout_s", "must be in (0, 600] s")
        require(1 <= self.qos_depth <= 1000, "qos_depth", "must be in [1, 1000]")
