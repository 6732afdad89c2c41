"""`hil scenarios`: every built-in scenario with its description."""

from __future__ import annotations

import argparse
import sys

from hil.commands import COMMANDS


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "scenarios",
        help=COMMANDS["scenarios"],
        description=(
            "List the built-in scenarios (hil/scenarios/*.yaml) that `hil run NAME` accepts, "
            "with their duration, controller and description."
        ),
    )
    p.set_defaults(func=run)


BUILTIN = (
    "nominal",
    "fleet4",
    "disturbance",
    "offload",
    "faults_drop",
    "faults_latency",
    "faults_bursts",
    "faults_restart",
    "faults_mixed",
)
"""The built-in scenarios in ``hil run``'s order (``hil.harness.scenario.BUILTIN``; a test
keeps the two equal)."""

DEFAULT_DURATION_S = 100.0
"""``Scenario.duration_s`` of a file that does not set it (a test keeps it equal)."""

DEFAULT_LAW = "pd"
"""``ControllerConfig.law`` of a file that does not set it (a test keeps it equal)."""


def run(args: argparse.Namespace) -> int:
    # The files are read as they are, not loaded as Scenarios: loading one imports every
    # service's config and with it the numerics stack (scipy, OSQP, filterpy), seconds of
    # start-up for a listing; `hil run NAME` checks the file in full.
    from collections.abc import Mapping
    from importlib import resources

    from shared.config import ConfigError, load_yaml

    rows = []
    for name in BUILTIN:
        try:
            # hil.harness.scenario.builtin_path, without importing that module
            data = load_yaml(str(resources.files("hil") / "scenarios" / f"{name}.yaml"))
        except ConfigError as exc:
            print(f"hil scenarios: {exc}", file=sys.stderr)
            return 2
        ctrl = data.get("controller")
        law = ctrl.get("law", DEFAULT_LAW) if isinstance(ctrl, Mapping) else DEFAULT_LAW
        duration = data.get("duration_s", DEFAULT_DURATION_S)
        rows.append((name, f"{duration:g} s", str(law), str(data.get("description", ""))))
    w = max(len(r[0]) for r in rows)
    for name, dur, law, desc in rows:
        print(f"  {name:<{w}}  {dur:>6}  {law:<3}  {desc}")
    print("\n  hil run NAME (or a YAML file of your own: see hil/scenarios/*.yaml)")
    return 0
