"""`hil report REC.mcap --out DIR`: metrics.json, series.csv and figure.png from a recording."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hil.commands import COMMANDS
from hil.commands.common import nonempty_path


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "report",
        help=COMMANDS["report"],
        description=(
            "Compute what `hil run` writes at the end of a run (metrics.json with t_a, t_b, "
            "RMSEs, time in cone, bits; series.csv; figure.png) from a recording: a "
            "`hil run --record` file, or a deployment recorded with "
            "`hil record --connect LOCATOR --for S FILE.mcap`. The metrics are computed by the "
            "same function as `hil run`'s, so a run's own recording reproduces its metrics.json. "
            "A recording that starts after t = 0 (hil record joined late) is said to, with "
            "what that does to each metric (t_a, t_b, restore time, RMSE window, bits)."
        ),
    )
    p.add_argument("file", type=Path, help="the .mcap recording")
    p.add_argument("--out", type=nonempty_path, required=True, help="output folder")
    p.add_argument(
        "--scenario",
        help="scenario to evaluate with (metric windows, disturbance, optics): a YAML file or "
        "a built-in name (default: the one stored in the recording, else nominal)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.results.report import ReportError, report
    from hil.results.summary import summary_table
    from shared.config import ConfigError

    try:
        doc, where = report(args.file, args.out, args.scenario)
    except (ReportError, ConfigError, ValueError) as exc:
        print(f"hil report: {exc}", file=sys.stderr)
        return 1
    print(f"hil report: {args.file} evaluated with {where}")
    for note in doc.get("late_start_notes", []):
        print(f"  NOTE: {note}")
    if "fleet" in doc:  # docs/fleet.md: a row per vehicle and the fleet's line
        from hil.results.fleet import fleet_summary

        print(fleet_summary(doc))
    else:
        print(summary_table(doc))
    print(f"  results in {args.out}/ (metrics.json, series.csv, figure.png)")
    return 0
