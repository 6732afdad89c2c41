"""The in-process reference run: the services' code in one process, with no messaging.

Each service's adapter (``services/*/service.py``, which calls the cores: ship path, plant RK4,
acoustic synthesis, localizer + Kalman, PD/MPC, optical link budget) is instantiated with an
in-memory :class:`Outputs` that numbers each message exactly as :class:`shared.bus.TopicPublisher`
does and hands it straight to the ``on_message`` of every service that reads the topic. Tick
``k`` steps the services in the lockstep order of ``docs/architecture.md``:

    ship, plant (its command is the controller's of tick k-1), acquisition, modem,
    ship_modem (its acks reach the modem at k+1), localizer, controller

which is a topological order of the SAME_TICK dependencies, so each step sees exactly the
messages the multi-process run lets it see (the Done put-count rule). The random streams are
the services' own (``default_rng([seed, k])``), so a run gives the same series, bit for bit,
as ``hil run`` with the same scenario: the wire format carries every float exactly.

Nothing here encodes, decodes, copies or waits, so it is both the messaging-free reference of
the tests and the compute floor of ``hil bench`` (``overhead_ratio``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from hil.harness.run_record import RECORDED
from hil.harness.scenario import Scenario, service_config
from services.acquisition.service import AcquisitionService
from services.controller.service import ControllerService
from services.localizer.service import LocalizerService
from services.modem.service import ModemService
from services.plant.service import PlantService
from services.ship.service import ShipService
from services.ship_modem.service import ShipModemService
from shared import runtime as rt
from shared.protocol import TOPICS, Message
from shared.runtime import STEP_CPU_SAMPLE, RuntimeConfig, Service

LOCKSTEP_ORDER: tuple[type[Service[Any]], ...] = (
    ShipService,
    PlantService,
    AcquisitionService,
    ModemService,
    ShipModemService,
    LocalizerService,
    ControllerService,
)
"""Step order within one tick (a topological order of every service's SAME_TICK list)."""



class _Router:
    """Delivers each published message to its readers at once, and records some topics."""

    def __init__(self, record: Sequence[str]) -> None:
        self.readers: dict[str, list[Service[Any]]] = {}
        self.messages: dict[str, list[Message]] = {t: [] for t in record}
        self.published: dict[str, int] = {}

    def deliver(self, topic: str, msg: Message) -> None:
        self.published[topic] = self.published.get(topic, 0) + 1
        rec = self.messages.get(topic)
        if rec is not None:
            rec.append(msg)
        for svc in self.readers.get(topic, ()):
            svc.on_message(topic, msg)


class Outputs(rt.Outputs):
    """Stands in for :class:`shared.runtime.Outputs`: numbers messages as a TopicPublisher
    does and hands them to the router instead of a bus."""

    def __init__(self, router: _Router, names: Sequence[str]) -> None:  # no bus: no super()
        self._router = router
        self._seq = dict.fromkeys(names, 0)

    def publish(self, topic: str, msg: Message) -> Message:
        try:
            seq = self._seq[topic] + 1
        except KeyError:
            raise KeyError(f"topic {topic!r} is not a declared output") from None
        self._seq[topic] = seq
        stamped = msg.with_seq(seq)
        self._router.deliver(topic, stamped)
        return stamped

    def put_counts(self) -> tuple[list[int], list[int]]:
        names = list(self._seq)
        return [TOPICS[n].id for n in names], [self._seq[n] for n in names]


@dataclass
class InprocRecord:
    """Same fields as the harness's record where they make sense (see ``RunRecord``)."""

    messages: dict[str, list[Any]]
    statuses: dict[str, dict[str, Any]]
    wall_s: float
    sim_s: float
    ticks: int
    step_s: dict[str, float]
    """Wall seconds spent in each service's step (and the on_message calls it triggered)."""
    cpu_s: dict[str, float]
    """CPU seconds (this thread) of the same, measured on one tick in ``STEP_CPU_SAMPLE``."""


def run_inproc(sc: Scenario, record: Sequence[str] = RECORDED) -> InprocRecord:
    """Run ``sc`` (lockstep) in this process; see the module docstring.

    Parameters
    ----------
    sc : Scenario
        The scenario; its ``clock`` is ignored (this is always lockstep) and so are
        ``faults`` (the fault layer lives in the bus).
    record : sequence of str
        Topic names whose messages are kept in the record.
    """
    router = _Router(record)
    runtime = RuntimeConfig(clock="lockstep", dt_s=sc.dt_s, seed=sc.seed)
    services: list[Service[Any]] = []
    for cls in LOCKSTEP_ORDER:
        svc = cls(service_config(sc, cls.NAME), runtime, Outputs(router, cls.OUTPUTS))
        services.append(svc)
        for topic in cls.INPUTS:
            router.readers.setdefault(topic, []).append(svc)
    step_s = dict.fromkeys(step_names := [svc.NAME for svc in services], 0.0)
    cpu_s = dict.fromkeys(step_names, 0.0)
    n_ticks = round(sc.duration_s / sc.dt_s)
    clock, cpu = time.perf_counter, time.thread_time
    t0 = clock()
    for k in range(n_ticks + 1):
        t_s = k * sc.dt_s
        # CPU on one tick in STEP_CPU_SAMPLE, scaled: thread_time is a ~9 us system call on
        # these VMs, and 14 of them a tick would add a tenth to this floor.
        sampled = k % STEP_CPU_SAMPLE == 0
        for svc in services:
            a, c = clock(), cpu() if sampled else 0.0
            svc.step(t_s, k)
            step_s[svc.NAME] += clock() - a
            if sampled:
                cpu_s[svc.NAME] += (cpu() - c) * STEP_CPU_SAMPLE
    wall = clock() - t0
    statuses = {svc.NAME: {"name": svc.NAME, "tick": n_ticks, **svc.status()} for svc in services}
    for name, st in statuses.items():
        st["published_by_topic"] = {
            t: n for t, n in router.published.items() if TOPICS[t].publisher == name
        }
    return InprocRecord(
        messages=dict(router.messages),
        statuses=statuses,
        wall_s=wall,
        sim_s=sc.duration_s,
        ticks=n_ticks + 1,
        step_s=step_s,
        cpu_s=cpu_s,
    )


__all__ = ["LOCKSTEP_ORDER", "InprocRecord", "Outputs", "run_inproc"]
