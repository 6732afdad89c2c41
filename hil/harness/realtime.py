"""The realtime clock: the launcher as the run's clock master, broadcasting the epoch.

In realtime the services run on their own monotonic clocks; the launcher publishes a time
beacon (a ``ClockTick`` whose ``t_s`` is the run's time when it was sent) once a second, the
same beacons as ``python -m services.clock`` (``services/clock``), from the epoch chosen once
every service is alive and linked (``docs/protocol.md``, "The run's epoch"). Meanwhile it
reports progress, carries out service faults and stops the run when a service dies.
"""

from __future__ import annotations

import time

from hil.harness.options import Progress, RunError
from hil.harness.router import Router
from hil.harness.run_dir import log_tail
from hil.harness.scenario import Scenario
from hil.harness.supervision import Supervision
from services.clock.core import BeaconClock, ClockConfig
from shared.protocol import TOPICS


def run_realtime(
    sc: Scenario,
    router: Router,
    supervision: Supervision,
    epoch: float,
    progress: Progress,
) -> int:
    """Run the clock from ``epoch`` (``time.monotonic()`` of t = 0) for the scenario's
    duration; returns the number of control periods that elapsed."""
    tick_pub = router.bus.publisher(TOPICS["tick"])
    beacons = BeaconClock(epoch, ClockConfig(dt_s=sc.dt_s))
    next_report = epoch
    end = epoch + sc.duration_s
    while True:
        now = time.monotonic()
        if now >= end:
            break
        if beacons.due_in(now) <= 0:
            tick_pub.publish(beacons.beacon(now))
        if now >= next_report:
            progress(f"  t = {now - epoch:6.1f} / {sc.duration_s:g} s (realtime)")
            next_report += max(sc.duration_s / 10, 1.0)
        supervision.supervise_realtime(now - epoch, epoch)
        dead = supervision.unsupervised_deaths(now - epoch, -1)
        if dead:
            name = dead[0].split(" ")[0]
            raise RunError(
                f"service {dead[0]} died at t = {now - epoch:.2f} s:\n"
                f"{log_tail(supervision.opts.out_dir, name)}"
            )
        router.drain(min(0.05, max(end - now, 0.0)))
    return int(sc.duration_s / sc.dt_s)
