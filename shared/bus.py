"""The message bus over zenoh-python: sessions, publishers, subscriptions, liveliness, status.

Every service and the launcher talk through :class:`Bus`. It

* opens a Zenoh session with multicast scouting off and only the endpoints it is given (the
  launcher hands out loopback endpoints; a lab network would hand out its own);
* numbers every published message per topic (the header ``seq``) and counts what it publishes;
* delivers received payloads either to a handler on Zenoh's receive thread (the services:
  :meth:`Bus.subscribe_direct`) or into a :class:`queue.SimpleQueue` that never blocks that
  thread (the launcher and the tools: :meth:`Bus.subscribe`); rejects are counted per reason;
* declares the service's liveliness token and answers its status query as JSON;
* passes every outgoing message through the topic's :class:`~shared.faults.Impairment` (if
  any), so fault injection needs no code in the services;
* with a run's keys (:class:`~shared.security.RunAuth`, from the environment the launcher
  gives its children), signs every put and control query with a MAC in the Zenoh attachment
  and refuses what arrives without a valid one before any handler sees it (docs/protocol.md,
  "Message authentication"); the payload bytes are unchanged.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import zenoh

from shared.config import require
from shared.names import SHARED_SERVICES, SHARED_TOPICS
from shared.plausibility import UNTRUSTED_CODES, reject_code
from shared.protocol import (
    Message,
    Topic,
    alive_key,
    run_key,
    status_key,
)
from shared.security import (
    RUN_KEY_FILE_ENV,
    RunAuth,
    SecurityConfig,
    auth_from_environ,
    insecure_endpoints,
    tls_settings,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BusConfig:
    """Where and how to reach the Zenoh network.

    ``connect``/``listen`` are Zenoh locators (``tcp/127.0.0.1:7447``); ``mode`` is the Zenoh
    session mode. ``prefix`` and ``vehicle`` start every key (``prefix/vehicle/...``).
    ``lease_s`` is the Zenoh link lease this session announces: a peer that hears nothing from
    it for that long closes the link (and drops what it had queued for it). It is long so that
    a process that is only slow (stopped, or starved on a loaded machine) keeps its links and
    its messages; a process that dies closes its sockets and is seen gone at once.
    """

    prefix: str = "hil"
    vehicle: str = "auv1"
    mode: Literal["peer", "client", "router"] = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    lowlatency: bool = False
    # --secure (docs/security.md): mutual TLS with these files and the access-control policy.
    security: SecurityConfig | None = None
    lease_s: float = 60.0
    # A fleet's shared id (docs/fleet.md): the key chunk under which the shared ship and the
    # tick are (shared.names.SHARED_TOPICS). Empty: the vehicle's own (one vehicle).
    fleet: str = ""

    def __post_init__(self) -> None:
        require(0.5 <= self.lease_s <= 3600, "lease_s", "must be in [0.5, 3600] s")
        require("/" not in self.fleet, "fleet", "one key chunk, or empty")
        require(bool(self.prefix) and "/" not in self.prefix, "prefix", "one non-empty chunk")
        require(bool(self.vehicle) and "/" not in self.vehicle, "vehicle", "one non-empty chunk")
        for ep in (*self.connect, *self.listen):
            require("/" in ep, "endpoints", f"{ep!r} is not a locator like tcp/127.0.0.1:7447")
        if self.security is not None:
            bad = insecure_endpoints((*self.connect, *self.listen))
            require(not bad, "endpoints", f"{', '.join(bad)}: a secure session uses tls/ only")

    @property
    def shared_id(self) -> str:
        """The key chunk of the shared topics and services: the fleet's, else the vehicle's."""
        return self.fleet or self.vehicle

    def topic_vehicle(self, topic: str) -> str:
        """The key chunk under which this session reads ``topic`` (a topic name)."""
        return self.shared_id if topic in SHARED_TOPICS else self.vehicle

    def service_vehicle(self, service: str) -> str:
        """The key chunk of ``service``'s done, status and token, as seen from here."""
        return self.shared_id if service in SHARED_SERVICES else self.vehicle


ZENOH_RUNTIME_DEFAULT = (
    "(app: (worker_threads: 1), rx: (handover: app), tx: (worker_threads: 1), "
    "acc: (handover: app), net: (handover: app))"
)
"""Zenoh's async runtimes (``ZENOH_RUNTIME``, read when the process opens its first session):
receiving folded onto one worker thread, sending on a thread of its own.

Receiving on one thread: Zenoh's default spreads one received message over several threads
(two rx workers waking each other, an accept runtime); each wake-up costs tens of us of CPU on
the small VMs this runs on, and one thread cut the CPU a received message costs from ~130 to
~75 us (docs/performance.md). Every subscription's callbacks run on that thread in turn.

Sending apart: a put with ``CongestionControl.BLOCK`` waits while its link's send queue (a few
64 KB batches) is full, and only the tx task empties it. With the tx task on the receive
thread too, a put made in a callback (every lockstep step), or a message the router forwards
(it does so on its receive thread), waited for the thread it was holding: once a callback had
put ~64 KB, its next put blocked 5 s, then Zenoh closed the link and the data was lost (a 1 MiB
OpticalFrames never reached the ship modem); a one-thread router lost every message over
~64 KB it forwarded (100 KB, 1 MiB) while 20 KB and 60 KB got through (docs/performance.md,
"Large messages"). Set ``ZENOH_RUNTIME`` to override (the environment wins); an override that
hands ``tx`` over to the thread that runs the callbacks brings that back."""


ZENOH_SETTINGS_ENV = "HIL_ZENOH_SETTINGS"
"""Environment variable with extra Zenoh settings for every session of a run (the launcher's
children inherit it), as JSON: ``{"config": {"PATH": VALUE, ...}, "publisher": {"express":
BOOL, "priority": "REAL_TIME"}}``. ``config`` entries go through ``Config.insert_json5``
after the project's own, so they win; ``publisher`` applies to every topic and done publisher.
For trying settings (``hil bench --settings``, docs/performance.md), not for a run's meaning:
an entry that loses messages stalls lockstep like any loss."""


def zenoh_settings(text: str | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """The ``config`` and ``publisher`` parts of :data:`ZENOH_SETTINGS_ENV` (``text``: its
    value; default: the environment's, read now), checked.

    Raises
    ------
    ValueError
        Naming the variable and what is wrong with it.
    """
    raw = os.environ.get(ZENOH_SETTINGS_ENV, "") if text is None else text
    config, publisher = _parse_settings(raw)
    return dict(config), dict(publisher)


@functools.lru_cache(maxsize=8)  # every publisher asks: parse each distinct value once
def _parse_settings(raw: str) -> tuple[dict[str, Any], dict[str, Any]]:
    if not raw.strip():
        return {}, {}
    where = f"${ZENOH_SETTINGS_ENV}"
    try:
        doc = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}: not JSON: {exc}") from None
    if not isinstance(doc, dict) or set(doc) - {"config", "publisher"}:
        raise ValueError(f'{where}: expected an object with "config" and/or "publisher"')
    config, publisher = doc.get("config", {}), doc.get("publisher", {})
    if not isinstance(config, dict) or not all(isinstance(k, str) for k in config):
        raise ValueError(f'{where}: "config" must map Zenoh config paths to values')
    if not isinstance(publisher, dict) or set(publisher) - {"express", "priority"}:
        raise ValueError(f'{where}: "publisher" takes only "express" and "priority"')
    out: dict[str, Any] = {}
    if "express" in publisher:
        if not isinstance(publisher["express"], bool):
            raise ValueError(f'{where}: "publisher.express" must be true or false')
        out["express"] = publisher["express"]
    if "priority" in publisher:
        name = publisher["priority"]
        prio = getattr(zenoh.Priority, str(name), None)
        if not isinstance(prio, zenoh.Priority):
            raise ValueError(f'{where}: "publisher.priority" {name!r} is not a zenoh.Priority')
        out["priority"] = prio
    return config, out


def publisher_options() -> dict[str, Any]:
    """Keyword arguments of every topic and done publisher: congestion control BLOCK (no
    loss), and :data:`ZENOH_SETTINGS_ENV`'s ``publisher`` part."""
    return {"congestion_control": zenoh.CongestionControl.BLOCK, **zenoh_settings()[1]}


def use_zenoh_runtime() -> None:
    """Select :data:`ZENOH_RUNTIME_DEFAULT` unless the environment names a runtime. Only
    effective before this process's first session; inherited by the processes it starts."""
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME_DEFAULT)


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """A zenoh.Config that never scouts by multicast and uses only the given endpoints."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(cfg.mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    c.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    c.insert_json5("adminspace/enabled", "true")
    c.insert_json5("open/return_conditions/connect_scouted", "false")
    # A router's open otherwise waits its scouting delay (500 ms, measured with zenoh 1.10) for
    # a multicast scouting that is off: half a second of every run's start-up.
    c.insert_json5("scouting/delay", "0")
    # A silent peer is dropped after lease_s (the launcher sets its stall limit): a 1 s lease
    # dropped a service stopped or starved for longer, with the messages queued for it.
    c.insert_json5("transport/link/tx/lease", str(round(cfg.lease_s * 1000)))
    c.insert_json5("transport/link/tx/keep_alive", "4")
    apply_limits(c)
    if cfg.lowlatency:
        c.insert_json5("transport/unicast/lowlatency", "true")
        c.insert_json5("transport/unicast/qos/enabled", "false")
    if cfg.security is not None:
        secure_zenoh_config(c, cfg.security)
    for path, value in zenoh_settings()[0].items():
        try:
            c.insert_json5(path, json.dumps(value))
        except zenoh.ZError as exc:
            why = str(exc).split(" at /")[0]  # drop zenoh's source location
            raise ValueError(f"${ZENOH_SETTINGS_ENV}: config {path!r}: {why}") from None
    return c


def secure_zenoh_config(c: zenoh.Config, sec: SecurityConfig) -> None:
    """Mutual TLS with ``sec``'s files and, when ``sec.acl`` names one, the access-control
    policy (shared/security.py). A missing or unreadable file stops here with its name."""
    for name in ("ca", "cert", "key", *(("acl",) if sec.acl else ())):
        path = getattr(sec, name)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"--secure: the {name} file {path} does not exist")
    for key, value in tls_settings(sec).items():
        c.insert_json5(key, json.dumps(value))
    if sec.acl:
        with open(sec.acl, encoding="utf-8") as f:
            text = f.read()
        try:
            json.loads(text)
        except ValueError as exc:
            raise ValueError(f"--secure: {sec.acl} is not valid JSON: {exc}") from None
        c.insert_json5("access_control", text)


MAX_MESSAGE_BYTES = 2 << 20
"""Largest message (payload) a session takes in. The largest message of the protocol is a
1 MiB DataChunk; a buffer is 8-16 kB. A bigger put is dropped by the receiving link
(scripts/measure_payload_limit.py) instead of holding it while a 50 MB message is
reassembled."""

ZENOH_HEADER_ROOM_BYTES = 64 << 10
"""What the receive limit allows above :data:`MAX_MESSAGE_BYTES` for Zenoh's own message
header (key expression, encoding, attachment): the limit counts the whole Zenoh message, so
at exactly 2 MiB a 2 MiB payload was dropped (2 097 000 bytes got through)."""

LINK_MAX_MESSAGE_BYTES = MAX_MESSAGE_BYTES + ZENOH_HEADER_ROOM_BYTES
"""``transport/link/rx/max_message_size`` of every session (Zenoh's default is 1 GiB)."""


def apply_limits(c: zenoh.Config) -> None:
    """Limits against a hostile or broken peer: the largest message taken in."""
    c.insert_json5("transport/link/rx/max_message_size", str(LINK_MAX_MESSAGE_BYTES))


def session_locators(session: zenoh.Session, timeout_s: float = 2.0) -> list[str]:
    """Locators a session actually listens on, read from its admin space."""
    zid = str(session.info.zid())
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.get(f"@/{zid}/**", timeout=1.0):
            if reply.ok is None:
                continue
            try:
                info = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                continue
            if isinstance(info, dict) and info.get("locators"):
                return [str(x) for x in info["locators"]]
        time.sleep(0.02)
    raise RuntimeError("the Zenoh admin space did not report any listening locator")


@dataclass
class Counters:
    """What a service did, answered by its status query."""

    published: Counter[str] = field(default_factory=Counter)
    received: Counter[str] = field(default_factory=Counter)
    rejected: Counter[str] = field(default_factory=Counter)
    reject_reasons: Counter[str] = field(default_factory=Counter)
    untrusted: Counter[str] = field(default_factory=Counter)
    # Messages accepted without a MAC from an external device that has no key.
    unauthenticated: Counter[str] = field(default_factory=Counter)
    deadline_misses: int = 0
    last_reject: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def snapshot(self, name: str) -> dict[str, Any]:
        return {
            "name": name,
            "pid": os.getpid(),
            "published": sum(self.published.values()),
            "received": sum(self.received.values()),
            "rejected": sum(self.rejected.values()),
            "published_by_topic": dict(self.published),
            "received_by_topic": dict(self.received),
            "rejected_by_topic": dict(self.rejected),
            "reject_reasons": dict(self.reject_reasons.most_common(20)),
            "last_reject": self.last_reject,
            "untrusted": sum(self.untrusted.values()),
            "untrusted_by_topic": dict(self.untrusted),
            "deadline_misses": self.deadline_misses,
            # Only when there were some: the answer of a run without them is unchanged.
            **(
                {"unauthenticated_by_topic": dict(self.unauthenticated)}
                if self.unauthenticated
                else {}
            ),
            **self.extra,
        }


Inbox = queue.SimpleQueue[tuple[str, bytes]]


class TopicPublisher:
    """Publishes one topic's messages, numbering them and counting them."""

    def __init__(self, bus: Bus, topic: Topic) -> None:
        self._bus = bus
        self.topic = topic
        self.key = topic.key(bus.cfg.prefix, bus.cfg.vehicle)
        self._pub = bus.session.declare_publisher(self.key, **publisher_options())
        self._seq = 0
        self.put_count = 0

    def publish(self, msg: Message) -> Message:
        """Stamp ``msg`` with the next sequence number and send it (through any impairment)."""
        self._seq += 1
        stamped = msg.with_seq(self._seq)
        self._bus.send(self, stamped.encode(), stamped.t_s)
        return stamped

    def put_raw(self, payload: bytes) -> None:
        """Send bytes as they are (used by the fault layer and by tests), with the bus's MAC
        attachment when it has a key, and count them."""
        self.send_signed(payload)
        self._count_put()

    def send_signed(self, payload: bytes) -> None:
        """The Zenoh put itself, with the bus's MAC attachment when it has a key."""
        att = self._bus.attachment(self.key, payload)
        if att is None:
            self._pub.put(payload)
        else:
            self._pub.put(payload, attachment=att)

    def _count_put(self) -> None:
        self.put_count += 1
        self._bus.counters.published[self.topic.name] += 1

    def resume(self, put_count: int, seq: int) -> None:
        """Continue a predecessor's numbering (a restarted service rejoining a run)."""
        self.put_count = put_count
        self._seq = seq

    def undeclare(self) -> None:
        self._pub.undeclare()


class Bus:
    """One service's connection to the network (see the module docstring).

    Parameters
    ----------
    cfg : BusConfig
        Endpoints, mode and key prefix.
    name : str
        The service name (used for the liveliness token, status key and logs).
    session : zenoh.Session, optional
        An open session to use instead of opening one (the services of a process group share
        their process's session, ``shared/group.py``); it is then not closed by :meth:`close`.
    """

    def __init__(self, cfg: BusConfig, name: str, session: zenoh.Session | None = None) -> None:
        self.cfg = cfg
        self.name = name
        self.counters = Counters()
        self.inbox: Inbox = queue.SimpleQueue()
        use_zenoh_runtime()  # before the process's first session; the environment wins
        self._own_session = session is None
        self.session = zenoh.open(zenoh_config(cfg)) if session is None else session
        self._publishers: dict[str, TopicPublisher] = {}
        self._raw_publishers: dict[str, zenoh.Publisher] = {}
        self._subs: list[zenoh.Subscriber] = []
        self._token: zenoh.LivelinessToken | None = None
        self._queryables: list[zenoh.Queryable] = []
        self.status_extra: Callable[[], dict[str, Any]] | None = None
        self.impair: Callable[[TopicPublisher, bytes, float], None] | None = None
        self.flush: Callable[[float], None] | None = None
        # Set by shared.faults.install_faults: when the fault layer next has a message due,
        # and its counters for the status answer. ``now_s`` is the time of the step being
        # run (set by the runtime), the fault layer's send time.
        self.next_due: Callable[[], float | None] | None = None
        self.fault_status: Callable[[], dict[str, Any]] | None = None
        self.now_s: float | None = None
        # The run's MAC keys (None: sign nothing, check nothing), and what to do with a
        # message refused for want of a valid MAC: ``refused(counted_as, code)`` (default:
        # :meth:`reject`; the launcher counts its own in its guard).
        self.auth: RunAuth | None = environ_auth()
        self.refused: Callable[[str, str], None] = self.reject
        self._base = f"{cfg.prefix}/{cfg.vehicle}/"
        # Keys on which a valid MAC has been seen: an external device that signs (it was given
        # its key) is no longer taken at its word unsigned there.
        self._signed: set[str] = set()

    # -- keys ---------------------------------------------------------------------------------
    def key(self, suffix: str) -> str:
        return f"{self.cfg.prefix}/{self.cfg.vehicle}/{suffix}"

    # -- publishing ---------------------------------------------------------------------------
    def publisher(self, topic: Topic) -> TopicPublisher:
        """The (single) publisher of ``topic`` in this session."""
        pub = self._publishers.get(topic.name)
        if pub is None:
            pub = self._publishers[topic.name] = TopicPublisher(self, topic)
        return pub

    def send(self, pub: TopicPublisher, payload: bytes, t_s: float) -> None:
        """Hand ``payload`` to the impairment layer, or straight to Zenoh without one."""
        if self.impair is None:
            pub.put_raw(payload)
        else:
            self.impair(pub, payload, t_s)

    def put_key(self, key: str, payload: bytes) -> None:
        """Publish on an arbitrary key (control messages such as clock dones)."""
        pub = self._raw_publishers.get(key)
        if pub is None:
            pub = self._raw_publishers[key] = self.session.declare_publisher(
                key, **publisher_options()
            )
        att = self.attachment(key, payload)
        if att is None:
            pub.put(payload)
        else:
            pub.put(payload, attachment=att)

    # -- authentication -----------------------------------------------------------------------
    def attachment(self, key: str, payload: bytes) -> bytes | None:
        """The MAC attachment of ``payload`` put by this bus on ``key`` (None without keys)."""
        return None if self.auth is None else self.auth.sign(self.name, key, payload)

    def admit(self, key: str, payload: bytes, att: bytes | None) -> bool:
        """Whether a received message may be used: True with a valid MAC, on a key the run
        does not authenticate, or without a MAC from an external device allowed to omit it
        (then counted as unauthenticated) as long as no signed message came on that key; else
        it is refused and counted (``unattributed``)."""
        if self.auth is None or not self.auth.verifies or not key.startswith(self._base):
            return True
        verdict, name = self.auth.check(key, key[len(self._base) :], payload, att)
        if verdict == "ok":
            self._signed.add(name)
        elif verdict == "unsigned" and name in self._signed:
            verdict = "refused"  # that device signs: an unsigned one is a stranger's
        if verdict == "refused":
            self.refused(name, "unattributed")
            return False
        if verdict == "unsigned":
            self.counters.unauthenticated[name] += 1
        return True

    # -- receiving ----------------------------------------------------------------------------
    def subscribe(self, key: str, tag: str, inbox: Inbox | None = None) -> None:
        """Deliver every sample on ``key`` into ``inbox`` (default: this bus's) as (tag, bytes).

        The callback only copies the payload into the queue, so Zenoh's thread never waits
        on the reader (the launcher and the tools read this way).
        """
        target = self.inbox if inbox is None else inbox
        put = target.put

        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            if self.admit(str(sample.key_expr), payload, _attachment(sample)):
                put((tag, payload))

        self._subs.append(self.session.declare_subscriber(key, on_sample))

    def subscribe_direct(self, key: str, tag: str, handler: Callable[[str, bytes], None]) -> None:
        """Call ``handler(tag, payload)`` on Zenoh's receive thread for every sample on ``key``.

        This is how a service reads: with Zenoh's receiving on one thread (``ZENOH_RUNTIME``),
        every subscription's samples arrive on that thread in turn, so the handler runs the
        service without another thread to wake (one wake-up per message instead of three:
        ~40 us of CPU each here, docs/performance.md). While the handler runs, this session
        receives nothing else; it must catch its own exceptions (Zenoh would print and drop).
        What it publishes, of any size, is sent by Zenoh's tx thread meanwhile
        (:data:`ZENOH_RUNTIME_DEFAULT`): a put waits only while the link's queue is full.
        """

        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            if self.admit(str(sample.key_expr), payload, _attachment(sample)):
                handler(tag, payload)

        cb = zenoh.handlers.Callback(on_sample, indirect=False)
        self._subs.append(self.session.declare_subscriber(key, cb))

    # -- presence and status ------------------------------------------------------------------
    def announce(self) -> None:
        """Declare the liveliness token and the status queryable of this service."""
        self._token = self.session.liveliness().declare_token(
            alive_key(self.cfg.prefix, self.cfg.vehicle, self.name)
        )
        self._queryables.append(
            self.session.declare_queryable(
                status_key(self.cfg.prefix, self.cfg.vehicle, self.name), self._answer_status
            )
        )

    def status(self) -> dict[str, Any]:
        snap = self.counters.snapshot(self.name)
        info = self.session.info  # who this session is and which peers it has direct links to
        snap["zid"] = str(info.zid())
        snap["peers"] = sorted(str(z) for z in info.peers_zid())
        if self.status_extra is not None:
            snap.update(self.status_extra())
        if self.fault_status is not None:
            snap.update(self.fault_status())
        return snap

    def _answer_status(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, json.dumps(self.status()).encode())

    def serve(self, key: str, handler: Callable[[zenoh.Query], None]) -> None:
        """Answer queries on ``key`` with ``handler`` (runs on a Zenoh thread: keep it short).

        A control endpoint: with the run's keys, a query without a valid MAC (from the harness
        or an enrolled tool) is refused, counted and answered with an error only."""

        def guarded(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            att = query.attachment.to_bytes() if query.attachment is not None else None
            if self.admit(str(query.key_expr), payload, att):
                handler(query)
                return
            refusal = {"service": self.name, "error": "refused: no valid MAC (docs/security.md)"}
            query.reply(query.key_expr, json.dumps(refusal).encode())

        self._queryables.append(self.session.declare_queryable(key, guarded))

    # -- rejects ------------------------------------------------------------------------------
    def reject(self, topic: str, code: str, detail: str = "") -> None:
        """Count a message that could not be used under ``code`` (one of
        :data:`shared.plausibility.REJECT_CODES`; implausible ones also count as untrusted)
        and log it, rate-limited, with ``detail`` (the offending value goes only to the log,
        so an attacker cannot grow the status answer)."""
        c = self.counters
        code = reject_code(code)
        c.rejected[topic] += 1
        c.reject_reasons[code] += 1
        if code in UNTRUSTED_CODES:
            c.untrusted[topic] += 1
        c.last_reject = f"{topic}: {code}"
        n = sum(c.rejected.values())
        if n <= 10 or n % 100 == 0:
            log.warning(
                "%s rejected a message on %s (%d so far): %s: %s",
                self.name,
                topic,
                n,
                code,
                detail[:200],
            )

    def close(self) -> None:
        """Undeclare everything and close the session (closed even when an undeclare is cut
        short: an open session's callback threads would hold the process at exit)."""
        try:
            if self._token is not None:
                self._token.undeclare()
            for q in self._queryables:
                q.undeclare()
            for s in self._subs:
                s.undeclare()
            for p in self._publishers.values():
                p.undeclare()
            for rp in self._raw_publishers.values():
                rp.undeclare()
        finally:
            if self._own_session:
                self.session.close()


def watch_run_end(
    session: zenoh.Session, prefix: str, vehicle: str, on_end: Callable[[], None]
) -> Any:
    """Call ``on_end()`` once when the harness announces the end of the run: its run token
    (:func:`shared.protocol.run_key`), seen alive, goes away. A token never seen (a deployment
    without the harness) never ends anything. Returns the subscriber (keep it)."""
    seen = threading.Event()
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            seen.set()
        elif seen.is_set() and not done.is_set():
            done.set()
            on_end()

    return session.liveliness().declare_subscriber(
        run_key(prefix, vehicle), on_sample, history=True
    )


def query_json(
    session: zenoh.Session,
    key: str,
    timeout_s: float = 2.0,
    payload: bytes | None = None,
    attachment: bytes | None = None,
) -> list[dict[str, Any]]:
    """Ask every queryable on ``key`` and return all JSON replies (``attachment``: a MAC,
    for a control endpoint of a run with keys).

    Replies are not consolidated (several services may answer on one key); errors and
    non-JSON replies are skipped.
    """
    out = []
    replies = session.get(
        key,
        payload=payload,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout_s,
        attachment=attachment,
    )
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            value = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            continue
        if isinstance(value, dict):
            out.append(value)
    return out


def _attachment(sample: zenoh.Sample) -> bytes | None:
    att = sample.attachment
    return None if att is None else att.to_bytes()


def environ_auth() -> RunAuth | None:
    """The run's keys the launcher handed this process in its environment
    (:func:`shared.security.auth_from_environ`), None without any."""
    path = os.environ.get(RUN_KEY_FILE_ENV)
    text = None
    if path:
        with open(path, encoding="ascii") as f:
            text = f.read()
    return auth_from_environ(os.environ, text)
