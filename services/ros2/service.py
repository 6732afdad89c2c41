"""The ROS 2 bridge (adapter): the run's messages out to ROS 2, a ROS controller's wrench in.

Two roles, one process each (``python -m services.ros2``, started by ``hil run --ros2``):

* **observer** (:class:`Ros2Observer`, service name ``ros2``): every stream of the run, truth
  included, published with standard types; in lockstep it is a participant like any service
  (it waits for the producers' Dones and their messages, delivers the tick with ``/clock``,
  waits for the ROS readers' acknowledgements, then publishes its Done, which the run's clock
  waits for), so a ``use_sim_time`` node sees every tick, in order.
* **controller** (:class:`Ros2Controller`, ``--front controller``): it *is* the run's
  controller service. At tick k it publishes ``/clock`` = t_k, then the controller's inputs
  (ship telemetry, nav odometry, the fix's velocity, the fix, the hydrophone buffer), each
  acknowledged by every reliable reader before the next; then it waits for the ROS node's
  wrench stamped at or after the fix, turns it into the ThrustCommand of tick k and lets the
  runtime publish its Done. No wrench within ``command_timeout_s`` is a deadline miss
  (counted; no command that tick). A node with ``use_sim_time`` is then as deterministic in
  lockstep as any service.

The conversion and its frames are :mod:`services.ros2.convert` and
:mod:`services.ros2.frames`; the topics, QoS and the node author's rules are docs/ros2.md.
"""

from __future__ import annotations

import logging
import signal
import time
from collections import deque
from typing import Any, ClassVar

from services.controller.service import ControllerService
from services.ros2.config import (
    OBSERVER_INPUTS,
    OBSERVER_NAME,
    OBSERVER_SAME_TICK,
    Ros2Config,
)
from services.ros2.convert import (
    CLOCK_TOPIC,
    COMMAND_TOPIC,
    STREAMS,
    Names,
    Stream,
    WrenchError,
    clock,
    stamp_s,
    wrench_thrust,
)
from services.ros2.node import RosSide
from shared.protocol import Fix, Message
from shared.runtime import Outputs, RuntimeConfig, Service

log = logging.getLogger(__name__)


class _Bridge(Service[Ros2Config]):
    """What both roles share: the node, the queue of a tick's inputs, the delivery order."""

    CONFIG: ClassVar[type] = Ros2Config
    COMMAND: ClassVar[bool] = False

    def __init__(self, cfg: Ros2Config, runtime: RuntimeConfig, out: Outputs) -> None:
        super().__init__(cfg, runtime, out)
        vehicle = out.vehicle
        self.names = Names(vehicle)
        wanted = set(self.INPUTS)
        self.streams: tuple[Stream, ...] = tuple(
            s for s in STREAMS if s.source in wanted and (cfg.publish_truth or not s.truth)
        )
        self.lockstep = runtime.clock == "lockstep"
        self.ros = RosSide(
            cfg.node_name,
            cfg.namespace or f"/{vehicle}",
            self.streams,
            self.lockstep,
            cfg.qos_depth,
            self.COMMAND,
        )
        self.pending: deque[tuple[str, Message]] = deque()
        # ROS time = project time + offset: 0 in lockstep (sim time), the Unix time of the
        # run's t = 0 in realtime (set at the first step).
        self.offset_s: float | None = 0.0 if self.lockstep else None
        self.counts = {"published_ros": 0, "build_errors": 0}

    def on_message(self, topic: str, msg: Message) -> None:
        self.pending.append((topic, msg))

    def _offset(self, t_s: float) -> float:
        if self.offset_s is None:
            self.offset_s = time.time() - t_s
        return self.offset_s

    def _built(self, t_s: float) -> list[tuple[str, object, Message]]:
        """What came in since the last step as ROS messages ``(topic, ros message, source
        message)``, stream by stream in :data:`STREAMS` order (one topic's in arrival order)."""
        offset = self._offset(t_s)
        taken = list(self.pending)
        self.pending.clear()
        out: list[tuple[str, object, Message]] = []
        for s in self.streams:
            for topic, msg in taken:
                if topic != s.source:
                    continue
                try:
                    ros_msg = s.build(msg, self.names, offset)
                except (ValueError, TypeError, OverflowError) as exc:
                    # A message valid on the wire that ROS cannot carry (a buffer too large
                    # for an image, say): counted and named, the rest of the tick goes on.
                    self.counts["build_errors"] += 1
                    log.warning("%s -> %s: %s", topic, s.topic, exc)
                    continue
                if ros_msg is not None:
                    out.append((s.topic, ros_msg, msg))
        return out

    def deliver(self, t_s: float, trigger: str | None = None) -> Message | None:
        """Publish what came in since the last step (:meth:`_built`); in lockstep ``/clock``
        = ``t_s`` with them. In lockstep every reliable reader acknowledges them all before
        the last message of stream ``trigger`` goes out (what a ROS controller reacts to:
        the inputs it reads are in its readers' histories by then). Returns the source
        message of that trigger, if one was published."""
        items = self._built(t_s)
        held = [i for i in items if i[0] == trigger][-1:]
        first = [i for i in items if not (held and i is held[0])]  # by identity: no msg ==
        if self.lockstep:
            self.ros.publish(CLOCK_TOPIC, clock(t_s))
        for topic, ros_msg, _ in first:
            self.ros.publish(topic, ros_msg)
        if self.lockstep:
            topics = {t for t, _, _ in first} | {CLOCK_TOPIC}
            self.ros.wait_acked(topics, self.cfg.ack_timeout_s)
        for topic, ros_msg, _ in held:
            self.ros.publish(topic, ros_msg)
        self.counts["published_ros"] += len(items)
        return held[0][2] if held else None

    def status(self) -> dict[str, Any]:
        return {**self.counts, **self.ros.counts, "ros_streams": [s.topic for s in self.streams]}

    def close(self) -> None:
        self.ros.close()


class Ros2Observer(_Bridge):
    """Every stream of the run to ROS 2 (see the module docstring); no Done, no output."""

    NAME = OBSERVER_NAME
    INPUTS = OBSERVER_INPUTS
    OUTPUTS = ()
    SAME_TICK = OBSERVER_SAME_TICK
    REALTIME_PERIOD_S = 0.05

    def on_message(self, topic: str, msg: Message) -> None:
        super().on_message(topic, msg)
        if not self.lockstep and self.offset_s is not None:
            self.deliver(msg.t_s)  # realtime: as it comes, once the run's epoch is known

    def step(self, t_s: float, k: int) -> None:
        self.deliver(t_s)


class Ros2Controller(_Bridge):
    """The run's controller, fronting a ROS 2 node (see the module docstring)."""

    NAME = "controller"
    INPUTS = (*ControllerService.INPUTS, "buffer")
    OUTPUTS = ControllerService.OUTPUTS
    SAME_TICK = (*ControllerService.SAME_TICK, "acquisition")
    REALTIME_TRIGGER = "fix"
    COMMAND = True

    def __init__(self, cfg: Ros2Config, runtime: RuntimeConfig, out: Outputs) -> None:
        super().__init__(cfg, runtime, out)
        self.counts.update({"commands": 0, "command_timeouts": 0, "commands_refused": 0})
        # Before this service announces itself (the run starts when it has): a node that came
        # late would miss the first ticks. A stop signal (blocked here, taken by the runtime
        # once it runs) ends the wait; the service then starts and stops at once.
        stops = {signal.SIGTERM, signal.SIGINT}
        self.ros.wait_for_node("fix", lambda: bool(signal.sigpending() & stops))

    def step(self, t_s: float, k: int) -> None:
        t_step = time.monotonic()
        fix = self.deliver(t_s, trigger="fix")
        if not isinstance(fix, Fix):
            return
        offset = self._offset(t_s)
        wait_s = self.cfg.command_timeout_s if self.lockstep else self.cfg.realtime_command_wait_s
        # Without a node (it died, or left), waiting would only slow every tick down: the
        # miss is counted at once, and the vehicle keeps the last command it had.
        present = self.ros.command_writers() > 0
        # The node answers the fix: its wrench is stamped with the fix's stamp (or later, e.g.
        # its own clock's now(), t_k); an older one answered an earlier fix.
        got = self.ros.wait_command(fix.t_s + offset, wait_s if present else 0.0)
        if got is None:
            self._missed(fix.t_s, present)
            return
        t_cmd = t_s if self.lockstep else t_s + (time.monotonic() - t_step)
        try:
            cmd = wrench_thrust(got, t_cmd, fix.buffer_seq)
        except WrenchError as exc:  # the node's fault: no command this tick, and said so
            self.counts["commands_refused"] += 1
            self.out.count_deadline_miss()
            n = self.counts["commands_refused"]
            if n <= 10 or n % 100 == 0:
                log.warning("wrench stamped %.3f s refused: %s (%d so far)",
                            stamp_s(got.header.stamp), exc, n)  # fmt: skip
            return
        self.counts["commands"] += 1
        self.out.publish("thrust", cmd)

    def _missed(self, t_fix_s: float, present: bool) -> None:
        """No wrench for the fix at ``t_fix_s``: a deadline miss (status ``deadline_misses``,
        ``command_timeouts``), logged for the first ten and then every hundredth."""
        self.counts["command_timeouts"] += 1
        self.out.count_deadline_miss()
        n = self.counts["command_timeouts"]
        if n <= 10 or n % 100 == 0:
            why = "" if present else " (no ROS 2 node publishes it any more)"
            log.warning(
                "no wrench on %s for the fix at t=%.3f s%s (%d so far)",
                COMMAND_TOPIC, t_fix_s, why, n,
            )  # fmt: skip
