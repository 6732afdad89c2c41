"""`hil record FILE.mcap`: record every message of a running emulation."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

from hil.commands import COMMANDS
from hil.commands.common import add_target_args, say_identity


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "record",
        help=COMMANDS["record"],
        description=(
            "Join a running emulation (--run OUT or --connect LOCATOR) and write every "
            "message under PREFIX/VEHICLE/** to FILE.mcap: one channel per key, one schema "
            "per message type (encoding hil-binary-v1), publish_time = the message's "
            "simulated time, log_time = wall time; plus the decoded channels Foxglove shows "
            "(docs/viewing.md) unless --raw-only. Stops after --for seconds or at Ctrl-C."
        ),
    )
    p.add_argument("file", type=Path, help="the .mcap file to write")
    add_target_args(p)
    p.add_argument("--for", dest="for_s", type=float, metavar="S", help="seconds to record")
    p.add_argument(
        "--keyexpr", help="what to record (default: PREFIX/VEHICLE/**; a fleet run's: PREFIX/**)"
    )
    p.add_argument(
        "--raw-only",
        action="store_true",
        help="only the raw wire channels, not the decoded Foxglove channels (docs/viewing.md)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.harness.join import JoinError, resolve_target
    from hil.observe.foxglove.live import builder_for_run_dir, fleet_of_run_dir
    from hil.observe.recorder import Recorder

    try:
        target = resolve_target(args, "record")
        say_identity("record", target.security, args.identity, "record")
    except JoinError as exc:
        print(f"hil record: {exc}", file=sys.stderr)
        return 2
    meta = {"clock": target.clock or "", "recorded_by": "hil record"}
    view = False if args.raw_only else builder_for_run_dir(target.run_dir)
    rec = Recorder(
        args.file,
        target.connect,
        target.prefix,
        target.vehicle,
        meta,
        key_expr=args.keyexpr,
        security=target.security,
        view=view,
        fleet=fleet_of_run_dir(target.run_dir),  # a fleet run: every vehicle and the ship
    )
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        rec.start()
    except Exception as exc:  # zenoh raises its own ZError when nothing listens there
        rec.stop()
        print(f"hil record: cannot connect to {', '.join(target.connect)}: {exc}", file=sys.stderr)
        return 2
    print(
        f"hil record: recording {rec.key_expr} from {', '.join(target.connect)} to {args.file}"
        + (f" for {args.for_s:g} s" if args.for_s else " (Ctrl-C to stop)"),
        file=sys.stderr,
        flush=True,
    )
    end = time.monotonic() + args.for_s if args.for_s else None
    while not stop.is_set():
        if end is not None and time.monotonic() >= end:
            break
        stop.wait(0.1)
    n = rec.stop()
    if rec.error is not None:
        print(f"hil record: writing failed: {rec.error}", file=sys.stderr)
        return 1
    print(f"hil record: {n} messages in {args.file}", file=sys.stderr)
    return 0
