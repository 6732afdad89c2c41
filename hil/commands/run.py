"""`hil run SCENARIO`: one full multi-process run, with metrics, series and a figure."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from hil.commands import COMMANDS
from hil.commands.common import nonempty_path, port_number, seed_number

if TYPE_CHECKING:  # the scenario module is imported only once the run starts
    from hil.harness.scenario import Scenario


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "run",
        help=COMMANDS["run"],
        description=(
            "Start an embedded Zenoh router and the services (ship, plant, acquisition, "
            "localizer, controller, modem, ship_modem) as separate processes (or in the "
            "--group processes), run SCENARIO, stop them all, "
            "and write metrics.json, series.csv, figure.png and the logs to --out."
        ),
    )
    _add_scenario_arguments(p)
    _add_device_arguments(p)
    _add_network_arguments(p)
    _add_view_arguments(p)
    _add_process_arguments(p)
    p.set_defaults(func=run)


def _add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """The scenario and what overrides it: control law, clock, seed, duration; where
    results go."""
    p.add_argument(
        "scenario",
        help="a YAML file, or a built-in name such as nominal (`hil scenarios` lists them all)",
    )
    p.add_argument("--controller", choices=["pd", "mpc"], help="control law (default: scenario's)")
    p.add_argument(
        "--clock",
        choices=["lockstep", "realtime"],
        help="clock (default: the scenario's, lockstep for the built-in ones; realtime when "
        "--external is given, since an outside device keeps its own time). The run's first "
        "line says which clock it uses and why",
    )
    p.add_argument("--seed", type=seed_number, help="random seed, 0..2**64-1 (default: scenario's)")
    p.add_argument("--duration", type=float, help="simulated seconds (default: scenario's)")
    p.add_argument(
        "--out", type=nonempty_path, help="output folder (default: runs/<scenario>-<time>)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def _add_device_arguments(p: argparse.ArgumentParser) -> None:
    """Outside devices (``--external``, ``--wait``, ``--shadow``) and recording."""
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
    p.add_argument(
        "--ros2",
        action="store_true",
        help="bridge the run to ROS 2 (needs the ros2 extra; docs/ros2.md): publish its "
        "streams with standard types under /VEHICLE and /clock in lockstep; with --external "
        "controller, a ROS 2 node's wrench on /VEHICLE/cmd/wrench is the run's controller "
        "(lockstep stays the default then: the bridge answers the ticks for the node)",
    )
    p.add_argument("--record", type=nonempty_path, metavar="FILE.mcap", help="record every message")
    p.add_argument(
        "--shadow",
        action="store_true",
        help="with --external: run the emulated twin of each external service on the same "
        "inputs (outputs under PREFIX/VEHICLE/shadow/..., read by nothing) and write "
        "OUT/shadow.json and OUT/shadow.png: per output field, max and RMS difference and when "
        "they first part",
    )


def _add_network_arguments(p: argparse.ArgumentParser) -> None:
    """Where the run's router listens and how links are secured."""
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="LOCATOR",
        help="where the run's router listens (default tcp/127.0.0.1:<free port>), e.g. "
        "tcp/<this host's lab address>:7447 for devices on a lab network (turns on --secure)",
    )
    p.add_argument(
        "--secure",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="mutual TLS on every link and access control generated from the topic table: "
        "only certified identities connect, each may put only its own outputs (default: on "
        "when --listen reaches beyond loopback or --keys is given; docs/security.md)",
    )
    p.add_argument(
        "--keys",
        type=Path,
        metavar="DIR",
        help="--secure with an enrolled key folder (`hil keys init DIR`); default: a fresh "
        "set for this run only, in a private folder outside --out, removed when the run ends",
    )


def _add_view_arguments(p: argparse.ArgumentParser) -> None:
    """Live viewing in Foxglove: ``--view`` and where it listens."""
    p.add_argument(
        "--view",
        nargs="?",
        type=port_number,
        const=8765,
        metavar="PORT",
        help="serve the run live to Foxglove over WebSocket on 127.0.0.1:PORT (default 8765; "
        "0: a free port, written to OUT/view.json); see docs/viewing.md",
    )
    p.add_argument(
        "--view-host",
        default="127.0.0.1",
        metavar="ADDR",
        help="where --view listens (default 127.0.0.1: this machine only)",
    )


def _add_process_arguments(p: argparse.ArgumentParser) -> None:
    """The run's key prefix and its process layout (``--group``)."""
    p.add_argument(
        "--prefix",
        metavar="NAME",
        help="first chunk of every key of the run (default hil); runs at the same time on one "
        "network need different prefixes (hil sweep --jobs gives each its own)",
    )
    p.add_argument(
        "--group",
        action="append",
        metavar="NAME,NAME[,...]|all|vehicle",
        help="run these services in one process, linked in memory (repeatable; `all` for one "
        "process; `vehicle` for a vehicle's six services without the ship; default: the "
        "scenario's `processes` section, else one process per service). In a fleet a group "
        "is made for each vehicle, and `all` puts the whole fleet in one process "
        "(docs/fleet.md). The series is the same; monitor, record, check and --external keep "
        "working",
    )


def decide_secure(flag: bool | None, listen: tuple[str, ...], keys: Path | None) -> bool:
    """--secure as given, else on whenever the router listens beyond loopback (a lab network:
    anyone there could otherwise steer the vehicle) or an enrolled key folder is given."""
    if flag is not None:
        if not flag and listen:
            from shared.security import beyond_loopback

            wide = beyond_loopback(listen)
            if wide:
                print(
                    f"hil run: warning: --no-secure while listening on {', '.join(wide)}: "
                    "anyone who can reach it can steer the vehicle",
                    file=sys.stderr,
                )
        return flag
    from shared.security import beyond_loopback

    return bool(beyond_loopback(listen)) or keys is not None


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
    # A shell starts a background job (`hil run ... &` in a script) with SIGINT ignored, and
    # Python then keeps it ignored: Ctrl-C (or `kill -INT`) would not stop the run. Ctrl-C
    # ends it as it does a foreground one, and SIGTERM (a CI job cancelled, `kill`) as Ctrl-C
    # does: every service stopped, metrics.json marked cut short.
    stop = _StopOnce()
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        return _plan_and_execute(args)
    except KeyboardInterrupt as exc:  # before the run's own handling began: nothing to stop
        print(f"hil run: {str(exc) or 'interrupted'} before the run started", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130


def _plan_and_execute(args: argparse.Namespace) -> int:
    problem = precheck(args)
    if problem:
        print(f"hil run: {problem}", file=sys.stderr)
        return 2
    try:
        plan = _plan(args)
    except _UsageError as exc:
        print(f"hil run: {exc}", file=sys.stderr)
        return 2
    print(
        f"hil run: {plan.sc.name}, {plan.sc.clock} clock ({plan.why})", file=sys.stderr, flush=True
    )
    return _execute(args, plan)


class _UsageError(Exception):
    """A command line that cannot run; the message follows ``hil run: `` (exit status 2)."""


class _Plan(NamedTuple):
    """What the command line resolved to, before anything starts (a NamedTuple: dataclasses
    would cost `hil run --help` 6 ms of imports)."""

    sc: Scenario
    external: tuple[str, ...]
    ros2_front: tuple[str, ...]
    groups: tuple[tuple[str, ...], ...] | None
    out: Path
    secure: bool
    why: str  # why this clock, for the run's first line


def _plan(args: argparse.Namespace) -> _Plan:
    """The scenario, external services, process groups, output folder and security of the
    run, checked in the order the errors are reported; may set ``args.clock`` (the default
    with --external). Raises :class:`_UsageError`."""
    from hil.harness.run_dir import default_out

    external = _external(args)
    ros2_front: tuple[str, ...] = ()
    if args.ros2:
        from hil.harness.options import ROS2_FRONTS

        ros2_front = tuple(n for n in external if n in ROS2_FRONTS)
        external = tuple(n for n in external if n not in ROS2_FRONTS)
    why = "--clock"
    if external and args.clock is None:
        args.clock = "realtime"  # an outside device keeps its own time (docs/bringup.md)
        why = "the default with --external: an outside device keeps its own time"
    sc = _scenario(args)
    if args.prefix is not None and (not args.prefix or "/" in args.prefix):
        raise _UsageError(f"--prefix {args.prefix!r}: one key chunk, no '/'")
    groups = _groups(args)
    out = args.out or default_out(sc.name)
    secure = _secure(args)
    if args.clock is None:
        why = f"scenario {sc.name!r}'s clock; --clock to choose"
    return _Plan(sc, external, ros2_front, groups, out, secure, why)


def _external(args: argparse.Namespace) -> tuple[str, ...]:
    """The --external services; --shadow needs at least one."""
    from hil.harness.options import parse_external

    try:
        external = parse_external(args.external)
    except ValueError as exc:
        raise _UsageError(f"--external: {exc}") from exc
    if args.shadow and not external:
        raise _UsageError("--shadow needs --external NAME (a twin shadows a device)")
    return external


def _scenario(args: argparse.Namespace) -> Scenario:
    """The scenario with the command line's overrides (controller, clock, seed, duration)."""
    from hil.harness.scenario import apply_cli, load_scenario
    from shared.config import ConfigError

    try:
        return apply_cli(
            load_scenario(args.scenario), args.controller, args.clock, args.seed, args.duration
        )
    except ConfigError as exc:
        raise _UsageError(f"bad scenario: {exc}") from exc
    except ValueError as exc:  # a command-line override out of range (__post_init__)
        raise _UsageError(f"bad option: {exc}") from exc


def _groups(args: argparse.Namespace) -> tuple[tuple[str, ...], ...] | None:
    """The --group process layout, or None for the scenario's."""
    if not args.group:
        return None
    from hil.harness.scenario import normalize_groups
    from shared.names import SERVICES

    for g in args.group:
        if any(not n.strip() for n in g.split(",")):
            raise _UsageError(
                f"--group {g!r}: an empty service name; give NAME,NAME[,...] of "
                f"{', '.join(SERVICES)}, or all, or vehicle"
            )

    try:
        return normalize_groups([g.split(",") for g in args.group])
    except ValueError as exc:
        raise _UsageError(f"--group: {exc}") from exc


def _secure(args: argparse.Namespace) -> bool:
    """Whether the run is secured (:func:`decide_secure`), refusing --keys without it and
    warning when a wildcard address meets an ephemeral key set."""
    secure = decide_secure(args.secure, tuple(args.listen), args.keys)
    if args.keys is not None and not secure:
        raise _UsageError("--keys needs --secure (turned off by --no-secure)")
    hosts = {e: e.split("/", 1)[-1].rsplit(":", 1)[0] for e in args.listen}
    wildcard = [e for e, h in hosts.items() if h in ("0.0.0.0", "[::]")]
    if secure and args.keys is None and wildcard:
        print(
            f"hil run: warning: {', '.join(wildcard)} with an ephemeral key set: a device "
            "checks that the router's certificate names the address it dials; listen on that "
            "address, or make the keys with `hil keys init DIR --host ADDRESS` and use --keys",
            file=sys.stderr,
        )
    return secure


def _execute(args: argparse.Namespace, plan: _Plan) -> int:
    """Run the plan and print its summary; the exit status (1: failed or incomplete, 130 and
    143: interrupted by Ctrl-C or SIGTERM)."""
    from hil.harness.options import RunError
    from hil.results.summary import summary_table
    from hil.studies.run import execute

    out = plan.out
    try:
        doc = execute(
            plan.sc,
            out,
            progress=not args.quiet,
            external=plan.external,
            wait_s=args.wait,
            record=args.record,
            listen=tuple(args.listen),
            secure=plan.secure,
            keys=args.keys,
            view_port=args.view,
            view_host=args.view_host,
            shadow=args.shadow,
            groups=plan.groups,
            prefix=args.prefix,
            ros2=args.ros2,
            ros2_front=plan.ros2_front,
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
    if plan.secure:
        print(f"  --secure: mutual TLS and access control (policy in {out}/acl.json)")
    if "fleet" in doc:  # docs/fleet.md: a row per vehicle and the fleet's line
        from hil.results.fleet import fleet_summary

        print(fleet_summary(doc))
    else:
        print(summary_table(doc))
    print(f"  results in {out}/ (metrics.json, series.csv, figure.png, logs/)")
    if args.record:
        print(f"  every message in {args.record}")
    if args.shadow:
        _print_shadow(out)
    if not doc.get("complete", True):
        print(f"hil run: the run is incomplete: {doc.get('reason')}", file=sys.stderr)
        return 1
    return 0


class Terminated(KeyboardInterrupt):
    """SIGTERM reached the launcher."""


class _StopOnce:
    """The handler of SIGINT and SIGTERM: the first one raises (KeyboardInterrupt, or
    :class:`Terminated`), and the run stops every service, closes its router and writes its
    cut-short metrics; any later one is ignored. A second signal raised in the middle of that
    clean-up cut it short and left the router's session open, and its callback thread then
    held the process at exit for ever (a cluster sweep interrupted: the worker's SIGINT, then
    the worker's death's SIGTERM). The clean-up is bounded (services get SIGKILL after their
    grace period); SIGKILL still ends the launcher at once."""

    def __init__(self) -> None:
        self.stopping = False

    def __call__(self, signum: int, frame: object) -> None:
        if self.stopping:
            return
        self.stopping = True
        if signum == signal.SIGTERM:
            raise Terminated("terminated by SIGTERM")
        raise KeyboardInterrupt


def _print_shadow(out: Path) -> None:
    import json

    from hil.bringup.shadow import summary_lines

    try:
        report = json.loads((out / "shadow.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        print(f"  shadow: no report ({exc})")
        return
    for line in summary_lines(report):
        print(line)
    print(f"  shadow twin: {out}/shadow.json, {out}/shadow.png")
