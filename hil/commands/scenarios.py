"""`hil scenarios`: every built-in scenario with its description."""

from __future__ import annotations

import argparse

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


def run(args: argparse.Namespace) -> int:
    from hil.harness.scenario import BUILTIN, load_scenario

    rows = []
    for name in BUILTIN:
        sc = load_scenario(name)
        rows.append((name, f"{sc.duration_s:g} s", sc.controller.law, sc.description))
    w = max(len(r[0]) for r in rows)
    for name, dur, law, desc in rows:
        print(f"  {name:<{w}}  {dur:>6}  {law:<3}  {desc}")
    print("\n  hil run NAME (or a YAML file of your own: see hil/scenarios/*.yaml)")
    return 0
