"""Service faults (``docs/faults.md``): planned kills, restarts, and proxy dones.

Before each lockstep tick (and every 50 ms in realtime) the supervisor kills the services whose
kill is due (SIGKILL; their last status is kept, so their counters are not lost), restarts those
whose restart is due (a new process that rejoins at that tick, continuing its predecessor's put
counts and sequence numbers, the plant from the last recorded pose), and while a service is
down publishes a *proxy done* for it with the put counts it had reached: its readers then wait
for exactly what it put before it died, and step without it. A service without service faults
that dies stops the run.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from hil.harness.collector import Collector
from hil.harness.dones import SERVICE_CLASSES, DoneBoard
from hil.harness.options import Progress, RunError, RunOptions
from hil.harness.router import Router
from hil.harness.run_dir import log_tail
from hil.harness.scenario import Scenario
from hil.harness.spawner import Spawner
from hil.harness.status import query_status, wait_mesh
from shared.faults import Supervisor
from shared.protocol import TOPICS, Done, done_key
from shared.runtime import PROXY_DONE_SEQ, RuntimeConfig

log = logging.getLogger(__name__)


class Supervision:
    """Carries out the scenario's service faults on the run's processes.

    Parameters
    ----------
    sc, opts : Scenario, RunOptions
        The run (``sc.faults.services`` says what to kill and restart).
    spawner, router, board, collector
        The processes, who is alive, the services' last dones, the recorded states.
    progress : Progress
        The run's progress lines.
    """

    def __init__(
        self,
        sc: Scenario,
        opts: RunOptions,
        spawner: Spawner,
        router: Router,
        board: DoneBoard,
        collector: Collector,
        progress: Progress,
    ) -> None:
        self.sc = sc
        self.opts = opts
        self.spawner = spawner
        self.router = router
        self.board = board
        self.collector = collector
        self.progress = progress
        self.supervisor = Supervisor(sc.faults)
        self.retired: dict[str, list[dict[str, Any]]] = {}

    @property
    def faults_planned(self) -> bool:
        return bool(self.supervisor.spec.services)

    def supervised(self, name: str) -> bool:
        return self.supervisor.supervised(name)

    def raise_if_dead(self, when: str) -> None:
        """A process that exited on its own (not one taken down on purpose) stops the run."""
        self.spawner.raise_if_dead(when, set(self.supervisor.down))

    def supervise_lockstep(self, k: int, t_s: float) -> None:
        """Before tick k: planned kills, due restarts, and a proxy done for each service that
        is down (so the clock does not stall on it)."""
        sup = self.supervisor
        for name in sup.kills_due(t_s):
            self._kill(name, t_s)
        for name in sup.restarts_due(t_s):
            self._restart(name, k, t_s, 0.0)
        for name in sup.down:
            self._proxy_done(name, k, t_s)

    def supervise_realtime(self, t_s: float, epoch: float) -> None:
        sup = self.supervisor
        for name in sup.kills_due(t_s):
            self._kill(name, t_s)
        for name in sup.restarts_due(t_s):
            self._restart(name, int(t_s / self.sc.dt_s), t_s, epoch)

    def unsupervised_deaths(self, t_s: float, k: int) -> list[str]:
        """Dead services that stop the run; a supervised one is marked down instead."""
        out = []
        for entry in self.spawner.dead(set(self.supervisor.down)):
            name = entry.split(" ")[0]
            if not self.supervisor.supervised(name):
                out.append(entry)
                continue
            code = self.spawner.procs[name].returncode
            self.progress(f"  {name} died (exit code {code}) at t = {t_s:.2f} s")
            self.supervisor.on_death(name, t_s, f"exit code {code}")
            if k >= 0 and self.board.tick_of(name) < k:
                self._proxy_done(name, k, t_s)
        return out

    def _proxy_done(self, name: str, k: int, t_s: float) -> None:
        """Publish done(k) for ``name`` with the put counts it had reached: its readers then
        wait for exactly what it put before it died, and step without it."""
        counts = self.board.counts_of(name)
        done = Done(
            seq=PROXY_DONE_SEQ,  # a stand-in: readers stop waiting for what died in flight
            t_s=t_s,
            tick=k,
            n_topics=len(counts),
            topic_ids=np.array(list(counts), np.uint32),
            put_counts=np.array(list(counts.values()), np.uint32),
        )
        self.board.dones[name] = done
        self.router.bus.put_key(done_key(self.opts.prefix, self.opts.vehicle, name), done.encode())

    def _kill(self, name: str, t_s: float) -> None:
        if not self.spawner.is_running(name):
            log.warning("cannot kill %s at t = %.2f s: not a running child", name, t_s)
            return
        # Its last counters: the successor continues its sequence numbers from them. The
        # answer is checked (hil/harness/status.py), so a ``faults`` row's ``last_seq`` that
        # :meth:`_rejoin_runtime` reads is an int when it is there at all.
        last = query_status(self.router.bus.session, self.opts.prefix, self.opts.vehicle, name, 1.0)
        self.retired.setdefault(name, []).extend(last[:1])
        self.spawner.kill(name)
        self.router.wait_gone(name, 3.0)
        self.progress(f"  killed {name} (SIGKILL) at t = {t_s:.2f} s")
        self.supervisor.on_death(name, t_s, "killed (SIGKILL)")

    def _rejoin_runtime(self, name: str, k: int, epoch: float) -> RuntimeConfig:
        """The clocking of ``name``'s next incarnation: it rejoins at tick k, has taken what its
        producers' dones count, and continues its predecessor's counts and sequence numbers."""
        cls = SERVICE_CLASSES[name]
        taken = []
        for topic in cls.INPUTS:
            producer = TOPICS[topic].publisher
            d = self.board.dones.get(producer)
            if d is not None:
                taken.append((topic, d.counts().get(TOPICS[topic].id, 0)))
        last = (self.retired.get(name) or [{}])[-1].get("faults", {})
        counts = self.board.counts_of(name)
        put_base = []
        for topic in cls.OUTPUTS:
            n = counts.get(TOPICS[topic].id, 0)
            put_base.append((topic, n, int(last.get(topic, {}).get("last_seq", n))))
        return RuntimeConfig(
            clock=self.sc.clock,
            dt_s=self.sc.dt_s,
            epoch_monotonic=epoch,
            seed=self.sc.seed,
            start_tick=k,
            taken_base=tuple(taken),
            put_base=tuple(put_base),
        )

    def _restart(self, name: str, k: int, t_s: float, epoch: float) -> None:
        """Start ``name`` again; in lockstep it rejoins at tick k (the clock waits for it)."""
        runtime = self._rejoin_runtime(name, k, epoch)
        n_restart = self.supervisor.restarts[name] + 1
        cfg = self.spawner.restart_config(name, self.collector.last_auv_state())
        proc = self.spawner.respawn(name, cfg, runtime, n_restart)
        t_spawn = time.monotonic()
        deadline = t_spawn + self.opts.startup_timeout_s
        while not self.router.is_alive(name):
            if proc.poll() is not None:
                raise RunError(
                    f"{name} died while restarting:\n{log_tail(self.opts.out_dir, name)}"
                )
            if time.monotonic() > deadline:
                raise RunError(f"{name} did not announce itself after its restart")
            time.sleep(0.01)
        # Before it gets a tick, let every other service link to it directly (as at the
        # start): published while its links were still coming up, its first outputs made the
        # restarted process block in a put on Zenoh's only thread, and the run stalled with
        # it "not alive" (issue 12).
        wait_mesh(
            self.router.bus.session,
            self.opts.prefix,
            self.opts.vehicle,
            self.spawner.procs,
            lambda: self.raise_if_dead("while starting"),
        )
        self.supervisor.on_restart(name, t_s, k)
        waited = "; the clock waited" if self.sc.clock == "lockstep" else ""
        self.progress(
            f"  restarted {name} at t = {t_s:.2f} s (tick {k}, pid {proc.pid}, up after "
            f"{time.monotonic() - t_spawn:.1f} s wall{waited})"
        )
