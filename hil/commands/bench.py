"""`hil bench`: speed and latency of the distributed emulation beside bare Zenoh floors."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from hil.commands import COMMANDS
from hil.commands.common import nonempty_path


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "bench",
        help=COMMANDS["bench"],
        description=(
            "Run the nominal scenario in-process and as six processes (lockstep, PD and MPC), "
            "measure a 16 KB hop through the bus and the sense-to-actuate latency in realtime, "
            "each beside a bare zenoh-python baseline measured in the same run; print a table "
            "(or one JSON object). The numbers depend on the machine and its load."
        ),
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--quick", action="store_true", help="short runs (smoke test): 4 s, 200 hops")
    p.add_argument(
        "--out", type=nonempty_path, help="folder for the runs' logs (default: runs/bench-<time>)"
    )
    p.add_argument(
        "--settings",
        nargs="?",
        const="all",
        metavar="NAME[,NAME...]",
        help=(
            "instead of the bench: try Zenoh and process settings against the default, "
            "alternated over two rounds of 15 s (realtime latency, lockstep --group all per tick, "
            "20 x 100 KB delivered); names: " + ", ".join(_setting_names()) + " (default all)"
        ),
    )
    p.set_defaults(func=run)


def _setting_names() -> list[str]:
    from hil.studies.bench_settings import SETTINGS

    return list(SETTINGS)


def run(args: argparse.Namespace) -> int:
    from hil.harness.options import RunError
    from hil.harness.run_dir import default_out
    from hil.studies.bench import measure, table

    out = args.out or default_out("bench")
    if args.settings is not None:
        return _run_settings(args, out)
    try:
        doc = measure(args.quick, out, progress=not args.json)
    except (RunError, RuntimeError, subprocess.SubprocessError) as exc:
        print(f"hil bench: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("hil bench: interrupted; every process has been stopped", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(doc))
    else:
        print(table(doc))
        print(f"  logs in {out}/")
    return 0


def _run_settings(args: argparse.Namespace, out: Path) -> int:
    from hil.studies.bench_settings import SETTINGS, measure_settings, settings_table

    names = tuple(SETTINGS) if args.settings == "all" else tuple(args.settings.split(","))
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        print(
            f"hil bench: --settings: unknown {', '.join(unknown)}; one of {', '.join(SETTINGS)}",
            file=sys.stderr,
        )
        return 2
    try:
        doc = measure_settings(args.quick, out, progress=not args.json, names=names)
    except KeyboardInterrupt:
        print("hil bench: interrupted; every process has been stopped", file=sys.stderr)
        return 130
    print(json.dumps(doc) if args.json else settings_table(doc))
    return 0
