"""Options and helpers shared by several verbs; imports nothing heavy."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_target_args(p: argparse.ArgumentParser) -> None:
    """The ``--connect``/``--run``/``--prefix``/``--vehicle`` options every tool shares."""
    g = p.add_argument_group("which run")
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="LOCATOR",
        help="Zenoh locator of the run's router or of a device, e.g. tcp/127.0.0.1:7447",
    )
    g.add_argument(
        "--run", type=Path, metavar="OUT", help="output folder of a running `hil run --out OUT`"
    )
    g.add_argument("--prefix", help="key prefix (default: the run's, else hil)")
    g.add_argument("--vehicle", help="vehicle id (default: the run's, else auv1)")
    g.add_argument(
        "--keys",
        type=Path,
        metavar="DIR",
        help="a secure run's key folder (default: the one in OUT/run.json); see docs/security.md",
    )
    g.add_argument(
        "--identity",
        metavar="NAME",
        help="secure run: join with DIR/NAME.pem (default: this tool's own read-only identity)",
    )
