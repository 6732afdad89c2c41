"""`hil compare SCENARIO`: PD and adaptive MPC as full runs, Table IV and Figs 11-16."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hil.commands import COMMANDS
from hil.commands.common import nonempty_path, seed_number


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "compare",
        help=COMMANDS["compare"],
        description=(
            "Run SCENARIO twice, each a full multi-process run over Zenoh like `hil run`: "
            "with the PD law (eq 14) and with the adaptive MPC (eqs 15-17), same seed. Writes "
            "DIR/compare.json ({'pd': metrics, 'mpc': metrics}, the keys of metrics.json), "
            "DIR/compare.md (Table IV's shape: RMSE_x, RMSE_y, RMSE_theta, t_a, plus t_b, "
            "restore time and time in cone, with the paper's numbers beside ours), the "
            "figures of Figs 11-13 / 14-16 with both controllers on each (states.png, xy.png, "
            "link_length.png, bitrate.png, pointing.png, and the overview figure.png), and "
            "each run's own folder DIR/pd and DIR/mpc (metrics.json, series.csv, figure.png, "
            "logs/). The paper's nominal rows are used for a scenario without a disturbance "
            "impulse, its 'with disturbances' rows otherwise."
        ),
    )
    p.add_argument("scenario", help="a YAML file, or a built-in name: nominal, disturbance")
    p.add_argument(
        "--out", type=nonempty_path, help="output folder (default: runs/compare-<scenario>-<time>)"
    )
    p.add_argument(
        "--seed", type=seed_number, help="random seed for both runs (default: scenario's)"
    )
    p.add_argument("--duration", type=float, help="simulated seconds (default: scenario's)")
    p.add_argument("--quiet", action="store_true", help="no per-run progress lines")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.harness.options import RunError
    from hil.harness.run_dir import default_out
    from hil.harness.scenario import apply_cli, load_scenario
    from hil.studies.compare import compare, summary_text

    try:
        sc = apply_cli(load_scenario(args.scenario), None, None, args.seed, args.duration)
    except ValueError as exc:  # ConfigError is a ValueError; so are range checks of overrides
        print(f"hil compare: bad scenario: {exc}", file=sys.stderr)
        return 2
    if sc.is_fleet:  # its table is the paper's, for one vehicle
        print(
            f"hil compare: {sc.name} is a fleet; compare its laws with `hil run {args.scenario} "
            "--controller pd` and `--controller mpc` (their fleet blocks side by side: "
            "docs/results.md, the fleet4 study)",
            file=sys.stderr,
        )
        return 2
    out: Path = args.out or default_out(f"compare-{sc.name}")
    try:
        docs, _ = compare(sc, out, progress=not args.quiet)
    except RunError as exc:
        print(f"hil compare: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("hil compare: interrupted; every service has been stopped", file=sys.stderr)
        return 130
    print(f"{sc.name}: PD vs adaptive MPC (seed {sc.seed}, {sc.duration_s:g} s), ours and paper")
    print(summary_text(sc, docs))
    print(f"  results in {out}/ (compare.json, compare.md, *.png, pd/, mpc/)")
    return 0
