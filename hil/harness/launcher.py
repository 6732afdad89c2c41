"""`hil run`'s engine: one run of a scenario, from the router's start to the last status.

The launcher is the run's only fixed point. It puts together the harness's pieces, each in
its own module:

1. the keys of a secure run (:mod:`hil.trust.secure`);
2. the embedded Zenoh router, and who is alive on it (:mod:`hil.harness.router`);
3. ``OUT/run.json``, through which tools and devices join (:mod:`hil.harness.run_dir`);
4. one process per service or group (:mod:`hil.harness.spawner`);
5. the clock: lockstep (:mod:`hil.harness.lockstep`) or realtime (:mod:`hil.harness.realtime`),
   with the service faults carried out around it (:mod:`hil.harness.supervision`);
6. what the harness records for the metrics (:mod:`hil.harness.collector`), and each
   service's status at the end (:mod:`hil.harness.status`).

Every child gets a death signal tied to the launcher, and the launcher stops them all on any
exit path (end of run, Ctrl-C, a crashed service, a stalled service, an exception), so no
process of the run is left behind. The result is a :class:`~hil.harness.run_record.RunRecord`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from hil.harness.collector import Collectors
from hil.harness.dones import DoneBoard
from hil.harness.lockstep import LockstepClock
from hil.harness.options import ROS2_OBSERVER, Progress, RunError, RunOptions
from hil.harness.realtime import run_realtime
from hil.harness.roster import Roster
from hil.harness.router import Router
from hil.harness.run_dir import dump_json, log_tail
from hil.harness.run_record import RunRecord, attach_partial
from hil.harness.scenario import Scenario
from hil.harness.spawner import Spawner, check_groups, group_label, lease_s
from hil.harness.status import collect_status, query_status, wait_mesh
from hil.harness.supervision import Supervision
from hil.trust.guard import HarnessGuard, count_lies
from hil.trust.run_keys import RunSecret
from shared.bus import BusConfig, zenoh_config

if TYPE_CHECKING:
    from hil.trust.secure import SecureSet

log = logging.getLogger(__name__)


def ros2_observers(opts: RunOptions, clock: str) -> dict[str, tuple[str, ...]]:
    """The ROS 2 observer as a lockstep participant (name -> its same-tick upstreams), when
    it runs in lockstep: the run waits for it, so ROS nodes see every tick (docs/ros2.md)."""
    if not (opts.ros2_observer and clock == "lockstep"):
        return {}
    from services.ros2.config import OBSERVER_NAME, OBSERVER_SAME_TICK

    return {OBSERVER_NAME: OBSERVER_SAME_TICK}


def _close_router(router: Router) -> None:
    try:
        router.close()
    except Exception as exc:  # closing must never mask the run's own error
        log.warning("closing the router session failed: %s", exc)


class Launcher:
    """One run: see the module docstring. Use :meth:`run`, which always cleans up."""

    def __init__(self, scenario: Scenario, opts: RunOptions) -> None:
        self.sc = scenario
        self.opts = opts
        self.progress = Progress(opts.progress)
        self.guard = HarnessGuard()
        self.roster = run_roster(scenario, opts)
        if self.roster.is_fleet and opts.external:  # vehicle ids -> their members
            try:
                opts = self.opts = replace(opts, external=self.roster.expand(opts.external))
            except ValueError as exc:
                raise RunError(f"--external: {exc}") from None
        self.groups = check_groups(scenario, opts, lambda n: n in scenario.faults.services)
        self.secure: SecureSet | None = None
        self.board = DoneBoard(ros2_observers(opts, scenario.clock), self.roster)
        self._epoch: float | None = None  # realtime: time.monotonic() of t = 0
        self.clock = LockstepClock(
            scenario,
            self.board,
            self.guard,
            self._not_alive,
            lambda name: log_tail(opts.out_dir, name),
            self.progress,
            self._count_lies,
        )
        # One collector per vehicle (its own topics, and the ship's under the shared id).
        self.collectors = Collectors(self.roster, self.guard, self._present_s)
        self.collector = self.collectors.first
        self.router: Router | None = None
        self.spawner = Spawner(scenario, opts, self.groups, self._identity, self.roster)
        self.run_secret: RunSecret | None = None
        self.supervision: Supervision | None = None

    # -- the pieces' glue ---------------------------------------------------------------------
    def _present_s(self) -> float | None:
        """The run's present: t of the tick after the one issued (lockstep), the time since
        the epoch (realtime; None before it)."""
        if self.sc.clock == "lockstep":
            return self.clock.present_s()
        return None if self._epoch is None else time.monotonic() - self._epoch

    def _count_lies(self, pending: list[str]) -> list[str]:
        """The false done counts ``pending`` wait on (hil/trust/guard.py, ``count_lies``):
        every service's status against what the harness itself took in."""
        assert self.router is not None
        session = self.router.bus.session
        statuses: dict[str, dict[str, Any]] = {}
        for m in self.roster.members:
            for st in query_status(session, self.opts.prefix, m.vehicle, m.service, 0.5):
                statuses[m.name] = st
        refused = self.guard.untrusted_by_topic()
        arrived = self.collectors.arrived()  # a fleet's topics per name, over its vehicles
        for t, n in refused.items():
            arrived[t] = arrived.get(t, 0) + n
        return count_lies(pending, statuses, arrived)

    def _not_alive(self, names: Any) -> list[str]:
        assert self.router is not None
        return self.router.not_alive(names)

    def _identity(self, bus: BusConfig, name: str) -> BusConfig:
        """``bus`` as identity ``name`` of a secure run; unchanged without --secure."""
        if self.secure is None:
            return bus
        from hil.trust.secure import identity_bus

        return identity_bus(self.secure, bus, name)

    def _prepare_security(self) -> None:
        """--secure: the run's keys and access-control file (hil/trust/secure.py)."""
        from hil.trust.keys import KeysError
        from hil.trust.secure import prepare, service_specs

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

    def _open_router(self) -> Router:
        cfg = BusConfig(
            prefix=self.opts.prefix,
            vehicle=self.roster.shared_id,
            mode="router",
            listen=self.opts.listen,
            lease_s=lease_s(self.sc),
        )
        router = Router(self._identity(cfg, "harness"), self.roster)
        # The run's MACs (hil/trust/run_keys.py): the harness signs its ticks, proxy dones and
        # control queries, and refuses what no process of the run sent, counted in its guard.
        assert self.run_secret is not None
        router.bus.auth = self.run_secret.auth()
        router.bus.refused = self.guard.refuse
        # Recorded messages and dones are taken in on Zenoh's thread (no thread to wake per
        # message); in lockstep the last done of a tick issues the next one from there.
        self.collectors.subscribe(router.bus, self.opts.prefix)
        self.clock.subscribe(router.bus, self.opts.prefix, self.roster.shared_id)
        return router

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

    # -- the run ------------------------------------------------------------------------------
    def _start(self, router: Router, supervision: Supervision) -> None:
        """Spawn the services, wait until every one is alive and linked to every other."""
        locator = router.locator
        # For devices and tools that join the run (hil monitor/check/record, a DAQ).
        dump_json(
            self.opts.out_dir / "run.json",
            {
                "locator": locator,
                "prefix": self.opts.prefix,
                "vehicle": self.roster.shared_id,
                **({"vehicles": list(self.roster.vehicles)} if self.roster.is_fleet else {}),
                "clock": self.sc.clock,
                "external": list(self.opts.external),
                "pid": os.getpid(),
                **self._secure_info(),
                **(self.run_secret.run_json() if self.run_secret is not None else {}),
            },
        )
        if self.run_secret is not None:
            for name in self.opts.external:
                path = self.run_secret.private / f"{name}.key"
                self.progress(f"{name}'s run key (docs/bringup.md): {path}")
        self.spawner.spawn_all(locator, 0.0)
        self.progress(started_line(self.sc, self.opts, self.spawner, locator))
        names = self.roster.names
        router.wait_alive(
            (*names, ROS2_OBSERVER) if self.opts.ros2_observer else names,
            (*self.opts.external, *self.opts.ros2_front),  # a ROS node comes when it comes
            self.opts.startup_timeout_s,
            self.opts.wait_external_s,
            lambda: supervision.raise_if_dead("while starting"),
            self.progress,
            self._join_hint(),
        )
        wait_mesh(
            router.bus.session,
            self.opts.prefix,
            self.opts.vehicle,
            self.spawner.procs,
            lambda: supervision.raise_if_dead("while starting"),
            roster=self.roster,
        )

    def _clock(self, router: Router, supervision: Supervision) -> int:
        """Run the scenario's clock to its end; returns the ticks issued."""
        n_ticks = round(self.sc.duration_s / self.sc.dt_s)
        if self.sc.clock == "lockstep":
            return self.clock.run(router.bus, n_ticks, supervision)
        epoch = self._epoch = time.monotonic()
        return run_realtime(self.sc, router, supervision, epoch, self.progress)

    def _settle(self, router: Router) -> None:
        """Let the last messages arrive (everything the last dones count, at most 2 s)."""
        end = time.monotonic() + 2.0
        board = self.board
        while time.monotonic() < end and not self.collectors.complete(
            board.dones, board.observers
        ):
            router.drain(0.02)
        if self.sc.clock == "realtime":
            end = time.monotonic() + 0.2
            while time.monotonic() < end:
                router.drain(0.02)

    def run(self) -> RunRecord:
        """Start, clock, collect, stop. Raises :class:`RunError` with a clear message."""
        self.opts.out_dir.mkdir(parents=True, exist_ok=True)
        # The offload journals of an earlier run in this directory are not this run's.
        shutil.rmtree(self.opts.out_dir / "offload", ignore_errors=True)
        try:
            try:  # a bad $HIL_ZENOH_SETTINGS would stop every process of the run: say it once
                zenoh_config(BusConfig())
            except ValueError as exc:
                raise RunError(str(exc)) from None
            self.run_secret = RunSecret(self.opts.external)
            self.spawner.extra_env = self.run_secret.child_env()
            if self.opts.secure:
                self._prepare_security()
            router = self.router = self._open_router()
            supervision = self.supervision = Supervision(
                self.sc, self.opts, self.spawner, router, self.board, self.collector,
                self.progress,
            )  # fmt: skip
            self._start(router, supervision)
            if self.opts.on_ready is not None:
                self.opts.on_ready(router.locator)
            t_run0 = time.monotonic()
            ticks = self._clock(router, supervision)
            wall = time.monotonic() - t_run0
            self._settle(router)
            statuses = collect_status(
                router.bus.session, self.opts.prefix, self.opts.vehicle, self.roster
            )
            if self.opts.before_stop is not None:
                self.opts.before_stop()
            while router.drain(0.0) is not None:
                pass
            router.announce_end()  # statuses in: devices and twins may stop (docs/protocol.md)
            pids = {n: p.pid for n, p in self.spawner.procs.items()}
            for n, st in statuses.items():
                pids.setdefault(n, int(st.get("pid", 0)))
        except BaseException as exc:  # cut short: keep what was counted (metrics.json)
            attach_partial(exc, self._partial_record())
            raise
        finally:
            # Every step runs even when one is cut short (Ctrl-C during the clean-up): a router
            # session left open keeps its callback thread, which holds the process at exit.
            with contextlib.ExitStack() as steps:  # run last to first
                if self.secure is not None:
                    steps.callback(self.secure.close)  # an ephemeral set's keys end here
                if self.router is not None:
                    steps.callback(_close_router, self.router)
                if self.run_secret is not None:
                    steps.callback(self.run_secret.close)
                steps.callback(self.spawner.stop_all)
        messages, per_vehicle, bad = self.collectors.messages()
        return RunRecord(
            messages=messages,
            vehicle_messages=per_vehicle,
            statuses=statuses,
            pids=pids,
            wall_s=wall,
            sim_s=self.sc.duration_s,
            ticks=ticks,
            router_locator=router.locator,
            rejected_by_harness=bad,
            untrusted_by_harness=self.guard.untrusted_by_topic(),
            unauthenticated_by_harness=dict(router.bus.counters.unauthenticated),
            restarts=dict(supervision.supervisor.restarts),
            service_events=list(supervision.supervisor.events),
            retired_statuses=supervision.retired,
            harness_messages={
                "recorded_in": self.collectors.taken,
                "dones_in": self.clock.dones_taken,
                "ticks_out": ticks if self.sc.clock == "lockstep" else 0,
                "ticks_resent": self.clock.resends,
            },
        )

    def _partial_record(self) -> RunRecord:
        """What a run cut short has counted so far: the services' last status (asked now,
        while they still run: their refusals and fault counters), the harness's refusals, the
        restarts and events; no messages (the series of a cut-short run is not written)."""
        statuses: dict[str, dict[str, Any]] = {}
        router = self.router
        if router is not None:
            try:
                statuses = collect_status(
                    router.bus.session, self.opts.prefix, self.opts.vehicle, self.roster
                )
            except Exception as exc:  # the counts are a courtesy: never mask the run's error
                log.warning("could not ask the services' last status: %s", exc)
        sup = self.supervision
        return RunRecord(
            messages={},
            statuses=statuses,
            pids={n: p.pid for n, p in self.spawner.procs.items()},
            wall_s=0.0,
            sim_s=self.sc.duration_s,
            ticks=max(self.clock.k_issued + 1, 0),
            router_locator=router.locator if router is not None else "",
            untrusted_by_harness=self.guard.untrusted_by_topic(),
            unauthenticated_by_harness=(
                dict(router.bus.counters.unauthenticated) if router is not None else {}
            ),
            restarts=dict(sup.supervisor.restarts) if sup is not None else {},
            service_events=list(sup.supervisor.events) if sup is not None else [],
            retired_statuses=sup.retired if sup is not None else {},
        )


def started_line(sc: Scenario, opts: RunOptions, spawner: Spawner, locator: str) -> str:
    """The progress line of a run whose processes were started: how many, the fleet, the
    process groups, who is waited for."""
    roster = spawner.roster
    n_procs = len({p.pid for p in spawner.procs.values()})
    parts = [
        f"started {len(spawner.procs)} services in {n_procs} processes ({sc.clock} clock) on "
        f"{locator}"
    ]
    if roster.is_fleet:
        parts.append(
            f"a fleet of {len(roster.vehicles)} vehicles ({', '.join(roster.vehicles)}) "
            "around one ship"
        )
    parts += [f"{group_label(g, roster)} in one process" for g in spawner.groups]
    if opts.external:
        parts.append(f"waiting for external {', '.join(opts.external)}")
    parts += [
        f"{n} is the ROS 2 bridge: waiting for a ROS 2 node on /{opts.vehicle}/cmd/wrench "
        "(docs/ros2.md)"
        for n in opts.ros2_front
    ]
    return "; ".join(parts)


def run_roster(sc: Scenario, opts: RunOptions) -> Roster:
    """The run's members (hil/harness/roster.py): a fleet's when the scenario has two or more
    vehicles, else the seven services of ``opts.vehicle``. What a fleet cannot do yet is
    refused here, by name."""
    if not sc.is_fleet:
        return Roster.single(opts.vehicle)
    refused = [
        (opts.external and opts.groups, "--external with --group"),
        (opts.ros2, "--ros2"),
        (opts.secure, "--secure (the access policy is written for one vehicle's keys)"),
    ]
    for given, what in refused:
        if given:
            raise RunError(f"{what} is not supported in a fleet run yet (docs/fleet.md)")
    return Roster(sc.fleet.shared_id, sc.vehicle_ids)


def run_scenario(scenario: Scenario, opts: RunOptions) -> RunRecord:
    """Run ``scenario`` with ``opts`` (see :class:`Launcher`)."""
    return Launcher(scenario, opts).run()
