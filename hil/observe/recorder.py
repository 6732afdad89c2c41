"""Recording a live run to MCAP (``hil record``, ``hil run --record``): :class:`Recorder`
joins the run from its own Zenoh session and writes every message under
``PREFIX/VEHICLE/**``, byte for byte, with the decoded view beside it (:mod:`hil.observe.mcap`
describes the file). :func:`recording_run` attaches one to a launch.

A fleet (docs/fleet.md: ``fleet`` names its vehicles, ``vehicle`` is then the shared id)
is recorded whole, ``PREFIX/**``: every vehicle's keys and the shared ship's and tick's; the
recorder waits for every member's status and dones, and the ``run`` metadata says
``vehicles`` and ``shared_id``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import zenoh

from hil.harness.options import RunOptions
from hil.observe.foxglove.convert import View, ViewBuilder, view_of
from hil.observe.mcap import McapLog
from hil.observe.wire import DONE_PREFIX, split_key
from shared.bus import BusConfig, query_json, zenoh_config
from shared.names import member_id
from shared.protocol import TOPICS_BY_ID, DecodeError, Done, alive_key, decode, status_key
from shared.security import SecurityConfig

_ALIVE = "\x00alive"
_GONE = "\x00gone"


class _RunLink:
    """The recorder's own Zenoh session on a run: joins it, hands every sample under
    ``key_expr`` (and, with ``alive``, each service coming or going) to ``put`` as
    ``(key, payload, receive time ns)``, and leaves.

    Parameters
    ----------
    cfg : BusConfig
        Peer mode, the run's locators, prefix, vehicle and security.
    key_expr : str
        What to subscribe to.
    fleet : bool, optional
        A fleet run: every vehicle's services answer and hold tokens, not only
        ``cfg.vehicle``'s (the shared id's).
    """

    def __init__(self, cfg: BusConfig, key_expr: str, fleet: bool = False) -> None:
        self.cfg = cfg
        self.key_expr = key_expr
        self.fleet = fleet
        # Where the services' statuses and tokens are: under the vehicle, or every chunk.
        self._chunk = "*" if fleet else cfg.vehicle
        self.session: zenoh.Session | None = None
        self._sub: Any = None
        self._alive_sub: Any = None

    def open(self, put: Callable[[tuple[str, bytes, int]], None], alive: bool) -> None:
        """Connect, subscribe, and make sure the router routes to us before returning."""
        self.session = zenoh.open(zenoh_config(self.cfg))
        deadline = time.monotonic() + 3.0
        info = self.session.info
        while not (list(info.routers_zid()) or list(info.peers_zid())):
            if time.monotonic() > deadline:  # a peer session retries silently
                raise RuntimeError(f"nothing answers at {', '.join(self.cfg.connect)}")
            time.sleep(0.01)

        def on_sample(sample: zenoh.Sample) -> None:
            put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

        self._sub = self.session.declare_subscriber(self.key_expr, on_sample)
        if alive:

            def on_alive(sample: zenoh.Sample) -> None:
                name = self.member_of(str(sample.key_expr))
                up = sample.kind == zenoh.SampleKind.PUT
                put((_ALIVE if up else _GONE, name.encode(), time.time_ns()))

            self._alive_sub = self.session.liveliness().declare_subscriber(
                alive_key(self.cfg.prefix, self._chunk, "*"), on_alive, history=True
            )
        self._barrier()
        zids = self._wait_linked()
        if zids:
            self._barrier()
            self._peer_barrier(zids)

    def member_of(self, token_key: str) -> str:
        """The member a liveliness token's key names: the service (one vehicle), or in a
        fleet its member name (``plant@auv2``; the ship's bare)."""
        chunks = token_key.split("/")
        if not self.fleet or len(chunks) < 4:
            return chunks[-1]
        return member_id(chunks[-1], chunks[1], self.cfg.vehicle)

    def _barrier(self) -> None:
        """A round trip to the router: it has processed our subscription when it answers."""
        assert self.session is not None
        for zid in self.session.info.routers_zid():
            for _reply in self.session.get(f"@/{zid}/router", timeout=2.0):
                pass

    def _wait_linked(self, timeout_s: float = 3.0) -> set[str]:
        """Wait until this session has a direct link to every service that answers its status
        query (peers publish to each other directly: until the link is up, a service may not
        yet know of our subscription and its first messages would miss us). Returns the
        services' session ids (empty: none to wait for)."""
        assert self.session is not None
        info = self.session.info
        key = status_key(self.cfg.prefix, self._chunk, "*")
        deadline = time.monotonic() + timeout_s
        zids = {str(r["zid"]) for r in query_json(self.session, key, 1.0) if r.get("zid")}
        while zids and time.monotonic() < deadline:
            if zids <= {str(z) for z in info.peers_zid()}:
                break
            time.sleep(0.01)
        return zids

    def _peer_barrier(self, zids: set[str], timeout_s: float = 5.0) -> None:
        """A round trip to every service over its new direct link: a service answers our
        status query after it has taken in our subscription, which went before the query on
        that link. Without it, a service on a loaded machine could still publish its first
        messages of the run (tick 1's fix, its thrust) to the subscribers it knew before ours
        (seen: 59 of 60 recorded under ``tools/busy``)."""
        assert self.session is not None
        key = status_key(self.cfg.prefix, self._chunk, "*")
        deadline = time.monotonic() + timeout_s
        answered: set[str] = set()
        while not zids <= answered and time.monotonic() < deadline:
            left = max(deadline - time.monotonic(), 0.1)
            answered |= {str(r["zid"]) for r in query_json(self.session, key, min(left, 1.0))
                         if r.get("zid")}  # fmt: skip

    def unsubscribe(self) -> None:
        """Stop taking samples in (the session stays open)."""
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        if self._alive_sub is not None:
            self._alive_sub.undeclare()
            self._alive_sub = None

    def close(self) -> None:
        """Close the session."""
        if self.session is not None:
            self.session.close()
            self.session = None


class Recorder:
    """Records a live run to MCAP from its own Zenoh session (client of the run's router).

    Parameters
    ----------
    path : Path
        The ``.mcap`` file to write (replaced if it exists).
    connect : sequence of str
        Zenoh locators of the run (``tcp/127.0.0.1:PORT`` from ``OUT/run.json``).
    prefix, vehicle : str
        Key prefix of the run; everything under ``prefix/vehicle/**`` is recorded.
    metadata : dict, optional
        Extra entries of the ``run`` metadata record (e.g. ``scenario`` as JSON).
    key_expr : str, optional
        What to record instead of ``prefix/vehicle/**``.
    security : SecurityConfig, optional
        A secure run: the recorder's certificate (docs/security.md).
    view : View or None, optional
        Converter of the decoded channels (default: one with the paper's geometry; a fleet's
        from :func:`hil.observe.foxglove.fleet.view_builder_for`); ``False`` records the raw
        channels only.
    fleet : sequence of str, optional
        A fleet run's vehicle ids (``vehicle`` is then the fleet's shared id): everything
        under ``prefix/**`` is recorded, and the ``run`` metadata has ``vehicles`` (comma-
        separated) and ``shared_id``. Empty: one vehicle.
    """

    def __init__(
        self,
        path: Path,
        connect: Sequence[str],
        prefix: str = "hil",
        vehicle: str = "auv1",
        metadata: dict[str, str] | None = None,
        key_expr: str | None = None,
        security: SecurityConfig | None = None,
        view: View | bool | None = None,
        fleet: Sequence[str] = (),
    ) -> None:
        self.path = Path(path)
        self.security = security
        self.connect = tuple(connect)
        self.prefix = prefix
        self.vehicle = vehicle
        self.fleet = tuple(fleet)
        # A fleet: every vehicle's keys and the shared ones (the ship, the tick) under prefix.
        self.key_expr = key_expr or (f"{prefix}/**" if self.fleet else f"{prefix}/{vehicle}/**")
        self.meta = {"prefix": prefix, "vehicle": vehicle, "locator": ",".join(self.connect)}
        if self.fleet:  # a one-vehicle recording keeps exactly the entries it always had
            self.meta.update(vehicles=",".join(self.fleet), shared_id=vehicle)
        self.meta.update(metadata or {})
        self._q: queue.SimpleQueue[tuple[str, bytes, int] | None] = queue.SimpleQueue()
        self._link: _RunLink | None = None
        self._thread: threading.Thread | None = None
        self._stream: IO[bytes] | None = None
        self._log: McapLog | None = None
        self._lock = threading.Lock()
        self._received = 0
        self._last_rx = time.monotonic()
        self._dones: dict[tuple[str, str], Done] = {}  # by (key's vehicle chunk, service)
        self._key_counts: Counter[str] = Counter()
        self.error: BaseException | None = None
        self.view: View | None = (
            None if view is False else ViewBuilder() if view is None or view is True else view
        )
        self.view_s = 0.0  # CPU time spent converting and writing the decoded channels
        self._epoch_ns = time.time_ns()
        self.closing = False  # set once the run is being stopped: services leaving is expected

    @property
    def received(self) -> int:
        return self._received

    def start(self) -> None:
        """Connect, subscribe, and make sure the router routes to us before returning."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = open(self.path, "wb")  # noqa: SIM115 - closed in stop()
        self._log = McapLog(self._stream)
        self._log.metadata("run", self.meta)
        self._epoch_ns = time.time_ns()
        if self.view is not None:
            self._log.metadata("view", {"epoch_ns": str(self._epoch_ns), "time": "epoch_ns + t_s"})
        # Peer mode: reaches a run's router and a device that listens itself (hil/harness/join.py).
        cfg = BusConfig(
            prefix=self.prefix,
            vehicle=self.vehicle,
            mode="peer",
            connect=self.connect,
            security=self.security,
        )
        self._link = _RunLink(cfg, self.key_expr, fleet=bool(self.fleet))
        self._link.open(self._q.put, alive=self.view is not None)
        self._thread = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)
        self._thread.start()

    def _write_loop(self) -> None:
        assert self._log is not None
        log = self._log
        while True:
            item = self._q.get()
            if item is None:
                return
            key, payload, t_ns = item
            try:
                if key in (_ALIVE, _GONE):
                    if self.view is not None:
                        events = self.view.on_service(payload.decode(), key == _ALIVE, self.closing)
                        log.write_view(events, self._epoch_ns)
                    continue
                log.write(key, payload, t_ns)
                if self.view is not None:
                    t0 = time.thread_time()
                    log.write_view(view_of(self.view, key, payload), self._epoch_ns)
                    self.view_s += time.thread_time() - t0
            except Exception as exc:  # keep the run going; stop() reports it
                self.error = exc
                return
            with self._lock:
                self._received += 1
                self._last_rx = time.monotonic()
                self._key_counts[key] += 1
                _p, chunk, suffix = split_key(key)
                if suffix.startswith(DONE_PREFIX):
                    with contextlib.suppress(DecodeError):
                        self._dones[chunk, suffix[len(DONE_PREFIX) :]] = decode(payload, Done)

    def complete(self) -> bool:
        """True when every message the last recorded dones account for has been recorded."""
        with self._lock:
            if not self._dones:
                return time.monotonic() - self._last_rx > 0.3
            if len({d.tick for d in self._dones.values()}) > 1:
                return False
            # A service puts under the chunk its done is under (a fleet's ship: the shared id).
            for (chunk, _service), d in self._dones.items():
                for tid, count in d.counts().items():
                    topic = TOPICS_BY_ID.get(tid)
                    if topic is None:
                        continue
                    key = topic.key(self.prefix, chunk)
                    if self._key_counts[key] < count:
                        return False
            return True

    def settle(self, timeout_s: float = 3.0, grace_s: float = 0.5) -> bool:
        """Wait until :meth:`complete` (or the timeout); returns whether it completed.

        Without any done (a realtime run) nothing says which message is the last, and the
        services publish until they are stopped, so the 0.3 s of silence :meth:`complete`
        waits for never comes: there, what is in flight gets ``grace_s``, and the recording
        ends once the writer has caught up (every realtime recorded run waited the whole
        ``timeout_s`` before). A lockstep run's dones are all written by then."""
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        while time.monotonic() < deadline:
            if self.complete():
                return True
            with self._lock:
                dones = bool(self._dones)
            if not dones and self._q.empty() and time.monotonic() - t0 >= grace_s:
                return True
            time.sleep(0.02)
        return self.complete()

    def stop(self) -> int:
        """Stop receiving, write everything queued, close the file; returns the message count."""
        if self._link is not None:
            self._link.unsubscribe()
        if self._thread is not None:
            self._q.put(None)
            self._thread.join(timeout=30.0)
            self._thread = None
        if self._log is not None:
            self._log.close()
        if self._stream is not None:
            self._stream.close()
            self._stream = None
        if self._link is not None:
            self._link.close()
            self._link = None
        return self._received


@contextlib.contextmanager
def recording_run(
    path: Path | None,
    opts: RunOptions,
    metadata: dict[str, str] | None = None,
    view: View | bool | None = None,
    holder: list[Recorder] | None = None,
) -> Iterator[RunOptions]:
    """``opts`` extended to record the run to ``path`` (unchanged when ``path`` is None).

    The recorder joins once every service is alive (``on_ready``) and, before the launcher
    stops anything, waits until it holds every message the last dones account for
    (``before_stop``); the file is finished on every exit path. ``view``: the converter of
    the decoded channels (None: the paper's geometry; False: raw channels only). A fleet run
    (``opts.fleet``) is recorded whole (:class:`Recorder`'s ``fleet``).
    """
    if path is None:
        yield opts
        return
    holder = [] if holder is None else holder  # the caller may pass a list to look at them
    meta = dict(metadata or {})

    def on_ready(locator: str) -> None:
        from hil.harness.join import read_run_json, target_security

        # A secure run: join with the record identity from the run's keys (run.json).
        security = target_security(read_run_json(opts.out_dir), None, "record")
        rec = Recorder(
            path,
            (locator,),
            opts.prefix,
            opts.vehicle,
            metadata=meta,
            security=security,
            view=view,
            fleet=opts.fleet,
        )
        rec.start()
        holder.append(rec)
        if opts.on_ready is not None:
            opts.on_ready(locator)

    def before_stop() -> None:
        if opts.before_stop is not None:
            opts.before_stop()
        for rec in holder:
            # Returns as soon as it holds what the last dones count; the bound is for a
            # machine so busy that the last messages are still on their way.
            rec.settle(20.0)
            rec.closing = True

    try:
        yield dataclasses.replace(opts, on_ready=on_ready, before_stop=before_stop)
    finally:
        for rec in holder:
            rec.stop()
