"""`hil run`: start the embedded Zenoh router and every service as its own process, clock the
run, record what the harness needs, stop everything, and write the results.

The launcher is the run's only fixed point: it opens a Zenoh session in router mode on a free
loopback port (read back from the admin space, so no port is guessed), hands that locator to
each service, waits for every service's liveliness token, and then either drives the lockstep
clock or, in realtime, broadcasts the epoch and watches. Every child gets a death signal tied
to the launcher, and the launcher stops them all on any exit path (end of run, Ctrl-C, a
crashed service, a stalled service, an exception), so no process of the run is left behind.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from hil.guard import HarnessGuard
from hil.scenario import Scenario, service_config
from services.clock.core import BeaconClock, ClockConfig
from services.registry import service_classes
from shared.bus import Bus, BusConfig, TopicPublisher, query_json, session_locators
from shared.config import to_mapping
from shared.faults import Supervisor
from shared.names import SERVICES
from shared.protocol import (
    TOPICS,
    TOPICS_BY_ID,
    AuvState,
    ClockTick,
    DecodeError,
    Done,
    alive_key,
    decode,
    done_key,
    status_key,
)
from shared.runtime import PROXY_DONE_SEQ, RuntimeConfig, Service, write_service_config

if TYPE_CHECKING:
    from hil.secure import SecureSet

log = logging.getLogger(__name__)

SERVICE_CLASSES: dict[str, type[Service[Any]]] = service_classes()
SLOW_REPORT_S = 2.0
"""Lockstep: a tick waiting this long for a service names it on the progress line."""
RECORDED = ("ship_truth", "auv_truth", "nav", "fix", "thrust", "link", "telemetry")


class RunError(RuntimeError):
    """The run could not complete; the message says which service and why."""


@dataclass(frozen=True)
class RunOptions:
    """How to launch (not what to simulate: that is the :class:`Scenario`)."""

    out_dir: Path
    external: tuple[str, ...] = ()
    wait_external_s: float | None = None
    progress: bool = True
    startup_timeout_s: float = 30.0
    prefix: str = "hil"
    vehicle: str = "auv1"
    python: str = sys.executable
    service_env: dict[str, str] = field(default_factory=dict)
    on_ready: Callable[[str], None] | None = None
    # Where the embedded router listens (a lab network adds the host's own lab address).
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    # Called after the services' status is collected, before anything is stopped.
    before_stop: Callable[[], None] | None = None
    # --secure (docs/security.md): mutual TLS and access control on every link; keys_dir is
    # an enrolled key folder (None: an ephemeral set in out_dir/keys).
    secure: bool = False
    keys_dir: Path | None = None
    # Process groups (`hil run --group`): None takes the scenario's `processes.groups`.
    groups: tuple[tuple[str, ...], ...] | None = None


@dataclass
class RunRecord:
    """What the harness collected: decoded messages per recorded topic, and service status."""

    messages: dict[str, list[Any]]
    statuses: dict[str, dict[str, Any]]
    pids: dict[str, int]
    wall_s: float
    sim_s: float
    ticks: int
    router_locator: str
    rejected_by_harness: int = 0
    # Implausible messages the harness refused (recorded topics, dones), per topic.
    untrusted_by_harness: dict[str, int] = field(default_factory=dict)
    # Service faults (docs/faults.md): restarts per service, kill/death/restart events, and
    # the last status of each incarnation that was killed (its counters are not lost).
    restarts: dict[str, int] = field(default_factory=dict)
    service_events: list[dict[str, Any]] = field(default_factory=list)
    retired_statuses: dict[str, list[dict[str, Any]]] = field(default_factory=dict)


def _child_env(extra: dict[str, str]) -> dict[str, str]:
    env = dict(os.environ)
    env.update(extra)
    env["HIL_PARENT_PID"] = str(os.getpid())
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


class Launcher:
    """One run: see the module docstring. Use :meth:`run`, which always cleans up."""

    def __init__(self, scenario: Scenario, opts: RunOptions) -> None:
        self.sc = scenario
        self.opts = opts
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self.alive: set[str] = set()
        self.alive_lock = threading.Lock()
        self.bus: Bus | None = None
        self.recorded: dict[str, list[bytes]] = {t: [] for t in RECORDED}
        self.dones: dict[str, Done | None] = {s: None for s in SERVICES}
        self.stopping = False
        self._alive_sub: Any = None
        self.locator = ""
        self.supervisor = Supervisor(scenario.faults)
        self.retired: dict[str, list[dict[str, Any]]] = {}
        # Lockstep clock: the last tick issued, and the last one the done callback may issue
        # by itself (-1: every tick goes through the main thread, which supervises services).
        self._clock_lock = threading.Lock()
        self._clock_evt = threading.Event()
        self._k_issued = -1
        self._k_next = -1  # lockstep: the tick being prepared (faults), see _lockstep
        self._auto_last = -1
        self._tick_pub: TopicPublisher | None = None
        self.secure: SecureSet | None = None
        self.groups = self._check_groups()
        self._epoch: float | None = None  # realtime: time.monotonic() of t = 0
        self.guard = HarnessGuard()

    def _check_groups(self) -> tuple[tuple[str, ...], ...]:
        """The run's process groups (options, else scenario), checked against the rest."""
        from hil.scenario import normalize_groups

        given = self.opts.groups if self.opts.groups is not None else self.sc.processes.groups
        try:
            groups = normalize_groups(given)
        except ValueError as exc:
            raise RunError(f"process groups: {exc}") from None
        if groups and self.opts.secure:
            # One session per group would need one certificate with the union of its members'
            # rights (shared.group.member_keys); until such group identities exist, refuse.
            raise RunError(
                "process groups cannot be used with --secure yet: each identity's certificate "
                "grants one service's rights (docs/security.md)"
            )
        for g in groups:
            ext = [n for n in g if n in self.opts.external]
            if ext:
                raise RunError(f"{', '.join(ext)} cannot be both external and in a group")
            faulted = [n for n in g if self.supervisor.supervised(n)]
            if faulted:  # killing one member would kill the whole group's process
                raise RunError(
                    f"{', '.join(faulted)} has service faults (kill/restart): it needs a "
                    "process of its own, not a group"
                )
        return groups

    # -- helpers ------------------------------------------------------------------------------
    def _progress(self, text: str) -> None:
        if self.opts.progress:
            print(text, file=sys.stderr, flush=True)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)
        self.inbox.put(("\x00alive", name.encode()))

    def _dead_services(self) -> list[str]:
        return [
            f"{name} (exit code {p.returncode})"
            for name, p in self.procs.items()
            if p.poll() is not None and name not in self.supervisor.down
        ]

    def _log_tail(self, name: str, lines: int = 8) -> str:
        path = self.opts.out_dir / "logs" / f"{name}.log"
        try:
            text = path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join("    " + s for s in text[-lines:])

    # -- start --------------------------------------------------------------------------------
    def _open_router(self) -> str:
        cfg = BusConfig(
            prefix=self.opts.prefix,
            vehicle=self.opts.vehicle,
            mode="router",
            listen=self.opts.listen,
            lease_s=self._lease_s(),
        )
        try:
            self.bus = Bus(self._identity_bus(cfg, "harness"), "harness")
        except zenoh.ZError as exc:  # e.g. --listen on an address in use or not this host's
            first = str(exc).split(" at /")[0]
            where = ", ".join(cfg.listen)
            raise RunError(f"cannot open the run's router on {where}: {first}") from None
        all_locs = session_locators(self.bus.session)
        locs = [loc for loc in all_locs if "127.0.0.1" in loc] or all_locs
        if not locs:
            raise RunError("the embedded Zenoh router is not listening on any locator")
        locator = locs[0]
        self._alive_sub = self.bus.session.liveliness().declare_subscriber(
            alive_key(self.opts.prefix, self.opts.vehicle, "*"), self._on_alive, history=True
        )
        # Recorded messages and dones are taken in on Zenoh's thread (no thread to wake per
        # message); in lockstep the last done of a tick issues the next one from there.
        for name in RECORDED:
            self.bus.subscribe_direct(
                TOPICS[name].key(self.opts.prefix, self.opts.vehicle), name, self._on_recorded
            )
        for s in SERVICES:
            self.bus.subscribe_direct(
                done_key(self.opts.prefix, self.opts.vehicle, s), s, self._on_done
            )
        return locator

    def _on_recorded(self, topic: str, payload: bytes) -> None:
        """A recorded message (on Zenoh's thread): kept unless it is implausible
        (shared/plausibility.py), so a flood or a forgery can neither grow the launcher's
        memory without bound nor enter the metrics unnoticed."""
        code = self.guard.recorded(topic, payload, self._present_s())
        if code:
            self.guard.refuse(topic, code)
            return
        self.recorded[topic].append(payload)

    def _present_s(self) -> float | None:
        """The run's present: t of the tick after the one issued (lockstep), the time since
        the epoch (realtime; None before it)."""
        if self.sc.clock == "lockstep":
            return (max(self._k_issued, 0) + 1) * self.sc.dt_s
        return None if self._epoch is None else time.monotonic() - self._epoch

    def _on_done(self, who: str, payload: bytes) -> None:
        """A service's done (on Zenoh's thread). When it completes tick k and the clock may run
        on by itself (:attr:`_auto_last`), issue k+1 at once; else wake the main thread."""
        try:
            d = decode(payload, Done)
        except DecodeError as exc:
            log.warning("harness: bad done from %s: %s", who, exc)
            return
        with self._clock_lock:
            prev = self.dones[who]
            bound = max(self._k_issued, self._k_next)
            code = self.guard.done(who, d, prev, bound, self.sc.dt_s)
            if code:
                self.guard.refuse(f"done/{who}", code)
            if code is None:
                self.dones[who] = d
            k = self._k_issued
            if k < 0 or any(self._done_tick(s) < k for s in SERVICES):
                return
            if k < self._auto_last:
                self._issue(k + 1)
                return
        self._clock_evt.set()  # tick k complete: the main thread issues the next, or ends

    def _issue(self, k: int) -> None:
        """Publish tick k (caller holds :attr:`_clock_lock`)."""
        assert self._tick_pub is not None
        self._k_issued = k
        self._tick_pub.publish(ClockTick(seq=0, t_s=k * self.sc.dt_s, tick=k, dt_s=self.sc.dt_s))

    def _prepare_security(self) -> None:
        """--secure: the run's keys and access-control file (hil/secure.py)."""
        from hil.keys import KeysError
        from hil.secure import prepare, service_specs

        try:
            self.secure = prepare(
                self.opts.out_dir,
                service_specs(),
                self.opts.prefix,
                self.opts.vehicle,
                self.opts.keys_dir,
                self.opts.listen,
            )
        except KeysError as exc:
            raise RunError(f"--secure: {exc}") from None

    def _identity_bus(self, bus: BusConfig, name: str) -> BusConfig:
        """``bus`` as identity ``name`` of a secure run (tls/ endpoints, its certificate and
        the policy); unchanged without --secure."""
        if self.secure is None:
            return bus
        from shared.security import as_tls

        return replace(
            bus,
            connect=tuple(as_tls(e) for e in bus.connect),
            listen=tuple(as_tls(e) for e in bus.listen),
            security=self.secure.config(name),
        )

    def _service_config(self, name: str) -> Any:
        return service_config(self.sc, name, (self.opts.out_dir / "offload").resolve())

    def _restart_config(self, name: str) -> Any:
        """The config of a restarted service: the plant resumes from the last pose recorded
        (the vehicle does not jump back to its start; it restarts at rest)."""
        cfg = self._service_config(name)
        if name != "plant" or not self.recorded["auv_truth"]:
            return cfg
        try:
            last = decode(self.recorded["auv_truth"][-1], AuvState)
        except DecodeError:
            return cfg
        yaw_deg = math.degrees(math.atan2(math.sin(last.psi_rad), math.cos(last.psi_rad)))
        return replace(cfg, start_x_m=last.x_m, start_y_m=last.y_m, start_yaw_deg=yaw_deg)

    def _service_bus(self, locator: str) -> BusConfig:
        """Services are Zenoh peers: they reach the router, learn of each other from it and
        connect to each other directly, so data goes one hop. (As clients every message went
        through the router: twice the latency, and ~130 us of the launcher's CPU per message
        forwarded; docs/performance.md.) Each listens on a free loopback port."""
        return BusConfig(
            prefix=self.opts.prefix,
            vehicle=self.opts.vehicle,
            mode="peer",
            connect=(locator,),
            listen=("tcp/127.0.0.1:0",),
            lease_s=self._lease_s(),
        )

    def _lease_s(self) -> float:
        """The Zenoh link lease of the run's sessions: as long as the lockstep stall limit, so
        that a service that is only slow keeps its links (and what is queued for it)."""
        return min(max(self.sc.stall_timeout_s, 0.5), 3600.0)

    def _wait_mesh(self, timeout_s: float = 5.0) -> None:
        """Wait until every spawned service has a direct link to every other one.

        Until a pair is linked the router brokers its messages, and a sample sent through the
        router just before the link comes up could arrive after one sent on the link: lockstep
        needs each topic in order. After ``timeout_s`` the run goes on (the router still
        delivers everything) with a warning."""
        assert self.bus is not None
        names = [n for n in SERVICES if n in self.procs]
        deadline = time.monotonic() + timeout_s
        while True:
            st: dict[str, dict[str, Any]] = {}
            for name in names:
                key = status_key(self.opts.prefix, self.opts.vehicle, name)
                for reply in query_json(self.bus.session, key, 1.0):
                    st[name] = reply
            dead = self._dead_services()
            if dead:  # a service that exits now is named at once, with its last log lines
                name = dead[0].split(" ")[0]
                raise RunError(f"service {dead[0]} died while starting:\n{self._log_tail(name)}")
            zids = {n: s.get("zid") for n, s in st.items()}
            if len(zids) == len(names) and all(
                {zids[o] for o in names if zids[o] != zids[n]} <= set(st[n].get("peers", ()))
                for n in names
            ):
                return
            if time.monotonic() > deadline:
                log.warning("services not all linked to each other after %.0f s", timeout_s)
                return
            time.sleep(0.02)

    def _spawn(self, locator: str, epoch: float) -> None:
        cfg_dir = self.opts.out_dir / "config"
        log_dir = self.opts.out_dir / "logs"
        cfg_dir.mkdir(parents=True, exist_ok=True)
        log_dir.mkdir(parents=True, exist_ok=True)
        bus = self._service_bus(locator)
        for name in SERVICES:
            runtime = RuntimeConfig(
                clock=self.sc.clock, dt_s=self.sc.dt_s, epoch_monotonic=epoch, seed=self.sc.seed
            )
            path = cfg_dir / f"{name}.json"
            write_service_config(
                path,
                self._service_config(name),
                self._identity_bus(bus, name),
                runtime,
                to_mapping(self.sc.faults),
            )
            if name in self.opts.external or any(name in g for g in self.groups):
                continue
            logf = open(log_dir / f"{name}.log", "wb")  # noqa: SIM115 - owned by the child
            self.procs[name] = subprocess.Popen(
                [self.opts.python, "-m", f"services.{name}", "--config", str(path)],
                stdout=logf,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=_child_env(self.opts.service_env),
                start_new_session=True,  # Ctrl-C reaches the launcher, which stops them in order
            )
            logf.close()
        for group in self.groups:
            self._spawn_group(group, cfg_dir, log_dir)

    def _spawn_group(self, group: tuple[str, ...], cfg_dir: Path, log_dir: Path) -> None:
        """One process for the services of ``group`` (shared/group.py), from the config files
        written for each; its log is logs/group-A+B.log, linked from each member's log name.
        (Not under --secure: :meth:`_check_groups` refuses that combination.)"""
        label = "+".join(group)
        log_path = log_dir / f"group-{label}.log"
        for name in group:
            link = log_dir / f"{name}.log"
            link.unlink(missing_ok=True)
            link.symlink_to(log_path.name)
        logf = open(log_path, "wb")  # noqa: SIM115 - owned by the child
        members = [f"{n}={cfg_dir / f'{n}.json'}" for n in group]
        proc = subprocess.Popen(
            [self.opts.python, "-m", "services.group", *members],
            stdout=logf,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=_child_env(self.opts.service_env),
            start_new_session=True,
        )
        logf.close()
        for name in group:
            self.procs[name] = proc

    def _wait_alive(self) -> None:
        """Wait for every liveliness token; name what is still missing every 3 s.

        Spawned services get ``startup_timeout_s``; external pieces ``wait_external_s``
        (None: wait until Ctrl-C, as a bring-up session may take a while).
        """
        need = set(SERVICES)
        external = set(self.opts.external)
        t_start = time.monotonic()
        t_report = t_start
        while True:
            with self.alive_lock:
                missing = sorted(need - self.alive)
            if not missing:
                return
            dead = self._dead_services()
            if dead:
                name = dead[0].split(" ")[0]
                raise RunError(f"service {dead[0]} died while starting:\n{self._log_tail(name)}")
            now = time.monotonic()
            waited = now - t_start
            ext_missing = [m for m in missing if m in external]
            own_missing = [m for m in missing if m not in external]
            keys = ", ".join(alive_key(self.opts.prefix, self.opts.vehicle, m) for m in ext_missing)
            if now - t_report >= 3.0:
                parts = []
                if ext_missing:
                    parts.append(
                        f"external {', '.join(ext_missing)} (no liveliness token on {keys}; "
                        f"connect it to {self.locator}{self._join_hint()})"
                    )
                if own_missing:
                    parts.append(", ".join(own_missing) + " to start")
                self._progress(f"still waiting for {' and '.join(parts)} ({waited:.0f} s)")
                t_report = now
            if own_missing and waited > self.opts.startup_timeout_s:
                raise RunError(
                    f"gave up after {self.opts.startup_timeout_s:g} s waiting for "
                    f"{', '.join(own_missing)} to announce itself"
                )
            limit = self.opts.wait_external_s
            if ext_missing and limit is not None and waited > limit:
                raise RunError(
                    f"gave up after {limit:g} s (--wait) waiting for external "
                    f"{', '.join(ext_missing)}: nothing announced itself on {keys}"
                )
            time.sleep(0.02)

    # -- clocks -------------------------------------------------------------------------------
    def _drain(self, block_s: float) -> tuple[str, bytes] | None:
        """Wait up to ``block_s`` for a liveliness event (recorded messages and dones do not
        come through the inbox)."""
        try:
            return self.inbox.get(timeout=block_s)
        except queue.Empty:
            return None

    def _done_tick(self, name: str) -> int:
        d = self.dones[name]
        return -1 if d is None else d.tick

    def _recording_complete(self) -> bool:
        """True when every recorded message the services say they put has arrived."""
        for d in self.dones.values():
            if d is None:
                continue
            for tid, count in d.counts().items():
                name = TOPICS_BY_ID[tid].name
                if name in self.recorded and len(self.recorded[name]) < count:
                    return False
        return True

    def _lockstep(self, n_ticks: int) -> int:
        """Issue ticks 0..n_ticks, each once every service is done with the one before.

        Without service faults the done callback issues the next tick itself (one thread
        fewer on the critical path); this thread then only watches for deaths, stalls and
        progress. With service faults every tick waits here for the supervisor."""
        assert self.bus is not None
        self._tick_pub = self.bus.publisher(TOPICS["tick"])
        dt = self.sc.dt_s
        t_wall0 = time.monotonic()
        next_report = 0.0
        auto = not self.supervisor.spec.services
        seen_k, t_issue, last_check = -1, t_wall0, t_wall0
        next_slow = SLOW_REPORT_S
        while True:
            with self._clock_lock:
                k = self._k_issued
                pending = [s for s in SERVICES if self._done_tick(s) < k] if k >= 0 else []
            if k >= 0 and not pending and k >= n_ticks:
                break
            if not pending and not (auto and k >= 0):
                t_next = (k + 1) * dt
                with self._clock_lock:
                    # From here a done for k+1 is genuine: the proxy dones published before
                    # the tick, and the services that step on them (not on the tick).
                    self._k_next = k + 1
                self._supervise_lockstep(k + 1, t_next)
                with self._clock_lock:
                    if auto:
                        self._auto_last = n_ticks
                    self._issue(k + 1)
                continue
            now = time.monotonic()
            if k != seen_k:
                seen_k, t_issue, next_slow = k, now, SLOW_REPORT_S
                t_s = k * dt
                if self.opts.progress and t_s >= next_report:
                    wall = now - t_wall0
                    self._progress(
                        f"  t = {t_s:6.1f} / {self.sc.duration_s:g} s   "
                        f"wall {wall:6.1f} s   rtf {t_s / wall if wall > 0 else 0:6.1f}"
                    )
                    next_report += max(self.sc.duration_s / 10, dt)
            if now - last_check > 0.05:
                last_check = now
                t_s = k * dt
                dead = self._unsupervised_deaths(t_s, k)
                if dead:
                    name = dead[0].split(" ")[0]
                    raise RunError(
                        f"service {dead[0]} died at t = {t_s:.2f} s (tick {k}):\n"
                        f"{self._log_tail(name)}"
                    )
                if pending:
                    next_slow = self._check_pending(pending, k, now - t_issue, next_slow)
                else:
                    next_slow = SLOW_REPORT_S
            self._clock_evt.wait(0.05)
            self._clock_evt.clear()
        return n_ticks + 1

    def _check_pending(
        self, pending: list[str], k: int, waited_s: float, next_slow: float
    ) -> float:
        """Lockstep liveness: tick k has waited ``waited_s`` for ``pending``. A service that has
        lost its liveliness token (for longer than a report period), or is silent beyond
        ``stall_timeout_s``, stops the run; one that is alive but slow is waited for and named
        every :data:`SLOW_REPORT_S`. Returns when to report next."""
        t_s = k * self.sc.dt_s
        limit = self.sc.stall_timeout_s
        with self.alive_lock:
            gone = [s for s in pending if s not in self.alive]
        if waited_s > limit or (gone and waited_s > SLOW_REPORT_S):
            extra = f" ({', '.join(gone)} not alive)" if gone else ""
            raise RunError(
                f"lockstep stalled at tick {k} (t = {t_s:.2f} s): no done from "
                f"{', '.join(pending)} within {min(waited_s, limit):.3g} s{extra}"
            )
        if waited_s < next_slow:
            return next_slow
        # The slow ones have every input of tick k; the others wait on them.
        with self._clock_lock:
            slow = [
                s
                for s in pending
                if all(self._done_tick(u) >= k for u in SERVICE_CLASSES[s].SAME_TICK)
            ] or pending
        behind = [s for s in pending if s not in slow]
        self._progress(
            f"  t = {t_s:6.2f} s: waiting for {', '.join(slow)} (alive, no done for "
            f"{waited_s:.0f} s; the run stops after {limit:g} s)"
            + (f"; {', '.join(behind)} waiting on it" if behind else "")
        )
        return next_slow + SLOW_REPORT_S

    def _realtime(self, epoch: float) -> int:
        assert self.bus is not None
        tick_pub = self.bus.publisher(TOPICS["tick"])
        # The launcher is the run's clock master (services/clock): the same beacons, and the
        # epoch chosen once every service is alive and linked (docs/protocol.md).
        beacons = BeaconClock(epoch, ClockConfig(dt_s=self.sc.dt_s))
        next_report = epoch
        end = epoch + self.sc.duration_s
        while True:
            now = time.monotonic()
            if now >= end:
                break
            if beacons.due_in(now) <= 0:
                tick_pub.publish(beacons.beacon(now))
            if now >= next_report:
                self._progress(f"  t = {now - epoch:6.1f} / {self.sc.duration_s:g} s (realtime)")
                next_report += max(self.sc.duration_s / 10, 1.0)
            self._supervise_realtime(now - epoch, epoch)
            dead = self._unsupervised_deaths(now - epoch, -1)
            if dead:
                name = dead[0].split(" ")[0]
                raise RunError(
                    f"service {dead[0]} died at t = {now - epoch:.2f} s:\n{self._log_tail(name)}"
                )
            self._drain(min(0.05, max(end - now, 0.0)))
        return int(self.sc.duration_s / self.sc.dt_s)

    # -- service faults (docs/faults.md) -----------------------------------------------------
    def _supervise_lockstep(self, k: int, t_s: float) -> None:
        """Before tick k: planned kills, due restarts, and a proxy done for each service that
        is down (so the clock does not stall on it)."""
        sup = self.supervisor
        for name in sup.kills_due(t_s):
            self._kill(name, t_s)
        for name in sup.restarts_due(t_s):
            self._restart(name, k, t_s, 0.0)
        for name in sup.down:
            self._proxy_done(name, k, t_s)

    def _supervise_realtime(self, t_s: float, epoch: float) -> None:
        sup = self.supervisor
        for name in sup.kills_due(t_s):
            self._kill(name, t_s)
        for name in sup.restarts_due(t_s):
            self._restart(name, int(t_s / self.sc.dt_s), t_s, epoch)

    def _unsupervised_deaths(self, t_s: float, k: int) -> list[str]:
        """Dead services that stop the run; a supervised one is marked down instead."""
        out = []
        for entry in self._dead_services():
            name = entry.split(" ")[0]
            if not self.supervisor.supervised(name):
                out.append(entry)
                continue
            code = self.procs[name].returncode
            self._progress(f"  {name} died (exit code {code}) at t = {t_s:.2f} s")
            self.supervisor.on_death(name, t_s, f"exit code {code}")
            if k >= 0 and self._done_tick(name) < k:
                self._proxy_done(name, k, t_s)
        return out

    def _last_counts(self, name: str) -> dict[int, int]:
        d = self.dones[name]
        if d is not None:
            return d.counts()
        return {TOPICS[t].id: 0 for t in SERVICE_CLASSES[name].OUTPUTS}

    def _proxy_done(self, name: str, k: int, t_s: float) -> None:
        """Publish done(k) for ``name`` with the put counts it had reached: its readers then
        wait for exactly what it put before it died, and step without it."""
        assert self.bus is not None
        counts = self._last_counts(name)
        done = Done(
            seq=PROXY_DONE_SEQ,  # a stand-in: readers stop waiting for what died in flight
            t_s=t_s,
            tick=k,
            n_topics=len(counts),
            topic_ids=np.array(list(counts), np.uint32),
            put_counts=np.array(list(counts.values()), np.uint32),
        )
        self.dones[name] = done
        self.bus.put_key(done_key(self.opts.prefix, self.opts.vehicle, name), done.encode())

    def _kill(self, name: str, t_s: float) -> None:
        p = self.procs.get(name)
        if p is None or p.poll() is not None:
            log.warning("cannot kill %s at t = %.2f s: not a running child", name, t_s)
            return
        assert self.bus is not None
        # Its last counters: the successor continues its sequence numbers from them.
        key = status_key(self.opts.prefix, self.opts.vehicle, name)
        self.retired.setdefault(name, []).extend(query_json(self.bus.session, key, 1.0)[:1])
        p.kill()
        p.wait(timeout=5.0)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            with self.alive_lock:
                if name not in self.alive:
                    break
            time.sleep(0.005)
        self._progress(f"  killed {name} (SIGKILL) at t = {t_s:.2f} s")
        self.supervisor.on_death(name, t_s, "killed (SIGKILL)")

    def _restart(self, name: str, k: int, t_s: float, epoch: float) -> None:
        """Start ``name`` again; in lockstep it rejoins at tick k (the clock waits for it)."""
        cls = SERVICE_CLASSES[name]
        taken = []
        for topic in cls.INPUTS:
            producer = TOPICS[topic].publisher
            d = self.dones.get(producer)
            if d is not None:
                taken.append((topic, d.counts().get(TOPICS[topic].id, 0)))
        last = (self.retired.get(name) or [{}])[-1].get("faults", {})
        counts = self._last_counts(name)
        put_base = []
        for topic in cls.OUTPUTS:
            n = counts.get(TOPICS[topic].id, 0)
            put_base.append((topic, n, int(last.get(topic, {}).get("last_seq", n))))
        runtime = RuntimeConfig(
            clock=self.sc.clock,
            dt_s=self.sc.dt_s,
            epoch_monotonic=epoch,
            seed=self.sc.seed,
            start_tick=k,
            taken_base=tuple(taken),
            put_base=tuple(put_base),
        )
        n_restart = self.supervisor.restarts[name] + 1
        path = self.opts.out_dir / "config" / f"{name}.restart{n_restart}.json"
        bus = self._identity_bus(self._service_bus(self.locator), name)
        write_service_config(
            path, self._restart_config(name), bus, runtime, to_mapping(self.sc.faults)
        )
        logf = open(self.opts.out_dir / "logs" / f"{name}.log", "ab")  # noqa: SIM115
        self.procs[name] = proc = subprocess.Popen(
            [self.opts.python, "-m", f"services.{name}", "--config", str(path)],
            stdout=logf,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=_child_env(self.opts.service_env),
            start_new_session=True,
        )
        logf.close()
        t_spawn = time.monotonic()
        deadline = t_spawn + self.opts.startup_timeout_s
        while True:
            with self.alive_lock:
                if name in self.alive:
                    break
            if proc.poll() is not None:
                raise RunError(f"{name} died while restarting:\n{self._log_tail(name)}")
            if time.monotonic() > deadline:
                raise RunError(f"{name} did not announce itself after its restart")
            time.sleep(0.01)
        # Before it gets a tick, let every other service link to it directly (as at the
        # start): published while its links were still coming up, its first outputs made the
        # restarted process block in a put on Zenoh's only thread, and the run stalled with
        # it "not alive" (issue 12).
        self._wait_mesh()
        self.supervisor.on_restart(name, t_s, k)
        waited = "; the clock waited" if self.sc.clock == "lockstep" else ""
        self._progress(
            f"  restarted {name} at t = {t_s:.2f} s (tick {k}, pid {proc.pid}, up after "
            f"{time.monotonic() - t_spawn:.1f} s wall{waited})"
        )

    def _join_hint(self) -> str:
        if self.secure is None:
            return ""
        return f" with its certificate from {self.secure.keys_dir}, docs/security.md"

    def _secure_info(self) -> dict[str, Any]:
        """What run.json says about --secure: the tools join with a certificate from ``keys``
        and enforce the policy in ``acl`` (docs/security.md)."""
        if self.secure is None:
            return {"secure": False}
        return {
            "secure": True,
            "keys": str(self.secure.keys_dir.resolve()),
            "acl": str(self.secure.acl.resolve()),
            "ephemeral_keys": self.secure.ephemeral,
        }

    # -- stop ---------------------------------------------------------------------------------
    def _collect_status(self) -> dict[str, dict[str, Any]]:
        assert self.bus is not None
        out: dict[str, dict[str, Any]] = {}
        for name in SERVICES:
            for reply in query_json(
                self.bus.session, status_key(self.opts.prefix, self.opts.vehicle, name), 2.0
            ):
                out[name] = reply
        return out

    def _stop_all(self) -> None:
        self.stopping = True
        for p in self.procs.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for p in self.procs.values():
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5.0)

    # -- run ----------------------------------------------------------------------------------
    def run(self) -> RunRecord:
        """Start, clock, collect, stop. Raises :class:`RunError` with a clear message."""
        self.opts.out_dir.mkdir(parents=True, exist_ok=True)
        # The offload journals of an earlier run in this directory are not this run's.
        shutil.rmtree(self.opts.out_dir / "offload", ignore_errors=True)
        time.monotonic()
        try:
            if self.opts.secure:
                self._prepare_security()
            locator = self._open_router()
            self.locator = locator
            # For devices and tools that join the run (hil monitor/check/record, a DAQ).
            dump_json(
                self.opts.out_dir / "run.json",
                {
                    "locator": locator,
                    "prefix": self.opts.prefix,
                    "vehicle": self.opts.vehicle,
                    "clock": self.sc.clock,
                    "external": list(self.opts.external),
                    "pid": os.getpid(),
                    **self._secure_info(),
                },
            )
            self._spawn(locator, 0.0)
            self._progress(
                f"started {len(self.procs)} services ({self.sc.clock} clock) on {locator}"
                + "".join(f"; {'+'.join(g)} in one process" for g in self.groups)
                + (
                    f"; waiting for external {', '.join(self.opts.external)}"
                    if self.opts.external
                    else ""
                )
            )
            self._wait_alive()
            self._wait_mesh()
            if self.opts.on_ready is not None:
                self.opts.on_ready(locator)
            n_ticks = round(self.sc.duration_s / self.sc.dt_s)
            t_run0 = time.monotonic()
            if self.sc.clock == "lockstep":
                ticks = self._lockstep(n_ticks)
            else:
                epoch = self._epoch = time.monotonic()
                ticks = self._realtime(epoch)
            wall = time.monotonic() - t_run0
            # Let the last messages arrive, then ask everyone for their counters.
            end = time.monotonic() + 2.0
            while time.monotonic() < end and not self._recording_complete():
                self._drain(0.02)
            if self.sc.clock == "realtime":
                end = time.monotonic() + 0.2
                while time.monotonic() < end:
                    self._drain(0.02)
            statuses = self._collect_status()
            if self.opts.before_stop is not None:
                self.opts.before_stop()
            while self._drain(0.0) is not None:
                pass
            pids = {n: p.pid for n, p in self.procs.items()}
            for n, st in statuses.items():
                pids.setdefault(n, int(st.get("pid", 0)))
        finally:
            self._stop_all()
            if self.bus is not None:
                try:
                    self.bus.close()
                except Exception as exc:  # closing must never mask the run's own error
                    log.warning("closing the router session failed: %s", exc)
        messages: dict[str, list[Any]] = {}
        bad = 0
        for name, payloads in self.recorded.items():
            out = []
            for p in payloads:
                try:
                    out.append(decode(p, TOPICS[name].message))
                except DecodeError:
                    bad += 1
            messages[name] = out
        return RunRecord(
            messages=messages,
            statuses=statuses,
            pids=pids,
            wall_s=wall,
            sim_s=self.sc.duration_s,
            ticks=ticks,
            router_locator=locator,
            rejected_by_harness=bad,
            untrusted_by_harness=self.guard.untrusted_by_topic(),
            restarts=dict(self.supervisor.restarts),
            service_events=list(self.supervisor.events),
            retired_statuses=self.retired,
        )


def run_scenario(scenario: Scenario, opts: RunOptions) -> RunRecord:
    """Run ``scenario`` with ``opts`` (see :class:`Launcher`)."""
    return Launcher(scenario, opts).run()


def dump_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n", encoding="utf-8")


__all__: Sequence[str] = ("RunError", "RunOptions", "RunRecord", "run_scenario")
