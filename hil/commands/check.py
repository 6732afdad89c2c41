"""`hil check NAME`: PASS/FAIL checks of a device (or emulated service) on a live run."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from hil.commands import COMMANDS
from hil.commands.common import add_target_args, say_identity
from shared.names import SERVICES

if TYPE_CHECKING:
    from hil.bringup.form import Check


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "check",
        help=COMMANDS["check"],
        description=(
            "Listen to whatever claims to be service NAME and check each of its output topics: "
            "every message decodes, rates within tolerance, sequence numbers and timestamps "
            "monotonic without gaps, and for acquisition buffers the shape, sample rate and "
            "window continuity. Then check what the numbers mean against the run's truth: "
            "acquisition buffers localised and compared with the true bearing and range (a wrong "
            "channel order, a polarity, a sign or a scale error such as a wrong sound speed is "
            "named), time offset, level and SNR, bias and spread against the Cramer-Rao bound; "
            "localizer fixes' bias and spread against the same bound; the controller against "
            "its contract (limits, timing, sign and stiffness, SAFE braking), with its distance "
            "from the project's PD law as INFO; plant and modem against their emulated twin fed "
            "the same inputs (docs/contracts/). With --recording, the same checks on an MCAP "
            "file, on its header times. Prints PASS/FAIL/SKIP/INFO per check; exits 1 on any "
            "FAIL."
        ),
    )
    p.add_argument("name", choices=SERVICES, help="the service the device claims to be")
    add_target_args(p)
    p.add_argument(
        "--for",
        dest="listen_s",
        type=float,
        default=3.0,
        metavar="S",
        help="seconds to listen (default 3)",
    )
    p.add_argument(
        "--recording",
        type=Path,
        metavar="FILE.mcap",
        help="check NAME offline in a recording (hil run --record / hil record) instead",
    )
    p.add_argument(
        "--form-only", action="store_true", help="only the protocol checks, not the meaning"
    )
    p.add_argument("--tolerance", type=float, default=0.1, help="relative rate tolerance")
    p.add_argument("--channels", type=int, help="expected channels (default: run's, else 4)")
    p.add_argument("--samples", type=int, help="expected samples per buffer (default 500)")
    p.add_argument("--fs", type=float, help="expected sample rate, Hz (default 10000)")
    p.set_defaults(func=run)


def _report(name: str, checks: list[Check]) -> int:
    for c in checks:
        print(c.line())
    failed = [c for c in checks if c.ok is False]
    passed = sum(1 for c in checks if c.ok)
    infos = sum(1 for c in checks if c.info)
    verdict = "FAIL" if failed else "PASS"
    print(
        f"check {name}: {verdict} ({passed} passed, {len(failed)} failed, "
        f"{len(checks) - passed - len(failed) - infos} skipped"
        + (f", {infos} for information)" if infos else ")")
    )
    return 1 if failed else 0


def _offline(args: argparse.Namespace) -> int:
    from hil.bringup.offline import check_recording

    path: Path = args.recording
    if not path.is_file():
        print(f"hil check: --recording {path}: no such file", file=sys.stderr)
        return 2
    try:
        checks, note = check_recording(path, args.name, args.tolerance, not args.form_only)
    except (OSError, ValueError) as exc:  # not an MCAP file, or a broken one
        print(f"hil check: --recording {path}: cannot read: {exc}", file=sys.stderr)
        return 2
    print(f"hil check {args.name}: recording {path} ({note})", flush=True)
    return _report(args.name, checks)


def run(args: argparse.Namespace) -> int:
    if args.recording is not None:
        return _offline(args)
    from hil.bringup.form import Expect, expect_from_run
    from hil.bringup.live import run_check
    from hil.harness.join import JoinError, open_session, resolve_target

    try:
        target = resolve_target(args, "check")
        say_identity("check", target.security, args.identity, "check")
        session = open_session(target)
    except JoinError as exc:
        print(f"hil check: {exc}", file=sys.stderr)
        return 2
    try:
        base = expect_from_run(target.run_dir, Expect())
        expect = Expect(
            n_channels=args.channels or base.n_channels,
            n_samples=args.samples or base.n_samples,
            fs_hz=args.fs or base.fs_hz,
            max_age_s=base.max_age_s,
        )
        print(
            f"hil check {args.name}: listening {args.listen_s:g} s on "
            f"{', '.join(target.connect)} ({target.base})",
            flush=True,
        )
        checks = run_check(
            session,
            target,
            args.name,
            args.listen_s,
            args.tolerance,
            expect,
            meaning=not args.form_only,
        )
    finally:
        session.close()
    return _report(args.name, checks)
