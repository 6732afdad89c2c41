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
    p.add_argument(
        "--clock",
        choices=["lockstep", "realtime"],
        help="clock (default: the scenario's, lockstep for the built-in ones; realtime when "
        "--external is given, since an outside device keeps its own time). The run's first "
        "line says which clock it uses and why",
    )
    p.add_argument("--seed", type=int, help="random seed (default: scenario's)")
    p.add_argument("--duration", type=float, help="simulated seconds (default: scenario's)")
    p.add_argument("--out", type=Path, help="output folder (default: runs/<scenario>-<time>)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument(
        "--external",
        metavar="NAME[,NAME...]",
        help="do not start these services: wait for outside devices to announce them "
        "(liveliness token on PREFIX/VEHICLE/alive/NAME); with it the default clock is realtime "
        "(give --clock lockstep for a device that answers ticks; see docs/bringup.md)",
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
    why = "--clock"
    if external and args.clock is None:
        args.clock = "realtime"  # an outside device keeps its own time (docs/bringup.md)
        why = "the default with --external: an outside device keeps its own time"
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
    out = args.out or default_out(sc.name)
    if args.clock is None:
        why = f"scenario {sc.name!r}'s clock; --clock to choose"
    print(f"hil run: {sc.name}, {sc.clock} clock ({why})", file=sys.stderr, flush=True)
    try:
        doc = execute(
            sc,
            out,
            progress=not args.quiet,
            external=external,
            wait_s=args.wait,
            record=args.record,
            listen=tuple(args.listen),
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
