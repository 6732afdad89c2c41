"""The run's embedded Zenoh router and who is alive on it.

The launcher's own session runs in router mode on a free loopback port (``tcp/127.0.0.1:0``,
read back from the admin space, so no port is guessed); every service connects to it, learns
of the others from it and then links to them directly. The same session follows the services'
liveliness tokens (:attr:`Router.alive`), and the other pieces of the harness subscribe on
:attr:`Router.bus` to what they take in (recorded topics, dones).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from hil.harness.options import Progress, RunError
from hil.harness.roster import Roster
from shared.bus import Bus, BusConfig, session_locators
from shared.protocol import alive_key, run_key

ALIVE_EVENT = "\x00alive"
"""Tag of a liveliness change in :attr:`Router.inbox` (the payload is the service name)."""


class Router:
    """The harness's router session: locator, liveliness, and the inbox of liveliness events.

    Parameters
    ----------
    cfg : BusConfig
        The session (mode ``router``), with the harness identity when the run is secure.
    """

    def __init__(self, cfg: BusConfig, roster: Roster | None = None) -> None:
        self.prefix, self.vehicle = cfg.prefix, cfg.vehicle
        # A fleet's members live under several key chunks (hil/harness/roster.py): their
        # tokens are watched under every chunk and named as members (``plant@auv2``).
        self.roster = roster if roster is not None and roster.is_fleet else None
        try:
            self.bus = Bus(cfg, "harness")
        except zenoh.ZError as exc:  # e.g. --listen on an address in use or not this host's
            first = str(exc).split(" at /")[0]
            if cfg.security is not None:  # zenoh names no file: say which one is wrong
                from hil.trust.keys import pair_problem

                sec = cfg.security
                cause = pair_problem(sec.cert, sec.key, sec.ca)
                first = f"{cause} (TLS: {first})" if cause else first
            where = ", ".join(cfg.listen)
            raise RunError(f"cannot open the run's router on {where}: {first}") from None
        all_locs = session_locators(self.bus.session)
        locs = [loc for loc in all_locs if "127.0.0.1" in loc] or all_locs
        if not locs:
            self.bus.close()
            raise RunError("the embedded Zenoh router is not listening on any locator")
        self.locator = locs[0]
        self.alive: set[str] = set()
        self.alive_lock = threading.Lock()
        self.inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        watched = alive_key(self.prefix, "*" if self.roster else self.vehicle, "*")
        self._alive_sub: Any = self.bus.session.liveliness().declare_subscriber(
            watched, self._on_alive, history=True
        )
        # Held while the run is on; devices stop on its going (docs/protocol.md, "End of the
        # run"). It also goes when this process dies: a device never outlives its harness.
        self._run_token: Any = self.bus.session.liveliness().declare_token(
            run_key(self.prefix, self.vehicle)
        )

    def announce_end(self) -> None:
        """The run is over: withdraw the run token (once; the statuses are collected)."""
        token, self._run_token = self._run_token, None
        if token is not None:
            token.undeclare()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        name = parts[-1]
        if self.roster is not None and len(parts) >= 4:
            name = self.roster.name_of(parts[-3], name)
        with self.alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)
        self.inbox.put((ALIVE_EVENT, name.encode()))

    def is_alive(self, name: str) -> bool:
        with self.alive_lock:
            return name in self.alive

    def not_alive(self, names: Iterable[str]) -> list[str]:
        """Those of ``names`` that hold no liveliness token now."""
        with self.alive_lock:
            return [n for n in names if n not in self.alive]

    def drain(self, block_s: float) -> tuple[str, bytes] | None:
        """Wait up to ``block_s`` for a liveliness event (recorded messages and dones do not
        come through the inbox)."""
        try:
            return self.inbox.get(timeout=block_s)
        except queue.Empty:
            return None

    def wait_gone(self, name: str, timeout_s: float) -> None:
        """Wait (at most ``timeout_s``) until ``name``'s token is gone."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self.is_alive(name):
                return
            time.sleep(0.005)

    def wait_alive(
        self,
        need: Iterable[str],
        external: Iterable[str],
        startup_timeout_s: float,
        wait_external_s: float | None,
        check_deaths: Callable[[], None],
        progress: Progress,
        join_hint: str = "",
    ) -> None:
        """Wait for every liveliness token of ``need``; name what is still missing every 3 s.

        Spawned services get ``startup_timeout_s``; external pieces ``wait_external_s``
        (None: wait until Ctrl-C, as a bring-up session may take a while). ``check_deaths``
        raises when a spawned process has exited.
        """
        need = set(need)
        external = set(external)
        t_start = time.monotonic()
        t_report = t_start
        while True:
            with self.alive_lock:
                missing = sorted(need - self.alive)
            if not missing:
                return
            check_deaths()
            now = time.monotonic()
            waited = now - t_start
            ext_missing = [m for m in missing if m in external]
            own_missing = [m for m in missing if m not in external]
            keys = ", ".join(self._alive_key(m) for m in ext_missing)
            if now - t_report >= 3.0:
                parts = []
                if ext_missing:
                    parts.append(
                        f"external {', '.join(ext_missing)} (no liveliness token on {keys}; "
                        f"connect it to {self.locator}{join_hint})"
                    )
                if own_missing:
                    parts.append(", ".join(own_missing) + " to start")
                progress(f"still waiting for {' and '.join(parts)} ({waited:.0f} s)")
                t_report = now
            if own_missing and waited > startup_timeout_s:
                raise RunError(
                    f"gave up after {startup_timeout_s:g} s waiting for "
                    f"{', '.join(own_missing)} to announce itself"
                )
            if ext_missing and wait_external_s is not None and waited > wait_external_s:
                raise RunError(
                    f"gave up after {wait_external_s:g} s (--wait) waiting for external "
                    f"{', '.join(ext_missing)}: nothing announced itself on {keys}"
                )
            time.sleep(0.02)

    def _alive_key(self, name: str) -> str:
        if self.roster is None:
            return alive_key(self.prefix, self.vehicle, name)
        m = self.roster.member(name)
        return alive_key(self.prefix, m.vehicle, m.service)

    def close(self) -> None:
        self.bus.close()
