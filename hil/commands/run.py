"""`hil run SCENARIO`: one full multi-process run, with metrics, series and a figure."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hil.commands import COMMANDS


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "run",
        help=COMMANDS["run"],
        description=(
            "Start an embedded Zenoh router and the six services (ship, plant, acquisition, "
            "localizer, controller, modem) as separate processes, run SCENARIO, stop them all, "
            "and write metrics.json, series.csv, figure.png and the logs to --out."
        ),
    )
    p.add_argument("scenario", help="a YAML file, or a built-in name: nominal, disturbance")
    p.add_argument("--controller", choices=["pd", "mpc"], help="control law (default: scenario's)")
    p.add_argument("--clock", choices=["lockstep", "realtime"], help="clock (default: lockstep)")
    p.add_argument("--seed", type=int, help="random seed (default: scenario's)")
    p.add_argument("--duration", type=float, help="simulated seconds (default: scenario's)")
    p.add_argument("--out", type=Path, help="output folder (default: runs/<scenario>-<time>)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument(
        "--external",
        metavar="NAME[,NAME...]",
        help="do not start these services: wait for outside devices to announce them "
        "(liveliness token on PREFIX/VEHICLE/alive/NAME); the clock becomes realtime unless "
        "--clock lockstep (see docs/bringup.md)",
    )
    p.add_argument(
        "--wait", type=float, metavar="S", help="with --external: give up after S s (default: wait)"
    )
    p.add_argument("--record", type=Path, metavar="FILE.mcap", help="record every message")
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="LOCATOR",
        help="where the run's router listens (default tcp/127.0.0.1:<free port>), e.g. "
        "tcp/<this host's lab address>:7447 for devices on a lab network",
    )
    p.add_argument(
        "--prefix",
        metavar="NAME",
        help="first chunk of every key of the run (default hil); runs at the same time on one "
        "network need different prefixes (hil sweep --jobs gives each its own)",
    )
    p.add_argument(
        "--group",
        action="append",
        metavar="NAME,NAME[,...]|all",
        help="run these services in one process, linked in memory (repeatable; `all` for one "
        "process; default: the scenario's `processes` section, else one process per service). "
        "The series is the same; monitor, record, check and --external keep working",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.launcher import RunError
    from hil.run import apply_cli, default_out, execute, parse_external, summary_table
    from hil.scenario import load_scenario
    from shared.config import ConfigError

    try:
        external = parse_external(args.external)
    except ValueError as exc:
        print(f"hil run: --external: {exc}", file=sys.stderr)
        return 2
    if external and args.clock is None:
        args.clock = "realtime"  # an outside device keeps its own time (docs/bringup.md)
    try:
        sc = apply_cli(
            load_scenario(args.scenario), args.controller, args.clock, args.seed, args.duration
        )
    except ConfigError as exc:
        print(f"hil run: bad scenario: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # a command-line override out of range (__post_init__)
        print(f"hil run: bad option: {exc}", file=sys.stderr)
        return 2
    if args.prefix is not None and (not args.prefix or "/" in args.prefix):
        print(f"hil run: --prefix {args.prefix!r}: one key chunk, no '/'", file=sys.stderr)
        return 2
    groups = None
    if args.group:
        from hil.scenario import normalize_groups

        try:
            groups = normalize_groups([g.split(",") for g in args.group])
        except ValueError as exc:
            print(f"hil run: --group: {exc}", file=sys.stderr)
            return 2
    out = args.out or default_out(sc.name)
    try:
        doc = execute(
            sc,
            out,
            progress=not args.quiet,
            external=external,
            wait_s=args.wait,
            record=args.record,
            listen=tuple(args.listen),
            groups=groups,
            prefix=args.prefix,
        )
    except RunError as exc:
        print(f"hil run: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("hil run: interrupted; every service has been stopped", file=sys.stderr)
        return 130
    print(summary_table(doc))
    print(f"  results in {out}/ (metrics.json, series.csv, figure.png, logs/)")
    if args.record:
        print(f"  every message in {args.record}")
    return 0
