"""`hil replay FILE.mcap --replace NAME`: re-run a recording with one service played."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from hil.commands import COMMANDS
from hil.commands.common import nonempty_path
from shared.names import SERVICES


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "replay",
        help=COMMANDS["replay"],
        description=(
            "Start a new run of the recorded scenario in which the recorded messages of "
            "service NAME replace the live service (in lockstep the replayer answers each "
            "tick with that tick's recorded messages and a Done), record it, and report per "
            "topic where its outputs differ from the recording."
        ),
    )
    p.add_argument("file", type=Path, help="an MCAP file from `hil run --record`")
    p.add_argument("--replace", required=True, choices=SERVICES, help="the service to play")
    p.add_argument("--out", type=nonempty_path, help="output folder (default: runs/replay-<time>)")
    p.add_argument("--scenario", help="scenario to run (default: the one in the recording)")
    p.add_argument("--clock", choices=["lockstep", "realtime"], help="default: the recording's")
    p.add_argument("--duration", type=float, help="simulated seconds (default: the recording's)")
    p.add_argument("--strict", action="store_true", help="exit 1 when any topic differs")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.harness.options import RunError
    from hil.harness.run_dir import default_out, dump_json
    from hil.observe.diff import compare_recordings, diff_table
    from hil.observe.mcap import read_mcap
    from hil.observe.replay import Replayer, scenario_of
    from hil.studies.run import execute
    from shared.config import ConfigError

    try:
        rec = read_mcap(args.file)
    except (OSError, ValueError) as exc:
        print(f"hil replay: cannot read {args.file}: {exc}", file=sys.stderr)
        return 2
    try:
        sc = scenario_of(rec, args.scenario, str(args.file))
        changes: dict[str, Any] = {}
        if args.clock:
            changes["clock"] = args.clock
        if args.duration:
            changes["duration_s"] = args.duration
        sc = sc.with_overrides(**changes) if changes else sc
    except ConfigError as exc:
        print(f"hil replay: bad scenario: {exc}", file=sys.stderr)
        return 2
    out: Path = args.out or default_out("replay")
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").unlink(missing_ok=True)  # the replayer waits for this run's file
    replayer = Replayer(rec, args.replace, sc, source=str(args.file))
    if replayer.n_messages == 0:
        print(f"hil replay: {args.file} holds no message of {args.replace}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(
            f"hil replay: {replayer.n_messages} recorded messages of {args.replace} from "
            f"{args.file} into a new {sc.clock} run ({sc.duration_s:g} s)",
            file=sys.stderr,
        )
    new_file = out / "replay.mcap"
    replayer.start(out)
    try:
        execute(
            sc,
            out,
            progress=not args.quiet,
            external=(args.replace,),
            wait_s=30.0,
            record=new_file,
        )
    except RunError as exc:
        why = f" (replayer: {replayer.error})" if replayer.error else ""
        print(f"hil replay: {exc}{why}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("hil replay: interrupted; every service has been stopped", file=sys.stderr)
        return 130
    finally:
        replayer.close()
    diffs = compare_recordings(rec, read_mcap(new_file))
    report = {
        "recording": str(args.file),
        "replaced": args.replace,
        "new_recording": str(new_file),
        "clock": sc.clock,
        "topics": [d.to_json() for d in diffs],
    }
    dump_json(out / "replay_report.json", report)
    print(f"replay of {args.replace} from {args.file} (new run in {out}/):")
    print(diff_table(diffs))
    differ = [d.suffix for d in diffs if not d.identical]
    print(
        "  every topic identical"
        if not differ
        else f"  differs on {', '.join(differ)} (details in {out}/replay_report.json)"
    )
    return 1 if (args.strict and differ) else 0
