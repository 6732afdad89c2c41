"""metrics.json, series.csv and figure.png of a fleet run (docs/fleet.md).

Each vehicle's results are today's, computed by the same functions as a one-vehicle run's
(:func:`hil.results.document.metrics_document`) on that vehicle's own record: its recorded
messages (its topics and the shared ship's), its services' statuses under their bare names,
its scenario (:meth:`~hil.harness.scenario.Scenario.for_vehicle`). What only a fleet has is
added beside them (:mod:`hil.results.fleet`): the ``fleet`` block (goodput, fairness,
separation) and a figure of every track.
"""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path
from typing import Any

from hil.harness.run_dir import dump_json
from hil.harness.run_record import RunRecord
from hil.harness.scenario import Scenario
from hil.results.document import metrics_document, offload_accounting, untrusted_metrics
from hil.results.fleet import fleet_block, fleet_figure, separation_series, tracks_from_series
from hil.results.series import Series
from hil.results.status_check import check_statuses
from shared.names import SHARED_SERVICES, split_member

RUN_KEYS = ("clock", "seed", "sim_s", "wall_s")
"""Keys of a vehicle's document that are the run's: said once, at the top of a fleet's."""


def vehicle_record(rec: RunRecord, shared_id: str, vehicle: str) -> RunRecord:
    """``rec`` as ``vehicle``'s own run: its messages, and the statuses and pids of its
    services and the shared ship under their bare names."""

    def mine(name: str) -> str | None:
        service, veh = split_member(name, shared_id)
        return service if veh == vehicle or service in SHARED_SERVICES else None

    statuses = {s: st for n, st in rec.statuses.items() if (s := mine(n)) is not None}
    pids = {s: pid for n, pid in rec.pids.items() if (s := mine(n)) is not None}
    retired = {s: st for n, st in rec.retired_statuses.items() if (s := mine(n)) is not None}
    return replace(
        rec,
        messages=rec.vehicle_messages.get(vehicle, {}),
        statuses=statuses,
        pids=pids,
        retired_statuses=retired,
        vehicle_messages={},
    )


def vehicle_scenario(sc: Scenario, vehicle: str, out_dir: Path) -> Scenario:
    """``vehicle``'s one-vehicle scenario, its offload journals where its modems kept them
    (``OUT/offload/VEHICLE``, hil/harness/scenario.py ``member_config``)."""
    vsc = sc.for_vehicle(vehicle)
    if vsc.offload.enabled and not vsc.offload.journal_dir:
        jdir = (out_dir / "offload" / vehicle).resolve()
        vsc = replace(vsc, offload=replace(vsc.offload, journal_dir=str(jdir)))
    return vsc


def write_fleet_series_csv(path: Path, series: dict[str, Series]) -> None:
    """Every vehicle's series in one CSV, a ``vehicle`` column first (the columns of a
    one-vehicle series.csv after it), vehicle by vehicle in the scenario's order."""
    columns = next(iter(series.values())).columns if series else ()
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(("vehicle", *columns))
        for vid, s in series.items():
            for row in zip(*(s[c] for c in columns), strict=True):
                w.writerow([vid, *(f"{v:.9g}" for v in row)])


def fleet_document(
    sc: Scenario, rec: RunRecord, out_dir: Path
) -> tuple[dict[str, Any], dict[str, Series]]:
    """metrics.json of a fleet run and each vehicle's series (see the module docstring)."""
    shared = sc.fleet.shared_id
    vehicles: dict[str, dict[str, Any]] = {}
    series: dict[str, Series] = {}
    for vid in sc.vehicle_ids:
        vsc = vehicle_scenario(sc, vid, out_dir)
        vrec = vehicle_record(rec, shared, vid)
        doc, s = metrics_document(vsc, vrec)
        offload = offload_accounting(vsc, vrec, s, out_dir)
        if offload is not None:
            doc["data"] = offload[0]
        for k in RUN_KEYS:
            doc.pop(k, None)
        doc["depth_m"] = vsc.plant.depth_m
        vehicles[vid] = doc
        series[vid] = s
    depths = {vid: float(d["depth_m"]) for vid, d in vehicles.items()}
    fleet = fleet_block(
        vehicles,
        tracks_from_series(series, depths),
        sc.fleet.separation_limit_m,
        sc.duration_s,
    )
    incomplete = [(v, d["reason"]) for v, d in vehicles.items() if not d["complete"]]
    checked = check_statuses(rec.statuses, rec.retired_statuses)
    doc = {
        "scenario": sc.name,
        "controller": sorted({d["controller"] for d in vehicles.values()}),
        "clock": sc.clock,
        "seed": sc.seed,
        "sim_s": rec.sim_s,
        "wall_s": rec.wall_s,
        "fleet": fleet,
        "vehicles": vehicles,
        **untrusted_metrics(rec, checked),
        "complete": not incomplete,
        "reason": "; ".join(f"{v}: {why}" for v, why in incomplete),
    }
    return doc, series


def write_fleet_results(
    sc: Scenario, rec: RunRecord, out_dir: Path, extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    """metrics.json, series.csv (a ``vehicle`` column first) and figure.png (every track,
    the cone at each vehicle's depth, the separations) of a fleet run into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    doc, series = fleet_document(sc, rec, out_dir)
    doc.update(extra or {})
    dump_json(out_dir / "metrics.json", doc)
    write_fleet_series_csv(out_dir / "series.csv", series)
    depths = {vid: float(doc["vehicles"][vid]["depth_m"]) for vid in series}
    first = next(iter(series.values()))
    ship_xy = list(zip(first["ship_x_m"], first["ship_y_m"], strict=True))
    fleet_figure(
        out_dir / "figure.png",
        series,
        ship_xy,
        sc.fleet.separation_limit_m,
        separation_series(tracks_from_series(series, depths)),
        depth_m_by_vehicle=depths,
        optical=sc.modem.optical,
        title=f"{sc.name}: {len(series)} vehicles, {sc.clock}, seed {sc.seed}",
    )
    return doc
