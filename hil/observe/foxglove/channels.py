"""The decoded channels of a run (:data:`CHANNELS`): topic, schema and encoding of each.

Foxglove's own protobuf schemas for the scene, transforms, poses and the event log; a JSON
schema per protocol message for the scalar channels (every scalar field plus a few derived
values); and ``hil.view.AcousticBuffer``, a protobuf of packed float arrays, for the
hydrophone buffers. ``docs/viewing.md`` lists the channels and what each shows.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from foxglove.messages import FrameTransforms, Log, PoseInFrame, SceneUpdate
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from shared.protocol import (
    AuvState,
    Fix,
    LinkStatus,
    Message,
    NavSensors,
    ShipState,
    ShipTelemetry,
    ThrustCommand,
)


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


class ChannelClock:
    """Log times of the decoded channels, each channel's never going back.

    A view message is logged at the run's epoch plus its simulated time, but view messages
    are made in the order their sources arrive, and that is not time order across keys: in
    realtime a ship state of t_k+1 may arrive before the AUV state of t_k, and both feed
    ``/scene``; an event is dated by what caused it. A player reads each channel by log time
    and an MCAP reader merges by it, so a time that went back would be shown out of place
    (or, in Foxglove, as a jump back). Such a message is logged at its channel's latest log
    time instead: at most the lateness of its arrival, and its own time stays in its data
    (and in the MCAP ``publish_time``).
    """

    def __init__(self, epoch_ns: int) -> None:
        self.epoch_ns = epoch_ns
        self._last: dict[str, int] = {}
        self.held = 0
        """How many messages were logged later than their own time (for tests, diagnostics)."""

    def own_ns(self, vm: ViewMessage) -> int:
        """The message's own time as a log time: the epoch plus its simulated time."""
        return self.epoch_ns + max(round(vm.t_s * 1e9), 0)

    def log_ns(self, vm: ViewMessage) -> int:
        """The log time of ``vm``: its own, or its channel's latest when that is later."""
        t_ns = self.own_ns(vm)
        last = self._last.get(vm.channel.topic)
        if last is not None and t_ns < last:
            self.held += 1
            return last
        self._last[vm.channel.topic] = t_ns
        return t_ns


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


AcousticBufferProto, _ACOUSTIC_FDS = _acoustic_proto()
"""The ``hil.view.AcousticBuffer`` message class (protobuf)."""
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
