"""Fault injection: link impairments in the bus layer and the service supervision plan.

Link impairments act on the PUBLISHER side of every topic, inside :class:`shared.bus.Bus`, so
every service gets them without code of its own (``docs/faults.md``):

* ``Bus.send`` hands each encoded message to :meth:`FaultEngine.impair`, which drops it (it is
  then never put on the wire and never counted in the lockstep ``Done``), corrupts it, puts it
  once or twice now, or schedules it for later;
* ``Bus.flush(t)`` (called by the runtime after each step, and in realtime from the main loop)
  releases every scheduled message whose due time is ``<= t``: in lockstep ``t`` is the tick's
  simulated time, so a 120 ms delay arrives at the first tick with ``t >= t_sent + 0.12``,
  deterministically, and is counted in that tick's ``Done``;
* a queryable on ``control_key(prefix, vehicle, "faults")`` lets ``hil fault`` list, set and
  clear impairments of a running emulation.

Every random decision comes from a generator seeded with ``(seed, topic id, incarnation)``,
independent of the service's own generator, and the same number of draws is made for every
message whatever the outcome, so one fault spec and one seed always give the same pattern (and
a sweep over ``drop_p`` drops a growing superset of the same messages).

The spec (:class:`FaultSpec`) is validated strictly with :func:`shared.config.from_mapping`.
:class:`Supervisor` is the launcher's pure plan of service kills and restarts.
"""

from __future__ import annotations

import heapq
import json
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
import numpy.typing as npt

from shared.config import ConfigError, from_mapping, require, to_mapping
from shared.names import SERVICES
from shared.protocol import TOPICS, Topic, control_key

if TYPE_CHECKING:
    import zenoh

    from shared.bus import Bus

log = logging.getLogger(__name__)

EPS_S = 1e-9
"""Tolerance of time comparisons (ticks are k * dt_s in floating point)."""

_SUFFIXES = {t.suffix: t.name for t in TOPICS.values()}
_NOT_IMPAIRABLE = {
    "tick": "it is the lockstep clock itself (the harness publishes it)",
    "data_tx": "an external application publishes it, not a service",
}
COUNT_KEYS = (
    "sent",
    "put",
    "dropped",
    "blackout_dropped",
    "burst_dropped",
    "delayed",
    "duplicated",
    "reordered",
    "corrupted",
)
"""Per-topic fault counters (see :meth:`FaultEngine.status`)."""


def topic_name(ref: str) -> str:
    """The topic name (``fix``) of a topic given by name or key suffix (``loc/fix``).

    A full key (``hil/auv1/loc/fix``) is accepted too. Raises ValueError naming ``ref``.
    """
    if ref in TOPICS:
        return ref
    if ref in _SUFFIXES:
        return _SUFFIXES[ref]
    parts = ref.split("/")
    if len(parts) > 2 and "/".join(parts[2:]) in _SUFFIXES:
        return _SUFFIXES["/".join(parts[2:])]
    known = ", ".join(
        f"{t.name} ({t.suffix})" for t in TOPICS.values() if t.name not in _NOT_IMPAIRABLE
    )
    raise ValueError(f"unknown topic {ref!r}; known topics: {known}")


# ---------------------------------------------------------------------------------------------
# The spec


@dataclass(frozen=True)
class GilbertElliott:
    """Bursty loss: a two-state Markov chain stepped once per message.

    ``p``: P(good -> bad), ``r``: P(bad -> good) per message; ``loss_good``/``loss_bad``: loss
    probability in each state. The mean burst (bad-state run) lasts ``1 / r`` messages and the
    chain spends ``p / (p + r)`` of the time in the bad state. A message is lost or kept
    according to the state it finds; the chain moves after it.
    """

    p: float = 0.05
    r: float = 0.5
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def __post_init__(self) -> None:
        for name in ("p", "r", "loss_good", "loss_bad"):
            v = getattr(self, name)
            require(0.0 <= v <= 1.0, name, f"must be a probability in [0, 1], got {v}")


@dataclass(frozen=True)
class Impairment:
    """What happens to one topic's messages sent in ``[t_from_s, t_to_s)`` (simulated time in
    lockstep, time since the run's epoch in realtime).

    Delay: ``latency_ms`` plus a jitter draw (``jitter``: ``uniform`` on
    ``[-jitter_ms, +jitter_ms]``, ``normal`` with standard deviation ``jitter_ms``,
    ``exponential`` with mean ``jitter_ms``), the total truncated at 0. Unequal delays reorder
    messages unless ``fifo`` (a message never overtakes an earlier one of the same topic).
    Loss: independent drops (``drop_p``), bursts (``burst``) and ``blackouts`` (``[t0, t1)``
    windows in which every message is lost). ``duplicate_p``: the message is put twice.
    ``reorder_p``: the message is held back and put right after the next one of its topic (or
    after ``reorder_max_hold_s`` if none comes). ``corrupt_p``: the payload is damaged
    (``bitflip``: ``corrupt_bits`` random bits anywhere, which the receiver's decoder catches
    only when a checked field is hit, as on a link without a checksum; ``truncate``: cut to a
    random shorter length, which every decoder rejects).
    """

    t_from_s: float = 0.0
    t_to_s: float | None = None
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    jitter: Literal["uniform", "normal", "exponential"] = "uniform"
    fifo: bool = False
    drop_p: float = 0.0
    burst: GilbertElliott | None = None
    blackouts: tuple[tuple[float, float], ...] = ()
    duplicate_p: float = 0.0
    reorder_p: float = 0.0
    reorder_max_hold_s: float = 1.0
    corrupt_p: float = 0.0
    corrupt: Literal["bitflip", "truncate"] = "bitflip"
    corrupt_bits: int = 1

    def __post_init__(self) -> None:
        require(self.t_from_s >= 0, "t_from_s", "must be >= 0")
        require(self.t_to_s is None or self.t_to_s > self.t_from_s, "t_to_s", "must be > t_from_s")
        require(self.latency_ms >= 0, "latency_ms", "must be >= 0")
        require(self.jitter_ms >= 0, "jitter_ms", "must be >= 0")
        for name in ("drop_p", "duplicate_p", "reorder_p", "corrupt_p"):
            v = getattr(self, name)
            require(0.0 <= v <= 1.0, name, f"must be a probability in [0, 1], got {v}")
        for i, (t0, t1) in enumerate(self.blackouts):
            require(
                0 <= t0 < t1,
                f"blackouts[{i}]",
                f"must be [t0, t1) with 0 <= t0 < t1, got {[t0, t1]}",
            )
        require(self.reorder_max_hold_s > 0, "reorder_max_hold_s", "must be > 0")
        require(self.corrupt_bits >= 1, "corrupt_bits", "must be >= 1")

    def active(self, t_s: float) -> bool:
        """Whether a message sent at ``t_s`` is subject to this impairment."""
        return self.t_from_s <= t_s + EPS_S and (self.t_to_s is None or t_s < self.t_to_s - EPS_S)


@dataclass(frozen=True)
class Rule(Impairment):
    """An :class:`Impairment` with its topic, for ``faults.rules`` (several windows per topic)."""

    topic: str = ""


@dataclass(frozen=True)
class ServiceFault:
    """Kills and the restart policy of one service.

    ``kill_at_s``: times at which the launcher SIGKILLs the service (simulated time in
    lockstep, since the epoch in realtime). ``restart``: ``on-failure`` restarts it
    ``restart_delay_s`` after it died (planned kill or crash), at most ``max_restarts`` times;
    ``never`` leaves it down and the run goes on without it. A service that is not listed here
    is not supervised: its death stops the run with an error, as without faults.
    """

    kill_at_s: tuple[float, ...] = ()
    restart: Literal["never", "on-failure"] = "on-failure"
    restart_delay_s: float = 1.0
    max_restarts: int = 10

    def __post_init__(self) -> None:
        require(all(t >= 0 for t in self.kill_at_s), "kill_at_s", "times must be >= 0")
        require(self.restart_delay_s >= 0, "restart_delay_s", "must be >= 0")
        require(self.max_restarts >= 0, "max_restarts", "must be >= 0")


@dataclass(frozen=True)
class FaultSpec:
    """The ``faults`` section of a scenario (``docs/faults.md``).

    ``topics``: one impairment per topic (name like ``buffer`` or key suffix like
    ``acq/buffer``); ``rules``: more, each naming its topic (they combine with ``topics``: the
    delays of the active ones add up, any of them may drop, duplicate, corrupt or hold a
    message); ``services``: kills and restart policies; ``seed``: the fault generator's seed
    (default: the run's seed).
    """

    topics: dict[str, Impairment] = field(default_factory=dict)
    rules: tuple[Rule, ...] = ()
    services: dict[str, ServiceFault] = field(default_factory=dict)
    seed: int | None = None

    def __post_init__(self) -> None:
        for ref in (*self.topics, *(r.topic for r in self.rules)):
            try:
                name = topic_name(ref)
            except ValueError as exc:
                raise ValueError(f"topics: {exc}") from None
            if name in _NOT_IMPAIRABLE:
                raise ValueError(f"topics: {ref!r} cannot be impaired: {_NOT_IMPAIRABLE[name]}")
        for name in self.services:
            require(
                name in SERVICES,
                "services",
                f"unknown service {name!r}; services: {', '.join(SERVICES)}",
            )
        require(self.seed is None or self.seed >= 0, "seed", "must be >= 0")

    def rules_by_topic(self) -> dict[str, list[Impairment]]:
        """Every impairment, by topic name (``topics`` first, then ``rules`` in order)."""
        out: dict[str, list[Impairment]] = {}
        for ref, imp in self.topics.items():
            out.setdefault(topic_name(ref), []).append(imp)
        for rule in self.rules:
            out.setdefault(topic_name(rule.topic), []).append(as_impairment(rule))
        return out

    @property
    def empty(self) -> bool:
        return not (self.topics or self.rules or self.services)


def as_impairment(rule: Impairment) -> Impairment:
    """The plain :class:`Impairment` of a :class:`Rule` (drops its ``topic``)."""
    if type(rule) is Impairment:
        return rule
    data = to_mapping(rule)
    data.pop("topic", None)
    return from_mapping(Impairment, data)


def parse_spec(data: Mapping[str, Any] | FaultSpec | None, where: str = "") -> FaultSpec:
    """A :class:`FaultSpec` from a mapping (strict; errors name ``where`` and the key)."""
    if data is None:
        return FaultSpec()
    if isinstance(data, FaultSpec):
        return data
    return from_mapping(FaultSpec, data, where, "faults")


# ---------------------------------------------------------------------------------------------
# The engine


class Publisher(Protocol):
    """What the engine needs of a :class:`shared.bus.TopicPublisher`."""

    @property
    def topic(self) -> Topic: ...

    def put_raw(self, payload: bytes) -> None: ...


@dataclass
class _TopicState:
    pub: Publisher
    rng: np.random.Generator
    crng: np.random.Generator
    rules: list[Impairment]
    ge_bad: list[bool]
    held: list[tuple[float, bytes]] = field(default_factory=list)
    last_due: float = -math.inf
    last_seq: int = 0
    counts: Counter[str] = field(default_factory=Counter)


_N_DRAWS = 7  # drop, duplicate, reorder, corrupt, jitter, burst loss, burst transition


def _jitter_ms(imp: Impairment, u: float) -> float:
    """A jitter draw (ms) by inversion of ``imp.jitter``'s distribution at ``u`` in [0, 1)."""
    j = imp.jitter_ms
    if j == 0.0:
        return 0.0
    if imp.jitter == "uniform":
        return j * (2.0 * u - 1.0)
    if imp.jitter == "normal":
        # Imported here: tools that only parse impairments (hil fault) load no scipy.
        from scipy.special import ndtri

        return j * float(ndtri(min(max(u, 1e-12), 1.0 - 1e-12)))
    return -j * math.log1p(-u)  # exponential, mean j


def corrupt_payload(
    payload: bytes, mode: Literal["bitflip", "truncate"], bits: int, rng: np.random.Generator
) -> bytes:
    """``payload`` with ``bits`` random bits flipped, or cut to a random shorter length."""
    if mode == "truncate" or len(payload) == 0:
        return payload[: int(rng.integers(0, max(len(payload), 1)))]
    b = bytearray(payload)
    for pos in rng.integers(0, len(b) * 8, size=bits):
        b[int(pos) >> 3] ^= 1 << (int(pos) & 7)
    return bytes(b)


class FaultEngine:
    """Impairs one service's outgoing messages (see the module docstring).

    Parameters
    ----------
    spec : FaultSpec
        The impairments (only the topics this process publishes are ever used).
    seed : int
        The run's seed; the fault generators derive from ``(seed, topic id, incarnation)``.
    incarnation : int
        Distinguishes a restarted process (its start tick), so it does not replay its
        predecessor's fault pattern.
    now : callable
        Current time (the tick's simulated time in lockstep, time since the epoch in realtime),
        or None when unknown, in which case the message's own ``t_s`` is used.
    service : str
        The service this engine belongs to (for live control and logs).
    """

    def __init__(
        self,
        spec: FaultSpec,
        seed: int,
        incarnation: int = 0,
        now: Callable[[], float | None] | None = None,
        service: str = "",
    ) -> None:
        self.spec = spec
        self.seed = spec.seed if spec.seed is not None else seed
        self.incarnation = incarnation
        self.now_fn = now or (lambda: None)
        self.service = service
        self._rules = spec.rules_by_topic()
        self._topics: dict[str, _TopicState] = {}
        self._pending: list[tuple[float, int, str, float, bytes]] = []
        self._order = 0
        self._lock = threading.Lock()
        self.events: list[dict[str, Any]] = []

    # -- sending ------------------------------------------------------------------------------
    def _state(self, pub: Publisher) -> _TopicState:
        st = self._topics.get(pub.topic.name)
        if st is None:
            tid = pub.topic.id
            rules = list(self._rules.get(pub.topic.name, []))
            st = _TopicState(
                pub=pub,
                rng=np.random.default_rng([self.seed, tid, self.incarnation, 0xFA]),
                crng=np.random.default_rng([self.seed, tid, self.incarnation, 0xFB]),
                rules=rules,
                ge_bad=[False] * len(rules),
            )
            self._topics[pub.topic.name] = st
        return st

    def _now(self, t_msg: float) -> float:
        t = self.now_fn()
        return t_msg if t is None else t

    def impair(self, pub: Publisher, payload: bytes, t_msg: float) -> None:
        """Decide the fate of one message (``Bus.impair``)."""
        with self._lock:
            now = self._now(t_msg)
            st = self._state(pub)
            c = st.counts
            c["sent"] += 1
            if len(payload) >= 8:
                st.last_seq = int.from_bytes(payload[4:8], "little")
            active = [(i, r) for i, r in enumerate(st.rules) if r.active(now)]
            if not active:
                self._put(st, payload)
                return
            lost = blackout = burst = False
            dup = hold = False
            delay_ms = 0.0
            fifo = False
            hold_s = 1.0
            corrupt: Impairment | None = None
            for i, r in active:
                u = st.rng.random(_N_DRAWS)
                if any(t0 - EPS_S <= now < t1 - EPS_S for t0, t1 in r.blackouts):
                    blackout = True
                if u[0] < r.drop_p:
                    lost = True
                if r.burst is not None:
                    ge = r.burst
                    bad = st.ge_bad[i]
                    if u[5] < (ge.loss_bad if bad else ge.loss_good):
                        burst = True
                    st.ge_bad[i] = (u[6] >= ge.r) if bad else (u[6] < ge.p)
                if u[1] < r.duplicate_p:
                    dup = True
                if u[2] < r.reorder_p:
                    hold, hold_s = True, r.reorder_max_hold_s
                if u[3] < r.corrupt_p and corrupt is None:
                    corrupt = r
                delay_ms += max(r.latency_ms + _jitter_ms(r, float(u[4])), 0.0)
                fifo = fifo or r.fifo
            if lost or blackout or burst:
                c["dropped"] += 1
                c["blackout_dropped"] += int(blackout)
                c["burst_dropped"] += int(burst and not blackout)
                return
            if corrupt is not None:
                payload = corrupt_payload(payload, corrupt.corrupt, corrupt.corrupt_bits, st.crng)
                c["corrupted"] += 1
            due = now + delay_ms / 1000.0
            if fifo:
                due = max(due, st.last_due)
            st.last_due = max(st.last_due, due)
            c["delayed"] += int(due > now + EPS_S)
            c["duplicated"] += int(dup)
            c["reordered"] += int(hold)
            for _ in range(2 if dup else 1):
                if due <= now + EPS_S:
                    if hold:
                        st.held.append((now + hold_s, payload))
                    else:
                        self._put(st, payload)
                else:
                    self._order += 1
                    heapq.heappush(
                        self._pending,
                        (due, self._order, pub.topic.name, hold_s if hold else 0.0, payload),
                    )

    def _put(self, st: _TopicState, payload: bytes, release_held: bool = True) -> None:
        st.pub.put_raw(payload)
        st.counts["put"] += 1
        if release_held and st.held:
            held, st.held = st.held, []
            for _, p in held:
                st.pub.put_raw(p)
                st.counts["put"] += 1

    def flush(self, t_s: float) -> None:
        """Put every message due at ``t_s`` (``Bus.flush``; lockstep: before ``done``)."""
        with self._lock:
            pend = self._pending
            while pend and pend[0][0] <= t_s + EPS_S:
                due, _, name, hold_s, payload = heapq.heappop(pend)
                st = self._topics[name]
                if hold_s > 0:
                    st.held.append((due + hold_s, payload))
                else:
                    self._put(st, payload)
            for st in self._topics.values():
                if st.held and any(d <= t_s + EPS_S for d, _ in st.held):
                    keep = []
                    for d, p in st.held:
                        if d <= t_s + EPS_S:
                            self._put(st, p, release_held=False)
                        else:
                            keep.append((d, p))
                    st.held = keep

    def next_due(self) -> float | None:
        """When :meth:`flush` next has something to put (None: nothing is waiting)."""
        with self._lock:
            dues = [self._pending[0][0]] if self._pending else []
            dues += [d for st in self._topics.values() for d, _ in st.held]
            return min(dues) if dues else None

    # -- accounting ---------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """Per-topic counters: ``sent`` (handed to the bus), ``put`` (on the wire, duplicates
        included), ``dropped`` (never put; of which ``blackout_dropped``, ``burst_dropped``),
        ``delayed``, ``duplicated``, ``reordered``, ``corrupted``, ``pending`` (still held),
        ``last_seq`` (the sequence number of the last message sent)."""
        with self._lock:
            pending = Counter(name for _, _, name, _, _ in self._pending)
            out: dict[str, Any] = {}
            for name, st in self._topics.items():
                row = {k: int(st.counts.get(k, 0)) for k in COUNT_KEYS}
                row["pending"] = pending.get(name, 0) + len(st.held)
                row["last_seq"] = st.last_seq
                out[name] = row
            return out

    def rules(self) -> dict[str, list[dict[str, Any]]]:
        """The impairments in force, by topic (as mappings)."""
        with self._lock:
            names = set(self._rules) | {n for n, st in self._topics.items() if st.rules}
            return {n: [to_mapping(r) for r in self._current_rules(n)] for n in sorted(names)}

    def _current_rules(self, name: str) -> list[Impairment]:
        st = self._topics.get(name)
        return list(st.rules) if st is not None else list(self._rules.get(name, []))

    # -- live control -------------------------------------------------------------------------
    def set_rules(self, name: str, rules: Sequence[Impairment]) -> None:
        """Replace the impairments of topic ``name`` (bursty-loss state restarts in good)."""
        with self._lock:
            self._rules[name] = list(rules)
            st = self._topics.get(name)
            if st is not None:
                st.rules = list(rules)
                st.ge_bad = [False] * len(rules)

    def own_topics(self) -> list[str]:
        """Topics this engine's service publishes."""
        return [t.name for t in TOPICS.values() if t.publisher == self.service]

    def control(self, request: Mapping[str, Any]) -> dict[str, Any]:
        """Answer one live-control request (``hil fault``); see ``docs/faults.md``.

        ``{"op": "list"}``; ``{"op": "set", "topic": T, "impairment": {...}, "add": false}``;
        ``{"op": "clear", "topic": T or null}``. Only the service that publishes ``T`` applies
        a change; every service answers (``applied`` says whether it did).
        """
        op = request.get("op")
        base: dict[str, Any] = {"service": self.service}
        if op == "list":
            mine = self.own_topics()
            rules = self.rules()
            stats = self.status()
            base["topics"] = {
                n: {"rules": rules.get(n, []), "counts": stats.get(n, {})} for n in mine
            }
            base["events"] = list(self.events)
            return base
        if op not in ("set", "clear"):
            return {**base, "error": f"unknown op {op!r} (list, set, clear)"}
        ref = request.get("topic")
        try:
            names = [topic_name(str(ref))] if ref else self.own_topics()
        except ValueError as exc:
            return {**base, "error": str(exc)}
        names = [n for n in names if TOPICS[n].publisher == self.service]
        if not names:
            return {**base, "applied": False}
        if op == "set":
            try:
                imp = from_mapping(
                    Impairment, request.get("impairment") or {}, "hil fault set", "impairment"
                )
            except ConfigError as exc:
                return {**base, "error": str(exc)}
            (name,) = names
            new = [*self._current_rules(name), imp] if request.get("add") else [imp]
            self.set_rules(name, new)
        else:
            for name in names:
                self.set_rules(name, [])
        event = {
            "op": op,
            "topics": names,
            "impairment": request.get("impairment") if op == "set" else None,
            "t_sim_s": self.now_fn(),
            "wall_time": time.time(),
            "wall_iso": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "service": self.service,
        }
        with self._lock:
            self.events.append(event)
        log.warning(
            "%s: fault %s on %s at t_sim = %s s (wall %s): %s",
            self.service,
            op,
            ", ".join(names),
            "?" if event["t_sim_s"] is None else f"{event['t_sim_s']:.3f}",
            event["wall_iso"],
            json.dumps(event["impairment"]),
        )
        return {**base, "applied": True, "event": event, "rules": self.rules()}

    def on_query(self, query: zenoh.Query) -> None:
        """The control queryable's handler (runs on a Zenoh thread)."""
        try:
            raw = query.payload.to_bytes() if query.payload is not None else b"{}"
            request = json.loads(raw or b"{}")
            if not isinstance(request, dict):
                raise ValueError("the request must be a JSON object")
            reply = self.control(request)
        except ValueError as exc:
            reply = {"service": self.service, "error": f"bad request: {exc}"}
        query.reply(query.key_expr, json.dumps(reply).encode())


def install_faults(
    bus: Bus, faults: Mapping[str, Any], seed: int, incarnation: int
) -> FaultEngine:
    """Put a :class:`FaultEngine` between ``bus``'s publishers and Zenoh (``service_main``).

    Every outgoing message then goes through :meth:`FaultEngine.impair` (a pass-through for a
    topic without impairments), the runtime's flushes release delayed ones, the status answer
    gains ``faults`` counters, and the control queryable serves ``hil fault``. ``seed`` is the
    run's seed and ``incarnation`` the tick a restarted service rejoined at (0 for the first
    incarnation; ``RuntimeConfig.start_tick``), so each incarnation draws its own faults.
    """
    spec = parse_spec(faults, f"{bus.name} config")
    engine = FaultEngine(
        spec,
        seed=seed,
        incarnation=incarnation,
        now=lambda: bus.now_s,
        service=bus.name,
    )
    bus.impair = engine.impair
    bus.flush = engine.flush
    bus.next_due = engine.next_due
    bus.fault_status = lambda: {"faults": engine.status(), "fault_events": list(engine.events)}
    bus.serve(control_key(bus.cfg.prefix, bus.cfg.vehicle, "faults"), engine.on_query)
    return engine


# ---------------------------------------------------------------------------------------------
# Service supervision (the launcher's plan; pure, no processes)


class Supervisor:
    """Which service to kill, and which to restart, at each tick (``docs/faults.md``).

    The launcher calls :meth:`kills_due` and :meth:`restarts_due` before each tick, reports
    every death with :meth:`on_death` and every restart with :meth:`on_restart`. While a
    service is :attr:`down`, the launcher stands in for it in lockstep (a proxy ``done``).
    """

    def __init__(self, spec: FaultSpec) -> None:
        self.spec = spec
        self._kills = {n: sorted(sf.kill_at_s) for n, sf in spec.services.items()}
        self.down: dict[str, float | None] = {}
        self.restarts: Counter[str] = Counter()
        self.events: list[dict[str, Any]] = []

    def supervised(self, name: str) -> bool:
        return name in self.spec.services

    def kills_due(self, t_s: float) -> list[str]:
        """Services to kill now (each planned kill is handed out once)."""
        out = []
        for name, times in self._kills.items():
            while times and times[0] <= t_s + EPS_S:
                times.pop(0)
                if name not in self.down and name not in out:
                    out.append(name)
        return out

    def on_death(self, name: str, t_s: float, cause: str) -> None:
        """``name`` died at ``t_s`` (``cause``: ``killed`` or ``exit code N``)."""
        sf = self.spec.services[name]
        restart: float | None = None
        if sf.restart == "on-failure" and self.restarts[name] < sf.max_restarts:
            restart = t_s + sf.restart_delay_s
        self.down[name] = restart
        self.events.append(
            {"t_s": t_s, "service": name, "event": "down", "cause": cause, "restart_at_s": restart}
        )

    def restarts_due(self, t_s: float) -> list[str]:
        return [n for n, t in self.down.items() if t is not None and t <= t_s + EPS_S]

    def on_restart(self, name: str, t_s: float, tick: int) -> None:
        self.down.pop(name, None)
        self.restarts[name] += 1
        self.events.append({"t_s": t_s, "service": name, "event": "restarted", "tick": tick})


# ---------------------------------------------------------------------------------------------
# Accounting for metrics.json


def aggregate_fault_counts(statuses: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, int]]:
    """Sum the ``faults`` counters of service status answers, per topic (every incarnation of
    a restarted service contributes its own status)."""
    out: dict[str, Counter[str]] = {}
    for st in statuses:
        for name, row in (st.get("faults") or {}).items():
            acc = out.setdefault(name, Counter())
            for k in (*COUNT_KEYS, "pending"):
                acc[k] += int(row.get(k, 0))
    return {n: {k: int(c[k]) for k in (*COUNT_KEYS, "pending")} for n, c in sorted(out.items())}


def link_outage_s(t: npt.ArrayLike, in_cone: npt.ArrayLike, link_up: npt.ArrayLike) -> float | None:
    """Time (s) the optical link was down after the first cone arrival.

    Samples hold until the next one (left rectangles, as in :mod:`hil.results.metrics`). None if the
    AUV never reached the cone.
    """
    ts = np.asarray(t, dtype=float)
    inside = np.asarray(in_cone, dtype=bool)
    up = np.asarray(link_up, dtype=bool)
    if ts.size < 2 or not inside.any():
        return None
    i0 = int(np.argmax(inside))
    w = np.diff(ts[i0:])
    return float(np.sum(w[~up[i0:-1]]))
