"""`hil models`: print the constants the models derive from the paper's parameters."""

from __future__ import annotations

import argparse
import json
from typing import Any

from hil.commands import COMMANDS


def run(args: argparse.Namespace) -> int:
    """Print the derived constants (one JSON line with ``--json``, else a table); return 0."""
    from hil.results.models import derived_constants, format_table

    constants = derived_constants()
    if getattr(args, "json", False):
        print(json.dumps(constants, sort_keys=False))
    else:
        print(format_table(constants))
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register the ``models`` subcommand on an ``argparse`` subparsers action.

    Parameters
    ----------
    subparsers
        The object returned by ``ArgumentParser.add_subparsers()``.

    Returns
    -------
    argparse.ArgumentParser
        The ``models`` parser, with ``func=run`` set as its default.
    """
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "models",
        help=COMMANDS["models"],
        description=(
            "Print every number the paper quotes that follows from its parameters, recomputed "
            "from the code the emulator runs, with the calibrated background radiance and the "
            "on-axis bit rate at a few ranges."
        ),
    )
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.set_defaults(func=run)
    return parser
