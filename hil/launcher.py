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
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from hil.guard import HarnessGuard
from hil.scenario import Scenario
from services.acquisition.service import AcquisitionService
from services.controller.service import ControllerService
from services.localizer.service import LocalizerService
from services.modem.service import ModemService
from services.plant.service import PlantService
from services.ship.service import ShipService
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

log = logging.getLogger(__name__)

SERVICE_CLASSES: dict[str, type[Service[Any]]] = {
    cls.NAME: cls
    for cls in (
        ShipService,
        PlantService,
        AcquisitionService,
        LocalizerService,
        ControllerService,
        ModemService,
    )
}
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
        self._auto_last = -1
        self._tick_pub: TopicPublisher | None = None
        self._epoch: float | None = None  # realtime: time.monotonic() of t = 0
        self.guard = HarnessGuard()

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
        )
        try:
            self.bus = Bus(cfg, "harness")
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
            code = self.guard.done(who, d, prev, self._k_issued, self.sc.dt_s)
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

    def _service_config(self, name: str) -> Any:
        return getattr(self.sc, name)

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
        )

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
            zids = {n: s.get("zid") for n, s in st.items()}
            if len(zids) == len(names) and all(
                {zids[o] for o in names if o != n} <= set(st[n].get("peers", ())) for n in names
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
                path, self._service_config(name), bus, runtime, to_mapping(self.sc.faults)
            )
            if name in self.opts.external:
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
                        f"connect it to {self.locator})"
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
        stall = self.sc.stall_timeout_s
        t_wall0 = time.monotonic()
        next_report = 0.0
        auto = not self.supervisor.spec.services
        seen_k, t_issue, last_check = -1, t_wall0, t_wall0
        while True:
            with self._clock_lock:
                k = self._k_issued
                pending = [s for s in SERVICES if self._done_tick(s) < k] if k >= 0 else []
            if k >= 0 and not pending and k >= n_ticks:
                break
            if not pending and not (auto and k >= 0):
                t_next = (k + 1) * dt
                self._supervise_lockstep(k + 1, t_next)
                with self._clock_lock:
                    if auto:
                        self._auto_last = n_ticks
                    self._issue(k + 1)
                continue
            now = time.monotonic()
            if k != seen_k:
                seen_k, t_issue = k, now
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
                if pending and now - t_issue > stall:
                    with self.alive_lock:
                        gone = [s for s in pending if s not in self.alive]
                    extra = f" ({', '.join(gone)} not alive)" if gone else ""
                    raise RunError(
                        f"lockstep stalled at tick {k} (t = {t_s:.2f} s): no done from "
                        f"{', '.join(pending)} within {stall:g} s{extra}"
                    )
            self._clock_evt.wait(0.05)
            self._clock_evt.clear()
        return n_ticks + 1

    def _realtime(self, epoch: float) -> int:
        assert self.bus is not None
        tick_pub = self.bus.publisher(TOPICS["tick"])
        k = 0
        next_beat = epoch
        next_report = epoch
        end = epoch + self.sc.duration_s
        while True:
            now = time.monotonic()
            if now >= end:
                break
            if now >= next_beat:
                # A time beacon for services that join late; realtime services keep their own time.
                tick_pub.publish(ClockTick(seq=0, t_s=now - epoch, tick=k, dt_s=self.sc.dt_s))
                k += 1
                next_beat += 1.0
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
        bus = self._service_bus(self.locator)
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
        time.monotonic()
        try:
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
                },
            )
            self._spawn(locator, 0.0)
            self._progress(
                f"started {len(self.procs)} services ({self.sc.clock} clock) on {locator}"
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
