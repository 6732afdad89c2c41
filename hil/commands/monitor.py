"""`hil monitor`: a live table of a run's topics (rate, jitter, size, gaps, alive)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

from hil.commands import COMMANDS
from hil.commands.common import add_target_args, say_identity


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "monitor",
        help=COMMANDS["monitor"],
        description=(
            "Listen to a running emulation (or a device) and show, per key, the message rate "
            "and jitter, payload size, sequence gaps, decode errors with the last reason, and "
            "which services are alive; in realtime, warnings when services disagree on the run's "
            "epoch or a key's data is stale or silent; from the services' status counters, in "
            "either clock, acquisition buffers extrapolated past the truth they were made from "
            "and realtime deadline misses (with how many came while it watched). Refreshes "
            "every second until Ctrl-C."
        ),
    )
    p.add_argument("keyexpr", nargs="?", help="what to watch (default: PREFIX/VEHICLE/**)")
    add_target_args(p)
    p.add_argument("--once", type=float, metavar="S", help="listen S seconds, print, exit")
    p.add_argument("--json", action="store_true", help="with --once: print JSON, not a table")
    p.add_argument(
        "--window", type=float, default=5.0, help="seconds the rate is measured over (default 5)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.harness.join import JoinError, open_session, resolve_target
    from hil.observe.monitor import Monitor, render

    try:
        target = resolve_target(args, "monitor")
        say_identity("monitor", target.security, args.identity, "monitor")
        session = open_session(target)
    except JoinError as exc:
        print(f"hil monitor: {exc}", file=sys.stderr)
        return 2
    mon = Monitor(session, target, args.keyexpr or f"{target.base}/**")
    stop = threading.Event()
    if args.once is None:
        signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        if args.once is not None:
            mon.pump(time.monotonic() + args.once)
            mon.check_epochs()
            snap = mon.snapshot(max(args.once, 1e-3))
            print(json.dumps(snap, indent=1) if args.json else render(snap))
            return 0
        tty = sys.stdout.isatty()
        while not stop.is_set():
            mon.pump(time.monotonic() + 1.0)
            mon.check_epochs()
            text = render(mon.snapshot(args.window))
            print(("\x1b[H\x1b[2J" if tty else "") + text + ("" if tty else "\n"), flush=True)
        return 0
    finally:
        mon.close()
        session.close()
