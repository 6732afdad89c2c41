"""Process groups: several services in one process, linked in memory (``hil run --group``).

The services of a group are the same :class:`~shared.runtime.Service` classes run by the same
:class:`~shared.runtime.Runner` (same decoding, validation, fault layer and lockstep rules) as
in their own processes; what changes is the bus under them (anchors: ROS 2 component
containers with intra-process communication, dora's operators sharing one runtime):

* one Zenoh session for the whole process (:class:`Group`), on which each member declares its
  liveliness token, its status queryable, its fault control and its publishers, so tools,
  the recorder, the launcher and the services of other processes see every member as before;
* :class:`GroupBus`, a :class:`~shared.bus.Bus` whose publishers also hand every payload to
  the members that read its key (:class:`LocalLinks`). A member subscribes through Zenoh
  only to keys produced outside the group; a key produced inside is never subscribed through
  Zenoh in this session, so nothing arrives twice. Every payload is still put on Zenoh, which
  sends it only where someone outside subscribes (the harness's recorder and clock,
  ``hil monitor``/``record``/``check``, the services of other processes);
* one lock for the group (:class:`GroupLock`): a member steps, takes in a message, or runs
  its realtime timer only while it holds the lock, and the payloads its step publishes to
  other members are delivered when the outermost holder is about to release it, one after
  the other in publishing order. No member is re-entered in the middle of its own step, and
  no delivery is nested inside another, so a message is handled exactly as it would be on
  arrival in a process of its own: in lockstep the Done put-count rule then gives the same
  inputs to every step, and the series is bit-identical to the all-separate layout;
* the Zenoh puts made under that lock are held and sent back to back when it is released
  (:meth:`LocalLinks.put`), the dones first and each key's messages in publishing order: the
  dozen puts of a lockstep tick leave in a burst instead of waking Zenoh's threads (and the
  receiver's) a dozen times.

``services/group.py`` is the entry point (``python -m services.group NAME=CONFIG ...``); the
launcher starts it for each group of ``hil run --group`` or the scenario's ``processes``.

Security hook (``--secure``): a group is one Zenoh session, so it must hold the union of
its members' permissions; :func:`member_keys` lists, per member, what it puts and reads,
from which the union is built.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import zenoh

from shared.bus import Bus, BusConfig, TopicPublisher, use_zenoh_runtime, zenoh_config
from shared.config import ConfigError, from_mapping, load_yaml
from shared.names import member_id
from shared.protocol import TOPICS, Topic, done_key
from shared.runtime import RuntimeConfig, Service

if TYPE_CHECKING:
    from shared.runtime import Runner

log = logging.getLogger(__name__)

Handler = Callable[[str, bytes], None]

GROUP_SWITCH_INTERVAL_S = 0.005
"""The GIL switch interval of a group process: Python's default, not the 0.5 ms of a service
process (``service_main``). There the Zenoh thread must get the GIL promptly to take a sample
in; in a group nearly all Python runs under the group lock, so handing the GIL to a thread
that will only block on that lock just costs two context switches (realtime, grouped
acquisition + localizer + controller, 15 s, two alternated pairs: sense-to-actuate median
1.28 / 1.51 ms with 5 ms against 1.49 / 1.65 ms with 0.5 ms)."""


class LocalLinks:
    """Who in the group reads which key, and the queue of payloads not yet handed to them.

    Parameters
    ----------
    produced : iterable of str
        Every key a member publishes (its output topics and its done key): those keys are
        read in memory by the other members.
    """

    def __init__(self, produced: Iterable[str]) -> None:
        self.produced = frozenset(produced)
        self.readers: dict[str, list[tuple[str, Handler]]] = {}
        self._queue: deque[tuple[Handler, str, bytes]] = deque()
        self.delivered = 0
        # Zenoh puts made under the lock, sent together once it is released (:meth:`put`):
        # the dones, then the data.
        self._outbox: list[tuple[Callable[[bytes], None], bytes]] = []
        self._outbox_first: list[tuple[Callable[[bytes], None], bytes]] = []
        self.holder: int | None = None  # the thread holding the group's lock (GroupLock)
        self.sent = 0
        self.flushes = 0

    def add_reader(self, key: str, tag: str, handler: Handler) -> None:
        self.readers.setdefault(key, []).append((tag, handler))

    def send(self, key: str, payload: bytes) -> None:
        """Queue ``payload`` for every member reading ``key`` (called under the group lock)."""
        for tag, handler in self.readers.get(key, ()):
            self._queue.append((handler, tag, payload))

    def drain(self) -> None:
        """Hand every queued payload to its reader, in order (the caller holds the lock)."""
        queue = self._queue
        while queue:
            handler, tag, payload = queue.popleft()
            self.delivered += 1
            handler(tag, payload)  # Runner._deliver: catches its own exceptions

    def put(self, send: Callable[[bytes], None], payload: bytes, done: bool = False) -> None:
        """A Zenoh put of a member: held when made by the thread holding the group's lock,
        else sent at once.

        Why: every put wakes Zenoh's tx thread and, on the far side, the receiving thread
        (~100 us of CPU each on these VMs, docs/performance.md), and one lockstep tick of a
        group makes a dozen puts spread over its steps; held, they leave back to back when
        the lock is released. The dones (``done``) go first, each key's messages in
        publishing order: nobody outside takes a done to mean its data has arrived (a
        reader waits for the counts it announces, docs/protocol.md), and the harness, whose
        clock needs only the dones, issues the next tick before it takes in the data it
        records, so that work overlaps the group's next tick instead of preceding it."""
        if self.holder == threading.get_ident():
            (self._outbox_first if done else self._outbox).append((send, payload))
        else:
            send(payload)
            self.sent += 1

    def flush(self) -> None:
        """Send every held put, dones first (the outermost holder, after :meth:`drain`). A
        put that fails (a session closing) is logged and the rest still go."""
        if not self._outbox and not self._outbox_first:
            return
        outbox = self._outbox_first + self._outbox
        self._outbox, self._outbox_first = [], []
        self.flushes += 1
        for send, payload in outbox:
            try:
                send(payload)
            except zenoh.ZError as exc:
                log.warning("group: a put failed: %s", exc)
            self.sent += 1


class GroupLock:
    """The group's one lock (reentrant): on the outermost release it first drains the links,
    so payloads published inside a step reach their readers after that step, not within it."""

    def __init__(self, links: LocalLinks) -> None:
        self._lock = threading.RLock()
        self._depth = 0
        self._links = links

    def __enter__(self) -> GroupLock:
        self._lock.acquire()
        self._depth += 1
        self._links.holder = threading.get_ident()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if self._depth == 1:
                self._links.drain()  # each delivery takes this lock again (depth 2): no drain
                self._links.flush()
        finally:
            self._depth -= 1
            if self._depth == 0:
                self._links.holder = None
            self._lock.release()


class _GroupPublisher(TopicPublisher):
    """A topic publisher that also hands each payload to the group's readers of its key."""

    def __init__(self, bus: GroupBus, topic: Topic) -> None:
        super().__init__(bus, topic)
        self._links = bus.links

    def put_raw(self, payload: bytes) -> None:
        # Counted now (the member's done, put after it, counts it); sent with the group's
        # other puts once the lock is released (LocalLinks.put).
        self._links.put(self.send_signed, payload)
        self._count_put()
        self._links.send(self.key, payload)


class GroupBus(Bus):
    """A member's bus in a group: the group's session, in-memory links for keys produced in
    the group (see the module docstring), Zenoh for everything else."""

    def __init__(self, cfg: BusConfig, name: str, group: Group) -> None:
        super().__init__(cfg, name, session=group.session)
        self.links = group.links

    def publisher(self, topic: Topic) -> TopicPublisher:
        pub = self._publishers.get(topic.name)
        if pub is None:
            pub = self._publishers[topic.name] = _GroupPublisher(self, topic)
        return pub

    def put_key(self, key: str, payload: bytes) -> None:
        self.links.put(lambda p: Bus.put_key(self, key, p), payload, done=True)
        self.links.send(key, payload)

    def subscribe_direct(self, key: str, tag: str, handler: Handler) -> None:
        if key in self.links.produced:
            self.links.add_reader(key, tag, handler)
        else:
            super().subscribe_direct(key, tag, handler)


def member_keys(
    members: Sequence[tuple[type[Service[Any]], BusConfig]],
) -> dict[str, dict[str, list[str]]]:
    """Per member (``NAME``, or ``NAME@VEHICLE`` when the group holds several vehicles' or a
    fleet's: docs/fleet.md), the keys it puts (outputs, done) and reads (inputs, upstream
    dones), each under its own bus's key chunks: what the group produces in memory, and what
    its session must be allowed, as the union over its members (``--secure``)."""
    out: dict[str, dict[str, list[str]]] = {}
    for cls, cfg in members:
        p, v = cfg.prefix, cfg.vehicle
        puts = [TOPICS[n].key(p, v) for n in cls.OUTPUTS]
        puts.append(done_key(p, v, cls.NAME))
        reads = [TOPICS[n].key(p, cfg.topic_vehicle(n)) for n in cls.INPUTS]
        reads += [done_key(p, cfg.service_vehicle(s), s) for s in (*cls.SAME_TICK, *cls.PREV_TICK)]
        out[member_id(cls.NAME, v, cfg.shared_id)] = {"put": puts, "read": reads}
    return out


class Group:
    """One process's session, links and lock, shared by the members' :class:`GroupBus`."""

    def __init__(
        self, cfg: BusConfig, members: Sequence[tuple[type[Service[Any]], BusConfig]]
    ) -> None:
        self.check_names(members)
        keys = member_keys(members)
        self.links = LocalLinks(k for v in keys.values() for k in v["put"])
        self.lock = GroupLock(self.links)
        use_zenoh_runtime()  # as Bus does: the group's session is the process's first
        self.session = zenoh.open(zenoh_config(cfg))

    @staticmethod
    def check_names(members: Sequence[tuple[type[Service[Any]], BusConfig]]) -> None:
        names = [member_id(c.NAME, b.vehicle, b.shared_id) for c, b in members]
        if len(set(names)) != len(names):
            raise ValueError(f"a service appears twice in the group {', '.join(names)}")

    def close(self) -> None:
        self.session.close()


@dataclass(frozen=True)
class MemberConfig:
    """One member's configuration, read from the file the launcher wrote for it."""

    cls: type[Service[Any]]
    service: Any
    bus: BusConfig
    runtime: RuntimeConfig
    faults: Mapping[str, Any] | None


def load_member(cls: type[Service[Any]], path: Path) -> MemberConfig:
    """Read a service config file (sections ``service``, ``bus``, ``runtime``, ``faults``),
    as ``python -m services.<name> --config`` does.

    Raises
    ------
    ConfigError
        Naming the file, the dotted key and the reason.
    """
    where = str(path)
    data = dict(load_yaml(path))
    unknown = set(data) - {"service", "bus", "runtime", "faults"}
    if unknown:
        raise ConfigError(where, ", ".join(sorted(unknown)), "unknown section")
    return MemberConfig(
        cls=cls,
        service=from_mapping(cls.CONFIG, data.get("service") or {}, where, "service"),
        bus=from_mapping(BusConfig, data.get("bus") or {}, where, "bus"),
        runtime=from_mapping(RuntimeConfig, data.get("runtime") or {}, where, "runtime"),
        faults=data.get("faults") or None,
    )


def _parse_members(argv: Sequence[str]) -> list[tuple[str, Path]]:
    """``NAME=CONFIG`` items -> (service name, config path); a fleet member's ``NAME`` may be
    ``service@vehicle`` (the vehicle is then read from its config's bus section)."""
    out = []
    for item in argv:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"{item!r}: expected NAME=CONFIG, e.g. localizer=localizer.json")
        out.append((name.partition("@")[0], Path(path)))
    return out


def _load_members(
    classes: Mapping[str, type[Service[Any]]], argv: Sequence[str]
) -> tuple[str, list[MemberConfig]]:
    """The group's label (``a+b``) and its members' configurations, checked: known and
    distinct services, one bus section for all.

    Raises
    ------
    ValueError, ConfigError, OSError
        On a malformed argument, an unknown or repeated service, differing bus sections or an
        unreadable or invalid config file.
    """
    pairs = _parse_members(argv)
    unknown = [n for n, _ in pairs if n not in classes]
    if unknown:
        raise ValueError(f"unknown service {', '.join(unknown)}; one of {', '.join(classes)}")
    members = [load_member(classes[n], p) for n, p in pairs]
    # One session for all: the bus sections may differ only in the vehicle (a fleet's
    # members, docs/fleet.md), whose keys each member's own bus builds.
    bus_cfgs = {replace(m.bus, vehicle="-") for m in members}
    if len(bus_cfgs) != 1:
        raise ValueError("the members' bus sections differ: a group has one session")
    Group.check_names([(m.cls, m.bus) for m in members])
    labels = [member_id(m.cls.NAME, m.bus.vehicle, m.bus.shared_id) for m in members]
    label = "+".join(labels) if len(labels) <= 7 else f"{len(labels)} services"
    return label, members


def _start_members(
    label: str, members: Sequence[MemberConfig]
) -> tuple[Group, list[Runner]] | None:
    """The group's session and one Runner per member on it (faults installed); None when
    one cannot start (said on stderr, and everything started so far closed)."""
    import sys

    from shared.runtime import Runner

    bus_cfg = members[0].bus
    runners: list[Runner] = []
    group: Group | None = None
    try:
        group = Group(bus_cfg, [(m.cls, m.bus) for m in members])
        for m in members:
            gbus = GroupBus(m.bus, m.cls.NAME, group)
            if m.faults:
                from shared.faults import install_faults

                install_faults(gbus, m.faults, m.runtime.seed, m.runtime.start_tick)
            runners.append(Runner(m.cls, m.service, m.bus, m.runtime, bus=gbus, lock=group.lock))
    except Exception as exc:
        print(f"group {label}: cannot start: {type(exc).__name__}: {exc}", file=sys.stderr)
        for r in runners:
            r.close()
        if group is not None:
            group.close()
        return None
    return group, runners


def _serve(label: str, group: Group, runners: Sequence[Runner]) -> int:
    """Run every member on a thread of its own until SIGTERM/SIGINT, or until one's loop
    ends by itself (then 1, so the launcher sees it); close them and the group."""
    import signal

    stop = threading.Event()

    def wait_signal() -> None:
        signal.sigwait({signal.SIGTERM, signal.SIGINT})
        stop.set()

    threading.Thread(target=wait_signal, daemon=True, name="signals").start()
    threads = [threading.Thread(target=r.run, name=r.cls.NAME, daemon=True) for r in runners]
    for th in threads:
        th.start()
    died: list[str] = []
    try:
        while not stop.wait(0.2):
            died = [th.name for th in threads if not th.is_alive()]
            if died:  # a member's loop ended by itself: end the process so the launcher sees it
                log.error("group %s: %s stopped running; stopping the group", label, died)
                break
    finally:
        for r in runners:
            r.stop.set()
        for th in threads:
            th.join(timeout=5.0)
        for r in runners:
            r.close()
        group.close()
    links = group.links
    log.info(
        "group %s stopped (%d messages handed over in memory; %d Zenoh puts, %d flushes of "
        "held puts)", label, links.delivered, links.sent, links.flushes,
    )  # fmt: skip
    return 1 if died else 0


def group_main(classes: Mapping[str, type[Service[Any]]], argv: Sequence[str]) -> int:
    """Entry point of ``python -m services.group NAME=CONFIG ...``: run the named services in
    this process (see the module docstring) until SIGTERM/SIGINT.

    The caller blocks SIGTERM and SIGINT before numpy and Zenoh start their threads."""
    import signal
    import sys

    from shared.runtime import _die_with_parent

    usage = "usage: python -m services.group NAME=CONFIG [NAME=CONFIG ...]"
    if not argv or argv[0] in ("-h", "--help"):
        print(
            usage + "\n\nRun several services in one process, linked in memory "
            "(normally started by `hil run --group`).",
            file=sys.stderr,
        )
        return 0 if argv else 2
    try:
        label, members = _load_members(classes, argv)
    except (ValueError, ConfigError, OSError) as exc:
        print(f"group: configuration error: {exc}", file=sys.stderr)
        return 2
    _die_with_parent()
    sys.setswitchinterval(GROUP_SWITCH_INTERVAL_S)
    logging.basicConfig(
        level=members[0].runtime.log_level,
        format=f"%(asctime)s {label} %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
    started = _start_members(label, members)
    if started is None:
        return 1
    return _serve(label, *started)


__all__ = [
    "Group",
    "GroupBus",
    "GroupLock",
    "LocalLinks",
    "MemberConfig",
    "group_main",
    "load_member",
    "member_keys",
]
