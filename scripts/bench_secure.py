"""What --secure costs: the same lockstep run with and without mutual TLS and access control.

Runs the nominal scenario (PD, lockstep) ``--pairs`` times each way, alternating so that the
machine's load hits both alike, and prints one JSON object: per mode the median wall time, the
real-time factor and the CPU seconds per simulated second of each service and of the launcher,
and whether every run's series.csv was byte-identical (it must be: --secure changes the links,
not the results). Usage::

    python scripts/bench_secure.py --duration-s 20 --pairs 3
"""

from __future__ import annotations

import argparse
import hashlib
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from hil.harness.launcher import run_scenario
from hil.harness.options import RunOptions
from hil.harness.scenario import apply_cli, load_scenario
from hil.results.document import metrics_document
from hil.results.series import write_series_csv
from shared.names import SERVICES


def one_run(out: Path, secure: bool, duration_s: float) -> dict[str, Any]:
    sc = apply_cli(load_scenario("nominal"), "pd", "lockstep", None, duration_s)
    cpu: dict[str, float] = {}

    def ready(_locator: str) -> None:
        cpu["t0"] = time.process_time()

    rec = run_scenario(sc, RunOptions(out_dir=out, progress=False, secure=secure, on_ready=ready))
    launcher_cpu = time.process_time() - cpu.get("t0", time.process_time())
    _, series = metrics_document(sc, rec)
    write_series_csv(out / "series.csv", series)
    per = {
        n: float(rec.statuses.get(n, {}).get("cpu_s", float("nan"))) / rec.sim_s for n in SERVICES
    }
    per["launcher"] = launcher_cpu / rec.sim_s
    return {
        "wall_s": rec.wall_s,
        "rtf": rec.sim_s / rec.wall_s,
        "cpu_per_sim_s": per,
        "series_md5": hashlib.md5((out / "series.csv").read_bytes()).hexdigest(),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=20.0, help="simulated seconds per run")
    p.add_argument("--pairs", type=int, default=3, help="runs per mode")
    args = p.parse_args()
    runs: dict[str, list[dict[str, Any]]] = {"plain": [], "secure": []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.pairs):
            for mode in ("plain", "secure"):
                out = Path(tmp) / f"{mode}{i}"
                runs[mode].append(one_run(out, mode == "secure", args.duration_s))
    summary: dict[str, Any] = {"duration_s": args.duration_s, "pairs": args.pairs}
    for mode, rs in runs.items():
        names = list(rs[0]["cpu_per_sim_s"])
        summary[mode] = {
            "wall_s_median": round(statistics.median(r["wall_s"] for r in rs), 3),
            "rtf_median": round(statistics.median(r["rtf"] for r in rs), 2),
            "cpu_per_sim_s_median": {
                n: round(statistics.median(r["cpu_per_sim_s"][n] for r in rs), 4) for n in names
            },
        }
    hashes = {r["series_md5"] for rs in runs.values() for r in rs}
    summary["series_identical"] = len(hashes) == 1
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
