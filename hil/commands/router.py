"""`hil router`: the run's Zenoh router on its own, for a deployment without Docker.

compose.yaml runs a ``zenoh`` container (zenohd with the ``zenohd.json5`` that `hil keys init`
writes: router mode, mutual TLS as the harness identity, the access-control policy of
``acl.json``, no multicast scouting). This verb opens the same router in this process, from
the same pieces the launcher's embedded router uses (:class:`hil.harness.router.Router` over
:func:`shared.bus.zenoh_config`), so the services, the clock master (``python -m
services.clock``) and the tools can be started by hand on one or several hosts.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from hil.commands import COMMANDS

DEFAULT_PORT = 7447
"""compose.yaml's router port (Zenoh's own default)."""


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "router",
        help=COMMANDS["router"],
        description=(
            "Start a run's Zenoh router without Docker, configured as compose.yaml's zenoh "
            "container: router mode, multicast scouting off, and with --keys DIR mutual TLS "
            "as the harness identity (DIR/harness.pem) under the access-control policy "
            "DIR/acl.json (the one `hil keys init` writes, as zenohd.json5 holds it). It "
            "prints the locators it listens on (connect the services with HIL_CONNECT=LOCATOR "
            "and the tools with --connect LOCATOR), then who announces itself alive, and runs "
            "until Ctrl-C or SIGTERM (exit status 0; 2 when it cannot open). Without --keys it "
            "listens on loopback only: a router reachable from other hosts needs --keys, or "
            "anyone on the network could steer the vehicle (docs/security.md)."
        ),
    )
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="LOCATOR",
        help=f"where to listen (repeatable; default tcp/127.0.0.1:{DEFAULT_PORT}, or tls/ "
        "with --keys; port 0 takes a free one)",
    )
    p.add_argument(
        "--keys",
        type=Path,
        metavar="DIR",
        help="a key folder of `hil keys init`: mutual TLS and its access-control policy",
    )
    p.add_argument("--prefix", default="hil", help="key prefix of the run (default hil)")
    p.add_argument("--vehicle", default="auv1", help="vehicle id of the run (default auv1)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.harness.join import JoinError, target_security
    from hil.harness.options import RunError
    from hil.harness.router import ALIVE_EVENT, Router
    from shared.bus import BusConfig, session_locators
    from shared.security import as_tls, beyond_loopback

    listen = tuple(args.listen) or (f"tcp/127.0.0.1:{DEFAULT_PORT}",)
    security = None
    if args.keys is not None:
        try:  # the harness's identity, as compose's router holds it (hil/trust/secure.py)
            security = target_security({"secure": True}, args.keys, "harness")
        except JoinError as exc:
            print(f"hil router: {exc}", file=sys.stderr)
            return 2
        listen = tuple(as_tls(ep) for ep in listen)
    elif beyond_loopback(listen):
        print(
            f"hil router: {', '.join(beyond_loopback(listen))} is reachable from other hosts: "
            "give --keys DIR (hil keys init DIR --host HOST) so that every link is mutual TLS "
            "under the access-control policy (docs/security.md)",
            file=sys.stderr,
        )
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        cfg = BusConfig(
            prefix=args.prefix,
            vehicle=args.vehicle,
            mode="router",
            listen=listen,
            security=security,
        )
        router = Router(cfg)
    except (RunError, ValueError, OSError) as exc:  # a bad locator, a missing or bad key file
        print(f"hil router: {exc}", file=sys.stderr)
        return 2
    try:
        for loc in session_locators(router.bus.session):
            print(f"hil router: listening on {loc}", flush=True)
        secure = f", mutual TLS with {args.keys}" if security is not None else ""
        print(f"hil router: {args.prefix}/{args.vehicle}{secure}; Ctrl-C stops it", flush=True)
        while not stop.is_set():
            event = router.drain(0.2)
            if event is not None and event[0] == ALIVE_EVENT:
                name = event[1].decode(errors="replace")
                state = "alive" if router.is_alive(name) else "gone"
                print(f"hil router: {name} {state}", flush=True)
    finally:
        router.close()
    print("hil router: stopped", flush=True)
    return 0
