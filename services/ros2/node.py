"""The bridge's ROS 2 side: one rclpy node, its publishers, and the wrench it waits for.

The node lives in its own rclpy context and spins on its own thread, so the Zenoh side (the
project's runtime, which steps the bridge on Zenoh's receive thread) only publishes and waits
on a condition. It is an ordinary rclpy node: it uses the environment's ``ROS_DOMAIN_ID``,
discovery range and ``RMW_IMPLEMENTATION`` like any other (docs/ros2.md).
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import rclpy
from geometry_msgs.msg import WrenchStamped
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rosgraph_msgs.msg import Clock

from services.ros2.convert import CLOCK_TOPIC, COMMAND_TOPIC, Stream, ros_class, stamp_s

log = logging.getLogger(__name__)


def lockstep_qos(depth: int) -> QoSProfile:
    """Reliable, volatile, keep-last ``depth``: what the bridge publishes in lockstep (each
    message acknowledged by every reliable reader before the next tick's ``/clock``)."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


PROFILE_ENV = "FASTDDS_DEFAULT_PROFILES_FILE"
PROFILE = Path(__file__).with_name("fastdds_profile.xml")
"""The bridge's Fast DDS profile: writers' heartbeat period 1 ms instead of 3 s, so that a
lockstep tick's acknowledgements come in a round trip (the file says why)."""


def use_bridge_profile() -> None:
    """Point Fast DDS at :data:`PROFILE` unless the environment names a profile file (read
    when the process's first participant is created, so before any node)."""
    if not os.environ.get(PROFILE_ENV) and not os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE"):
        os.environ[PROFILE_ENV] = str(PROFILE)


@dataclass
class Command:
    """A wrench taken in: its stamp (ROS seconds) and the message."""

    stamp_s: float
    msg: WrenchStamped


class RosSide:
    """A node named ``node_name`` in ``namespace`` with a publisher per stream, ``/clock``
    (lockstep) and, when ``command`` is true, a subscription to the wrench.

    Parameters
    ----------
    node_name, namespace : str
        The node's name and namespace (``/auv1``); stream topics are relative to it.
    streams : sequence of Stream
        What it publishes.
    lockstep : bool
        Reliable streams (:meth:`wait_acked`) and ``/clock``; else the sensor-data profile
        (best effort, keep last 5) and no ``/clock``.
    depth : int
        History depth of the reliable publishers.
    command : bool
        Subscribe to ``cmd/wrench`` (a ROS controller in front of the bridge).
    """

    def __init__(
        self,
        node_name: str,
        namespace: str,
        streams: tuple[Stream, ...],
        lockstep: bool,
        depth: int,
        command: bool,
    ) -> None:
        use_bridge_profile()
        self.context = Context()
        rclpy.init(context=self.context, args=[])
        try:
            self.node = Node(node_name, namespace=namespace, context=self.context)
            qos = lockstep_qos(depth) if lockstep else qos_profile_sensor_data
            self.publishers: dict[str, Any] = {}
            for s in streams:
                if s.topic not in self.publishers:
                    self.publishers[s.topic] = self.node.create_publisher(
                        ros_class(s.ros_type), s.topic, qos,
                        event_callbacks=PublisherEventCallbacks(
                            incompatible_qos=self._incompatible(s.topic, lockstep)
                        ),
                    )  # fmt: skip
            self.clock_pub = (
                self.node.create_publisher(Clock, CLOCK_TOPIC, lockstep_qos(depth))
                if lockstep
                else None
            )
            self._commands: deque[Command] = deque(maxlen=64)
            self._cv = threading.Condition()
            self.counts = {
                "commands_in": 0, "commands_stale": 0, "ack_timeouts": 0,
                "incompatible_readers": 0,
            }  # fmt: skip
            self._command_sub = None
            if command:
                self._command_sub = self.node.create_subscription(
                    WrenchStamped, COMMAND_TOPIC, self._on_command,
                    lockstep_qos(depth) if lockstep else qos_profile_sensor_data,
                )  # fmt: skip
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
        except BaseException:
            self.context.try_shutdown()
            raise
        self._thread = threading.Thread(target=self._spin, name="rclpy", daemon=True)
        self._thread.start()

    def _incompatible(self, topic: str, lockstep: bool) -> Callable[[Any], None]:
        """A warning, once per topic, for a reader whose QoS cannot match this writer's (it
        gets nothing): the usual case is a reliable reader in realtime."""
        warned: list[bool] = []

        def warn(_event: Any) -> None:
            self.counts["incompatible_readers"] += 1
            if warned:
                return
            warned.append(True)
            ns = self.node.get_namespace().rstrip("/")
            how = (
                "the bridge publishes reliable, volatile, keep last in lockstep"
                if lockstep
                else "in realtime the bridge publishes with the sensor-data profile (best "
                "effort): subscribe with rclpy.qos.qos_profile_sensor_data"
            )
            log.warning("a reader of %s/%s has a QoS that cannot match (%s; docs/ros2.md)",
                        ns, topic, how)  # fmt: skip

        return warn

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass
        except Exception:
            if self.context.ok():  # not a handle freed by close() while the spin ended
                log.exception("the rclpy executor stopped")

    def _on_command(self, msg: WrenchStamped) -> None:
        with self._cv:
            self._commands.append(Command(stamp_s(msg.header.stamp), msg))
            self.counts["commands_in"] += 1
            self._cv.notify_all()

    # -- out ----------------------------------------------------------------------------------
    def publish(self, topic: str, msg: object) -> None:
        """Publish on ``topic`` (a stream's, or :data:`CLOCK_TOPIC`)."""
        pub = self.clock_pub if topic == CLOCK_TOPIC else self.publishers[topic]
        if pub is not None:
            pub.publish(msg)

    def wait_acked(self, topics: set[str], timeout_s: float) -> None:
        """Wait up to ``timeout_s`` until every reliable reader of ``topics`` has acknowledged
        what was published on them. All were published before the first wait, so their
        acknowledgements come in parallel: one round trip for the lot. A timeout is counted,
        not raised: a slow reader must not stop the run, it only forfeits the tick's order."""
        deadline = time.monotonic() + timeout_s
        for topic in sorted(topics):
            pub = self.clock_pub if topic == CLOCK_TOPIC else self.publishers[topic]
            if pub is None or pub.get_subscription_count() == 0:
                continue
            left = max(deadline - time.monotonic(), 0.0)
            if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                self.counts["ack_timeouts"] += 1

    # -- in -----------------------------------------------------------------------------------
    def wait_command(self, not_before_s: float, timeout_s: float) -> WrenchStamped | None:
        """The first wrench stamped at or after ``not_before_s`` (ROS seconds, less 1 us),
        waiting up to ``timeout_s``; older ones are dropped and counted as stale. None on
        timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                while self._commands:
                    c = self._commands.popleft()
                    if c.stamp_s >= not_before_s - 1e-6:
                        return c.msg
                    self.counts["commands_stale"] += 1
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(left)

    def command_writers(self) -> int:
        """How many ROS writers of the wrench this node has matched (0: no node any more)."""
        return 0 if self._command_sub is None else self._command_sub.get_publisher_count()

    def wait_for_node(self, trigger: str, stop: Callable[[], bool]) -> bool:
        """Wait until a ROS node reads ``trigger`` and publishes the wrench (both matched with
        this node), logging every 10 s; False if ``stop()`` came first. Before the first tick,
        so that the node misses no tick of the run."""
        t0 = time.monotonic()
        next_log = t0
        ns = self.node.get_namespace().rstrip("/")
        while not stop():
            readers = self.publishers[trigger].get_subscription_count()
            writers = self.command_writers()
            # The graph (every node's announcement) may know a reader before this writer has
            # matched it; wait until each writer has matched every reader the graph knows of,
            # so that the node's other inputs are matched too when its trigger is.
            matched = all(
                p.get_subscription_count() >= self.node.count_subscribers(p.topic_name)
                for p in self.publishers.values()
            )
            if readers > 0 and writers > 0 and matched:
                log.info("a ROS 2 node reads %s/%s and publishes %s/%s", ns, trigger, ns,
                         COMMAND_TOPIC)  # fmt: skip
                return True
            now = time.monotonic()
            if now >= next_log:
                log.info(
                    "waiting for a ROS 2 node that subscribes to %s/%s and publishes %s/%s "
                    "(%d and %d so far, %.0f s; ROS_DOMAIN_ID=%s)", ns, trigger, ns,
                    COMMAND_TOPIC, readers, writers, now - t0,
                    os.environ.get("ROS_DOMAIN_ID", "0"),
                )  # fmt: skip
                next_log = now + 10.0
            time.sleep(0.05)
        return False

    def close(self) -> None:
        """Stop the context (the executor's spin ends), then the node."""
        self.context.try_shutdown()
        self._thread.join(timeout=2.0)
        with contextlib.suppress(Exception):  # already gone with the context: nothing to free
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
