"""The `hil` command: run, compare and inspect emulations of the AUV tracking system."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from hil import (
    bench_cmd,
    check_cmd,
    compare_cmd,
    fault_cmd,
    models_cmd,
    monitor_cmd,
    record_cmd,
    replay_cmd,
    run_cmd,
    sweep_cmd,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hil",
        description=(
            "Hardware-in-the-loop emulator of an AUV that tracks a surface ship by acoustic "
            "angle of arrival and keeps it inside the optical link's connectivity cone. "
            "Every piece runs as its own process over Eclipse Zenoh."
        ),
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    run_cmd.add_parser(sub)
    compare_cmd.add_parser(sub)
    models_cmd.add_parser(sub)
    fault_cmd.add_parser(sub)
    sweep_cmd.add_parser(sub)
    monitor_cmd.add_parser(sub)
    check_cmd.add_parser(sub)
    record_cmd.add_parser(sub)
    replay_cmd.add_parser(sub)
    bench_cmd.add_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
