"""The emulated twin: a service replayed offline on a run's recorded inputs, and how far a
device's outputs are from the twin's (the checks of meaning of :mod:`hil.bringup.meaning`).

On a lockstep run the replay follows the lockstep rule on the header times and is exact (an
emulated service differs from its replay by 0); on a realtime run it takes the inputs in the
order they arrived and steps where the device published.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from hil.bringup.form import Check
from hil.bringup.observed import Observed
from hil.harness.scenario import service_config
from shared.geometry import wrap_angle
from shared.protocol import TOPICS, ClockTick, Message
from shared.runtime import Outputs, RuntimeConfig, Service

# ---------------------------------------------------------------------------------------------
# Replaying an emulated service on recorded inputs


class _Capture(Outputs):
    """Outputs that keep what the service publishes instead of sending it."""

    def __init__(self) -> None:
        self.published: list[tuple[str, Message]] = []

    def publish(self, topic: str, msg: Message) -> Message:
        self.published.append((topic, msg))
        return msg


def replay_service(
    cls: type[Service[Any]],
    cfg: Any,
    inputs: Mapping[str, Sequence[Message]],
    step_times_s: Sequence[float],
    runtime: RuntimeConfig,
    prime: Callable[[Any], None] | None = None,
) -> list[tuple[str, Message]]:
    """Run the emulated ``cls`` offline on recorded inputs: its outputs, in order.

    Before the step at ``t`` the service takes in each input message whose header time is at
    most ``t`` (inputs from a ``PREV_TICK`` producer: at most ``t - dt_s``), in arrival order;
    this is the lockstep rule of ``docs/architecture.md`` expressed on header times.
    ``prime``, when given, sets the new service's state first (a replay joining mid-run).
    """
    out = _Capture()
    svc = cls(cfg, runtime, out)
    if prime is not None:
        prime(svc)
    prev = set(cls.PREV_TICK)
    queues = {n: list(inputs.get(n, ())) for n in cls.INPUTS}
    pos = dict.fromkeys(queues, 0)
    for t in sorted(step_times_s):
        for name, q in queues.items():
            cut = t - (runtime.dt_s if TOPICS[name].publisher in prev else 0.0) + 1e-9
            while pos[name] < len(q) and q[pos[name]].t_s <= cut:
                svc.on_message(name, q[pos[name]])
                pos[name] += 1
        svc.step(t, round(t / runtime.dt_s))
    return out.published


def lockstep_ticks(obs: Observed) -> list[float] | None:
    """The lockstep clock's tick times, or None when the run was not lockstep."""
    ticks = [m.t_s for m in obs.of("tick") if isinstance(m, ClockTick)]
    if len(ticks) >= 3 and max(np.diff(ticks)) < 0.5:
        return ticks
    return None


def replay_in_arrival_order(
    cls: type[Service[Any]],
    cfg: Any,
    obs: Observed,
    out_topic: str,
    runtime: RuntimeConfig,
    prime: Callable[[Any], None] | None = None,
) -> list[tuple[str, Message]]:
    """Realtime: run the emulated ``cls`` on the run's messages in the order they arrived.

    A realtime service steps when its trigger arrives (or on its timer) with whatever inputs
    it has by then. Replayed here: inputs are taken in as they arrived at the recorder, and
    the twin steps where the device published ``out_topic`` (at that message's time); a
    timer-driven service (the plant) also steps up to each input's header time before taking
    it in, so a command holds from when it was sent. Exact only in lockstep
    (:func:`replay_service`); in realtime the arrival order is the recorder's, not the
    device's, so small differences remain.
    """
    out = _Capture()
    svc = cls(cfg, replace(runtime, clock="realtime"), out)
    if prime is not None:
        prime(svc)
    inputs, timer = set(cls.INPUTS), cls.REALTIME_TRIGGER is None
    for topic, i in obs.order:
        msg = obs.msgs[topic][i]
        if topic in inputs:
            if timer:
                svc.step(msg.t_s, -1)
            svc.on_message(topic, msg)
        elif topic == out_topic:
            svc.step(msg.t_s, -1)
    return out.published


def runtime_of(obs: Observed) -> RuntimeConfig:
    sc = obs.scenario
    return RuntimeConfig(clock="lockstep", dt_s=sc.dt_s, seed=sc.seed)


@dataclass(frozen=True)
class FieldDiff:
    """Device minus twin for one output field over the messages both produced."""

    name: str
    n: int
    max_abs: float
    rms: float
    first_part_s: float | None  # first header time the difference exceeded ``tolerance``
    tolerance: float


def field_diffs(
    device: Sequence[Message], twin: Sequence[Message], fields: Mapping[str, float]
) -> list[FieldDiff]:
    """Per field (name -> tolerance): max and RMS difference over messages paired by time."""
    by_t = {round(m.t_s, 6): m for m in twin}
    pairs = [(m, by_t[round(m.t_s, 6)]) for m in device if round(m.t_s, 6) in by_t]
    out = []
    for name, tol_f in fields.items():
        if not pairs:
            out.append(FieldDiff(name, 0, math.nan, math.nan, None, tol_f))
            continue
        d = np.array([float(getattr(a, name)) - float(getattr(b, name)) for a, b in pairs])
        if name.endswith("_rad"):
            d = np.asarray(wrap_angle(d))
        over = np.flatnonzero(np.abs(d) > tol_f)
        first = float(pairs[int(over[0])][0].t_s) if over.size else None
        rms = float(np.sqrt(np.mean(d * d)))
        out.append(FieldDiff(name, len(pairs), float(np.max(np.abs(d))), rms, first, tol_f))
    return out


REALTIME_RMS_FACTOR = 20.0
"""Realtime: a twin replayed in the recorder's arrival order sees its inputs a little
differently from the device (which nav came before which fix), so the line is judged on the
RMS difference, against this many times each field's tolerance; lockstep is judged on every
message against the tolerance itself."""


def diff_line(what: str, diffs: Sequence[FieldDiff], cause: str, realtime: bool = False) -> Check:
    if not diffs or diffs[0].n == 0:
        return Check(None, what, "no output of the device matches a twin output in time")
    parts = [f"{d.name} max {d.max_abs:.3g} rms {d.rms:.3g} (tol {d.tolerance:g})" for d in diffs]
    parted = [d for d in diffs if d.first_part_s is not None]
    bad = [d for d in diffs if d.rms > REALTIME_RMS_FACTOR * d.tolerance] if realtime else parted
    text = f"{diffs[0].n} paired: " + ", ".join(parts)
    if parted:
        first = min(parted, key=lambda d: d.first_part_s or 0.0)
        text += f"; parts first at t = {first.first_part_s:.2f} s on {first.name}"
    if realtime:
        text += f" (realtime: judged on RMS <= {REALTIME_RMS_FACTOR:g} x tol)"
    if bad:
        text += f"; {cause}"
    return Check(not bad, what, text)


def twin_outputs(
    obs: Observed,
    name: str,
    topic: str,
    dev: Sequence[Message],
    prime: Callable[[Any], None] | None = None,
    from_s: float = -math.inf,
) -> list[Message]:
    from services.registry import service_class

    cls = service_class(name)
    cfg, rt = service_config(obs.scenario, name), runtime_of(obs)
    ticks = lockstep_ticks(obs)
    if ticks is None:
        pub = replay_in_arrival_order(cls, cfg, obs, topic, rt, prime)
    else:
        ticks = [t for t in ticks if t > from_s + 1e-9]
        pub = replay_service(cls, cfg, {n: obs.of(n) for n in cls.INPUTS}, ticks, rt, prime)
    return [m for t, m in pub if t == topic]
