"""`hil fault`: list, set or clear the link impairments of a running emulation."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from hil.commands import COMMANDS
from hil.commands.common import say_identity, signed_query, tool_auth_of

DEFAULT_IDENTITY = "fault"
"""The identity ``hil fault`` acts as in a secure run unless ``--identity`` names another."""


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "fault",
        help=COMMANDS["fault"],
        description=(
            "Change the impairments of a running emulation (see docs/faults.md). Find the run "
            "with --run OUT (the --out folder of `hil run`, which holds run.json) or "
            "--connect LOCATOR. Examples: `hil fault --run runs/x list`; "
            "`hil fault --run runs/x set fix latency_ms=200 jitter_ms=20`; "
            "`hil fault --run runs/x set buffer drop_p=0.3`; `hil fault --run runs/x clear`."
        ),
    )
    _add_options(p, None)
    ops = p.add_subparsers(dest="fault_op", metavar="OP")
    ls = ops.add_parser("list", help="impairments and counters of every topic")
    s = ops.add_parser("set", help="set the impairment of one topic (replaces what it had)")
    s.add_argument("topic", help="topic name (fix) or key suffix (loc/fix)")
    s.add_argument(
        "fields",
        nargs="*",
        metavar="KEY=VALUE",
        help="impairment fields, e.g. latency_ms=200 drop_p=0.1 burst.p=0.05 "
        "blackouts=[[30,32]] (see docs/faults.md)",
    )
    s.add_argument("--add", action="store_true", help="add to the topic's impairments instead")
    c = ops.add_parser("clear", help="remove the impairments of one topic, or of all")
    c.add_argument("topic", nargs="?", help="topic (default: every topic)")
    for op in (ls, s, c):
        # The same options after the operation (`hil fault list --run OUT`): SUPPRESS keeps
        # one given before it, which the sub-command's own default would otherwise replace.
        _add_options(op, argparse.SUPPRESS)
    p.set_defaults(func=run)


def _add_options(p: argparse.ArgumentParser, default: object) -> None:
    """Where the run is, who acts, and how to answer; ``default`` replaces every default
    (``argparse.SUPPRESS`` on the operations)."""
    d = (lambda v: v) if default is None else (lambda v: default)
    p.add_argument(
        "--run", type=Path, default=d(None), help="output folder of the running `hil run`"
    )
    p.add_argument(
        "--connect",
        default=d(None),
        help="Zenoh locator of the run's router, e.g. tcp/127.0.0.1:7447",
    )
    p.add_argument("--prefix", default=d(None), help="key prefix (default: run.json's, else hil)")
    p.add_argument(
        "--vehicle", default=d(None), help="vehicle name (default: run.json's, else auv1)"
    )
    p.add_argument(
        "--keys",
        type=Path,
        default=d(None),
        metavar="DIR",
        help="a secure run's key folder (default: the one in OUT/run.json); docs/security.md",
    )
    p.add_argument(
        "--identity",
        default=d(None),
        metavar="NAME",
        help=f"secure run: the identity to act as (default {DEFAULT_IDENTITY}: the tool's own, "
        "which may change impairments and nothing else)",
    )
    p.add_argument(
        "--timeout", type=float, default=d(2.0), help="seconds to wait for answers (default 2)"
    )
    p.add_argument("--json", action="store_true", default=d(False), help="print the raw JSON")


def run(args: argparse.Namespace) -> int:
    from hil.harness.join import JoinError, read_run_json, target_security
    from hil.observe.fault import FaultCommandError, locate, parse_assignments, render, request
    from shared.config import ConfigError, from_mapping
    from shared.faults import Impairment, topic_name
    from shared.protocol import control_key
    from shared.security import as_tls

    op = args.fault_op
    if op is None:
        print("hil fault: say list, set or clear (hil fault --help)", file=sys.stderr)
        return 2
    req: dict[str, Any] = {"op": op}
    try:
        if op in ("set", "clear") and args.topic:
            req["topic"] = topic_name(args.topic)
        if op == "set":
            fields = parse_assignments(args.fields)
            from_mapping(Impairment, fields, "hil fault set", "")  # refuse it here, clearly
            req["impairment"] = fields
            req["add"] = bool(args.add)
        locator, prefix, vehicle = locate(args.run, args.connect)
        info = read_run_json(args.run) if args.run is not None else {}
        security = target_security(info, args.keys, args.identity or DEFAULT_IDENTITY)
        who = say_identity("fault", security, args.identity, DEFAULT_IDENTITY)
        endpoint = as_tls(locator) if security is not None else locator
        own = tool_auth_of(info)
        if own is None:
            replies = request(
                endpoint,
                args.prefix or prefix or "hil",
                args.vehicle or vehicle or "auv1",
                req,
                args.timeout,
                security,
            )
        else:  # the run's control endpoints answer only its own tools (docs/security.md)
            key = control_key(args.prefix or prefix or "hil", args.vehicle or vehicle or "auv1",
                              "faults")  # fmt: skip
            answers = signed_query(
                endpoint, key, json.dumps(req).encode(), own, args.timeout, security
            )
            replies = sorted(answers, key=lambda r: str(r.get("service", "")))
    except (ValueError, ConfigError, FaultCommandError, JoinError) as exc:
        print(f"hil fault: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(replies, indent=2))
        return 0 if replies else 1
    text, code = render(op, replies)
    print(text)
    if not replies and who not in (None, DEFAULT_IDENTITY, "harness"):
        print(
            f"hil fault: a secure run answers control/faults only to the {DEFAULT_IDENTITY!r} "
            f"and 'harness' identities, not {who!r} (docs/security.md)",
            file=sys.stderr,
        )
    return code
