"""The decoded view of a fleet (docs/fleet.md, docs/viewing.md): the fleet's builder fed by key,
the recorder's fleet bookkeeping, and real `fleet4` runs: recorded, read back and converted
offline with every vehicle in the scene, and served live to a Foxglove WebSocket client."""

from __future__ import annotations

import asyncio
import io
import json
import math
import threading
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from hil.harness.options import RunError
from hil.harness.scenario import load_scenario
from hil.observe.foxglove.channels import ViewMessage
from hil.observe.foxglove.convert import ViewBuilder, view_of
from hil.observe.foxglove.decode import decode_view
from hil.observe.foxglove.fleet import (
    FleetViewBuilder,
    cone_radius_at,
    vehicle_frame,
    view_builder_for,
    view_builder_for_run,
)
from hil.observe.foxglove.scene import ViewGeometry
from hil.observe.mcap import McapLog, convert_recording, read_mcap
from hil.observe.recorder import Recorder
from hil.studies.run import execute
from shared.protocol import (
    AcqBuffer,
    AuvState,
    Done,
    Fix,
    LinkStatus,
    Message,
    NavSensors,
    ShipState,
    ShipTelemetry,
    ThrustCommand,
)
from tests.test_live_view import _client

DEPTHS = {"auv1": 3.8, "auv2": 2.3}


def _decode(vm: ViewMessage) -> Any:
    ch = vm.channel
    return decode_view(
        ch.schema_name, ch.schema_encoding, ch.schema_data, ch.message_encoding, vm.data
    )


def _vehicle_tick(k: int, depth: float, rng: np.random.Generator) -> list[tuple[str, Message]]:
    t = k * 0.05
    return [
        ("auv/truth", AuvState(seq=k, t_s=t, x_m=8.0 + t, y_m=1.0, psi_rad=0.1, depth_m=depth)),
        ("auv/nav", NavSensors(seq=k, t_s=t, heading_rad=0.1, depth_m=depth)),
        ("acq/buffer", AcqBuffer(seq=k, t_s=t, t0_s=t - 0.05,
                                 samples=rng.normal(size=(4, 500)).astype(np.float32))),
        ("loc/fix", Fix(seq=k, t_s=t, valid=1, e_x_m=2.0, e_y_m=1.0, cov_xx=0.5, cov_yy=0.2)),
        ("ctrl/thrust", ThrustCommand(seq=k, t_s=t, tau_surge_n=3.0)),
        ("modem/link", LinkStatus(seq=k, t_s=t, d_m=5.0, bitrate_bps=8e6, in_cone=1, link_up=1)),
    ]  # fmt: skip


def _feed(b: FleetViewBuilder, ticks: int = 3) -> list[ViewMessage]:
    """Two vehicles and the ship, by key, as a recorder would hand them over (raw bytes)."""
    rng = np.random.default_rng(7)
    out: list[ViewMessage] = []
    for k in range(1, ticks + 1):
        t = k * 0.05
        ship = ShipState(seq=k, t_s=t, x_m=10.0 + t, y_m=2.0, heading_rad=0.2, vx_mps=1.0)
        out += view_of(b, "hil/fleet/ship/truth", ship.encode())
        tel = ShipTelemetry(seq=k, t_s=t, heading_rad=0.2, speed_mps=1.0)
        out += view_of(b, "hil/fleet/ship/telemetry", tel.encode())
        for v, depth in DEPTHS.items():
            for suffix, msg in _vehicle_tick(k, depth, rng):
                out += view_of(b, f"hil/{v}/{suffix}", msg.encode())
    return out


def _entities(msgs: list[ViewMessage]) -> dict[str, Any]:
    """The scene's entities by id after every ``/scene`` update (a later one replaces)."""
    ents: dict[str, Any] = {}
    for vm in msgs:
        if vm.channel.topic == "/scene":
            ents.update({e.id: e for e in _decode(vm).entities})
    return ents


def test_fleet_scene_has_every_auv_at_its_depth_and_the_ship_once() -> None:
    g = ViewGeometry(cone_d_c_m=7.968, cone_half_angle_rad=math.radians(30.0))
    b = FleetViewBuilder(("auv1", "auv2"), "fleet", {"auv1": g, "auv2": g})
    out = _feed(b)
    ents = _entities(out)
    for v, depth in DEPTHS.items():
        auv = ents[f"{v}/auv"]
        assert auv.cylinders[0].pose.position.z == pytest.approx(depth)
        assert auv.texts[0].text == v
        cone = ents[f"{v}/cone"].cylinders[0]
        assert cone.pose.position.z == pytest.approx(depth)
        assert cone.size.x == pytest.approx(2 * depth * math.tan(math.radians(30.0)))
        assert ents[f"{v}/hydrophones"].frame_id == vehicle_frame(v) == f"{v}/base_link"
        assert ents[f"{v}/fix"].frame_id == f"{v}/base_link"
        assert [p.z for p in ents[f"{v}/optical_line"].lines[0].points] == [0.0, depth]
    colors = {(e.cylinders[0].color.r, e.cylinders[0].color.g) for k, e in ents.items()
              if k.endswith("/auv")}  # fmt: skip
    assert len(colors) == 2  # each vehicle its own colour
    assert "auv" not in ents and "ship" in ents and "cone" in ents
    # The whole scene at once: the ship a single time, both vehicles.
    whole = [e.id for e in _decode(b.scene(0.15)).entities]
    assert whole.count("ship") == 1 and {"auv1/auv", "auv2/auv"} <= set(whole)


def test_fleet_channels_are_per_vehicle_and_the_ships_once() -> None:
    b = FleetViewBuilder(("auv1", "auv2"))
    out = _feed(b, ticks=3)
    seen = Counter(vm.channel.topic for vm in out)
    for v in DEPTHS:
        for topic in ("auv/state", "auv/pose", "auv/nav", "fix", "fix/ship_estimate", "thrust",
                      "link", "acoustic/buffer"):  # fmt: skip
            assert seen[f"/{v}/{topic}"] == 3, (v, topic)
    assert seen["/ship/state"] == seen["/ship/pose"] == seen["/ship/telemetry"] == 3
    assert not {"/auv/state", "/fix", "/link", "/auv1/ship/state"} & set(seen)
    assert set(seen) <= {ch.topic for ch in b.channels}  # a live client was offered them all
    for vm in out:
        assert _decode(vm) is not None
    frames = set()
    for vm in out:
        if vm.channel.topic == "/tf":
            frames |= {t.child_frame_id for t in _decode(vm).transforms}
    assert frames == {"ned", "ship", "auv1/base_link", "auv2/base_link"}
    est = next(_decode(vm) for vm in out if vm.channel.topic == "/auv2/fix/ship_estimate")
    assert est.frame_id == "auv2/base_link"


def test_fleet_events_and_unknown_keys_are_routed_by_vehicle() -> None:
    b = FleetViewBuilder(("auv1", "auv2"))
    plant = b.on_service("plant@auv2", False)
    assert [vm.channel.topic for vm in plant] == ["/auv2/events"]
    assert _decode(plant[0]).name == "plant" and "went away" in _decode(plant[0]).message
    ship = b.on_service("ship", True)
    assert [vm.channel.topic for vm in ship] == ["/events"]
    bad = view_of(b, "hil/auv1/loc/fix", b"AH\x01\x08garbage")
    assert [vm.channel.topic for vm in bad] == ["/auv1/events"]
    state = AuvState(seq=1, t_s=0.05, depth_m=3.0).encode()
    assert view_of(b, "hil/auv9/auv/truth", state) == []  # not a vehicle of this fleet


def test_the_builder_of_a_scenario_and_of_a_recordings_metadata() -> None:
    one = view_builder_for(load_scenario("nominal"))
    assert type(one) is ViewBuilder
    fleet = view_builder_for(load_scenario("fleet4"))
    assert isinstance(fleet, FleetViewBuilder)
    assert fleet.vehicles == ("auv1", "auv2", "auv3", "auv4") and fleet.shared_id == "fleet"
    meta = view_builder_for_run({"vehicles": "a,b", "shared_id": "s", "vehicle": "s"})
    assert isinstance(meta, FleetViewBuilder) and meta.vehicles == ("a", "b")
    assert type(view_builder_for_run({"vehicle": "auv1"})) is ViewBuilder
    # Below h_C the cone's spherical cap binds (docs/fleet.md: 4.61 m at 6.5 m).
    g = ViewGeometry(cone_d_c_m=7.968, cone_half_angle_rad=math.radians(30.0))
    assert cone_radius_at(g, 6.5) == pytest.approx(3.753, abs=1e-3)
    assert cone_radius_at(g, 7.5) == pytest.approx(math.sqrt(7.968**2 - 7.5**2))


def _done(k: int, topic_id: int, n: int) -> bytes:
    return Done(seq=k, t_s=0.05 * k, tick=k, n_topics=1,
                topic_ids=np.array([topic_id], np.uint32),
                put_counts=np.array([n], np.uint32)).encode()  # fmt: skip


def test_recorder_of_a_fleet_records_all_and_settles_on_every_members_dones() -> None:
    one = Recorder(Path("x.mcap"), ("tcp/127.0.0.1:1",))
    assert one.key_expr == "hil/auv1/**"
    assert set(one.meta) == {"prefix", "vehicle", "locator"}  # as before fleets
    rec = Recorder(Path("x.mcap"), ("tcp/127.0.0.1:1",), vehicle="fleet", view=False,
                   fleet=("auv1", "auv2"))  # fmt: skip
    assert rec.key_expr == "hil/**"
    assert rec.meta["vehicles"] == "auv1,auv2" and rec.meta["shared_id"] == "fleet"
    rec._log = McapLog(io.BytesIO())  # the writer thread's work, without a network
    ship = ShipState(seq=1, t_s=0.05).encode()
    for item in (
        ("hil/fleet/clock/done/ship", _done(1, 2, 1)),  # ship_truth, under the shared id
        ("hil/auv2/clock/done/plant", _done(1, 5, 1)),  # auv_truth, under auv2
        ("hil/fleet/ship/truth", ship),
    ):
        rec._q.put((*item, 1))
    rec._q.put(None)
    rec._write_loop()
    assert not rec.complete()  # auv2's state is still missing, whatever the ship's says
    rec._q.put(("hil/auv2/auv/truth", AuvState(seq=1, t_s=0.05).encode(), 2))
    rec._q.put(None)
    rec._write_loop()
    assert rec.complete()


def test_a_fleet_still_refuses_shadow(tmp_path: Path) -> None:
    with pytest.raises(RunError, match="--shadow is not supported in a fleet"):
        execute(load_scenario("fleet4"), tmp_path / "s", progress=False, shadow=True)


def _scene_ids(path: Path) -> set[str]:
    """Every entity id on ``/scene`` of an MCAP file, decoded through its own schema."""
    ids: set[str] = set()
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=["/scene"]):
            assert schema is not None
            scene = decode_view(schema.name, schema.encoding, schema.data,
                                channel.message_encoding, message.data)  # fmt: skip
            ids |= {e.id for e in scene.entities}
    return ids


@pytest.mark.multiproc
def test_fleet4_recorded_read_back_and_converted(tmp_path: Path, no_orphans: None) -> None:
    sc = replace(load_scenario("fleet4"), duration_s=3.0)
    mcap = tmp_path / "f.mcap"
    doc = execute(sc, tmp_path / "run", progress=False, record=mcap)
    assert doc["complete"], doc["reason"]
    rec = read_mcap(mcap)
    assert rec.run["vehicles"] == "auv1,auv2,auv3,auv4" and rec.run["shared_id"] == "fleet"
    assert rec.run["vehicle"] == "fleet" and rec.run["recorded_by"] == "hil run"
    counts = Counter(m.key for m in rec.messages)
    ticks = counts["hil/fleet/clock/tick"]
    assert ticks >= 60 and counts["hil/fleet/ship/truth"] == ticks
    for v in sc.vehicle_ids:
        # Every vehicle's state of every tick: the recorder settled on all 25 members' dones.
        assert counts[f"hil/{v}/auv/truth"] == ticks, v
        assert counts[f"hil/{v}/clock/done/plant"] == ticks, v
    ids = _scene_ids(mcap)
    assert {"ship", "cone"} <= ids
    assert {f"{v}/auv" for v in sc.vehicle_ids} <= ids
    # `hil view FILE.mcap`: the decoded view made anew from the raw channels and metadata.
    out = tmp_path / "f.view.mcap"
    done = convert_recording(mcap, out)
    assert done.vehicles == sc.vehicle_ids and done.raw == len(rec.messages)
    assert {f"{v}/auv" for v in sc.vehicle_ids} | {"ship"} <= _scene_ids(out)
    again = read_mcap(out)
    assert [m.data for m in again.messages] == [m.data for m in rec.messages]


@pytest.mark.multiproc
def test_fleet4_live_view_serves_every_vehicle(tmp_path: Path, no_orphans: None) -> None:
    sc = replace(load_scenario("fleet4"), duration_s=4.0, clock="realtime")
    out = tmp_path / "run"
    docs: list[dict[str, Any]] = []
    runner = threading.Thread(
        target=lambda: docs.append(execute(sc, out, progress=False, view_port=0))
    )
    runner.start()
    try:
        deadline = time.monotonic() + 60
        while not (out / "view.json").exists():
            assert runner.is_alive() and time.monotonic() < deadline, "no view.json"
            time.sleep(0.05)
        url = json.loads((out / "view.json").read_text())["url"]
        got = asyncio.run(_client(url, 60.0))
    finally:
        runner.join(120)
    assert docs and docs[0]["complete"], docs
    topics = {c["topic"] for c in got["channels"].values()}
    assert {f"/{v}/auv/state" for v in sc.vehicle_ids} <= topics and "/ship/state" in topics
    assert "/auv/state" not in topics
    for v in sc.vehicle_ids:
        assert got["got"][f"/{v}/auv/state"] > 10, v
    assert got["got"]["/scene"] > 40 and got["got"]["/ship/state"] > 10
