"""`hil bench`: speed and latency of the distributed emulation beside bare Zenoh floors."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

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
    p.add_argument("--quick", action="store_true", help="short runs (smoke test): 10 s, 200 hops")
    p.add_argument(
        "--out", type=nonempty_path, help="folder for the runs' logs (default: runs/bench-<time>)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.harness.options import RunError
    from hil.harness.run_dir import default_out
    from hil.studies.bench import measure, table

    out = args.out or default_out("bench")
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
