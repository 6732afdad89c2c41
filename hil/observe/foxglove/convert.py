"""Protocol messages -> Foxglove messages: the decoded view of a run (pure, no I/O).

The channels are declared in :mod:`~hil.observe.foxglove.channels`, the scene and its frames
built in :mod:`~hil.observe.foxglove.scene`, the event log in
:mod:`~hil.observe.foxglove.events`; :class:`ViewBuilder` feeds them message by message.

The recorder (:mod:`hil.observe.recorder`) writes these beside the raw ``hil-binary-v1``
channels, and the live view (:mod:`hil.observe.foxglove.live`) serves the same channels over the
Foxglove WebSocket protocol, so a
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
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
from foxglove.messages import PoseInFrame

from hil.observe.foxglove.channels import (
    CH_AUV,
    CH_AUV_POSE,
    CH_BUFFER,
    CH_FIX,
    CH_FIX_POSE,
    CH_LINK,
    CH_NAV,
    CH_SHIP,
    CH_SHIP_POSE,
    CH_TELEMETRY,
    CH_THRUST,
    CHANNELS,
    AcousticBufferProto,
    ViewChannel,
    ViewMessage,
)
from hil.observe.foxglove.events import EventTracker, PlannedEvent, log_message
from hil.observe.foxglove.scene import (
    FRAME_AUV,
    FRAME_WORLD,
    ViewGeometry,
    _pose,
    covariance_ellipse,
    scene_update,
    stamp,
    transforms,
)
from hil.observe.wire import header_time_s, message_class_for, split_key
from shared.protocol import (
    AcqBuffer,
    AuvState,
    BeaconParams,
    ClockTick,
    ControlMode,
    DataChunk,
    DecodeError,
    Done,
    Fix,
    FixReasonCode,
    LinkStatus,
    Message,
    NavSensors,
    SampleType,
    ShipState,
    ShipTelemetry,
    ThrustCommand,
    decode,
)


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
    _mode: int | None = None
    events: EventTracker = field(init=False)

    def __post_init__(self) -> None:
        self.events = EventTracker(self.planned)

    # -- events -------------------------------------------------------------------------------
    def log(self, t_s: float, level: str, name: str, text: str) -> ViewMessage:
        """One ``/events`` entry (``level``: DEBUG, INFO, WARNING or ERROR)."""
        return log_message(t_s, level, name, text)

    def on_service(self, name: str, alive: bool, expected: bool = False) -> list[ViewMessage]:
        """A service's liveliness token appeared (``alive``) or went away (``expected``: the
        run is being stopped, so this is not a fault)."""
        return self.events.service(self.t_last_s, name, alive, expected)

    def on_undecodable(self, key: str, reason: str, t_s: float | None = None) -> list[ViewMessage]:
        """A payload on ``key`` did not decode: logged the first time and every 100th after."""
        return self.events.undecodable(self.t_last_s if t_s is None else t_s, key, reason)

    @property
    def channels(self) -> tuple[ViewChannel, ...]:
        """Every channel this builder may write (what the live view advertises)."""
        return CHANNELS

    # -- messages -----------------------------------------------------------------------------
    def on_keyed(self, key: str, msg: Message) -> list[ViewMessage]:
        """:meth:`on_message`: one vehicle's messages need no routing by ``key``."""
        return self.on_message(msg)

    def on_message(self, msg: Message) -> list[ViewMessage]:
        """The view messages of one decoded protocol message (empty for clock and data)."""
        t = float(msg.t_s)
        if math.isfinite(t):
            self.t_last_s = max(self.t_last_s, t)
        out = self.events.due(self.t_last_s)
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
        out += self.events.transition(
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
        out += self.events.transition(
            t, "in_cone", int(msg.in_cone), "modem",
            off="AUV left the connectivity cone", on="AUV entered the connectivity cone",
        )  # fmt: skip
        out += self.events.transition(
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
        head = AcousticBufferProto(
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
        return transforms(t_s, self.ship, self.auv)

    def scene(self, t_s: float) -> ViewMessage:
        """``/scene`` at ``t_s`` from the last states (entities replace those of the same id)."""
        return scene_update(t_s, self.geometry, self.ship, self.auv, self.link, self.fix)


def convert_all(builder: ViewBuilder, msgs: Iterable[Message]) -> list[ViewMessage]:
    """Every view message of ``msgs`` in order (tests, offline conversion)."""
    out: list[ViewMessage] = []
    for m in msgs:
        out += builder.on_message(m)
    return out



_NOT_VIEWED = (Done, ClockTick, BeaconParams, DataChunk)


class View(Protocol):
    """What the recorder and the live view feed: a :class:`ViewBuilder` (one vehicle) or a
    fleet's builder (:class:`hil.observe.foxglove.fleet.FleetViewBuilder`), which routes
    each message by its key's vehicle chunk."""

    @property
    def channels(self) -> tuple[ViewChannel, ...]: ...

    def on_keyed(self, key: str, msg: Message) -> list[ViewMessage]: ...

    def on_service(self, name: str, alive: bool, expected: bool = False) -> list[ViewMessage]: ...

    def on_undecodable(
        self, key: str, reason: str, t_s: float | None = None
    ) -> list[ViewMessage]: ...


def view_of(view: View, key: str, payload: bytes) -> list[ViewMessage]:
    """The decoded view messages of one raw payload received on ``key`` (see the module
    docstring); an undecodable payload gives its ``/events`` entry. ``view`` routes by the
    key (a fleet's builder) or not (one vehicle's)."""
    _p, _v, suffix = split_key(key)
    cls = message_class_for(suffix)
    if cls is None or cls in _NOT_VIEWED:
        return []
    try:
        msg = decode(payload, cls)
    except DecodeError as exc:
        return view.on_undecodable(key, str(exc), header_time_s(payload))
    return view.on_keyed(key, msg)
