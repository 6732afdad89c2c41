"""The lockstep clock: tick k+1 is issued once every service is done with tick k.

The harness publishes ``clock/tick`` (k, t_k = k T_c) and takes in every ``clock/done/NAME``
on Zenoh's thread. Without service faults the callback that takes in the last done of tick k
issues k+1 itself (one thread fewer on the critical path) and the main thread only watches for
deaths, stalls and progress; with service faults every tick waits for the main thread, where
the supervisor kills, restarts and stands in for services before the tick
(:mod:`hil.harness.supervision`). A done that the protocol cannot produce (for a tick not yet
issued, going back, counting another service's topics) is refused and counted as untrusted
(:class:`~hil.trust.guard.HarnessGuard`).

Liveness: a service that is alive but slow is waited for and named every
:data:`SLOW_REPORT_S`; one that has lost its liveliness token, or is silent beyond the
scenario's ``stall_timeout_s``, stops the run with an error naming it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable
from typing import Protocol

from hil.harness.dones import DoneBoard
from hil.harness.options import Progress, RunError
from hil.harness.scenario import Scenario
from hil.trust.guard import HarnessGuard
from shared.bus import Bus, TopicPublisher
from shared.protocol import TOPICS, ClockTick, DecodeError, Done, decode, done_key

log = logging.getLogger(__name__)

SLOW_REPORT_S = 2.0
"""Lockstep: a tick waiting this long for a service names it on the progress line."""

TICK_RESEND_S = 1.0
"""Lockstep: a tick still waited for after this long is published once more. A service takes
a repeat of the tick it waits for as nothing new (``shared/runtime.py``), so the repeat costs
nothing, and it recovers a tick lost on the way. (Once in this round's runs on a loaded
machine, a run stalled at tick 0 with every service alive; the cause was not found, and a
lost tick is the one this can mend: a lost done still stops the run, naming the service.)"""


class TickSupervisor(Protocol):
    """What the clock asks of the service supervisor (:mod:`hil.harness.supervision`)."""

    @property
    def faults_planned(self) -> bool:
        """True when some service will be killed or restarted (every tick then waits for the
        main thread)."""

    def supervise_lockstep(self, k: int, t_s: float) -> None:
        """Before tick k: planned kills, due restarts, proxy dones for services that are down."""

    def unsupervised_deaths(self, t_s: float, k: int) -> list[str]:
        """Dead services that stop the run (``"NAME (exit code N)"``)."""


class LockstepClock:
    """Issues the ticks of one lockstep run (see the module docstring).

    Parameters
    ----------
    sc : Scenario
        Period, duration and stall limit.
    board : DoneBoard
        The services' last dones (its lock also guards this clock's state).
    guard : HarnessGuard
        Judges each done before it counts.
    not_alive : callable
        Those of the given services without a liveliness token.
    log_tail : callable
        The last lines of a service's log, for the error of one that died.
    progress : Progress
        The run's progress lines.
    audit : callable, optional
        ``audit(pending)``: the false counts the services in ``pending`` wait on (one line
        each, :func:`hil.trust.guard.count_lies`), asked once a tick has waited
        :data:`SLOW_REPORT_S`: a stall on messages that were never put ends the run at once,
        naming the liar, instead of after ``stall_timeout_s``.
    """

    def __init__(
        self,
        sc: Scenario,
        board: DoneBoard,
        guard: HarnessGuard,
        not_alive: Callable[[Iterable[str]], list[str]],
        log_tail: Callable[[str], str],
        progress: Progress,
        audit: Callable[[list[str]], list[str]] | None = None,
    ) -> None:
        self.sc = sc
        self.audit = audit
        self.board = board
        self.guard = guard
        self.not_alive = not_alive
        self.log_tail = log_tail
        self.progress = progress
        self._evt = threading.Event()
        # The last tick issued, the tick being prepared (a done for it is genuine: proxy dones
        # go out before the tick, and services that step on dones answer them), and the last
        # one the done callback may issue by itself (-1: every tick goes through the main
        # thread, which supervises services).
        self.k_issued = -1
        self._k_next = -1
        self._auto_last = -1
        self._tick_pub: TopicPublisher | None = None
        self.dones_taken = 0
        """Dones taken in, refused ones included (hil bench: messages per tick)."""
        self.resends = 0
        """Ticks published again (:data:`TICK_RESEND_S`)."""

    def subscribe(self, bus: Bus, prefix: str, vehicle: str) -> None:
        """Take in every participant's dones on ``bus`` (the router's session): a member's
        under its own key chunk (a fleet's, hil/harness/roster.py), an observer's under
        ``vehicle``'s."""
        board = self.board
        for s in board.participants:
            where = vehicle if s in board.observers else board.roster.member(s).vehicle
            service = board.service_of(s)
            bus.subscribe_direct(done_key(prefix, where, service), s, self._on_done)

    def present_s(self) -> float:
        """The run's present: t of the tick after the one issued."""
        return (max(self.k_issued, 0) + 1) * self.sc.dt_s

    def _on_done(self, who: str, payload: bytes) -> None:
        """A service's done (on Zenoh's thread). When it completes tick k and the clock may run
        on by itself (:attr:`_auto_last`), issue k+1 at once; else wake the main thread."""
        try:
            d = decode(payload, Done)
        except DecodeError as exc:
            log.warning("harness: bad done from %s: %s", who, exc)
            return
        board = self.board
        with board.lock:
            self.dones_taken += 1
            prev = board.dones[who]
            bound = max(self.k_issued, self._k_next)
            code = self.guard.done(board.service_of(who), d, prev, bound, self.sc.dt_s)
            if code:
                self.guard.refuse(f"done/{who}", code)
            if code is None:
                board.dones[who] = d
            k = self.k_issued
            if k < 0 or any(board.tick_of(s) < k for s in board.participants):
                return
            if k < self._auto_last:
                self._issue(k + 1)
                return
        self._evt.set()  # tick k complete: the main thread issues the next, or ends

    def _issue(self, k: int) -> None:
        """Publish tick k (caller holds the board's lock)."""
        assert self._tick_pub is not None
        self.k_issued = k
        self._tick_pub.publish(ClockTick(seq=0, t_s=k * self.sc.dt_s, tick=k, dt_s=self.sc.dt_s))

    def _resend(self, k: int, pending: list[str]) -> None:
        """Publish tick k again (see :data:`TICK_RESEND_S`)."""
        with self.board.lock:
            if self.k_issued != k:
                return
            self.resends += 1
            self._issue(k)
        log.info("lockstep: tick %d sent again (no done yet from %s)", k, ", ".join(pending))

    def _next(self, k: int, n_ticks: int, auto: bool, supervisor: TickSupervisor) -> None:
        """Prepare and issue tick k+1 from the main thread."""
        t_next = (k + 1) * self.sc.dt_s
        with self.board.lock:
            self._k_next = k + 1
        supervisor.supervise_lockstep(k + 1, t_next)
        with self.board.lock:
            if auto:
                self._auto_last = n_ticks
            self._issue(k + 1)

    def run(self, bus: Bus, n_ticks: int, supervisor: TickSupervisor) -> int:
        """Issue ticks 0..n_ticks, each once every service is done with the one before;
        returns the number of ticks issued."""
        self._tick_pub = bus.publisher(TOPICS["tick"])
        dt = self.sc.dt_s
        t_wall0 = time.monotonic()
        next_report = 0.0
        auto = not supervisor.faults_planned
        seen_k, t_issue, last_check = -1, t_wall0, t_wall0
        next_slow = SLOW_REPORT_S
        resent_k = -1
        while True:
            with self.board.lock:
                k = self.k_issued
                pending = self.board.pending(k)
            if k >= 0 and not pending and k >= n_ticks:
                break
            if not pending and not (auto and k >= 0):
                self._next(k, n_ticks, auto, supervisor)
                continue
            now = time.monotonic()
            if k != seen_k:
                seen_k, t_issue, next_slow = k, now, SLOW_REPORT_S
                if self.progress.enabled and k * dt >= next_report:
                    self._report(k * dt, now - t_wall0)
                    next_report += max(self.sc.duration_s / 10, dt)
            if now - last_check > 0.05:
                last_check = now
                self._raise_on_death(supervisor, k)
                if pending and k >= 0 and k != resent_k and now - t_issue > TICK_RESEND_S:
                    resent_k = k
                    self._resend(k, pending)
                if pending:
                    next_slow = self._check_pending(pending, k, now - t_issue, next_slow)
                else:
                    next_slow = SLOW_REPORT_S
            self._evt.wait(0.05)
            self._evt.clear()
        return n_ticks + 1

    def _report(self, t_s: float, wall: float) -> None:
        self.progress(
            f"  t = {t_s:6.1f} / {self.sc.duration_s:g} s   "
            f"wall {wall:6.1f} s   rtf {t_s / wall if wall > 0 else 0:6.1f}"
        )

    def _raise_on_death(self, supervisor: TickSupervisor, k: int) -> None:
        t_s = k * self.sc.dt_s
        dead = supervisor.unsupervised_deaths(t_s, k)
        if dead:
            name = dead[0].split(" ")[0]
            raise RunError(
                f"service {dead[0]} died at t = {t_s:.2f} s (tick {k}):\n{self.log_tail(name)}"
            )

    def _check_pending(
        self, pending: list[str], k: int, waited_s: float, next_slow: float
    ) -> float:
        """Lockstep liveness: tick k has waited ``waited_s`` for ``pending``. A service that has
        lost its liveliness token (for longer than a report period), or is silent beyond
        ``stall_timeout_s``, stops the run; one that is alive but slow is waited for and named
        every :data:`SLOW_REPORT_S`. Returns when to report next."""
        t_s = k * self.sc.dt_s
        limit = self.sc.stall_timeout_s
        gone = self.not_alive(pending)
        if waited_s > limit or (gone and waited_s > SLOW_REPORT_S):
            extra = f" ({', '.join(gone)} not alive)" if gone else ""
            raise RunError(
                f"lockstep stalled at tick {k} (t = {t_s:.2f} s): no done from "
                f"{', '.join(pending)} within {min(waited_s, limit):.3g} s{extra}"
            )
        if waited_s < next_slow:
            return next_slow
        lies = self.audit(pending) if self.audit is not None else []
        if lies:
            raise RunError(
                f"lockstep stalled at tick {k} (t = {t_s:.2f} s) on counts that were never "
                f"put: {'; '.join(lies)}"
            )
        # The slow ones have every input of tick k; the others wait on them.
        with self.board.lock:
            slow = [
                s
                for s in pending
                if all(self.board.tick_of(u) >= k for u in self.board.same_tick(s))
            ] or pending
        behind = [s for s in pending if s not in slow]
        self.progress(
            f"  t = {t_s:6.2f} s: waiting for {', '.join(slow)} (alive, no done for "
            f"{waited_s:.0f} s; the run stops after {limit:g} s)"
            + (f"; {', '.join(behind)} waiting on it" if behind else "")
        )
        return next_slow + SLOW_REPORT_S
