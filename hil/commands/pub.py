"""`hil pub KEY FIELD=V ...`: publish hand-made messages, e.g. to bench-test a device."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.commands import COMMANDS
from hil.commands.common import add_target_args, say_identity

if TYPE_CHECKING:
    import zenoh

    from shared.protocol import Topic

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
            "FIELD=VALUE, every other field its default. Once, or --count N times at --rate HZ "
            "(until Ctrl-C with --rate alone). The message is checked as a receiver would "
            "check it before anything is sent. Sequence numbers continue the topic's own "
            "(a receiver refuses numbers far from the newest it took: seq_window): hil pub "
            "listens to KEY briefly and starts after the highest seq it hears (else after "
            "what the owner's status counts, else at 1), and t_s goes on from that message's "
            "time (else from 0) by the time since the first one; --seq N, or seq=/t_s= "
            "fields, say otherwise. Afterwards it asks the receivers' status and says how "
            "many they refused, and why; the exit status is 1 when any was refused, 2 on a "
            "bad command or run, else 0. Example: hil pub thrust tau_surge_n=20 --rate 20. "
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
    p.add_argument(
        "--seq",
        type=_seq_number,
        metavar="N",
        help="first sequence number (default: after the topic's last, learned from the run)",
    )
    p.set_defaults(func=run)


SEQ_MAX = 2**32 - 1
"""Header ``seq`` is an unsigned 32-bit field (docs/protocol.md)."""

STATUS_TIMEOUT_S = 1.0
"""How long the receivers' status answers are waited for, before and after publishing."""


REFUSAL_HINTS = {
    "seq_window": "seq far from the topic's newest (docs/plausibility.md): leave --seq out to "
    "continue the topic's numbering, or give one near it",
    "future_dated": "t_s beyond the receiver's present: leave t_s= out, or give the run's time",
    "unattributed": "the run takes this topic only with a valid MAC of its publisher (the "
    "run's keys, which hil pub does not hold); to drive it by hand, run its owner as "
    "--external NAME: a device's own topics take unsigned messages (docs/bringup.md)",
    "flood": "more than the receivers take in per second: a lower --rate",
}
"""What to do about the refusal codes a hand-made message meets most."""


def _seq_number(text: str) -> int:
    try:
        seq = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= seq <= SEQ_MAX:
        raise argparse.ArgumentTypeError(f"seq {seq} is out of range: 0..{SEQ_MAX}")
    return seq


def _listen_s(rate_hz: float) -> float:
    """How long to listen for the topic's last message: two and a half periods of its nominal
    rate (within 0.5 .. 3 s); an on-demand topic (rate 0) is asked of its owner instead."""
    return min(3.0, max(0.5, 2.5 / rate_hz)) if rate_hz > 0 else 0.5


def run(args: argparse.Namespace) -> int:
    from hil.harness.join import JoinError, open_session, resolve_target
    from hil.observe.echo import build_message, suggest_topic, topic_for
    from shared.protocol import TOPICS

    topic = topic_for(args.key)
    if topic is None:
        near = suggest_topic(args.key)
        hint = f" (did you mean {near!r}?)" if near else ""
        names = ", ".join(TOPICS)
        print(f"hil pub: {args.key!r} is not a topic{hint}; one of {names}", file=sys.stderr)
        return 2
    if args.rate is not None and not args.rate > 0:
        print("hil pub: --rate must be > 0", file=sys.stderr)
        return 2
    if args.count is not None and args.count < 1:
        print("hil pub: --count must be >= 1", file=sys.stderr)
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
    try:
        return _publish(args, session, topic, target.base, count)
    finally:
        session.close()


def _publish(
    args: argparse.Namespace, session: zenoh.Session, topic: Topic, base: str, count: int | None
) -> int:
    """Publish (continuing the topic's numbering), then report what the receivers refused."""
    import zenoh

    from hil.observe.echo import build_message, statuses

    key = topic.key(*base.split("/", 1))
    before = statuses(session, base, STATUS_TIMEOUT_S)
    first_seq, t_base = _start_of(args, session, topic, key, before)
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    period = 1.0 / args.rate if args.rate else 0.0
    t0 = time.monotonic()
    n = 0
    try:
        while not stop.is_set() and (count is None or n < count):
            seq = (first_seq + n) & SEQ_MAX  # the wire's 32 bits wrap, as a device's would
            msg = build_message(topic, args.fields, seq, t_base + time.monotonic() - t0)
            pub.put(msg.encode())
            n += 1
            if count is not None and n >= count:
                break
            stop.wait(max(t0 + n * period - time.monotonic(), 0.0))
        time.sleep(0.2)  # let the last message leave (and be taken in) before asking
    finally:
        pub.undeclare()
    last = (first_seq + n - 1) & SEQ_MAX
    print(f"hil pub: {n} {topic.message.__name__} on {key} (seq {first_seq} .. {last})",
          file=sys.stderr)  # fmt: skip
    return _report(session, topic, base, before, n)


def _start_of(
    args: argparse.Namespace,
    session: zenoh.Session,
    topic: Topic,
    key: str,
    before: dict[str, dict[str, Any]],
) -> tuple[int, float]:
    """The first seq to use and the time the messages' t_s starts from (see the help)."""
    from hil.observe.echo import last_from_owner, last_on_topic

    if args.seq is not None:
        return args.seq, 0.0
    last = last_on_topic(session, key, _listen_s(topic.rate_hz)) or last_from_owner(
        before.get(topic.publisher), topic
    )
    if last is None:
        print(f"hil pub: nothing heard of {topic.name}: numbering from 1", file=sys.stderr)
        return 1, 0.0
    print(f"hil pub: continuing after seq {last.seq} ({last.source})", file=sys.stderr)
    return (last.seq + 1) & SEQ_MAX, last.t_s if last.t_s is not None else 0.0


def _report(
    session: zenoh.Session, topic: Topic, base: str, before: dict[str, dict[str, Any]], sent: int
) -> int:
    """Say what the receivers (by their status counters) refused; 1 when any refused some."""
    from hil.observe.echo import refusals, statuses

    after = statuses(session, base, STATUS_TIMEOUT_S)
    if not after:
        print("hil pub: no service answered its status: whether any took them is unknown",
              file=sys.stderr)  # fmt: skip
        return 0
    receivers, refused = refusals(before, after, topic)
    for r in refused:
        print(f"hil pub: {r.describe(sent)}", file=sys.stderr)
        for code in r.reasons:
            if code in REFUSAL_HINTS:
                print(f"  {code}: {REFUSAL_HINTS[code]}", file=sys.stderr)
    if refused:
        return 1
    if receivers:
        print(f"hil pub: none refused by {', '.join(receivers)}", file=sys.stderr)
    else:
        print(f"hil pub: no service that answered reads {topic.name}", file=sys.stderr)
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
