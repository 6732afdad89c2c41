"""The decoded (Foxglove) view of a run: the pure converter, and a recording made by `hil run`.

The converter's output is decoded back through each channel's own schema (protobuf through
the FileDescriptorSet stored with it, JSON checked against its JSON schema); the recording is
read with the mcap reader and mcap-protobuf-support's decoder, as Foxglove would.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from foxglove.messages import Color
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from hil.harness.scenario import load_scenario
from hil.observe.foxglove.channels import CH_EVENTS, CH_SCENE, CHANNELS, ChannelClock, ViewMessage
from hil.observe.foxglove.convert import ViewBuilder, view_of
from hil.observe.foxglove.decode import ViewDecodeError, decode_view
from hil.observe.foxglove.events import planned_events
from hil.observe.foxglove.scene import (
    ViewGeometry,
    bitrate_color,
    covariance_ellipse,
    geometry_from_scenario,
)
from hil.observe.mcap import ENCODING
from shared.protocol import (
    TOPICS,
    AcqBuffer,
    AuvState,
    ControlMode,
    Fix,
    LinkStatus,
    Message,
    NavSensors,
    ShipState,
    ShipTelemetry,
    ThrustCommand,
)
from tests.bringup_util import run_hil


def _decode(vm: ViewMessage) -> object:
    ch = vm.channel
    return decode_view(
        ch.schema_name, ch.schema_encoding, ch.schema_data, ch.message_encoding, vm.data
    )


def _tick(k: int, rng: np.random.Generator, link_up: int = 1, mode: int = 0) -> list[Message]:
    t = k * 0.05
    return [
        ShipState(seq=k, t_s=t, x_m=10.0 + t, y_m=2.0, heading_rad=0.2, vx_mps=1.0),
        AuvState(seq=k, t_s=t, x_m=8.0 + t, y_m=1.0, psi_rad=0.1, u_mps=1.0, depth_m=5.0),
        NavSensors(seq=k, t_s=t, heading_rad=0.1, u_mps=1.0, depth_m=5.0),
        AcqBuffer(
            seq=k, t_s=t, t0_s=t - 0.05, samples=rng.normal(size=(4, 500)).astype(np.float32)
        ),
        Fix(
            seq=k,
            t_s=t - 0.025,
            valid=1,
            e_x_m=2.0,
            e_y_m=1.0,
            cov_xx=0.5,
            cov_xy=0.1,
            cov_yy=0.2,
            range_m=5.5,
        ),
        ThrustCommand(seq=k, t_s=t, mode=mode, tau_surge_n=3.0),
        LinkStatus(
            seq=k, t_s=t, d_m=5.5, bitrate_bps=8e6 * link_up, in_cone=link_up, link_up=link_up
        ),
        ShipTelemetry(seq=k, t_s=t, heading_rad=0.2, speed_mps=1.0),
    ]


def test_every_channel_decodes_through_its_own_schema() -> None:
    rng = np.random.default_rng(3)
    b = ViewBuilder()
    out: list[ViewMessage] = []
    for k in range(1, 4):
        for m in _tick(k, rng):
            out += b.on_message(m)
    seen = Counter(vm.channel.topic for vm in out)
    # Every channel but /events (nothing happened) carries messages.
    assert set(seen) == {c.topic for c in CHANNELS} - {CH_EVENTS.topic}
    for vm in out:
        assert vm.channel.schema_encoding in ("protobuf", "jsonschema")
        assert _decode(vm) is not None
    buf = next(_decode(vm) for vm in out if vm.channel.topic == "/acoustic/buffer")
    assert len(buf.h1) == 500 and len(buf.rms) == 4  # type: ignore[attr-defined]
    fix = next(_decode(vm) for vm in out if vm.channel.topic == "/fix")
    assert fix["reason_name"] == "OK" and fix["cov_xy"] == 0.1  # type: ignore[index]


def test_scene_holds_ship_auv_cone_line_hydrophones_and_fix() -> None:
    g = ViewGeometry(cone_d_c_m=8.0, cone_half_angle_rad=math.radians(30.0))
    b = ViewBuilder(geometry=g)
    rng = np.random.default_rng(4)
    for m in _tick(1, rng):
        b.on_message(m)
    scene = _decode(b.scene(0.05))
    ents = {e.id: e for e in scene.entities}  # type: ignore[attr-defined]
    assert set(ents) == {"ship", "auv", "cone", "optical_line", "hydrophones", "fix"}
    cone = ents["cone"].cylinders[0]
    h = 8.0 * math.cos(math.radians(30.0))
    assert cone.size.z == pytest.approx(h)
    assert cone.size.x == pytest.approx(2 * h * math.tan(math.radians(30.0)))
    # apex (bottom, scale 0) at the ship's transceiver: centre h/2 below it in ned
    assert (cone.bottom_scale, cone.top_scale) == (0.0, 1.0)
    assert cone.pose.position.z == pytest.approx(h / 2)
    assert cone.pose.position.x == pytest.approx(10.05)
    assert len(ents["hydrophones"].spheres) == 4 and ents["hydrophones"].frame_id == "auv"
    line = ents["optical_line"].lines[0]
    assert [p.z for p in line.points] == [0.0, 5.0]
    assert line.color.g == pytest.approx(0.8) and line.color.r == pytest.approx(0.2)


def test_events_link_watchdog_planned_and_undecodable() -> None:
    sc = load_scenario("faults_restart")
    b = ViewBuilder(geometry_from_scenario(sc), planned_events(sc))
    rng = np.random.default_rng(5)
    logs: list[str] = []

    def feed(msgs: list[Message]) -> None:
        for m in msgs:
            logs.extend(_decode(v).message for v in b.on_message(m) if v.channel is CH_EVENTS)  # type: ignore[attr-defined]

    feed(_tick(1, rng))
    feed(_tick(2, rng, link_up=0, mode=int(ControlMode.SAFE)))
    feed(_tick(3, rng, link_up=1))
    assert "optical link down" in logs and "AUV left the connectivity cone" in logs
    assert any(s.startswith("watchdog trip") for s in logs)
    assert any(s.startswith("optical link up") for s in logs)
    assert not any("planned kill" in s for s in logs)  # due at 40 s
    late = ShipState(seq=9, t_s=40.0, x_m=0.0, y_m=0.0)
    texts = [_decode(v).message for v in b.on_message(late) if v.channel is CH_EVENTS]  # type: ignore[attr-defined]
    assert texts == ["planned kill of localizer (restart after 1 s)"]
    # A corrupted payload is reported once, then every 100th time.
    key = TOPICS["fix"].key("hil", "auv1")
    bad = [len(view_of(b, key, b"AH\x01\x09garbage")) for _ in range(200)]
    assert bad[0] == 1 and sum(bad) == 3 and bad[99] == bad[199] == 1


def test_pure_helpers() -> None:
    major, minor, angle = covariance_ellipse(4.0, 0.0, 1.0)
    assert (major, minor) == pytest.approx((2.0, 1.0)) and abs(math.sin(angle)) < 1e-12
    major, minor, angle = covariance_ellipse(1.0, 0.0, 9.0)
    assert (major, minor) == pytest.approx((3.0, 1.0)) and abs(math.cos(angle)) < 1e-12

    def rgb(c: Color) -> tuple[float, float, float]:
        s = Color.get_schema()
        d = decode_view(s.name, s.encoding, s.data, "protobuf", c.encode())
        return d.r, d.g, d.b  # type: ignore[attr-defined]

    assert rgb(bitrate_color(5e6, True, 10e6)) == pytest.approx((0.5, 0.5, 0.0))
    assert rgb(bitrate_color(20e6, True, 10e6)) == pytest.approx((0.0, 1.0, 0.0))
    assert rgb(bitrate_color(20e6, False, 10e6)) == pytest.approx((0.5, 0.5, 0.5))  # grey
    with pytest.raises(ViewDecodeError, match="missing"):
        decode_view("x", "jsonschema", b'{"required": ["a"]}', "json", b"{}")
    with pytest.raises(ViewDecodeError, match="is not number"):
        decode_view(
            "x", "jsonschema", b'{"properties": {"a": {"type": "number"}}}', "json", b'{"a": "s"}'
        )


def test_ned_to_enu_transform() -> None:
    b = ViewBuilder()
    tf = _decode(b._transforms(0.0)).transforms[0]  # type: ignore[attr-defined]
    q = tf.rotation
    x, y, z, w = q.x, q.y, q.z, q.w
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    north, east, down = np.eye(3)
    assert R @ north == pytest.approx([0, 1, 0])  # enu y
    assert R @ east == pytest.approx([1, 0, 0])  # enu x
    assert R @ down == pytest.approx([0, 0, -1])


def _check_recording_view(path: Path) -> Counter[str]:
    """Every non-raw channel: protobuf or jsonschema, and every message decodes with it."""
    n: Counter[str] = Counter()
    scenes: list[set[str]] = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        view = [c for c in summary.channels.values() if c.message_encoding != ENCODING]
        assert view
        for c in view:
            assert summary.schemas[c.schema_id].encoding in ("protobuf", "jsonschema"), c.topic
        proto = [c.topic for c in view if c.message_encoding == "protobuf"]
        for _s, ch, _m, decoded in reader.iter_decoded_messages(topics=proto):
            assert decoded is not None
            n[ch.topic] += 1
            if ch.topic == CH_SCENE.topic:
                scenes.append({e.id for e in decoded.entities})
        f.seek(0)
        reader = make_reader(f)
        for schema, ch, m in reader.iter_messages(
            topics=[c.topic for c in view if c.message_encoding == "json"]
        ):
            assert schema is not None
            doc = decode_view(schema.name, schema.encoding, schema.data, "json", m.data)
            assert isinstance(doc["t_s"], float)
            # publish time: epoch + the message's simulated time; log time the same, or its
            # channel's latest when the message arrived after a later one (ChannelClock)
            assert m.log_time >= m.publish_time
            n[ch.topic] += 1
        f.seek(0)
        last: dict[str, int] = {}
        for _schema, ch, m in make_reader(f).iter_messages(
            topics=[c.topic for c in view], log_time_order=False
        ):  # in the order written: each decoded channel's log time never goes back
            assert m.log_time >= last.get(ch.topic, 0), (ch.topic, m.log_time, last[ch.topic])
            last[ch.topic] = m.log_time
    # The scene holds the ship, the AUV and the cone (the very first one may precede the
    # first ship state: the AUV's and the ship's states of a tick arrive in either order).
    assert scenes and all({"ship", "auv", "cone", "optical_line"} <= ids for ids in scenes[1:])
    return n


@pytest.mark.multiproc
def test_recording_has_decodable_view_channels(tmp_path: Path, no_orphans: None) -> None:
    rec_file = tmp_path / "v.mcap"
    res = run_hil(
        "run", "nominal", "--duration", "2", "--out", str(tmp_path / "a"), "--quiet",
        "--record", str(rec_file),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    n = _check_recording_view(rec_file)
    assert set(n) == {c.topic for c in CHANNELS}, set(n) ^ {c.topic for c in CHANNELS}
    assert n["/scene"] == 40 + 1 and n["/acoustic/buffer"] == 40
    with open(rec_file, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    epoch = int(meta["view"]["epoch_ns"])
    with open(rec_file, "rb") as f:
        times = [
            (m.log_time - epoch) / 1e9
            for _s, _c, m in make_reader(f).iter_messages(topics=["/link"])
        ]
    assert times[-1] == pytest.approx(2.0)  # log time = epoch + simulated time
    assert json.loads(meta["run"]["scenario"])["duration_s"] == 2.0


@pytest.mark.multiproc
def test_realtime_recording_view_channels_are_monotonic(tmp_path: Path, no_orphans: None) -> None:
    """In realtime the sources arrive in any order across keys (the ship's state of t_k+1
    before the AUV's of t_k): each decoded channel still goes forward in log time."""
    rec_file = tmp_path / "rt.mcap"
    res = run_hil(
        "run", "nominal", "--clock", "realtime", "--duration", "3", "--out", str(tmp_path / "a"),
        "--quiet", "--record", str(rec_file),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    n = _check_recording_view(rec_file)
    assert n["/scene"] > 0 and n["/acoustic/buffer"] > 0


def test_channel_clock_holds_a_late_message_at_its_channels_latest_time() -> None:
    clock = ChannelClock(epoch_ns=1_000)
    a, b = CHANNELS[0], CHANNELS[1]
    assert clock.log_ns(ViewMessage(a, 2.0, b"")) == 1_000 + 2_000_000_000
    late = ViewMessage(a, 1.5, b"")
    assert clock.log_ns(late) == 1_000 + 2_000_000_000  # held at the channel's latest
    assert clock.own_ns(late) == 1_000 + 1_500_000_000  # its own time is kept apart
    assert clock.log_ns(ViewMessage(b, 1.0, b"")) == 1_000 + 1_000_000_000  # per channel
    assert clock.log_ns(ViewMessage(a, 2.5, b"")) == 1_000 + 2_500_000_000
    assert clock.held == 1


def _fields_of(ch: Any) -> set[str]:
    if ch.schema_encoding == "jsonschema":
        return set(json.loads(ch.schema_data)["properties"])
    from google.protobuf import descriptor_pb2, descriptor_pool

    fds = descriptor_pb2.FileDescriptorSet.FromString(ch.schema_data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return {f.name for f in pool.FindMessageTypeByName(ch.schema_name).fields}


def test_layout_file_is_current_and_names_existing_fields() -> None:
    from hil.observe.foxglove.layout import app_layout, layout_json

    path = Path(__file__).resolve().parent.parent / "docs" / "foxglove_layout.json"
    assert path.read_text(encoding="utf-8") == layout_json(), (
        "regenerate: python -m hil.observe.foxglove.layout > docs/foxglove_layout.json"
    )
    by_topic = {c.topic: c for c in CHANNELS}
    cfg = app_layout()["configById"]
    paths = [p["value"] for c in cfg.values() for p in c.get("paths", [])]
    paths += [c["path"] for c in cfg.values() if "path" in c]
    assert len(paths) >= 10
    for p in paths:
        topic, field = p.split(".", 1)
        assert field.removesuffix("[:]") in _fields_of(by_topic[topic]), p
    topics = {t for c in cfg.values() for t in c.get("topics", {})}
    topics |= {c[k] for c in cfg.values() for k in ("topicToRender", "topicPath") if k in c}
    assert topics <= set(by_topic) and "/scene" in topics and "/events" in topics
