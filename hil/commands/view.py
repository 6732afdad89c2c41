"""`hil view`: serve a running emulation live to Foxglove over WebSocket, or write a
recording's decoded view anew (``hil view FILE.mcap``)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

from hil.commands import COMMANDS
from hil.commands.common import add_target_args, port_number, say_identity


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "view",
        help=COMMANDS["view"],
        description=(
            "Join a running emulation (--run OUT or --connect LOCATOR) and serve its decoded "
            "channels (3D scene, poses, fixes, thrust, link, acoustic buffers, events) over "
            "the Foxglove WebSocket protocol, read-only, until Ctrl-C. In Foxglove: Open "
            "connection, Foxglove WebSocket, ws://127.0.0.1:PORT; then import "
            "docs/foxglove_layout.json (docs/viewing.md). With FILE.mcap instead: write its "
            "raw channels and their decoded view, made anew (a fleet's with every vehicle), "
            "to --out (default FILE.view.mcap), and open that in Foxglove."
        ),
    )
    p.add_argument(
        "recording", nargs="?", type=Path, metavar="FILE.mcap", help="a recording to convert"
    )
    p.add_argument(
        "--out", type=Path, metavar="OUT.mcap", help="the converted recording (FILE.mcap only)"
    )
    add_target_args(p)
    p.add_argument(
        "--port", type=port_number, default=8765, help="WebSocket port (default 8765; 0: free)"
    )
    p.add_argument(
        "--host", default="127.0.0.1", help="where to listen (default 127.0.0.1: this machine)"
    )
    p.add_argument("--for", dest="for_s", type=float, metavar="S", help="stop after S s")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.recording is not None:
        return _convert(args)
    from hil.harness.join import JoinError, open_session, resolve_target
    from hil.observe.foxglove.live import LiveView, builder_for_run_dir, fleet_of_run_dir

    try:
        target = resolve_target(args, "monitor")  # a read-only tool identity
        say_identity("view", target.security, args.identity, "monitor")
        open_session(target).close()  # says clearly when nothing answers there
    except JoinError as exc:
        print(f"hil view: {exc}", file=sys.stderr)
        return 2
    live = LiveView(
        args.host,
        args.port,
        builder_for_run_dir(target.run_dir),
        target.prefix,
        target.vehicle,
        fleet_of_run_dir(target.run_dir),  # a fleet run: every vehicle and the ship
    )
    try:
        live.serve()
    except Exception as exc:  # the SDK raises its own error when the port is taken
        print(f"hil view: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        live.join(target.connect)
        print(
            f"hil view: {target.base} on {live.url} (Ctrl-C to stop)", file=sys.stderr, flush=True
        )
        end = None if args.for_s is None else time.monotonic() + args.for_s
        while not stop.wait(0.2):
            if end is not None and time.monotonic() >= end:
                break
    finally:
        live.close()
    if live.error is not None:
        print(f"hil view: converting failed: {live.error}", file=sys.stderr)
        return 1
    print(f"hil view: {live.logged} messages served", file=sys.stderr)
    return 0


def _convert(args: argparse.Namespace) -> int:
    """``hil view FILE.mcap``: the recording with its decoded view made anew."""
    from mcap.exceptions import McapError

    from hil.observe.mcap import convert_recording

    src: Path = args.recording
    if args.run is not None or args.connect:
        print("hil view: give a recording or --run/--connect, not both", file=sys.stderr)
        return 2
    dst: Path = args.out or src.with_suffix(".view.mcap")
    if dst.resolve() == src.resolve():
        print(f"hil view: --out {dst} is the recording itself", file=sys.stderr)
        return 2
    try:
        done = convert_recording(src, dst)
    except (OSError, ValueError, McapError) as exc:  # no such file, or not an MCAP file
        print(f"hil view: cannot convert {src}: {exc}", file=sys.stderr)
        return 2
    who = f", vehicles {', '.join(done.vehicles)}" if done.vehicles else ""
    print(
        f"hil view: {done.raw} raw and {done.view} decoded messages{who} in {dst} "
        "(Foxglove: Open local file)",
        file=sys.stderr,
    )
    return 0
