"""`hil echo KEY`: print the decoded messages of one key, live or from a recording."""

from __future__ import annotations

import argparse
import queue
import signal
import sys
import threading
import time
from pathlib import Path

from hil.commands import COMMANDS
from hil.commands.common import add_target_args, say_identity


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "echo",
        help=COMMANDS["echo"],
        description=(
            "Print each message of KEY decoded: one readable block each, or one JSON line "
            "each with --json. KEY is a topic name (fix), a key suffix (loc/fix), a full key "
            "(hil/auv1/loc/fix) or an expression with * (clock/done/*). Live from a run "
            "(--run OUT or --connect LOCATOR) until Ctrl-C or --count, or from a recording "
            "(--recording FILE.mcap). A payload that does not decode is shown with the reason. "
            "A KEY that names no topic (nor a done, status, alive or control key) is refused with "
            "the nearest topic's name (exit status 2)."
        ),
    )
    p.add_argument("key", help="topic name, key suffix, full key, or key expression")
    add_target_args(p)
    p.add_argument("--recording", type=Path, metavar="FILE.mcap", help="read from a recording")
    p.add_argument("--count", type=int, metavar="N", help="stop after N messages")
    p.add_argument("--json", action="store_true", help="one JSON line per message")
    p.add_argument("--for", dest="for_s", type=float, metavar="S", help="live: stop after S s")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.observe.echo import format_block, format_json, recorded, resolve_key

    fmt = format_json if args.json else format_block
    if args.count is not None and args.count < 1:
        print("hil echo: --count must be >= 1", file=sys.stderr)
        return 2
    if args.recording is not None:
        if not args.recording.exists():
            print(f"hil echo: no such recording: {args.recording}", file=sys.stderr)
            return 2
        from hil.observe.mcap import read_mcap

        rec = read_mcap(args.recording)  # its run metadata names the prefix and vehicle
        prefix = args.prefix or rec.run.get("prefix", "hil")
        vehicle = args.vehicle or rec.run.get("vehicle", "auv1")
        if not _known(args.key, prefix, vehicle):
            return 2
        expr = resolve_key(args.key, prefix, vehicle)
        n = 0
        for key, payload in recorded(args.recording, expr):
            print(fmt(key, payload), flush=True)
            n += 1
            if args.count is not None and n >= args.count:
                break
        if n == 0:
            print(f"hil echo: no message on {expr} in {args.recording}", file=sys.stderr)
            return 1
        return 0
    return _live(args, fmt)


def _live(args: argparse.Namespace, fmt: object) -> int:
    from hil.harness.join import JoinError, open_session, resolve_target
    from hil.observe.echo import resolve_key

    try:
        target = resolve_target(args, "echo")
        if not _known(args.key, target.prefix, target.vehicle):
            return 2
        say_identity("echo", target.security, args.identity, "echo")
        session = open_session(target)
    except JoinError as exc:
        print(f"hil echo: {exc}", file=sys.stderr)
        return 2
    expr = resolve_key(args.key, target.prefix, target.vehicle)
    inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    sub = session.declare_subscriber(
        expr, lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes()))
    )
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(f"hil echo: {expr} from {', '.join(target.connect)}", file=sys.stderr, flush=True)
    end = None if args.for_s is None else time.monotonic() + args.for_s
    n = 0
    try:
        while not stop.is_set() and (end is None or time.monotonic() < end):
            try:
                key, payload = inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            print(fmt(key, payload), flush=True)  # type: ignore[operator]
            n += 1
            if args.count is not None and n >= args.count:
                break
    finally:
        sub.undeclare()
        session.close()
    return 0


def _known(ref: str, prefix: str, vehicle: str) -> bool:
    """Whether ``ref`` names something of the run; if not, say so with the nearest topic (an
    unknown key would otherwise be listened to in silence until Ctrl-C)."""
    from hil.observe.echo import suggest_topic, unknown_ref
    from shared.protocol import TOPICS

    if not unknown_ref(ref, prefix, vehicle):
        return True
    near = suggest_topic(ref)
    hint = f" (did you mean {near!r}?)" if near else ""
    names = ", ".join(TOPICS)
    print(f"hil echo: {ref!r} is not a topic{hint}; topics: {names}", file=sys.stderr)
    return False
