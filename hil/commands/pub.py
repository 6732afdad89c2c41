"""`hil pub KEY FIELD=V ...`: publish hand-made messages, e.g. to bench-test a device."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

from hil.commands import COMMANDS
from hil.commands.common import add_target_args, say_identity

DEFAULT_IDENTITY = "pub"
"""The identity ``hil pub`` joins a secure run as unless ``--identity`` names another: its own,
which is no topic's publisher, so that acting as a service is always an explicit choice."""


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "pub",
        help=COMMANDS["pub"],
        description=(
            "Publish a message of KEY's type (topic name: fix, thrust, data_tx, ...; or its "
            "key suffix) into a run (--run OUT or --connect LOCATOR): the fields given as "
            "FIELD=VALUE, every other field its default; seq counts up from 0 and t_s is the "
            "time since the first message unless given. Once, or --count N times at --rate HZ "
            "(until Ctrl-C with --rate alone). The message is checked as a receiver would "
            "check it before anything is sent. Example: hil pub thrust tau_surge_n=20 --rate 20. "
            "A secure run takes a topic only from its publisher: hil pub joins as its own "
            "identity (pub), whose puts the run drops, unless --identity OWNER says to act as "
            "the owner (docs/security.md)"
        ),
    )
    p.add_argument("key", help="topic name or key suffix")
    p.add_argument("fields", nargs="*", metavar="FIELD=VALUE", help="field values")
    add_target_args(p)
    p.add_argument("--rate", type=float, metavar="HZ", help="publish repeatedly at HZ")
    p.add_argument("--count", type=int, metavar="N", help="publish N messages (default 1)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.harness.join import JoinError, open_session, resolve_target
    from hil.observe.echo import build_message, topic_for
    from shared.protocol import TOPICS

    topic = topic_for(args.key)
    if topic is None:
        names = ", ".join(TOPICS)
        print(f"hil pub: {args.key!r} is not a topic; one of {names}", file=sys.stderr)
        return 2
    if args.rate is not None and not args.rate > 0:
        print("hil pub: --rate must be > 0", file=sys.stderr)
        return 2
    count = args.count if args.count is not None else (None if args.rate else 1)
    try:
        build_message(topic, args.fields, 0, 0.0)  # refuse a bad message before joining
        # A secure run lets only the topic's own publisher put it, and acting as that service
        # must be asked for: by default pub joins as its own identity (--identity OWNER).
        target = resolve_target(args, DEFAULT_IDENTITY)
        who = say_identity("pub", target.security, args.identity, DEFAULT_IDENTITY)
        if who is not None and target.security is not None:
            _warn_if_dropped(target.security.acl, who, topic.key(target.prefix, target.vehicle),
                             topic.publisher)  # fmt: skip
        session = open_session(target)
    except ValueError as exc:
        print(f"hil pub: {exc}", file=sys.stderr)
        return 2
    except JoinError as exc:
        print(f"hil pub: {exc}", file=sys.stderr)
        return 2
    import zenoh

    key = topic.key(target.prefix, target.vehicle)
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    period = 1.0 / args.rate if args.rate else 0.0
    t0 = time.monotonic()
    n = 0
    try:
        while not stop.is_set() and (count is None or n < count):
            msg = build_message(topic, args.fields, n, time.monotonic() - t0)
            pub.put(msg.encode())
            n += 1
            if count is not None and n >= count:
                break
            stop.wait(max(t0 + n * period - time.monotonic(), 0.0))
        time.sleep(0.2)  # let the last message leave before the session closes
    finally:
        pub.undeclare()
        session.close()
    print(f"hil pub: {n} {topic.message.__name__} on {key}", file=sys.stderr)
    return 0


def _warn_if_dropped(acl_path: str, who: str, key: str, owner: str) -> None:
    """Say so when the run's policy (``acl_path``; empty: none known) takes no put of ``key``
    from ``who``: the messages will go out and be dropped by every receiver."""
    if not acl_path:
        return
    import json

    from shared.security import allowed

    try:
        acl = json.loads(Path(acl_path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return  # the session reports a policy it cannot read
    if not allowed(acl, who, "put", key):
        print(
            f"hil pub: the run drops puts on {key} from {who!r}: only {owner!r} may put them "
            f"(--identity {owner} to act as it)",
            file=sys.stderr,
            flush=True,
        )
