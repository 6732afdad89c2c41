"""A fleet around one ship (docs/fleet.md): the `vehicles:` scenario format, the run's members,
the fleet's process layouts, and real runs of `fleet4` over Zenoh whose series must not depend
on the layout."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from hil.harness.options import RunError, RunOptions
from hil.harness.roster import Roster
from hil.harness.scenario import apply_cli, load_scenario, member_config, merge_vehicles
from hil.harness.spawner import group_label, member_groups
from hil.studies.run import execute
from shared.config import ConfigError, from_mapping
from shared.names import SERVICES

FLEET_KEYS = {"goodput_bps", "jain_fairness", "min_separation_m", "separation_limit_m",
              "time_below_limit_s"}  # fmt: skip


def _fleet_yaml(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "fleet.yaml"
    path.write_text(body)
    return path


# -- the scenario format ----------------------------------------------------------------------
def test_fleet4_loads_with_each_vehicle_merged_over_the_top_level() -> None:
    sc = load_scenario("fleet4")
    assert sc.is_fleet and sc.vehicle_ids == ("auv1", "auv2", "auv3", "auv4")
    depths = {v.id: v.plant.depth_m for v in sc.vehicles}
    assert depths == {"auv1": 3.8, "auv2": 2.3, "auv3": 5.3, "auv4": 6.5}
    auv3 = sc.for_vehicle("auv3")
    # The entry's keys win; the rest comes from the top-level sections.
    assert (auv3.plant.start_x_m, auv3.plant.start_y_m) == (-5.0, 5.0)
    assert auv3.acquisition.channel.snr_db == 30.0 and auv3.controller.law == "pd"
    assert auv3.vehicles == () and not auv3.is_fleet
    slots = member_config(sc, "modem", "auv3", None).slots
    assert (slots.count, slots.index, slots.optical_slot_s) == (4, 2, 0.5)
    assert member_config(sc, "ship_modem", "auv1", None).slots.index == 0
    assert member_config(sc, "ship", "fleet", None) == sc.ship


def test_merge_is_deep_and_a_vehicles_faults_are_its_own(tmp_path: Path) -> None:
    path = _fleet_yaml(tmp_path, """
acquisition: {channel: {snr_db: 15.0, phase_uncertainty_std_rad: 0.02}}
faults: {topics: {telemetry: {drop_p: 0.5}}}
vehicles:
  - {id: a, acquisition: {channel: {snr_db: 20.0}}}
  - {id: b, faults: {topics: {fix: {drop_p: 0.25}}}}
""")
    sc = load_scenario(str(path))
    a, b = sc.for_vehicle("a"), sc.for_vehicle("b")
    assert a.acquisition.channel.snr_db == 20.0
    assert a.acquisition.channel.phase_uncertainty_std_rad == 0.02  # kept from the top level
    assert set(a.faults.topics) == {"telemetry"}
    assert set(b.faults.topics) == {"telemetry", "fix"}


def test_a_one_entry_list_is_a_one_vehicle_run(tmp_path: Path) -> None:
    body = "plant: {depth_m: 3.8}\nvehicles:\n  - {id: solo, plant: {depth_m: 4.5}}\n"
    path = _fleet_yaml(tmp_path, body)
    sc = load_scenario(str(path))
    assert not sc.is_fleet and sc.vehicle_ids == ()
    assert sc.plant.depth_m == 4.5 and sc.vehicles[0].id == "solo"


@pytest.mark.parametrize(
    ("body", "key", "reason"),
    [
        ("vehicles: [{id: a}, {id: a}]", "vehicles", "more than once"),
        ("vehicles: [{id: a}, {id: fleet}]", "fleet.shared_id", "also a vehicle id"),
        ("vehicles: [{id: 'a/b'}, {id: c}]", "vehicles", "letters, digits"),
        ("vehicles: [{id: a, plnt: {}}, {id: c}]", "vehicles[0].plnt", "not a vehicle section"),
        ("vehicles: [{depth_m: 3}]", "vehicles[0]", "with an `id`"),
        ("vehicles: {id: a}", "vehicles", "must be a list"),
        ("faults: {services: {plant: {kill_at_s: [3.0]}}}\nvehicles: [{id: a}, {id: b}]",
         "faults.services", "not supported in a fleet"),
        ("vehicles: [{id: a, faults: {services: {plant: {kill_at_s: [3.0]}}}}, {id: b}]",
         "vehicles.a.faults.services", "not supported in a fleet"),
        ("fleet: {optical_slot_s: 0}\nvehicles: [{id: a}, {id: b}]", "optical_slot_s", "> 0"),
    ],
)  # fmt: skip
def test_bad_fleets_are_refused_naming_the_key(
    tmp_path: Path, body: str, key: str, reason: str
) -> None:
    with pytest.raises(ConfigError) as err:
        load_scenario(str(_fleet_yaml(tmp_path, body)))
    assert key in str(err.value) and reason in str(err.value)


def test_controller_override_reaches_every_vehicle() -> None:
    sc = apply_cli(load_scenario("fleet4"), "mpc", None, None, None)
    assert {v.controller.law for v in sc.vehicles} == {"mpc"}
    assert sc.for_vehicle("auv4").controller.law == "mpc"


# -- members and layouts ----------------------------------------------------------------------
def test_one_vehicle_roster_is_the_seven_services() -> None:
    r = Roster.single("auv1")
    assert not r.is_fleet and r.names == SERVICES
    assert {m.vehicle for m in r.members} == {"auv1"}
    assert r.same_tick("controller", ("localizer", "plant", "ship")) == (
        "localizer", "plant", "ship",
    )  # fmt: skip


def test_fleet_roster_shares_the_ship() -> None:
    r = Roster("fleet", ("auv1", "auv2"))
    assert r.is_fleet and r.names[0] == "ship" and len(r.names) == 1 + 2 * 6
    assert r.member("ship").vehicle == "fleet"
    m = r.member("plant@auv2")
    assert (m.service, m.vehicle) == ("plant", "auv2")
    assert r.same_tick("controller@auv2", ("localizer", "plant", "ship")) == (
        "localizer@auv2", "plant@auv2", "ship",
    )  # fmt: skip
    assert [x.name for x in r.of_vehicle("auv1")] == [
        "ship", *(f"{s}@auv1" for s in SERVICES if s != "ship"),
    ]  # fmt: skip
    with pytest.raises(KeyError, match="auv9"):
        r.member("plant@auv9")


def test_fleet_groups_all_and_per_vehicle() -> None:
    r = Roster("fleet", ("auv1", "auv2", "auv3"))
    (everything,) = member_groups((SERVICES,), r)
    assert set(everything) == set(r.names) and group_label(everything, r) == "all"
    per = member_groups((tuple(s for s in SERVICES if s != "ship"),), r)
    assert len(per) == 3 and [group_label(g, r) for g in per] == ["auv1", "auv2", "auv3"]
    assert all("ship" not in g for g in per)
    # Any other group is made once per vehicle; the shared ship joins the first one's.
    pair = member_groups((("ship", "plant"),), r)
    assert pair == (("ship", "plant@auv1"),)
    trio = member_groups((("acquisition", "localizer", "controller"),), r)
    assert trio[1] == ("acquisition@auv2", "localizer@auv2", "controller@auv2")


def test_what_a_fleet_cannot_do_yet_is_refused(tmp_path: Path) -> None:
    from hil.harness.launcher import run_roster

    sc = load_scenario("fleet4")
    for opts in (
        RunOptions(out_dir=tmp_path, ros2=True),
        RunOptions(out_dir=tmp_path, secure=True),
        RunOptions(out_dir=tmp_path, external=("auv2",), groups=(SERVICES,)),
    ):
        with pytest.raises(RunError, match="not supported in a fleet"):
            run_roster(sc, opts)
    # --external in a fleet names vehicles or members; a bare service is ambiguous.
    roster = run_roster(sc, RunOptions(out_dir=tmp_path))
    assert roster.expand(("auv2", "ship", "plant@auv3")) == (
        *(f"{s}@auv2" for s in SERVICES if s != "ship"), "ship", "plant@auv3",
    )  # fmt: skip
    with pytest.raises(ValueError, match="name the vehicle: controller@auv1"):
        roster.expand(("controller",))
    with pytest.raises(ValueError, match="'auv9' is not a service of this run"):
        roster.expand(("auv9",))
    with pytest.raises(RunError, match="--shadow is not supported in a fleet"):
        execute(sc, tmp_path / "shadow", progress=False, shadow=True, external=("auv2",))


# -- real runs --------------------------------------------------------------------------------
def _rows(path: Path) -> list[list[str]]:
    with path.open(newline="") as f:
        return list(csv.reader(f))


@pytest.fixture(scope="module")
def fleet_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, dict[str, Any]]]:
    """fleet4 for 4 s, three layouts: one process per service (25), one per vehicle (4 + the
    ship), and the whole fleet in one."""
    sc = replace(load_scenario("fleet4"), duration_s=4.0)
    out: dict[str, tuple[Path, dict[str, Any]]] = {}
    for layout, groups in (
        ("separate", None),
        ("vehicle", ((tuple(s for s in SERVICES if s != "ship")),)),
        ("all", (SERVICES,)),
    ):
        d = tmp_path_factory.mktemp(f"fleet-{layout}")
        record = d / "fleet.mcap" if layout == "all" else None
        out[layout] = (d, execute(sc, d, progress=False, groups=groups, record=record))
    return out


@pytest.mark.multiproc
def test_fleet_series_do_not_depend_on_the_layout(
    fleet_runs: dict[str, tuple[Path, dict[str, Any]]], no_orphans: None
) -> None:
    ref = _rows(fleet_runs["separate"][0] / "series.csv")
    assert ref[0][0] == "vehicle"
    per_vehicle = {r[0] for r in ref[1:]}
    assert per_vehicle == {"auv1", "auv2", "auv3", "auv4"}
    assert len(ref) - 1 == 4 * 81  # ticks 0..80 of each vehicle
    for layout in ("vehicle", "all"):
        assert _rows(fleet_runs[layout][0] / "series.csv") == ref, layout


@pytest.mark.multiproc
def test_fleet_metrics_have_every_vehicle_and_the_fleet_block(
    fleet_runs: dict[str, tuple[Path, dict[str, Any]]], no_orphans: None
) -> None:
    out, doc = fleet_runs["separate"]
    assert doc == json.loads((out / "metrics.json").read_text())
    assert doc["complete"], doc["reason"]
    assert set(doc["vehicles"]) == {"auv1", "auv2", "auv3", "auv4"}
    for vid, block in doc["vehicles"].items():
        for key in ("t_a_s", "t_b_s", "time_in_cone_frac", "rmse_x_m", "bits_delivered"):
            assert key in block, (vid, key)
    fleet = doc["fleet"]
    assert set(fleet) >= FLEET_KEYS
    # The layers are 1.2 m apart at the least and the plant keeps its depth.
    assert fleet["min_separation_m"] >= fleet["separation_limit_m"] == 1.0
    assert fleet["min_separation_m"] >= 1.2 - 1e-6
    assert fleet["time_below_limit_s"] == 0.0
    total = sum(b["bits_delivered"] for b in doc["vehicles"].values())
    assert fleet["goodput_bps"] == pytest.approx(total / 4.0)
    statuses = {s["name"] for s in doc["vehicles"]["auv1"]["services"]}
    assert statuses == set(SERVICES)
    assert (out / "figure.png").stat().st_size > 20_000
    logs = {p.name for p in (out / "logs").iterdir()}
    assert {"ship.log", "plant@auv2.log", "ship_modem@auv4.log"} <= logs
    run = json.loads((out / "run.json").read_text())
    assert run["vehicle"] == "fleet" and run["vehicles"] == ["auv1", "auv2", "auv3", "auv4"]


@pytest.mark.multiproc
def test_a_fleet_recording_reports_what_the_run_wrote(
    fleet_runs: dict[str, tuple[Path, dict[str, Any]]], tmp_path: Path
) -> None:
    from hil.results.report import report

    out, doc = fleet_runs["all"]
    rep, where = report(out / "fleet.mcap", tmp_path / "rep")
    assert "stored in the recording" in where
    assert (tmp_path / "rep" / "series.csv").read_bytes() == (out / "series.csv").read_bytes()
    for vid, block in doc["vehicles"].items():
        for key in ("t_a_s", "t_b_s", "rmse_x_m", "bits_delivered", "loc_rmse_m"):
            assert rep["vehicles"][vid][key] == block[key], (vid, key)
    assert rep["fleet"]["min_separation_m"] == doc["fleet"]["min_separation_m"]
    # Each member's messages are counted as its own (plant@auv2), not summed per service.
    published = {s["name"]: s["published"] for s in rep["vehicles"]["auv2"]["services"]}
    assert published["plant"] == 2 * 81 and published["ship"] > 0


@pytest.mark.multiproc
def test_a_one_entry_vehicles_list_gives_the_one_vehicle_series(
    tmp_path: Path, no_orphans: None
) -> None:
    base = replace(load_scenario("nominal"), duration_s=2.0)
    data: dict[str, Any] = json.loads(json.dumps(_mapping(base)))
    data["vehicles"] = [{"id": "auv1"}]
    one = from_mapping(type(base), merge_vehicles(data, "test"), "test")
    a = execute(base, tmp_path / "a", progress=False)
    b = execute(one, tmp_path / "b", progress=False)
    assert "fleet" not in b and a["t_a_s"] == b["t_a_s"]
    assert (tmp_path / "a" / "series.csv").read_bytes() == (
        tmp_path / "b" / "series.csv"
    ).read_bytes()


def _mapping(sc: Any) -> Any:
    from shared.config import to_mapping

    return to_mapping(sc)


# -- sweeps over a fleet ----------------------------------------------------------------------
def test_a_sweep_sets_every_vehicle_and_reads_the_fleet_block() -> None:
    from hil.studies.sweep import build_grid, metric_of

    base = load_scenario("fleet4")
    (p,) = build_grid(base, [("plant.mass_factor", [1.2])], ["mpc"], [3])
    assert {v.controller.law for v in p.scenario.vehicles} == {"mpc"}
    assert {v.plant.mass_factor for v in p.scenario.vehicles} == {1.2}
    # Each keeps its own start and depth; a list index reaches one vehicle.
    assert [v.plant.depth_m for v in p.scenario.vehicles] == [3.8, 2.3, 5.3, 6.5]
    (q,) = build_grid(base, [("vehicles.1.plant.depth_m", [2.0])], ["pd"], [1])
    assert [v.plant.depth_m for v in q.scenario.vehicles] == [3.8, 2.0, 5.3, 6.5]
    doc = {"fleet": {"goodput_bps": 5.0}, "vehicles": {"auv2": {"t_a_s": 9.1}}, "seed": 1}
    assert metric_of(doc, "fleet.goodput_bps") == 5.0
    assert metric_of(doc, "vehicles.auv2.t_a_s") == 9.1
    assert metric_of(doc, "seed") == 1 and metric_of(doc, "fleet.nothing") is None
