"""`hil keys init DIR` / `hil keys add NAME`: certificates for --secure runs (docs/security.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil.commands import COMMANDS


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "keys",
        help=COMMANDS["keys"],
        description=(
            "Make and extend the key folder of secure runs (hil run --secure --keys DIR): a "
            "certificate authority (ca.pem, ca.key) and NAME.pem + NAME.key for every service, "
            "the harness, the tools and each enrolled device, plus acl.json, the access-control "
            "policy generated from the topic table. The folder is made 0700 and every key 0600. "
            "Keep ca.key off the devices; give a device ca.pem, its own NAME.pem and NAME.key "
            "(docs/security.md)."
        ),
    )
    ops = p.add_subparsers(dest="keys_op", metavar="OP")
    i = ops.add_parser("init", help="a new CA and a certificate per service, tool and NAME")
    i.add_argument("dir", type=Path, help="the key folder to create")
    i.add_argument(
        "--name", action="append", default=[], metavar="NAME", help="also enrol this device"
    )
    _common(i)
    i.add_argument("--force", action="store_true", help="replace an existing CA")
    i.add_argument(
        "--no-clock",
        dest="clock_master",
        action="store_false",
        help="do not enrol the realtime clock master (clock.pem/clock.key): only a deployment "
        "that runs `python -m services.clock` (compose.yaml) needs it; `hil run` is its own clock",
    )
    a = ops.add_parser("add", help="enrol one more identity (a device) with the folder's CA")
    a.add_argument("name", help="identity name: the certificate's common name")
    a.add_argument("--keys", type=Path, required=True, metavar="DIR", help="the key folder")
    _common(a)
    s = ops.add_parser("policy", help="print the access-control policy (JSON)")
    s.add_argument("--keys", type=Path, metavar="DIR", help="include devices enrolled in DIR")
    s.add_argument("--prefix", default="hil", help="key prefix (default hil)")
    s.add_argument("--vehicle", default="auv1", help="vehicle id (default auv1)")
    p.set_defaults(func=run)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="HOST",
        help="an address or DNS name the identity listens on besides localhost/127.0.0.1 "
        "(the certificate must name it: e.g. the lab address of the router or a device)",
    )
    p.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    p.add_argument("--prefix", default="hil", help="key prefix of acl.json (default hil)")
    p.add_argument("--vehicle", default="auv1", help="vehicle id of acl.json (default auv1)")


def _write_policies(keys_dir: Path, prefix: str, vehicle: str) -> None:
    """acl.json (for HIL_KEYS / --keys sessions) and zenohd.json5 (the same policy for a
    zenohd router that mounts the folder at /keys, as compose.yaml does)."""
    from hil.trust.keys import KeysError
    from hil.trust.secure import policy_for, router_config, write_policy

    acl = policy_for(keys_dir, prefix, vehicle)
    write_policy(keys_dir / "acl.json", acl)
    write_policy(keys_dir / "zenohd.json5", router_config(acl))
    if not (keys_dir / "harness.pem").is_file():
        raise KeysError(f"{keys_dir / 'harness.pem'} is missing: the router's identity")


def run(args: argparse.Namespace) -> int:
    from hil.trust.keys import KeysError, add_key, init_keys
    from hil.trust.secure import policy_for

    op = args.keys_op
    if op is None:
        print("hil keys: say init, add or policy (hil keys --help)", file=sys.stderr)
        return 2
    if op != "policy" and not 1 <= args.days <= 36500:
        print(f"hil keys: --days must be in 1..36500, got {args.days}", file=sys.stderr)
        return 2
    try:
        if op == "init":
            names = init_keys(
                args.dir, args.name, args.host, args.days, args.force,
                clock_master=args.clock_master,
            )  # fmt: skip
            _write_policies(args.dir, args.prefix, args.vehicle)
            print(f"hil keys: CA and {len(names)} identities in {args.dir}: {', '.join(names)}")
            print(
                f"  access-control policy in {args.dir / 'acl.json'} (and zenohd.json5 for a "
                "router of its own, compose.yaml); keep ca.key private"
            )
        elif op == "add":
            files = add_key(args.keys, args.name, args.host, args.days)
            _write_policies(args.keys, args.prefix, args.vehicle)
            print(f"hil keys: enrolled {args.name}: {files.cert}, {files.key}")
            print(f"  give the device {args.keys / 'ca.pem'}, {files.cert.name}, {files.key.name}")
        else:
            print(json.dumps(policy_for(args.keys, args.prefix, args.vehicle), indent=1))
    except KeysError as exc:
        print(f"hil keys: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"hil keys: {exc}", file=sys.stderr)
        return 2
    return 0
