"""`hil sweep --jobs N`: runs at the same time, each on its own router and key prefix, give
the same results as one at a time; and the default layout (each run's services in one
process) gives the results of one process per service (``--separate``)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from hil.harness.scenario import load_scenario
from hil.studies.sweep import one_process_args, sweep
from shared.names import SERVICES


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    for r in rows:  # the only columns that may differ: wall time and folder
        r.pop("wall_s")
        r.pop("dir")
    return rows


@pytest.mark.multiproc
def test_sweep_jobs_2_gives_the_results_of_jobs_1(tmp_path: Path, no_orphans: None) -> None:
    base = load_scenario("nominal")
    sets = [("faults.topics.buffer.drop_p", [0.0, 0.5])]
    common = {"controllers": ("pd",), "seeds": (1, 2), "duration_s": 3.0, "progress": False}
    one = sweep(base, sets, tmp_path / "j1", jobs=1, separate=True, **common)  # type: ignore[arg-type]
    two = sweep(base, sets, tmp_path / "j2", jobs=2, **common)  # type: ignore[arg-type]
    assert [r["status"] for r in one] == ["ok"] * 4 == [r["status"] for r in two]
    rows1, rows2 = _rows(tmp_path / "j1" / "sweep.csv"), _rows(tmp_path / "j2" / "sweep.csv")
    assert rows1 == rows2 and len(rows1) == 4
    assert len({r["loc_rmse_m"] for r in rows1}) > 1  # the points differ from each other
    prefixes = {
        p.read_text().split('"prefix": "', 1)[1].split('"', 1)[0]
        for p in (tmp_path / "j2" / "runs").glob("*/config/ship.json")
    }
    assert prefixes == {"sweep0", "sweep1", "sweep2", "sweep3"}
    for jobs, want in (("j1", len(SERVICES)), ("j2", 1)):  # processes per run
        for metrics in (tmp_path / jobs / "runs").glob("*/metrics.json"):
            pids = {s["pid"] for s in json.loads(metrics.read_text())["services"]}
            assert len(pids) == want, (metrics, pids)


def test_the_default_layout_keeps_services_with_service_faults_apart() -> None:
    assert one_process_args(load_scenario("nominal")) == ["--group", ",".join(SERVICES)]
    sc = load_scenario("faults_restart")
    faulted = set(sc.faults.services)
    assert faulted
    args = one_process_args(sc)
    assert args[0] == "--group" and faulted.isdisjoint(args[1].split(","))
    assert set(args[1].split(",")) == set(SERVICES) - faulted
