"""Protocol messages -> Foxglove messages: the decoded view of a run (pure, no I/O).

The recorder (hil/record.py) writes these beside the raw ``hil-binary-v1`` channels, and the
live view (hil/view.py) serves the same channels over the Foxglove WebSocket protocol, so a
Foxglove (or any MCAP/protobuf/JSON) user sees values, not byte tables. ``docs/viewing.md``
describes the channels and the layout.

Channels (:data:`CHANNELS`):

* ``/scene`` ``foxglove.SceneUpdate``: the ship, the AUV, the connectivity cone under the ship
  (apex at the transceiver, axis down, height ``h_C``), the optical line from the ship to the
  AUV coloured by bit rate (red 0 -> green at the target rate; grey while the link is down),
  the hydrophone array in the AUV's frame, and the fix's 2-sigma covariance ellipse;
* ``/tf`` ``foxglove.FrameTransforms``: ``enu`` (z up, the frame to display) -> ``ned``
  (the simulation's earth frame {W}: x north, y east, z down) -> ``ship`` and ``auv`` (body
  frames: x forward, y starboard, z down, eq 13);
* ``/ship/pose``, ``/auv/pose`` ``foxglove.PoseInFrame`` (in ``ned``), ``/fix/ship_estimate``
  ``foxglove.PoseInFrame`` (the fix's ship position, in ``auv``);
* ``/ship/state``, ``/auv/state``, ``/auv/nav``, ``/ship/telemetry``, ``/fix``, ``/thrust``,
  ``/link`` JSON (schema encoding ``jsonschema``): every scalar field of the message, plus a
  few derived values (speeds, degrees, mode and reason names), for Plot and Raw Message panels;
* ``/acoustic/buffer`` protobuf ``hil.view.AcousticBuffer``: the four hydrophone signals of
  each buffer as arrays ``h1..h4`` (physical units: sample / gain) and their RMS: a Plot
  panel with the x axis "index" shows the latest window;
* ``/events`` ``foxglove.Log``: faults and service events: planned kills, blackout windows and
  impairments of the scenario (when their time comes), services going away and coming back,
  watchdog trips (the controller's SAFE mode), link up/down, cone entry/exit, fixes becoming
  (in)valid, and payloads that do not decode.

Time: every view message carries the message's simulated time ``t_s``; its log time is
``epoch_ns + t_s`` (the caller picks ``epoch_ns``: the wall clock when recording began), so a
player shows the run at simulated speed on one timeline with the raw channels.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from foxglove.messages import (
    Color,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    Log,
    LogLevel,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from shared.protocol import (
    AcqBuffer,
    AuvState,
    ControlMode,
    Fix,
    FixReasonCode,
    LinkStatus,
    Message,
    NavSensors,
    SampleType,
    ShipState,
    ShipTelemetry,
    ThrustCommand,
)

if TYPE_CHECKING:
    from hil.scenario import Scenario

FRAME_DISPLAY = "enu"
FRAME_WORLD = "ned"
FRAME_SHIP = "ship"
FRAME_AUV = "auv"

# enu <- ned: a half turn about (1, 1, 0)/sqrt(2) swaps x and y and flips z (north-east-down to
# east-north-up), so Foxglove's z-up 3D panel shows the ship on top and the AUV below.
_NED_IN_ENU = Quaternion(x=math.sqrt(0.5), y=math.sqrt(0.5), z=0.0, w=0.0)


@dataclass(frozen=True)
class ViewChannel:
    """One decoded channel: topic, schema (name, encoding, data) and message encoding."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str


@dataclass(frozen=True)
class ViewMessage:
    """One encoded view message on ``channel`` at simulated time ``t_s``."""

    channel: ViewChannel
    t_s: float
    data: bytes


def _proto_channel(topic: str, cls: Any) -> ViewChannel:
    s = cls.get_schema()
    return ViewChannel(topic, s.name, s.encoding, bytes(s.data), "protobuf")


def _num(kind: str) -> dict[str, str]:
    return {"type": kind}


def _json_schema(title: str, props: Mapping[str, Any]) -> bytes:
    doc = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": dict(props),
        "required": sorted(props),
    }
    return json.dumps(doc, sort_keys=True).encode()


def _fields_schema(cls: type[Message], extra: Mapping[str, Any]) -> dict[str, Any]:
    props: dict[str, Any] = {"t_s": _num("number"), "seq": _num("integer")}
    for name, code in cls.FIELDS:
        props[name] = _num("number" if code in "df" else "integer")
    props.update(extra)
    return props


def _json_channel(topic: str, cls: type[Message], extra: Mapping[str, Any]) -> ViewChannel:
    name = f"hil.view.{cls.__name__}"
    return ViewChannel(
        topic, name, "jsonschema", _json_schema(name, _fields_schema(cls, extra)), "json"
    )


_STR = {"type": "string"}

CH_SCENE = _proto_channel("/scene", SceneUpdate)
CH_TF = _proto_channel("/tf", FrameTransforms)
CH_SHIP_POSE = _proto_channel("/ship/pose", PoseInFrame)
CH_AUV_POSE = _proto_channel("/auv/pose", PoseInFrame)
CH_FIX_POSE = _proto_channel("/fix/ship_estimate", PoseInFrame)
CH_EVENTS = _proto_channel("/events", Log)
CH_SHIP = _json_channel(
    "/ship/state", ShipState, {"speed_mps": _num("number"), "heading_deg": _num("number")}
)
CH_AUV = _json_channel(
    "/auv/state", AuvState, {"speed_mps": _num("number"), "psi_deg": _num("number")}
)
CH_NAV = _json_channel("/auv/nav", NavSensors, {"heading_deg": _num("number")})
CH_TELEMETRY = _json_channel("/ship/telemetry", ShipTelemetry, {"heading_deg": _num("number")})
CH_FIX = _json_channel(
    "/fix",
    Fix,
    {
        "reason_name": _STR,
        "alpha_deg": _num("number"),
        "beta_deg": _num("number"),
        "sigma_major_m": _num("number"),
        "sigma_minor_m": _num("number"),
    },
)
CH_THRUST = _json_channel("/thrust", ThrustCommand, {"mode_name": _STR})
CH_LINK = _json_channel(
    "/link", LinkStatus, {"bitrate_mbps": _num("number"), "psi_deg": _num("number")}
)


def _acoustic_proto() -> tuple[Any, bytes]:
    """The ``hil.view.AcousticBuffer`` protobuf class and its FileDescriptorSet.

    Packed float arrays: a buffer costs 8 KB and ~0.2 ms to encode (as JSON: 41 KB, 1.1 ms).
    """
    F = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(
        name="hil/view/acoustic_buffer.proto", package="hil.view", syntax="proto3"
    )
    m = fdp.message_type.add(name="AcousticBuffer")
    fields = [
        ("t_s", F.TYPE_DOUBLE, False),
        ("seq", F.TYPE_UINT32, False),
        ("t0_s", F.TYPE_DOUBLE, False),
        ("fs_hz", F.TYPE_DOUBLE, False),
        ("clipped", F.TYPE_BOOL, False),
        ("h1", F.TYPE_FLOAT, True),
        ("h2", F.TYPE_FLOAT, True),
        ("h3", F.TYPE_FLOAT, True),
        ("h4", F.TYPE_FLOAT, True),
        ("rms", F.TYPE_FLOAT, True),
    ]
    for number, (name, kind, repeated) in enumerate(fields, start=1):
        m.field.add(
            name=name,
            number=number,
            type=kind,
            label=F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL,
        )
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("hil.view.AcousticBuffer"))
    return cls, descriptor_pb2.FileDescriptorSet(file=[fdp]).SerializeToString()


_AcousticBuffer, _ACOUSTIC_FDS = _acoustic_proto()
CH_BUFFER = ViewChannel(
    "/acoustic/buffer", "hil.view.AcousticBuffer", "protobuf", _ACOUSTIC_FDS, "protobuf"
)

CHANNELS: tuple[ViewChannel, ...] = (
    CH_SCENE,
    CH_TF,
    CH_SHIP_POSE,
    CH_AUV_POSE,
    CH_FIX_POSE,
    CH_EVENTS,
    CH_SHIP,
    CH_AUV,
    CH_NAV,
    CH_TELEMETRY,
    CH_FIX,
    CH_THRUST,
    CH_LINK,
    CH_BUFFER,
)
"""Every decoded channel, in a fixed order (the live view advertises them all at start)."""


# ---------------------------------------------------------------------------------------------
# Geometry of the scene


@dataclass(frozen=True)
class ViewGeometry:
    """What the scene draws besides the messages: the cone, the hydrophones, the colour scale.

    ``cone_d_c_m`` and ``cone_half_angle_rad``: the connectivity cone (Section II-C);
    ``hydrophones_m``: body-frame positions (x fwd, y stbd, z down), m; ``target_bitrate_bps``:
    the rate at which the optical line turns fully green.
    """

    cone_d_c_m: float = 7.97
    cone_half_angle_rad: float = math.radians(30.0)
    hydrophones_m: tuple[tuple[float, float, float], ...] = (
        (-1.0, 0.0, 0.0),
        (1.0, 0.0, 0.0),
        (0.0, -1.0, 0.0),
        (0.0, 1.0, 0.0),
    )
    target_bitrate_bps: float = 10e6

    @property
    def cone_h_c_m(self) -> float:
        return self.cone_d_c_m * math.cos(self.cone_half_angle_rad)


@dataclass(frozen=True)
class PlannedEvent:
    """A scenario fault announced on ``/events`` when the run reaches ``t_s``."""

    t_s: float
    level: str
    name: str
    text: str


def geometry_from_scenario(sc: Scenario) -> ViewGeometry:
    """The scene geometry of a scenario: its modem's cone and its hydrophone array."""
    from services.modem.core import solve_cone

    cone = solve_cone(sc.modem.optical)
    return ViewGeometry(
        cone_d_c_m=cone.d_c_m,
        cone_half_angle_rad=cone.half_angle_rad,
        hydrophones_m=tuple(_xyz(p) for p in sc.acquisition.channel.hydrophones_m),
        target_bitrate_bps=sc.modem.optical.target_bitrate_bps,
    )


def _xyz(p: Sequence[float]) -> tuple[float, float, float]:
    return float(p[0]), float(p[1]), float(p[2])


def planned_events(sc: Scenario) -> list[PlannedEvent]:
    """The scenario's faults as timed events: kills, blackout windows, impairment windows."""
    out: list[PlannedEvent] = []
    for name, sf in sc.faults.services.items():
        for t in sf.kill_at_s:
            how = (
                f"restart after {sf.restart_delay_s:g} s"
                if sf.restart == "on-failure"
                else "no restart"
            )
            out.append(PlannedEvent(t, "WARNING", name, f"planned kill of {name} ({how})"))
    for topic, imps in sc.faults.rules_by_topic().items():
        for imp in imps:
            for t0, t1 in imp.blackouts:
                out.append(PlannedEvent(t0, "WARNING", topic, f"blackout of {topic} begins"))
                out.append(PlannedEvent(t1, "INFO", topic, f"blackout of {topic} ends"))
            what = _impairment_text(imp)
            if what:
                until = "" if imp.t_to_s is None else f" until {imp.t_to_s:g} s"
                out.append(PlannedEvent(imp.t_from_s, "INFO", topic, f"{topic}: {what}{until}"))
    return sorted(out, key=lambda e: e.t_s)


def _impairment_text(imp: Any) -> str:
    parts = []
    if imp.latency_ms or imp.jitter_ms:
        parts.append(f"latency {imp.latency_ms:g} ms +- {imp.jitter_ms:g} ms")
    for name in ("drop_p", "duplicate_p", "reorder_p", "corrupt_p"):
        v = getattr(imp, name)
        if v:
            parts.append(f"{name} {v:g}")
    if imp.burst is not None:
        parts.append("burst losses")
    return ", ".join(parts)


# ---------------------------------------------------------------------------------------------
# Small builders


def stamp(t_s: float) -> Timestamp:
    """A Foxglove timestamp of simulated time ``t_s`` (>= 0)."""
    ns = max(round(t_s * 1e9), 0)
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def yaw_quaternion(psi_rad: float) -> Quaternion:
    """Rotation about z by ``psi_rad`` (body -> ``ned``, eq 13)."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(psi_rad / 2), w=math.cos(psi_rad / 2))


def _pose(x: float, y: float, z: float, psi_rad: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=yaw_quaternion(psi_rad))


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> Color:
    return Color(r=r, g=g, b=b, a=a)


def bitrate_color(bitrate_bps: float, link_up: bool, target_bps: float) -> Color:
    """Red (0 bit/s) to green (the target rate or more); grey while the link is down."""
    if not link_up:
        return _rgba(0.5, 0.5, 0.5, 0.6)
    f = min(max(bitrate_bps / max(target_bps, 1.0), 0.0), 1.0)
    return _rgba(1.0 - f, f, 0.0, 1.0)


def covariance_ellipse(cov_xx: float, cov_xy: float, cov_yy: float) -> tuple[float, float, float]:
    """1-sigma semi-axes (major, minor), m, and the major axis' angle from x, rad."""
    P = np.array([[cov_xx, cov_xy], [cov_xy, cov_yy]], dtype=np.float64)
    if not np.isfinite(P).all():
        return 0.0, 0.0, 0.0
    w, V = np.linalg.eigh(P)
    w = np.clip(w, 0.0, None)
    return float(math.sqrt(w[1])), float(math.sqrt(w[0])), float(math.atan2(V[1, 1], V[0, 1]))


def _scalars(msg: Message) -> dict[str, Any]:
    out: dict[str, Any] = {"t_s": float(msg.t_s), "seq": int(msg.seq)}
    for name, code in type(msg).FIELDS:
        v = getattr(msg, name)
        out[name] = float(v) if code in "df" else int(v)
    return out


def _json(channel: ViewChannel, t_s: float, doc: Mapping[str, Any]) -> ViewMessage:
    # allow_nan=False: a NaN would make the JSON unreadable to strict parsers; non-finite
    # values are replaced by None before this (see _finite).
    return ViewMessage(channel, t_s, json.dumps(doc, allow_nan=False).encode())


def _finite(doc: dict[str, Any]) -> dict[str, Any]:
    return {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in doc.items()
    }


def _enum_name(enum_cls: Any, value: int) -> str:
    try:
        return str(enum_cls(value).name)
    except ValueError:
        return f"UNKNOWN({value})"


def _buffer_arrays(msg: AcqBuffer) -> npt.NDArray[np.float32]:
    """The samples in physical units (sample / gain), float32, channel-major."""
    x = np.asarray(msg.samples)
    if msg.sample_type == SampleType.INT16 or msg.gain != 1.0:
        return (x.astype(np.float64) / msg.gain).astype(np.float32)
    return x.astype(np.float32, copy=False)


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        low, n = n & 0x7F, n >> 7
        out.append(low | 0x80 if n else low)
        if not n:
            return bytes(out)


def _packed_floats(field_number: int, values: npt.NDArray[np.float32]) -> bytes:
    """One packed ``repeated float`` field in protobuf wire format (tag, length, LE floats)."""
    data = np.ascontiguousarray(values, dtype="<f4").tobytes()
    return _varint(field_number << 3 | 2) + _varint(len(data)) + data


_LEVELS = {
    "DEBUG": LogLevel.Debug,
    "INFO": LogLevel.Info,
    "WARNING": LogLevel.Warning,
    "ERROR": LogLevel.Error,
}


# ---------------------------------------------------------------------------------------------
# The converter


@dataclass
class ViewBuilder:
    """Turns protocol messages into :class:`ViewMessage` lists (pure; keeps the last states).

    Feed every decoded message with :meth:`on_message` (and service liveliness with
    :meth:`on_service`, undecodable payloads with :meth:`on_undecodable`); each returns the
    view messages to write or serve. Scenario faults (``planned``) come out, on ``/events``,
    with the first message at or past their time.
    """

    geometry: ViewGeometry = field(default_factory=ViewGeometry)
    planned: Sequence[PlannedEvent] = ()
    ship: ShipState | None = None
    auv: AuvState | None = None
    fix: Fix | None = None
    link: LinkStatus | None = None
    t_last_s: float = 0.0
    _next_planned: int = 0
    _mode: int | None = None
    _flags: dict[str, int] = field(default_factory=dict)  # last link_up, in_cone, fix valid
    _bad_keys: dict[str, int] = field(default_factory=dict)

    # -- events -------------------------------------------------------------------------------
    def log(self, t_s: float, level: str, name: str, text: str) -> ViewMessage:
        """One ``/events`` entry (``level``: DEBUG, INFO, WARNING or ERROR)."""
        msg = Log(timestamp=stamp(t_s), level=_LEVELS[level], message=text, name=name)
        return ViewMessage(CH_EVENTS, t_s, msg.encode())

    def _due(self, t_s: float) -> list[ViewMessage]:
        out = []
        while self._next_planned < len(self.planned) and (
            self.planned[self._next_planned].t_s <= t_s + 1e-9
        ):
            ev = self.planned[self._next_planned]
            out.append(self.log(ev.t_s, ev.level, ev.name, ev.text))
            self._next_planned += 1
        return out

    def on_service(self, name: str, alive: bool, expected: bool = False) -> list[ViewMessage]:
        """A service's liveliness token appeared (``alive``) or went away (``expected``: the
        run is being stopped, so this is not a fault)."""
        t = self.t_last_s
        if alive:
            return [self.log(t, "INFO", name, f"{name} is alive")]
        if expected:
            return [self.log(t, "INFO", name, f"{name} stopped")]
        return [self.log(t, "WARNING", name, f"{name} went away (liveliness token dropped)")]

    def on_undecodable(self, key: str, reason: str, t_s: float | None = None) -> list[ViewMessage]:
        """A payload on ``key`` did not decode: logged the first time and every 100th after."""
        n = self._bad_keys.get(key, 0) + 1
        self._bad_keys[key] = n
        if n != 1 and n % 100:
            return []
        t = self.t_last_s if t_s is None else t_s
        return [self.log(t, "ERROR", key, f"undecodable payload #{n} on {key}: {reason}")]

    def _transition(
        self, t_s: float, flag: str, value: int, name: str, off: str, on: str
    ) -> list[ViewMessage]:
        """An event when ``flag`` changes: ``on`` (INFO) when it becomes 1, ``off`` (WARNING)
        when it becomes 0; nothing for the first value seen."""
        prev = self._flags.get(flag)
        self._flags[flag] = value
        if prev is None or prev == value:
            return []
        return [self.log(t_s, "INFO" if value else "WARNING", name, on if value else off)]

    # -- messages -----------------------------------------------------------------------------
    def on_message(self, msg: Message) -> list[ViewMessage]:
        """The view messages of one decoded protocol message (empty for clock and data)."""
        t = float(msg.t_s)
        if math.isfinite(t):
            self.t_last_s = max(self.t_last_s, t)
        out = self._due(self.t_last_s)
        if isinstance(msg, ShipState):
            out += self._ship(msg)
        elif isinstance(msg, AuvState):
            out += self._auv(msg)
        elif isinstance(msg, Fix):
            out += self._fix(msg)
        elif isinstance(msg, LinkStatus):
            out += self._link(msg)
        elif isinstance(msg, ThrustCommand):
            out += self._thrust(msg)
        elif isinstance(msg, AcqBuffer):
            out.append(self._buffer(msg))
        elif isinstance(msg, NavSensors):
            doc = _scalars(msg)
            doc["heading_deg"] = math.degrees(msg.heading_rad)
            out.append(_json(CH_NAV, t, _finite(doc)))
        elif isinstance(msg, ShipTelemetry):
            doc = _scalars(msg)
            doc["heading_deg"] = math.degrees(msg.heading_rad)
            out.append(_json(CH_TELEMETRY, t, _finite(doc)))
        return out

    def _ship(self, msg: ShipState) -> list[ViewMessage]:
        self.ship = msg
        t = float(msg.t_s)
        doc = _scalars(msg)
        doc["speed_mps"] = math.hypot(msg.vx_mps, msg.vy_mps)
        doc["heading_deg"] = math.degrees(msg.heading_rad)
        pose = PoseInFrame(
            timestamp=stamp(t),
            frame_id=FRAME_WORLD,
            pose=_pose(msg.x_m, msg.y_m, 0.0, msg.heading_rad),
        )
        return [
            _json(CH_SHIP, t, _finite(doc)),
            ViewMessage(CH_SHIP_POSE, t, pose.encode()),
            self._transforms(t),
        ]

    def _auv(self, msg: AuvState) -> list[ViewMessage]:
        self.auv = msg
        t = float(msg.t_s)
        doc = _scalars(msg)
        doc["speed_mps"] = math.hypot(msg.u_mps, msg.v_mps)
        doc["psi_deg"] = math.degrees(msg.psi_rad)
        pose = PoseInFrame(
            timestamp=stamp(t),
            frame_id=FRAME_WORLD,
            pose=_pose(msg.x_m, msg.y_m, msg.depth_m, msg.psi_rad),
        )
        return [
            _json(CH_AUV, t, _finite(doc)),
            ViewMessage(CH_AUV_POSE, t, pose.encode()),
            self._transforms(t),
            self.scene(t),
        ]

    def _fix(self, msg: Fix) -> list[ViewMessage]:
        self.fix = msg
        t = float(msg.t_s)
        major, minor, _angle = covariance_ellipse(msg.cov_xx, msg.cov_xy, msg.cov_yy)
        doc = _scalars(msg)
        doc.update(
            reason_name=_enum_name(FixReasonCode, msg.reason),
            alpha_deg=math.degrees(msg.alpha_rad),
            beta_deg=math.degrees(msg.beta_rad),
            sigma_major_m=major,
            sigma_minor_m=minor,
        )
        pose = PoseInFrame(
            timestamp=stamp(t), frame_id=FRAME_AUV, pose=_pose(msg.e_x_m, msg.e_y_m, 0.0)
        )
        out = [_json(CH_FIX, t, _finite(doc)), ViewMessage(CH_FIX_POSE, t, pose.encode())]
        reason = _enum_name(FixReasonCode, msg.reason)
        out += self._transition(
            t, "fix_valid", int(msg.valid), "localizer",
            off=f"fixes invalid ({reason})", on="fixes valid again",
        )  # fmt: skip
        return out

    def _link(self, msg: LinkStatus) -> list[ViewMessage]:
        self.link = msg
        t = float(msg.t_s)
        doc = _scalars(msg)
        doc["bitrate_mbps"] = msg.bitrate_bps / 1e6
        doc["psi_deg"] = math.degrees(msg.psi_rad)
        out = [_json(CH_LINK, t, _finite(doc))]
        out += self._transition(
            t, "in_cone", int(msg.in_cone), "modem",
            off="AUV left the connectivity cone", on="AUV entered the connectivity cone",
        )  # fmt: skip
        out += self._transition(
            t, "link_up", int(msg.link_up), "modem",
            off="optical link down", on=f"optical link up ({msg.bitrate_bps / 1e6:.1f} Mbit/s)",
        )  # fmt: skip
        return out

    def _thrust(self, msg: ThrustCommand) -> list[ViewMessage]:
        t = float(msg.t_s)
        doc = _scalars(msg)
        doc["mode_name"] = _enum_name(ControlMode, msg.mode)
        out = [_json(CH_THRUST, t, _finite(doc))]
        prev, self._mode = self._mode, int(msg.mode)
        if prev is not None and prev != msg.mode:
            name = _enum_name(ControlMode, msg.mode)
            if msg.mode == ControlMode.SAFE:
                out.append(
                    self.log(t, "WARNING", "controller", "watchdog trip: no valid fix, SAFE mode")
                )
            else:
                out.append(self.log(t, "INFO", "controller", f"controller mode {name}"))
        return out

    def _buffer(self, msg: AcqBuffer) -> ViewMessage:
        x = _buffer_arrays(msg)
        if not np.isfinite(x).all():
            x = np.where(np.isfinite(x), x, np.float32(0.0))
        rms = np.sqrt(np.mean(np.square(x, dtype=np.float64), axis=1)) if x.size else ()
        head = _AcousticBuffer(
            t_s=float(msg.t_s),
            seq=int(msg.seq),
            t0_s=float(msg.t0_s),
            fs_hz=float(msg.fs_hz),
            clipped=bool(msg.clipped),
            rms=rms,
        ).SerializeToString()
        # h1..h4 (fields 6-9) appended as packed floats: the same bytes protobuf would write,
        # ~5 us instead of ~300 us through the message class (a message's fields may come in
        # any order on the wire).
        rows = b"".join(_packed_floats(6 + c, x[c]) for c in range(min(x.shape[0], 4)))
        return ViewMessage(CH_BUFFER, float(msg.t_s), head + rows)

    # -- scene --------------------------------------------------------------------------------
    def _transforms(self, t_s: float) -> ViewMessage:
        ts = stamp(t_s)
        tfs = [
            FrameTransform(
                timestamp=ts,
                parent_frame_id=FRAME_DISPLAY,
                child_frame_id=FRAME_WORLD,
                translation=Vector3(x=0.0, y=0.0, z=0.0),
                rotation=_NED_IN_ENU,
            )
        ]
        if self.ship is not None:
            tfs.append(
                self._body_tf(
                    ts, FRAME_SHIP, self.ship.x_m, self.ship.y_m, 0.0, self.ship.heading_rad
                )
            )
        if self.auv is not None:
            a = self.auv
            tfs.append(self._body_tf(ts, FRAME_AUV, a.x_m, a.y_m, a.depth_m, a.psi_rad))
        return ViewMessage(CH_TF, t_s, FrameTransforms(transforms=tfs).encode())

    @staticmethod
    def _body_tf(
        ts: Timestamp, child: str, x: float, y: float, z: float, psi: float
    ) -> FrameTransform:
        return FrameTransform(
            timestamp=ts,
            parent_frame_id=FRAME_WORLD,
            child_frame_id=child,
            translation=Vector3(x=x, y=y, z=z),
            rotation=yaw_quaternion(psi),
        )

    def scene(self, t_s: float) -> ViewMessage:
        """``/scene`` at ``t_s`` from the last states (entities replace those of the same id)."""
        ts = stamp(t_s)
        ents = [self._hydrophones(ts)]
        if self.ship is not None:
            ents += self._ship_entities(ts, self.ship)
        if self.auv is not None:
            ents.append(self._auv_entity(ts, self.auv))
        if self.ship is not None and self.auv is not None:
            ents.append(self._optical_line(ts, self.ship, self.auv))
        if self.fix is not None and self.fix.valid:
            ents.append(self._fix_entity(ts, self.fix))
        return ViewMessage(CH_SCENE, t_s, SceneUpdate(entities=ents).encode())

    def _ship_entities(self, ts: Timestamp, ship: ShipState) -> list[SceneEntity]:
        g = self.geometry
        hull = SceneEntity(
            timestamp=ts,
            frame_id=FRAME_WORLD,
            id="ship",
            cubes=[],
            spheres=[],
            cylinders=[
                CylinderPrimitive(
                    pose=Pose(
                        position=Vector3(x=ship.x_m, y=ship.y_m, z=-0.5),
                        orientation=_hull_orientation(ship.heading_rad),
                    ),
                    size=Vector3(x=2.0, y=2.0, z=8.0),
                    bottom_scale=1.0,
                    top_scale=0.4,
                    color=_rgba(0.85, 0.85, 0.9, 1.0),
                )
            ],
            texts=[_label(ship.x_m, ship.y_m, -2.5, "ship")],
        )
        h = g.cone_h_c_m
        r = h * math.tan(g.cone_half_angle_rad)
        inside = self.link is not None and bool(self.link.in_cone)
        cone = SceneEntity(
            timestamp=ts,
            frame_id=FRAME_WORLD,
            id="cone",
            # The cylinder's bottom (-z, up in ned) is the apex at the transceiver, its top
            # (+z, down) the base at h_C: a cone of half-angle Psi_C (Section II-C).
            cylinders=[
                CylinderPrimitive(
                    pose=_pose(ship.x_m, ship.y_m, h / 2),
                    size=Vector3(x=2 * r, y=2 * r, z=h),
                    bottom_scale=0.0,
                    top_scale=1.0,
                    color=_rgba(0.1, 0.8, 0.2, 0.25) if inside else _rgba(0.2, 0.5, 1.0, 0.2),
                )
            ],
        )
        return [hull, cone]

    def _auv_entity(self, ts: Timestamp, auv: AuvState) -> SceneEntity:
        return SceneEntity(
            timestamp=ts,
            frame_id=FRAME_WORLD,
            id="auv",
            cylinders=[
                CylinderPrimitive(
                    pose=Pose(
                        position=Vector3(x=auv.x_m, y=auv.y_m, z=auv.depth_m),
                        orientation=_hull_orientation(auv.psi_rad),
                    ),
                    size=Vector3(x=0.6, y=0.6, z=2.5),
                    bottom_scale=1.0,
                    top_scale=1.0,
                    color=_rgba(1.0, 0.8, 0.0, 1.0),
                )
            ],
            texts=[_label(auv.x_m, auv.y_m, auv.depth_m + 1.0, "AUV")],
        )

    def _optical_line(self, ts: Timestamp, ship: ShipState, auv: AuvState) -> SceneEntity:
        up = self.link is not None and bool(self.link.link_up)
        rate = 0.0 if self.link is None else self.link.bitrate_bps
        text = f"{rate / 1e6:.1f} Mbit/s" if up else "link down"
        return SceneEntity(
            timestamp=ts,
            frame_id=FRAME_WORLD,
            id="optical_line",
            lines=[
                LinePrimitive(
                    thickness=0.15,
                    points=[
                        Point3(x=ship.x_m, y=ship.y_m, z=0.0),
                        Point3(x=auv.x_m, y=auv.y_m, z=auv.depth_m),
                    ],
                    color=bitrate_color(rate, up, self.geometry.target_bitrate_bps),
                )
            ],
            texts=[
                _label((ship.x_m + auv.x_m) / 2, (ship.y_m + auv.y_m) / 2, auv.depth_m / 2, text)
            ],
        )

    def _hydrophones(self, ts: Timestamp) -> SceneEntity:
        return SceneEntity(
            timestamp=ts,
            frame_id=FRAME_AUV,
            id="hydrophones",
            frame_locked=True,
            spheres=[
                SpherePrimitive(
                    pose=_pose(x, y, z),
                    size=Vector3(x=0.25, y=0.25, z=0.25),
                    color=_rgba(0.9, 0.2, 0.9, 1.0),
                )
                for x, y, z in self.geometry.hydrophones_m
            ],
        )

    def _fix_entity(self, ts: Timestamp, fix: Fix) -> SceneEntity:
        major, minor, angle = covariance_ellipse(fix.cov_xx, fix.cov_xy, fix.cov_yy)
        return SceneEntity(
            timestamp=ts,
            frame_id=FRAME_AUV,
            id="fix",
            frame_locked=True,
            spheres=[
                SpherePrimitive(
                    pose=_pose(fix.e_x_m, fix.e_y_m, 0.0, angle),
                    # 2-sigma ellipse, at least 0.2 m across so that it stays visible
                    size=Vector3(x=max(4 * major, 0.2), y=max(4 * minor, 0.2), z=0.1),
                    color=_rgba(1.0, 0.3, 0.1, 0.5),
                )
            ],
        )


def _hull_orientation(psi_rad: float) -> Quaternion:
    """A cylinder's axis (z) laid along the body's x axis, then yawed by ``psi_rad``."""
    # q = yaw(psi) * rot_y(pi/2)
    c, s = math.cos(psi_rad / 2), math.sin(psi_rad / 2)
    h = math.sqrt(0.5)
    return Quaternion(x=-s * h, y=c * h, z=s * h, w=c * h)


def _label(x: float, y: float, z: float, text: str) -> TextPrimitive:
    return TextPrimitive(
        pose=_pose(x, y, z),
        billboard=True,
        font_size=14.0,
        scale_invariant=True,
        color=_rgba(1.0, 1.0, 1.0, 1.0),
        text=text,
    )


def convert_all(builder: ViewBuilder, msgs: Iterable[Message]) -> list[ViewMessage]:
    """Every view message of ``msgs`` in order (tests, offline conversion)."""
    out: list[ViewMessage] = []
    for m in msgs:
        out += builder.on_message(m)
    return out


# ---------------------------------------------------------------------------------------------
# Reading view messages back (tests, `hil view` clients)


class ViewDecodeError(ValueError):
    """A view message does not decode with its channel's schema."""


def _check_json(doc: Any, schema: Mapping[str, Any], where: str) -> None:
    if not isinstance(doc, dict):
        raise ViewDecodeError(f"{where}: not a JSON object")
    kinds: dict[str, tuple[type, ...]] = {
        "number": (int, float),
        "integer": (int,),
        "string": (str,),
        "boolean": (bool,),
        "array": (list,),
    }
    for key in schema.get("required", ()):
        if key not in doc:
            raise ViewDecodeError(f"{where}: missing {key!r}")
    for key, prop in schema.get("properties", {}).items():
        v = doc.get(key)
        if v is None:
            continue  # a non-finite number is written as null
        want = kinds.get(prop.get("type", ""), (object,))
        if not isinstance(v, want) or (isinstance(v, bool) and bool not in want):
            raise ViewDecodeError(f"{where}: {key}={v!r} is not {prop.get('type')}")


def decode_view(
    schema_name: str, schema_encoding: str, schema_data: bytes, message_encoding: str, data: bytes
) -> Any:
    """Decode one view message with its schema: a protobuf message, or a checked JSON dict.

    Raises :class:`ViewDecodeError` naming the schema when it does not decode.
    """
    if schema_encoding == "protobuf" and message_encoding == "protobuf":
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
        pool = descriptor_pool.DescriptorPool()
        for fdp in fds.file:
            pool.Add(fdp)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
        try:
            return cls.FromString(data)
        except Exception as exc:  # protobuf's DecodeError and friends
            raise ViewDecodeError(f"{schema_name}: {exc}") from exc
    if schema_encoding == "jsonschema" and message_encoding == "json":
        try:
            doc = json.loads(data)
        except ValueError as exc:
            raise ViewDecodeError(f"{schema_name}: {exc}") from exc
        _check_json(doc, json.loads(schema_data), schema_name)
        return doc
    raise ViewDecodeError(f"{schema_name}: unknown encoding {schema_encoding}/{message_encoding}")
