"""Run one service under the lockstep or the realtime clock, with the same service code.

A service is a :class:`Service` subclass: it names the topics it reads and writes, stores what
it receives in :meth:`Service.on_message`, and produces its outputs in :meth:`Service.step`.
:class:`Runner` owns the bus; it decodes, validates and dispatches each message on Zenoh's
receive thread as it arrives (one lock keeps that and the main thread's realtime timers apart).

Lockstep (the harness is the clock, ``docs/architecture.md``): for tick ``k`` at ``t_k`` a
service steps once it has the tick and the ``done(k)`` of every service in ``SAME_TICK`` and
the ``done(k-1)`` of every service in ``PREV_TICK``; then it publishes its outputs, releases
any messages the fault layer holds until ``t_k``, and publishes its own ``done(k)``. The harness
issues ``k+1`` when every service is done with ``k``. Waiting explicitly for the producers'
``done`` (which leaves the producer after its data, on the same link) makes each step see the
same inputs on every run, whatever the thread timing.

Realtime: ``t`` is the wall clock since the run's epoch (``time.monotonic`` is system-wide).
A service steps when its ``REALTIME_TRIGGER`` topic delivers a message, or every
``REALTIME_PERIOD_S`` (offset by :meth:`Service.realtime_phase_s`) when it has no trigger (the
acquisition device's buffers are the heartbeat; the plant integrates on its own 5 ms timer).
t = 0 comes from the harness's time beacons, each one that arrived faster than all before it.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import logging
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Generic, Literal, TypeVar

import numpy as np

from shared.bus import Bus, BusConfig, TopicPublisher
from shared.config import ConfigError, from_mapping, load_yaml, require
from shared.plausibility import (
    IntakeGate,
    SeqWindow,
    beacon_plausible,
    done_code,
    future_dated,
    tick_plausible,
    track_plausible,
)
from shared.protocol import (
    TOPICS,
    TOPICS_BY_ID,
    ClockTick,
    DecodeError,
    Done,
    Message,
    decode,
    done_key,
)

log = logging.getLogger(__name__)

C = TypeVar("C")
PROXY_DONE_SEQ = 0xFFFFFFFF
"""``seq`` of a Done the launcher publishes for a service that is down (docs/faults.md; a
service's own Done for tick k has ``seq = k``). Its counts are the last the dead service
announced; messages it put that died with it in flight will never come, so a reader takes
them as arrived instead of waiting for them (a SIGKILL between a put and its delivery stalled
lockstep)."""
_TICK_TAG = "\x00tick"
_DONE_TAG = "\x00done:"


STEP_CPU_SAMPLE = 8
"""A service's ``step_cpu_s`` is measured on one step in this many (see :class:`Runner`)."""

TRACE_ENV = "HIL_TRACE"
TRACE_LEN = 4096


def new_trace() -> deque[tuple[float, int]] | None:
    """A bounded record of ``(time.monotonic(), sequence number)`` pairs when the environment
    variable ``HIL_TRACE`` is set, else None. The acquisition (buffers published) and the
    plant (commands received, by ``fix_seq``) keep one and answer it in their status, so that
    ``hil bench`` can measure the sense-to-actuate latency (the monotonic clock is system-wide).
    """
    return deque(maxlen=TRACE_LEN) if os.environ.get(TRACE_ENV) else None


@dataclass(frozen=True)
class RuntimeConfig:
    """How a service is clocked.

    ``epoch_monotonic`` is the ``time.monotonic()`` value of t = 0 in realtime; 0 means "take it
    from the harness's first tick" (``start: first_tick``) or "now" (``start: immediately``,
    for services run without the harness, e.g. in containers). ``seed`` seeds the service's
    random generator (each service derives its own stream from it).

    ``start_tick``, ``taken_base``, ``put_base``: set by the launcher for a service restarted
    in a lockstep run (``docs/faults.md``). It rejoins at tick ``start_tick`` and does not wait
    for dones of earlier ticks; ``taken_base`` is, per input topic, how many messages were put
    before it subscribed (what the producers' dones already count); ``put_base`` is, per
    output topic, the put count and last sequence number of its predecessor, which it
    continues.
    """

    clock: Literal["lockstep", "realtime"] = "lockstep"
    dt_s: float = 0.05
    epoch_monotonic: float = 0.0
    seed: int = 0
    start: Literal["first_tick", "immediately"] = "first_tick"
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    start_tick: int = 0
    taken_base: tuple[tuple[str, int], ...] = ()
    put_base: tuple[tuple[str, int, int], ...] = ()

    def __post_init__(self) -> None:
        require(0 < self.dt_s <= 1.0, "dt_s", "must be in (0, 1] s")
        require(self.seed >= 0, "seed", "must be non-negative")
        require(self.start_tick >= 0, "start_tick", "must be >= 0")
        for name, *_ in (*self.taken_base, *self.put_base):
            require(name in TOPICS, "taken_base/put_base", f"unknown topic {name!r}")


class Service(Generic[C]):
    """Base class of the six services: declare topics and dependencies, implement the hooks."""

    NAME: ClassVar[str] = ""
    INPUTS: ClassVar[tuple[str, ...]] = ()
    OUTPUTS: ClassVar[tuple[str, ...]] = ()
    SAME_TICK: ClassVar[tuple[str, ...]] = ()
    PREV_TICK: ClassVar[tuple[str, ...]] = ()
    REALTIME_TRIGGER: ClassVar[str | None] = None
    REALTIME_PERIOD_S: ClassVar[float] = 0.05
    # Realtime, trigger-driven: also step when no trigger came for this long (a watchdog
    # must see time pass when its input stops).
    REALTIME_IDLE_S: ClassVar[float | None] = None
    CONFIG: ClassVar[type]

    def __init__(self, cfg: C, runtime: RuntimeConfig, out: Outputs) -> None:
        self.cfg = cfg
        self.runtime = runtime
        self.out = out

    def on_message(self, topic: str, msg: Message) -> None:
        """Store an input (called on the main thread, in arrival order)."""

    def step(self, t_s: float, k: int) -> None:
        """Produce this step's outputs with ``self.out.publish``."""

    def status(self) -> dict[str, Any]:
        """Service-specific counters added to the status answer."""
        return {}

    def unusable(self, topic: str, msg: Message) -> str | None:
        """``"unusable"`` when a decoded input is valid on the wire but not for this service
        (e.g. a buffer with another channel count than configured), else None. It is then
        refused and counted before :meth:`on_message` sees it."""
        return None

    def realtime_phase_s(self) -> float:
        """Realtime, timer-driven: offset of this service's timer from the period grid."""
        return 0.0

    def close(self) -> None:
        """Release what the service holds outside the bus (called once, when it stops)."""

    @classmethod
    def takes_tick_from_dones(cls, clock: str) -> bool:
        """True when, under ``clock``, this service does not subscribe to ``clock/tick`` but
        takes tick k from its same-tick upstreams' done(k) (lockstep, SAME_TICK not empty)."""
        return clock == "lockstep" and bool(cls.SAME_TICK)


class Outputs:
    """The publishers of a service, by topic name; only declared outputs can be published."""

    def __init__(self, bus: Bus, names: Sequence[str]) -> None:
        self._pubs: dict[str, TopicPublisher] = {n: bus.publisher(TOPICS[n]) for n in names}
        self._counters = bus.counters
        self.vehicle = bus.cfg.vehicle

    def count_deadline_miss(self) -> None:
        """Count a step that could not produce its output in time (status
        ``deadline_misses``), e.g. a bridged device that did not answer."""
        self._counters.deadline_misses += 1

    def put_counts(self) -> tuple[list[int], list[int]]:
        """Topic ids and cumulative wire counts of every output (for :class:`Done`)."""
        pubs = list(self._pubs.values())
        return [p.topic.id for p in pubs], [p.put_count for p in pubs]

    def publish(self, topic: str, msg: Message) -> Message:
        try:
            pub = self._pubs[topic]
        except KeyError:
            raise KeyError(f"topic {topic!r} is not a declared output") from None
        return pub.publish(msg)


class LockstepBarrier:
    """When a lockstep service may step tick k (see the module docstring): the tick it waits
    for, the last done of each upstream, and how many messages of each input it has taken
    against the put counts those dones announce. Bookkeeping only: the :class:`Runner`
    decodes, refuses, steps and publishes; this decides, and builds the Done it publishes.

    Attributes
    ----------
    tick : ClockTick or None
        The latest tick accepted (the harness's, or taken from the same-tick upstreams' dones).
    stepped : int
        The last tick stepped, -1 before the first.
    dones : dict of str to Done or None
        The last done accepted from each SAME_TICK and PREV_TICK upstream.
    taken : dict of int to int
        Per input topic id, the messages taken (counted on arrival, whatever they hold).
    tick_from_dones : bool
        Tick k is taken from the same-tick upstreams' done(k) (see
        :meth:`Service.takes_tick_from_dones`), not from the harness.
    """

    def __init__(self, service_cls: type[Service[Any]], runtime: RuntimeConfig) -> None:
        self._same_tick = service_cls.SAME_TICK
        self._prev_tick = service_cls.PREV_TICK
        self._start_tick = runtime.start_tick
        self._dt_s = runtime.dt_s
        self.dones: dict[str, Done | None] = {
            s: None for s in (*service_cls.SAME_TICK, *service_cls.PREV_TICK)
        }
        self.taken: dict[int, int] = {TOPICS[n].id: 0 for n in service_cls.INPUTS}
        for name, count in runtime.taken_base:  # a restarted service rejoining (faults.md)
            if TOPICS[name].id in self.taken:
                self.taken[TOPICS[name].id] = count
        self.tick: ClockTick | None = None
        self.stepped = -1
        # In lockstep a service with same-tick upstreams takes tick k from their done(k) (which
        # cannot exist before the harness issued k), so it does not need the tick itself: four
        # of the six services skip a message per tick, and the tick's fan-out no longer wakes
        # them while ship and plant, the first to step, need the CPU (docs/performance.md).
        self.tick_from_dones = service_cls.takes_tick_from_dones(runtime.clock)

    def next_tick(self) -> int:
        """The tick this service steps next."""
        return max(self.stepped + 1, self._start_tick)

    def take(self, topic: str) -> None:
        """Count one message of input ``topic`` as taken."""
        self.taken[TOPICS[topic].id] += 1

    def accept_tick(self, tick: ClockTick, expected: int) -> str | None:
        """Take the harness's ``tick`` when plausible for the tick ``expected`` next: None,
        else the reject code (``""``: the tick already waited for, again; not counted)."""
        code = tick_plausible(tick.tick, tick.t_s, self._dt_s, expected)
        if code is None and self.tick is not None and tick.tick <= self.tick.tick:
            code = ""  # the tick already waited for, again
        if code is None:
            self.tick = tick
        return code

    def accept_done(self, who: str, done: Done, max_tick: int) -> str | None:
        """Take ``who``'s ``done`` unless implausible (``max_tick``: the latest tick it may be
        for): None, else the reject code (``""``: a repeat, not counted)."""
        code = done_code(who, done, self.dones[who], max_tick, self._dt_s)
        if code is not None:
            return code
        self.dones[who] = done
        if done.seq == PROXY_DONE_SEQ:
            for tid, count in done.counts().items():  # what died in flight will not come
                if tid in self.taken and self.taken[tid] < count:
                    self.taken[tid] = count
        if self.tick_from_dones:
            self._tick_from_upstream()
        return None

    def _tick_from_upstream(self) -> None:
        """Tick k (and t_k) once every same-tick upstream has announced done(k)."""
        first: Done | None = None
        for s in self._same_tick:
            d = self.dones[s]
            if d is None:
                return
            if first is None or d.tick < first.tick:
                first = d
        if first is not None and (self.tick is None or first.tick > self.tick.tick):
            self.tick = ClockTick(seq=0, t_s=first.t_s, tick=first.tick, dt_s=self._dt_s)

    def ready(self) -> bool:
        """The tick is new, and every upstream has announced its done for it (a PREV_TICK
        upstream: for the tick before) and all it counts has been taken."""
        tick = self.tick
        if tick is None or tick.tick <= self.stepped:
            return False
        k = tick.tick
        for names, need in ((self._same_tick, k), (self._prev_tick, k - 1)):
            for s in names:
                if need < self._start_tick:  # before this process joined the run
                    continue
                done = self.dones[s]
                if done is None or done.tick < need:
                    return False
                for tid, count in done.counts().items():
                    if self.taken.get(tid, count) < count:
                        return False  # its data is still on the way
        return True

    def waiting_for(self) -> dict[str, int]:
        """Per input topic whose messages have not all come, the count the upstreams' dones
        claim (empty when nothing is missing). Answered in the status, so that the harness
        can tell a stall on data that was never put (a done whose counts lie) from a slow
        service (hil/trust/guard.py, :func:`~hil.trust.guard.count_lies`)."""
        out: dict[str, int] = {}
        for d in list(self.dones.values()):
            if d is None:
                continue
            for tid, count in d.counts().items():
                if self.taken.get(tid, count) < count:
                    name = TOPICS_BY_ID[tid].name
                    out[name] = max(out.get(name, 0), count)
        return out

    def stepped_to(self, k: int) -> None:
        """Tick ``k`` has been stepped: record it and forget what was taken beyond the dones'
        counts (:meth:`_clamp_taken`)."""
        self.stepped = k
        self._clamp_taken()

    def _clamp_taken(self) -> None:
        """After a lockstep step: no producer can have put more than its done counts (its
        next messages need the next tick, which needs this service's done), so anything
        taken beyond that was forged. Forgetting it keeps a flood that has stopped from
        letting this service step ahead of its data for the rest of the run."""
        for d in self.dones.values():
            if d is None:
                continue
            for tid, count in d.counts().items():
                if self.taken.get(tid, 0) > count:
                    self.taken[tid] = count

    @staticmethod
    def done(k: int, t_s: float, topic_ids: list[int], put_counts: list[int]) -> Done:
        """This service's done(k): the cumulative put count of each of its outputs."""
        return Done(
            seq=k,
            t_s=t_s,
            tick=k,
            n_topics=len(topic_ids),
            topic_ids=np.array(topic_ids, np.uint32),
            put_counts=np.array(put_counts, np.uint32),
        )


class RealtimeClock:
    """Realtime: the run's t = 0 (``epoch``) on this host's ``time.monotonic()``.

    Given (``RuntimeConfig.epoch_monotonic``), this process's start (``start: immediately``),
    or taken from the harness's time beacons (``start: first_tick``, :meth:`take_beacon`);
    None until known.
    """

    def __init__(self, runtime: RuntimeConfig) -> None:
        self.epoch: float | None = runtime.epoch_monotonic or None
        self._from_beacons = self.epoch is None and runtime.start == "first_tick"
        if runtime.clock == "realtime" and runtime.start == "immediately" and self.epoch is None:
            self.epoch = time.monotonic()
        # The epoch first established: beacons are bounded against it, not against the
        # latest estimate, so forged beacons cannot walk t = 0 step by step.
        self._epoch0 = self.epoch

    def now(self) -> float:
        """Time on the run's clock, s (before the epoch is known: since the monotonic zero)."""
        return time.monotonic() - (self.epoch or 0.0)

    def take_beacon(self, t_s: float) -> str | None:
        """A time beacon saying "now is ``t_s``": None when taken, else its reject code.

        The launcher's time beacons (one a second): each one that came faster than any before
        moves t = 0 to match (a minimum-delay filter), so one beacon delayed by a stall does
        not skew this service's clock against the others' for the whole run (the
        acquisition's lag is only 5 ms). A beacon that would move an established epoch by
        more than a bound is refused.
        """
        now = time.monotonic()
        code = beacon_plausible(self._epoch0, now, t_s)
        if code:
            return code
        est = now - t_s
        if self.epoch is None or (self._from_beacons and est < self.epoch):
            self.epoch = est
        if self._epoch0 is None:
            self._epoch0 = self.epoch
        return None


@dataclass
class _Timer:
    """Realtime, timer-driven: the period, the due time (run's clock) and number of the next
    step."""

    period_s: float
    next_due_s: float
    k: int = 0


class Runner:
    """Main loop of one service process (see the module docstring).

    The lockstep bookkeeping is its :attr:`barrier` (:class:`LockstepBarrier`), the realtime
    epoch its :attr:`clock` (:class:`RealtimeClock`).
    """

    def __init__(
        self,
        service_cls: type[Service[Any]],
        cfg: Any,
        bus_cfg: BusConfig,
        runtime: RuntimeConfig,
        bus_setup: Callable[[Bus], None] | None = None,
        bus: Bus | None = None,
        lock: AbstractContextManager[Any] | None = None,
    ) -> None:
        # ``bus`` and ``lock``: given by a process group (shared/group.py), whose services share
        # one session, in-memory links and one lock; by default this runner's own.
        self.cls = service_cls
        self.runtime = runtime
        own_bus = bus is None
        self.bus = Bus(bus_cfg, service_cls.NAME) if bus is None else bus
        try:
            if bus_setup is not None:
                bus_setup(self.bus)
            self.out = Outputs(self.bus, service_cls.OUTPUTS)
            self.service = service_cls(cfg, runtime, self.out)
        except BaseException:
            # An open session keeps Zenoh's threads (and the process) alive: a service that
            # cannot start must close it, or it hangs instead of exiting (issue 13). A group's
            # shared session is its owner's to close.
            if own_bus:
                self.bus.close()
            raise
        self.stop = threading.Event()
        self.barrier = LockstepBarrier(service_cls, runtime)
        self._seq: dict[str, SeqWindow] = {n: SeqWindow() for n in service_cls.INPUTS}
        self._gates: dict[str, IntakeGate] = {}
        for name, count, seq in runtime.put_base:
            if name in service_cls.OUTPUTS:
                self.bus.publisher(TOPICS[name]).resume(count, seq)
        self._last_step_s = 0.0
        self._cpu0 = time.process_time()
        # CPU seconds of this thread inside the service's own step (its cores and its
        # publishing), beside the process's cpu_s: the rest is the runtime's intake
        # (decode, checks, barrier) and the process's other threads (hil bench's breakdown).
        # Measured on every STEP_CPU_SAMPLE-th step and scaled: time.thread_time is a system
        # call costing ~9 us on these VMs, a tenth of a small service's step.
        self._step_cpu_s = 0.0
        self._steps = 0
        self._expect: dict[str, type[Message]] = {n: TOPICS[n].message for n in service_cls.INPUTS}
        prefix, vehicle = bus_cfg.prefix, bus_cfg.vehicle
        self.clock = RealtimeClock(runtime)
        self._done_key = done_key(prefix, vehicle, service_cls.NAME)
        self._tick_key = TOPICS["tick"].key(prefix, bus_cfg.topic_vehicle("tick"))
        self.bus.status_extra = self._status
        # Messages are handled on Zenoh's receive thread as they arrive (Bus.subscribe_direct);
        # the main thread runs the realtime timers. The lock keeps the two from interleaving
        # inside the service. Everything above is set before the first message can arrive.
        self._lock: AbstractContextManager[Any] = threading.Lock() if lock is None else lock
        # In a fleet the tick and the ship's topics are read under the fleet's shared id
        # (docs/fleet.md); with one vehicle that id is the vehicle's own.
        subs = [(TOPICS[n].key(prefix, bus_cfg.topic_vehicle(n)), n) for n in service_cls.INPUTS]
        if not self.barrier.tick_from_dones:
            subs.append((self._tick_key, _TICK_TAG))
        if runtime.clock == "lockstep":
            subs += [
                (done_key(prefix, bus_cfg.service_vehicle(s), s), _DONE_TAG + s)
                for s in self.barrier.dones
            ]
        for key, tag in subs:
            self.bus.subscribe_direct(key, tag, self._deliver)

    @property
    def epoch(self) -> float | None:
        """Realtime: ``time.monotonic()`` of the run's t = 0, None while unknown."""
        return self.clock.epoch

    def _status(self) -> dict[str, Any]:
        return {
            "tick": self.barrier.stepped,
            "clock": self.runtime.clock,
            "cpu_s": time.process_time() - self._cpu0,
            "step_cpu_s": self._step_cpu_s,
            "steps": self._steps,
            "epoch_monotonic": self.epoch,
            # Realtime: this service's time on the run's clock when it answered. Host-free
            # (monotonic clocks differ between hosts): the clock master and `hil monitor`
            # compare it with their own clock (docs/protocol.md, "The run's epoch").
            "t_now_s": (
                self._now() if self.runtime.clock == "realtime" and self.epoch is not None else None
            ),
            **self.service.status(),
            # Only while some input is missing: the answer of a service that waits for
            # nothing is unchanged.
            **({"waiting_for": waiting} if (waiting := self.barrier.waiting_for()) else {}),
        }

    # -- dispatch -----------------------------------------------------------------------------
    def _deliver(self, tag: str, payload: bytes) -> None:
        """One received message (on Zenoh's receive thread): handle it, then step if ready."""
        if self.stop.is_set():
            return
        gate = self._gates.get(tag)
        if gate is None:
            gate = self._gates[tag] = IntakeGate()
        if not gate.allow(time.monotonic()):
            self._drop_flooded(tag)
            return
        try:
            with self._lock:
                self._handle(tag, payload)
                if self.runtime.clock == "lockstep":
                    self._lockstep_advance()
        except Exception as exc:  # never let one message end this session's deliveries
            log.exception("%s: failed on a message tagged %r", self.cls.NAME, tag)
            self.bus.reject(tag.lstrip("\x00"), "runtime_error", f"{type(exc).__name__}: {exc}")

    def _drop_flooded(self, tag: str) -> None:
        """A message beyond its input's intake rate: dropped undecoded and counted. A data
        message still counts as taken (its producer's done counts it), so a dropped genuine
        one never stalls lockstep; the barrier forgets the excess after the step."""
        with self._lock:
            if tag in TOPICS:
                self.barrier.take(tag)
            self.bus.reject(tag.lstrip("\x00"), "flood")

    def _handle(self, tag: str, payload: bytes) -> None:
        if tag == _TICK_TAG:
            self._handle_tick(payload)
            return
        if tag.startswith(_DONE_TAG):
            self._handle_done(tag[len(_DONE_TAG) :], payload)
            return
        # Counted before any check: the producer's done counts what it put, whatever arrives.
        self.barrier.take(tag)
        try:
            msg = decode(payload, self._expect[tag])
        except DecodeError as exc:
            self.bus.reject(tag, "malformed", str(exc))
            return
        code = self._implausible(tag, msg)
        if code:
            self.bus.reject(tag, code, f"seq {msg.seq}, t_s {msg.t_s!r}")
            return
        self.bus.counters.received[tag] += 1
        try:
            self.service.on_message(tag, msg)
        except Exception as exc:  # a bad-but-decodable message must not kill the service
            log.exception("%s: handler failed on %s", self.cls.NAME, tag)
            self.bus.reject(tag, "handler_error", f"{type(exc).__name__}: {exc}")
            return
        realtime = self.runtime.clock == "realtime"
        if realtime and tag == self.cls.REALTIME_TRIGGER and self.epoch is not None:
            self._step(self._now(), -1)

    def _present_s(self) -> float | None:
        """The receiver's present (shared/plausibility.py): t of the tick it waits for in
        lockstep, the time since the epoch in realtime (None before the epoch is known)."""
        if self.runtime.clock == "lockstep":
            return (self._next_tick() + 1) * self.runtime.dt_s  # a period of slack: t_{k+1}
        return None if self.epoch is None else self._now()

    def _next_tick(self) -> int:
        """The lockstep tick this service steps next."""
        return self.barrier.next_tick()

    def _done_bound(self) -> int:
        """The latest tick a done may be for: the tick this service steps next (a service the
        barrier waits for is never more than that behind its producers)."""
        return self._next_tick()

    def _implausible(self, tag: str, msg: Message) -> str | None:
        """Reject code of a decoded input that cannot be genuine or cannot be used, or None."""
        present = self._present_s()
        if future_dated(msg.t_s, present):
            return "future_dated"
        track = getattr(msg, "track", None)
        if isinstance(track, np.ndarray) and not track_plausible(track, msg.t_s):
            return "track_future"
        if not self._seq[tag].accept(msg.seq, msg.t_s, present):
            return "seq_window"
        return self.service.unusable(tag, msg)

    def _handle_tick(self, payload: bytes) -> None:
        try:
            tick = decode(payload, ClockTick)
        except DecodeError as exc:
            self.bus.reject("tick", "malformed", str(exc))
            return
        if self.runtime.clock == "realtime":  # a time beacon (RealtimeClock.take_beacon)
            code = self.clock.take_beacon(tick.t_s)
            if code:
                self.bus.reject("tick", code, f"beacon t_s {tick.t_s!r}")
                return
            self.bus.counters.received["tick"] += 1
            return
        expected = self._next_tick()
        code = self.barrier.accept_tick(tick, expected)
        if code:
            self.bus.reject("tick", code, f"tick {tick.tick}, expected {expected}")
        if code is not None:
            return
        self.bus.counters.received["tick"] += 1

    def _handle_done(self, who: str, payload: bytes) -> None:
        try:
            done = decode(payload, Done)
        except DecodeError as exc:
            self.bus.reject(f"done/{who}", "malformed", str(exc))
            return
        code = self.barrier.accept_done(who, done, self._done_bound())
        if code:
            detail = f"done tick {done.tick}, counts {done.counts()}"
            self.bus.reject(f"done/{who}", code, detail)

    def _step(self, t_s: float, k: int) -> None:
        self.bus.now_s = self._last_step_s = t_s  # the fault layer's send time
        sampled = self._steps % STEP_CPU_SAMPLE == 0
        c0 = time.thread_time() if sampled else 0.0
        try:
            self.service.step(t_s, k)
        except Exception:
            log.exception("%s: step failed at t=%.3f s", self.cls.NAME, t_s)
            self.bus.counters.extra["step_errors"] = (
                self.bus.counters.extra.get("step_errors", 0) + 1
            )
        if sampled:
            self._step_cpu_s += (time.thread_time() - c0) * STEP_CPU_SAMPLE
        self._steps += 1

    def _lockstep_advance(self) -> None:
        barrier = self.barrier
        while barrier.ready():
            assert barrier.tick is not None
            k, t_s = barrier.tick.tick, barrier.tick.t_s
            self._step(t_s, k)
            barrier.stepped_to(k)
            if self.bus.flush is not None:
                self.bus.flush(t_s)
            done = barrier.done(k, t_s, *self.out.put_counts())
            self.bus.put_key(self._done_key, done.encode())

    # -- realtime -----------------------------------------------------------------------------
    def _now(self) -> float:
        return self.clock.now()

    def _realtime_housekeeping(self) -> float:
        """Realtime: the idle step of a trigger-driven service, and the fault layer's due
        messages (wall time). Returns how long the main loop may wait for input."""
        now = self._now()
        wait = 0.2
        idle = self.cls.REALTIME_IDLE_S
        if idle is not None and self.cls.REALTIME_TRIGGER is not None:
            if now - self._last_step_s >= idle:
                self._step(now, -1)
            wait = min(wait, max(self._last_step_s + idle - now, 0.0))
        if self.bus.flush is not None:
            self.bus.flush(now)
            due = self.bus.next_due() if self.bus.next_due is not None else None
            if due is not None:
                wait = min(wait, max(due - now, 0.0))
        return wait

    def _fire_timer(self, timer: _Timer) -> float:
        """Realtime, timer-driven: step when due (one that fell behind is counted as a
        deadline miss, and the timer starts over from now instead of bursting). Returns how
        long until the next step is due."""
        now = self._now()
        if now >= timer.next_due_s:
            self._step(max(now, 0.0), timer.k)
            if self.bus.flush is not None:
                self.bus.flush(now)
            timer.k += 1
            timer.next_due_s = max(timer.next_due_s + timer.period_s, 0.0)
            if timer.next_due_s < now - timer.period_s:  # fell behind: count it, do not burst
                self.bus.counters.deadline_misses += 1
                timer.next_due_s = now + timer.period_s
        return max(timer.next_due_s - self._now(), 0.0)

    def _run_realtime(self) -> None:
        """The realtime main loop, until :attr:`stop`: the timer of a service without a
        trigger, the idle step and the fault layer's due messages once the epoch is known."""
        timer = None
        if self.cls.REALTIME_TRIGGER is None:
            timer = _Timer(self.cls.REALTIME_PERIOD_S, self.service.realtime_phase_s())
        t_wait0 = time.monotonic()
        next_wait_log = t_wait0
        if self.runtime.start == "immediately":
            log.warning(
                "%s: bench mode (start: immediately): t = 0 is this process's own start, "
                "not the run's epoch; other services will disagree",
                self.cls.NAME,
            )
        while not self.stop.is_set():
            if self.epoch is not None:
                with self._lock:
                    timeout = 0.2 if timer is None else min(0.2, self._fire_timer(timer))
                    timeout = min(timeout, self._realtime_housekeeping())
            else:
                timeout = 0.005  # waiting for the clock master's first beacon (Zenoh's thread)
                t_wait = time.monotonic()
                if t_wait >= next_wait_log:
                    waited = t_wait - t_wait0
                    log.info(
                        "%s waiting for the clock master's time beacon on %s (%.0f s)",
                        self.cls.NAME,
                        self._tick_key,
                        waited,
                    )
                    next_wait_log = t_wait + 10.0
            if timeout > 0:
                self.stop.wait(timeout)

    # -- loop ---------------------------------------------------------------------------------
    def run(self) -> None:
        """Serve until :attr:`stop` is set (by SIGTERM/SIGINT or a caller).

        Messages are handled as they arrive on Zenoh's thread (:meth:`_deliver`), lockstep
        steps too; in realtime this thread runs the timer, the idle step and the fault
        layer's due messages (:meth:`_run_realtime`)."""
        self._cpu0 = time.process_time()
        self.bus.announce()
        log.info("%s up (%s clock)", self.cls.NAME, self.runtime.clock)
        if self.runtime.clock != "lockstep":
            self._run_realtime()
            return
        while not self.stop.is_set():
            self.stop.wait(0.2)

    def close(self) -> None:
        try:
            self.service.close()
        finally:
            self.bus.close()


def _parse_args(name: str, argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog=f"python -m services.{name}",
        description=(
            f"The {name} service of the AUV HIL emulator. Normally started by `hil run`; "
            "run it by hand (or in a container) to replace one piece of an emulation. "
            "Every option can also be given as an environment variable (in brackets); "
            "options win over the environment, which wins over the config file."
        ),
    )
    env = os.environ.get
    p.add_argument(
        "--config",
        default=env("HIL_CONFIG"),
        help="YAML/JSON file with sections 'service', 'bus', 'runtime', 'faults' (all optional)"
        " [HIL_CONFIG]",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[e for e in (env("HIL_CONNECT") or "").split(",") if e],
        help="Zenoh locator to connect to, e.g. tcp/127.0.0.1:7447 [HIL_CONNECT, comma-separated]",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=[e for e in (env("HIL_LISTEN") or "").split(",") if e],
        help="Zenoh locator to listen on [HIL_LISTEN]",
    )
    p.add_argument(
        "--mode", choices=["peer", "client"], default=env("HIL_MODE"), help="Zenoh mode [HIL_MODE]"
    )
    p.add_argument(
        "--clock",
        choices=["lockstep", "realtime"],
        default=env("HIL_CLOCK"),
        help="clock mode [HIL_CLOCK]",
    )
    p.add_argument(
        "--start",
        choices=["first_tick", "immediately"],
        default=env("HIL_START"),
        help="realtime: take t = 0 from the clock master's beacons (first_tick, the default: "
        "`hil run` or `python -m services.clock`), or from this process's own start "
        "(immediately: a bench mode for one service alone) [HIL_START]",
    )
    p.add_argument(
        "--keys",
        default=env("HIL_KEYS"),
        metavar="DIR",
        help="--secure: mutual TLS with DIR/ca.pem and DIR/NAME.pem + DIR/NAME.key, enforcing "
        "DIR/acl.json (made by `hil keys init`); every endpoint must be tls/ [HIL_KEYS]",
    )
    p.add_argument("--prefix", default=env("HIL_PREFIX"), help="key prefix [HIL_PREFIX]")
    p.add_argument("--vehicle", default=env("HIL_VEHICLE"), help="vehicle id [HIL_VEHICLE]")
    # A string default goes through type=int too, so a bad HIL_SEED is an argparse error.
    p.add_argument(
        "--seed", type=int, default=env("HIL_SEED") or None, help="random seed [HIL_SEED]"
    )
    return p.parse_args(argv)


def _die_with_parent() -> None:
    """When started by the launcher, ask the kernel to SIGTERM us if the launcher dies."""
    parent = os.environ.get("HIL_PARENT_PID")
    if not parent or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != int(parent):  # the launcher died before prctl took effect
        sys.exit(1)


def _load_service_config(
    service_cls: type[Service[Any]], args: argparse.Namespace
) -> tuple[BusConfig, RuntimeConfig, Any, Any]:
    """The bus, runtime, service and faults sections of a service process: the config file
    (``--config``), overridden by the options (and their environment variables).

    Raises
    ------
    ConfigError
        Naming the file, the dotted key and the reason.
    """
    data: dict[str, Any] = {}
    where = "<defaults>"
    if args.config:
        where = args.config
        data = dict(load_yaml(args.config))
    unknown = set(data) - {"service", "bus", "runtime", "faults"}
    if unknown:
        raise ConfigError(where, ", ".join(sorted(unknown)), "unknown section")
    bus_data = dict(data.get("bus") or {})
    if args.connect:
        bus_data["connect"] = args.connect
    if args.listen:
        bus_data["listen"] = args.listen
    if args.mode:
        bus_data["mode"] = args.mode
    if args.prefix:
        bus_data["prefix"] = args.prefix
    if args.vehicle:
        bus_data["vehicle"] = args.vehicle
    if args.keys:
        bus_data["security"] = keys_security(args.keys, service_cls.NAME)
    rt_data = dict(data.get("runtime") or {})
    if args.clock:
        rt_data["clock"] = args.clock
    if args.seed is not None:
        rt_data["seed"] = args.seed
    if args.start:
        rt_data["start"] = args.start
    bus_cfg = from_mapping(BusConfig, bus_data, where, "bus")
    runtime = from_mapping(RuntimeConfig, rt_data, where, "runtime")
    cfg: Any = from_mapping(service_cls.CONFIG, data.get("service") or {}, where, "service")
    return bus_cfg, runtime, cfg, data.get("faults")


def _prepare_process(name: str, log_level: str) -> None:
    """Process-wide set-up of a service before its session opens: die with the launcher, a
    short GIL switch interval, logging, and the stop signals blocked."""
    _die_with_parent()
    # Zenoh's receive thread needs the GIL to hand us a sample; with the default 5 ms switch
    # interval a busy main thread delays every delivery by up to that much (ZENOH_NOTES.md).
    sys.setswitchinterval(0.0005)
    logging.basicConfig(
        level=log_level,
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    # Block the stop signals before Zenoh starts its threads, then wait for them with a
    # polling loop: a bare Event().wait() in a handler sometimes never returned (ZENOH_NOTES).
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})


def service_main(
    service_cls: type[Service[Any]],
    argv: Sequence[str] | None = None,
    bus_setup: Callable[[Bus], None] | None = None,
) -> int:
    """Entry point of ``python -m services.<name>``: load config, run until SIGTERM/SIGINT."""
    args = _parse_args(service_cls.NAME, argv)
    try:
        bus_cfg, runtime, cfg, faults = _load_service_config(service_cls, args)
    except ConfigError as exc:
        print(f"{service_cls.NAME}: configuration error: {exc}", file=sys.stderr)
        return 2
    _prepare_process(service_cls.NAME, runtime.log_level)

    def setup(bus: Bus) -> None:
        if faults:
            from shared.faults import install_faults

            install_faults(bus, faults, runtime.seed, runtime.start_tick)
        if bus_setup is not None:
            bus_setup(bus)

    try:
        runner = start_runner(service_cls, cfg, bus_cfg, runtime, setup)
    except Exception as exc:
        print(f"{service_cls.NAME}: cannot start: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    if runner is None:  # stopped by a signal while waiting for the network
        log.info("%s stopped before it was connected", service_cls.NAME)
        return 0

    def wait_signal() -> None:
        signal.sigwait({signal.SIGTERM, signal.SIGINT})
        runner.stop.set()

    threading.Thread(target=wait_signal, daemon=True, name="signals").start()
    try:
        runner.run()
    finally:
        runner.close()
    log.info("%s stopped", service_cls.NAME)
    return 0


def keys_security(keys_dir: str, name: str) -> dict[str, str]:
    """The ``bus.security`` section for identity ``name`` from a key folder (``--keys``)."""
    d = Path(keys_dir)
    acl = d / "acl.json"
    return {
        "ca": str(d / "ca.pem"),
        "cert": str(d / f"{name}.pem"),
        "key": str(d / f"{name}.key"),
        "acl": str(acl) if acl.is_file() else "",
    }


CONNECT_RETRY_S = (0.2, 0.5, 1.0, 2.0)
"""Waits between attempts to open the session while nothing answers (the last one repeats)."""


def start_runner(
    service_cls: type[Service[Any]],
    cfg: Any,
    bus_cfg: BusConfig,
    runtime: RuntimeConfig,
    bus_setup: Callable[[Bus], None] | None = None,
) -> Runner | None:
    """A :class:`Runner`, retrying while its Zenoh session cannot be opened (see
    :func:`open_retrying`); None when a stop signal came first."""
    return open_retrying(
        lambda: Runner(service_cls, cfg, bus_cfg, runtime, bus_setup), service_cls.NAME, bus_cfg
    )


T = TypeVar("T")


def open_retrying(factory: Callable[[], T], name: str, bus_cfg: BusConfig) -> T | None:
    """``factory()``, retried while it cannot open its Zenoh session (a client whose router
    is not up yet fails at once; containers start in any order). Between attempts it waits
    for SIGTERM/SIGINT (which the caller has blocked), so a stop signal ends the wait: then
    None. Any other start-up error is raised at once."""
    import zenoh

    attempt = 0
    while True:
        try:
            return factory()
        except zenoh.ZError as exc:
            where = ", ".join(bus_cfg.connect) or "(no endpoint)"
            if attempt % 20 == 0:
                log.warning(
                    "%s: cannot open a %s session to %s (%s); retrying until it answers",
                    name,
                    bus_cfg.mode,
                    where,
                    exc,
                )
        delay = CONNECT_RETRY_S[min(attempt, len(CONNECT_RETRY_S) - 1)]
        attempt += 1
        if signal.sigtimedwait({signal.SIGTERM, signal.SIGINT}, delay) is not None:
            return None


def write_service_config(
    path: Path, service: Any, bus: BusConfig, runtime: RuntimeConfig, faults: Any = None
) -> None:
    """Write the config file a service process reads (used by the launcher)."""
    from shared.config import to_mapping

    data: dict[str, Any] = {
        "service": to_mapping(service),
        "bus": to_mapping(bus),
        "runtime": to_mapping(runtime),
    }
    if faults:
        data["faults"] = faults
    path.write_text(json.dumps(data, indent=1), encoding="utf-8")
