"""`hil sweep`: a grid of fault levels x controllers x seeds, with tables and a plot."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.commands import COMMANDS
from hil.commands.common import SEED_MAX, nonempty_path, seed_number

if TYPE_CHECKING:
    from hil.studies.cluster import ClusterSpec


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "sweep",
        help=COMMANDS["sweep"],
        description=(
            "Run SCENARIO for every value of each --set KEY=V1,V2,... (KEY: a dotted path into "
            "the scenario, e.g. faults.topics.buffer.drop_p or faults.topics.fix.latency_ms), "
            "for each controller and seed, each as a full `hil run`; write sweep.csv, "
            "summary.csv, summary.md and sweep.png into --out."
        ),
    )
    p.add_argument(
        "scenario", nargs="?", help="a YAML file, or a built-in name (nominal, ...)"
    )
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        metavar="KEY=V1,V2,...",
        help="a swept parameter (repeat for a product grid; the plot's x axis is the first)",
    )
    p.add_argument("--seeds", type=int, default=1, help="seeds per point (default 1)")
    p.add_argument("--seed0", type=seed_number, help="first seed (default: the scenario's)")
    p.add_argument("--controller", default="pd", help="pd, mpc or pd,mpc (default pd)")
    p.add_argument("--duration", type=float, help="simulated seconds (default: scenario's)")
    p.add_argument("--out", type=nonempty_path, help="output folder (default runs/sweep-<time>)")
    p.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        help="runs at a time, each on its own router and key prefix (default: the CPU count, "
        f"{os.cpu_count() or 1} here); the results are those of --jobs 1",
    )
    p.add_argument(
        "--group",
        action="append",
        metavar="NAME,NAME[,...]|all",
        help="process groups for every run, as `hil run --group` (repeatable; default: "
        "each run's services in one process, but those with service faults)",
    )
    p.add_argument(
        "--separate",
        action="store_true",
        help="one process per service in every run (slower: the runs' metrics are the same "
        "in every layout, docs/architecture.md)",
    )
    p.add_argument(
        "--metrics",
        help="metrics to plot, comma-separated (default time_in_cone_frac,t_a_s,loc_rmse_m)",
    )
    where = p.add_argument_group(
        "on a Dask cluster (docs/cluster.md; needs the cluster extra)",
        "Each run is one Dask task, a whole `hil run` on its worker; sweep.csv is the same "
        "as with --jobs. A task whose worker dies is given to another (the scheduler's "
        "allowed-failures); a run that fails on its own is a row with its reason.",
    )
    where.add_argument(
        "--cluster",
        metavar="local[:N]|slurm[:N]",
        help="start a cluster for the sweep: local (a LocalCluster of N worker processes on "
        "127.0.0.1, default the CPU count) or slurm (N SLURM jobs, default 1, through "
        "dask-jobqueue and your jobqueue.yaml)",
    )
    where.add_argument(
        "--scheduler",
        metavar="tcp://HOST:8786",
        help="submit to a running Dask scheduler (workers started as docs/cluster.md says)",
    )
    where.add_argument(
        "--figures", action="store_true", help="bring each run's figure.png back too"
    )
    p.add_argument(
        "--resume",
        type=nonempty_path,
        metavar="OUT",
        help="go on with the interrupted sweep in OUT: its finished runs are kept and only "
        "the missing points run (the grid is OUT/sweep-plan.json; give no SCENARIO or --set)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def _cluster(args: argparse.Namespace) -> ClusterSpec | None:
    """--cluster / --scheduler as a :class:`ClusterSpec` (None: local --jobs)."""
    from hil.studies.cluster import ClusterSpec, parse_cluster

    if args.cluster and args.scheduler:
        raise ValueError("--cluster and --scheduler: choose one")
    if args.scheduler:
        if "://" not in args.scheduler:
            raise ValueError(f"--scheduler {args.scheduler!r}: an address like tcp://HOST:8786")
        return ClusterSpec(scheduler=args.scheduler, figure=args.figures)
    if args.cluster:
        kind, workers = parse_cluster(args.cluster)
        return ClusterSpec(cluster=kind, workers=workers, figure=args.figures)
    if args.figures:
        raise ValueError("--figures is for --cluster/--scheduler (local runs keep theirs)")
    return None


def _grid(args: argparse.Namespace) -> dict[str, Any]:
    """The sweep's grid from the command line, or from OUT/sweep-plan.json with --resume."""
    from hil.harness.scenario import load_scenario
    from hil.studies.sweep import DEFAULT_METRICS, build_grid, parse_set, read_plan

    if args.resume is not None:
        if args.scenario or args.sets:
            raise ValueError("--resume OUT takes the grid from OUT/sweep-plan.json: no "
                             "SCENARIO or --set")  # fmt: skip
        plan = read_plan(args.resume)
        plan["base"] = plan.pop("scenario")
        plan["out"] = args.resume
        return plan
    if not args.scenario or not args.sets:
        raise ValueError("give SCENARIO and at least one --set KEY=V1,V2,... (or --resume OUT)")
    base = load_scenario(args.scenario)
    sets = [parse_set(s) for s in args.sets]
    laws = [c.strip() for c in args.controller.split(",") if c.strip()]
    bad = [c for c in laws if c not in ("pd", "mpc")]
    if bad or not laws:
        raise ValueError(f"--controller: {', '.join(bad) or 'nothing'} (use pd, mpc)")
    if args.seeds < 1:
        raise ValueError("--seeds must be >= 1")
    seed0 = base.seed if args.seed0 is None else args.seed0
    if seed0 + args.seeds - 1 > SEED_MAX:
        raise ValueError(
            f"--seed0 {seed0} with --seeds {args.seeds} goes beyond the largest seed, "
            f"{SEED_MAX} (2**64 - 1)"
        )
    metrics = [m.strip() for m in (args.metrics or ",".join(DEFAULT_METRICS)).split(",")]
    build_grid(base, sets, laws, [seed0], args.duration)  # validate before anything runs
    run_args: list[str] = []
    if args.group and args.separate:
        raise ValueError("--group and --separate: choose one")
    if args.group:
        from hil.harness.scenario import normalize_groups

        if any(not n.strip() for g in args.group for n in g.split(",")):
            raise ValueError("--group: an empty service name (give NAME,NAME[,...] or all)")
        normalize_groups([g.split(",") for g in args.group])  # refuse bad names now
        for g in args.group:
            run_args += ["--group", g]
    return {
        "base": base,
        "sets": sets,
        "controllers": laws,
        "seeds": list(range(seed0, seed0 + args.seeds)),
        "duration_s": args.duration,
        "metrics": [m for m in metrics if m],
        "run_args": run_args,
        "separate": args.separate,
        "out": args.out or Path("runs") / f"sweep-{time.strftime('%Y%m%d-%H%M%S')}",
    }


def run(args: argparse.Namespace) -> int:
    from hil.studies.cluster import ClusterError
    from hil.studies.sweep import sweep
    from shared.config import ConfigError

    try:
        if args.jobs < 1:
            raise ValueError("--jobs must be >= 1")
        grid = _grid(args)
        cluster = _cluster(args)
    except (ValueError, ConfigError) as exc:
        print(f"hil sweep: {exc}", file=sys.stderr)
        return 2
    out: Path = grid.pop("out")
    try:
        results = sweep(
            grid.pop("base"),
            grid.pop("sets"),
            out,
            jobs=args.jobs,
            progress=not args.quiet,
            cluster=cluster,
            **grid,
        )
    except ClusterError as exc:
        print(f"hil sweep: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(
            f"hil sweep: interrupted; every run has been stopped; `hil sweep --resume {out}` "
            "goes on with the missing points",
            file=sys.stderr,
        )
        return 130
    failed = [r for r in results if r["status"] != "ok"]
    print((out / "summary.md").read_text(encoding="utf-8"))
    print(
        f"  {len(results)} runs ({len(failed)} failed) in {out}/ (sweep.csv, summary.*, sweep.png)"
    )
    return 1 if failed else 0
