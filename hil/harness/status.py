"""The services' status answers (``PREFIX/VEHICLE/status/NAME``, JSON counters): collected at
the end of a run, before a planned kill (the incarnation's last counters), and while waiting
until every service is linked to every other one."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from shared.bus import query_json
from shared.names import SERVICES
from shared.protocol import status_key

log = logging.getLogger(__name__)


def query_status(
    session: zenoh.Session, prefix: str, vehicle: str, name: str, timeout_s: float
) -> list[dict[str, Any]]:
    """Every status answer of ``name`` within ``timeout_s``."""
    return query_json(session, status_key(prefix, vehicle, name), timeout_s)


def collect_status(session: zenoh.Session, prefix: str, vehicle: str) -> dict[str, dict[str, Any]]:
    """The last status answer of each service (those that answer within 2 s)."""
    out: dict[str, dict[str, Any]] = {}
    for name in SERVICES:
        for reply in query_status(session, prefix, vehicle, name, 2.0):
            out[name] = reply
    return out


def wait_mesh(
    session: zenoh.Session,
    prefix: str,
    vehicle: str,
    spawned: Iterable[str],
    raise_if_dead: Callable[[], None],
    timeout_s: float = 5.0,
) -> None:
    """Wait until every spawned service has a direct link to every other one.

    Until a pair is linked the router brokers its messages, and a sample sent through the
    router just before the link comes up could arrive after one sent on the link: lockstep
    needs each topic in order. After ``timeout_s`` the run goes on (the router still
    delivers everything) with a warning. ``raise_if_dead`` names a service that exits now,
    with its last log lines.
    """
    names = [n for n in SERVICES if n in set(spawned)]
    deadline = time.monotonic() + timeout_s
    while True:
        st: dict[str, dict[str, Any]] = {}
        for name in names:
            for reply in query_status(session, prefix, vehicle, name, 1.0):
                st[name] = reply
        raise_if_dead()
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
