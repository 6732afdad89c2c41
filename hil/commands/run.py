"""`hil run SCENARIO`: one full multi-process run, with metrics, series and a figure."""

from __future__ import annotations

import argparse
import signal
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
    p.set_defaults(func=run)


def precheck(args: argparse.Namespace) -> str | None:
    """What is wrong with the command line before anything heavy is imported, or None.

    The scenario file is parsed here with the safe loader (size, alias and depth limits,
    ``shared/safe_yaml.py``), so a hostile file is refused in well under a second; the
    output folder must be creatable and writable; locators must look like ``proto/addr``."""
    from shared.config import ConfigError, load_yaml

    ref = Path(args.scenario)
    if ref.suffix or ref.is_file():
        try:
            load_yaml(ref)
        except ConfigError as exc:
            return f"bad scenario: {exc}"
    if args.duration is not None and not 0 < args.duration <= 86400:
        return f"bad option: --duration {args.duration:g}: duration_s must be in (0, 86400] s"
    if args.wait is not None and args.wait < 0:
        return f"--wait {args.wait:g}: must be >= 0"
    for loc in args.listen:
        proto, sep, addr = loc.partition("/")
        host, colon, port = addr.rpartition(":")
        if not (sep and proto in ("tcp", "udp", "tls", "quic") and colon and host):
            return f"--listen {loc!r}: not a locator like tcp/192.168.1.10:7447"
        if not port.isdigit() or not 0 <= int(port) <= 65535:
            return f"--listen {loc!r}: port must be a number in 0..65535"
    for what, path in (("--out", args.out), ("--record", args.record)):
        if path is None:
            continue
        folder = path if what == "--out" else path.parent
        problem = _unwritable(folder)
        if problem:
            return f"{what} {path}: {problem}"
    return None


def _unwritable(folder: Path) -> str | None:
    """Why ``folder`` cannot be created and written to, or None (it is created)."""
    import os
    import tempfile

    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=folder, prefix=".hil-write-test-")
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        return f"cannot write there ({exc.strerror or exc})"
    return None


def run(args: argparse.Namespace) -> int:
    problem = precheck(args)
    if problem:
        print(f"hil run: {problem}", file=sys.stderr)
        return 2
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
    out = args.out or default_out(sc.name)
    # SIGTERM (a CI job cancelled, `kill`) ends the run as Ctrl-C does: every service is
    # stopped and metrics.json says the run was cut short.
    signal.signal(signal.SIGTERM, _terminated)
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
    except KeyboardInterrupt as exc:
        why = str(exc) or "interrupted"
        print(f"hil run: {why}; every service has been stopped", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130
    except OSError as exc:  # e.g. the output folder vanished or filled up during the run
        print(f"hil run: {exc.filename or out}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    print(summary_table(doc))
    print(f"  results in {out}/ (metrics.json, series.csv, figure.png, logs/)")
    if args.record:
        print(f"  every message in {args.record}")
    if not doc.get("complete", True):
        print(f"hil run: the run is incomplete: {doc.get('reason')}", file=sys.stderr)
        return 1
    return 0


class Terminated(KeyboardInterrupt):
    """SIGTERM reached the launcher."""


def _terminated(signum: int, frame: object) -> None:
    raise Terminated("terminated by SIGTERM")
