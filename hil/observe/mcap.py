"""The MCAP files of runs: the layout written, the writer (:class:`McapLog`) and the reader.

The live recorder is :mod:`hil.observe.recorder`; comparing two recordings,
:mod:`hil.observe.diff`.

An MCAP file written here holds every message seen under ``PREFIX/VEHICLE/**``, byte for byte
as it crossed the network, with

* one **channel** per Zenoh key (``hil/auv1/acq/buffer``, ``hil/auv1/clock/done/plant``, ...),
  ``message_encoding`` :data:`ENCODING`;
* one **schema** per message type (``hil.AcqBuffer``, ...), encoding :data:`ENCODING`, whose
  data is a text description of the byte layout (the tables of ``docs/protocol.md``, generated
  from ``shared/protocol.py``);
* ``publish_time`` = the message header's ``t_s`` (simulated time, or wall time since the run's
  t = 0 in realtime) and ``log_time`` = the wall clock (Unix ns) when the recorder received it;
  ``sequence`` = the header's ``seq``;
* messages in the order the recorder received them (per key this is the publisher's order);
* metadata record ``run``: prefix, vehicle, clock, locator, and the scenario as JSON when the
  recording was made by ``hil run --record``; a fleet's (docs/fleet.md) also ``vehicles``
  (the ids, comma-separated) and ``shared_id`` (= ``vehicle``), and its channels are every
  vehicle's keys and the shared ones (``hil/fleet/ship/truth``, ``hil/fleet/clock/tick``).

Payloads that are not valid messages (injected faults, a device in bring-up) are recorded too,
on their key's channel, with ``publish_time`` 0 when their header cannot be read.

Beside these raw channels the recorder writes the **decoded view** of the run
(:mod:`hil.observe.foxglove.convert`: poses, scene, transforms, fixes, thrust, link, acoustic
buffers, events), channels whose names start with ``/``, schema encoding ``protobuf`` (Foxglove
schemas) or ``jsonschema``, message encoding ``protobuf`` or ``json``, ``log_time`` = the
recording's start (wall clock, Unix ns, metadata record ``view``) + the message's simulated
``t_s``, so Foxglove plays them at simulated speed. :func:`read_mcap` reads only the raw channels;
:func:`convert_recording` writes a recording's decoded view anew from its raw channels
(``hil view FILE.mcap``).
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from mcap.reader import make_reader
from mcap.writer import Writer

from hil.observe.foxglove.channels import ChannelClock, ViewMessage
from hil.observe.wire import header_seq, header_time_s, message_class_for, split_key
from shared.protocol import HEADER_SIZE, MAGIC, MESSAGE_TYPES, TOPICS, Message
from shared.protocol_doc import message_table

if TYPE_CHECKING:
    from hil.observe.foxglove.convert import View

ENCODING = "hil-binary-v1"
"""Schema and message encoding name of this project's binary format, protocol version 1."""

LIBRARY = "auv-hil recorder (mcap-python)"
_HEADER_TEXT = """\
hil-binary-v1: one message = 16-byte header | body, little-endian, no padding.

| offset | field | type | meaning |
|---|---|---|---|
| 0 | magic | 2 bytes | 0x41 0x48 ("AH") |
| 2 | version | uint8 | 1 |
| 3 | type | uint8 | message type id |
| 4 | seq | uint32 | per-publisher, per-topic sequence number |
| 8 | t_s | float64 | time the message refers to, s |

Body (offsets from the start of the message):

"""


def schema_text(cls: type[Message]) -> str:
    """Text description of ``cls``'s wire layout (MCAP schema data)."""
    return _HEADER_TEXT + message_table(cls) + "\n"


# ---------------------------------------------------------------------------------------------
# Writing


class McapLog:
    """An MCAP file being written: channels and schemas are registered as keys appear.

    Not thread-safe: one thread writes (the :class:`Recorder`'s writer thread, or a caller).
    """

    def __init__(self, stream: IO[bytes]) -> None:
        self._writer = Writer(stream)
        self._writer.start(profile="", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._view_channels: dict[str, int] = {}
        self._view_clock: ChannelClock | None = None
        self.counts: Counter[str] = Counter()
        self.closed = False

    def _schema_id(self, cls: type[Message] | None) -> int:
        if cls is None:
            return 0  # schemaless channel: a key this build does not know
        name = f"hil.{cls.__name__}"
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._schemas[name] = self._writer.register_schema(
                name=name, encoding=ENCODING, data=schema_text(cls).encode("utf-8")
            )
        return sid

    def _channel_id(self, key: str, payload: bytes) -> int:
        cid = self._channels.get(key)
        if cid is not None:
            return cid
        _prefix, _vehicle, suffix = split_key(key)
        cls = message_class_for(suffix)
        if cls is None and len(payload) >= HEADER_SIZE and payload[:2] == MAGIC:
            cls = MESSAGE_TYPES.get(payload[3])
        meta = {"suffix": suffix}
        if cls is not None:
            meta["message"] = cls.__name__
        topic = next((t for t in TOPICS.values() if t.suffix == suffix), None)
        if topic is not None:
            meta["topic"] = topic.name
            meta["publisher"] = topic.publisher
        cid = self._channels[key] = self._writer.register_channel(
            topic=key, message_encoding=ENCODING, schema_id=self._schema_id(cls), metadata=meta
        )
        return cid

    def write(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """Append one message received on ``key`` at wall time ``log_time_ns``."""
        t_s = header_time_s(payload)
        publish_ns = max(round(t_s * 1e9), 0) if t_s is not None else 0
        self._writer.add_message(
            channel_id=self._channel_id(key, payload),
            log_time=int(log_time_ns),
            data=payload,
            publish_time=publish_ns,
            sequence=header_seq(payload),
        )
        self.counts[key] += 1

    def write_view(self, items: Iterable[ViewMessage], epoch_ns: int) -> None:
        """Append decoded view messages: publish time ``epoch_ns`` + their simulated time, and
        log time the same unless that is earlier than their channel's latest, which they are
        then logged at (:class:`~hil.observe.foxglove.channels.ChannelClock`: each decoded
        channel's log time never goes back, whatever order the sources arrived in)."""
        if self._view_clock is None or self._view_clock.epoch_ns != epoch_ns:
            self._view_clock = ChannelClock(epoch_ns)
        clock = self._view_clock
        for vm in items:
            ch = vm.channel
            cid = self._view_channels.get(ch.topic)
            if cid is None:
                sid = self._schemas.get(ch.schema_name)
                if sid is None:
                    sid = self._schemas[ch.schema_name] = self._writer.register_schema(
                        name=ch.schema_name, encoding=ch.schema_encoding, data=ch.schema_data
                    )
                cid = self._view_channels[ch.topic] = self._writer.register_channel(
                    topic=ch.topic,
                    message_encoding=ch.message_encoding,
                    schema_id=sid,
                    metadata={"view": "decoded"},
                )
            self._writer.add_message(
                channel_id=cid,
                log_time=clock.log_ns(vm),
                data=vm.data,
                publish_time=clock.own_ns(vm),
            )
            self.counts[ch.topic] += 1

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def close(self) -> None:
        if not self.closed:
            self._writer.finish()
            self.closed = True


def write_messages(
    path: Path, items: Iterable[tuple[str, bytes, int]], meta: dict[str, str]
) -> int:
    """Write ``(key, payload, log_time_ns)`` items to a new MCAP file (tests, conversions)."""
    n = 0
    with open(path, "wb") as f:
        log = McapLog(f)
        log.metadata("run", meta)
        for key, payload, t_ns in items:
            log.write(key, payload, t_ns)
            n += 1
        log.close()
    return n


def load_json_meta(rec: Recording, name: str) -> Any:
    """A JSON-valued entry of the ``run`` metadata (e.g. ``scenario``), or None."""
    text = rec.run.get(name)
    if not text:
        return None
    try:
        return json.loads(text)
    except ValueError:
        return None


# ---------------------------------------------------------------------------------------------
# Reading


@dataclass(frozen=True)
class Recorded:
    """One recorded message."""

    key: str
    suffix: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    schema: str


@dataclass
class Recording:
    """A whole MCAP recording, in the order it was received, plus its metadata."""

    messages: list[Recorded]
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def run(self) -> dict[str, str]:
        return self.metadata.get("run", {})

    def by_suffix(self, suffix: str) -> list[Recorded]:
        return [m for m in self.messages if m.suffix == suffix]

    def suffixes(self) -> list[str]:
        seen: dict[str, None] = {}
        for m in self.messages:
            seen.setdefault(m.suffix, None)
        return list(seen)


def read_mcap(path: Path) -> Recording:
    """Read a recording made by :class:`Recorder` (or any MCAP file with these channels)."""
    msgs: list[Recorded] = []
    meta: dict[str, dict[str, str]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding != ENCODING:
                continue  # a decoded view channel (hil.observe.foxglove), not a wire message
            _p, _v, suffix = split_key(channel.topic)
            msgs.append(
                Recorded(
                    key=channel.topic,
                    suffix=suffix,
                    log_time_ns=message.log_time,
                    publish_time_ns=message.publish_time,
                    data=bytes(message.data),
                    schema=schema.name if schema is not None else "",
                )
            )
        f.seek(0)
        for m in make_reader(f).iter_metadata():
            meta[m.name] = dict(m.metadata)
    return Recording(msgs, meta)


# ---------------------------------------------------------------------------------------------
# Converting


@dataclass(frozen=True)
class Converted:
    """What :func:`convert_recording` wrote: raw and decoded message counts, the vehicles."""

    raw: int
    view: int
    vehicles: tuple[str, ...]


def convert_recording(src: Path, dst: Path, view: View | None = None) -> Converted:
    """Write ``src``'s raw channels to ``dst`` unchanged, with their decoded view made anew.

    ``view`` is the converter (default: the one the ``run`` metadata calls for,
    :func:`hil.observe.foxglove.fleet.view_builder_for_run`: a fleet's recording shows every
    vehicle). ``src``'s own decoded channels are left out (``dst`` has the new ones); the
    decoded log times start at ``src``'s ``view`` epoch, else at its first raw message.
    """
    from hil.observe.foxglove.convert import view_of
    from hil.observe.foxglove.fleet import FleetViewBuilder, view_builder_for_run

    with open(src, "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    run = meta.get("run", {})
    builder = view if view is not None else view_builder_for_run(run)
    epoch = _int_or_none(meta.get("view", {}).get("epoch_ns"))
    raw = 0
    with open(src, "rb") as f, open(dst, "wb") as out:
        log = McapLog(out)
        log.metadata("run", run)
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding != ENCODING:
                continue  # the source's own decoded channels: made anew below
            if raw == 0:  # the decoded channels' time origin, as the recorder writes it
                epoch = int(message.log_time) if epoch is None else epoch
                log.metadata("view", {"epoch_ns": str(epoch), "time": "epoch_ns + t_s"})
            assert epoch is not None
            data = bytes(message.data)
            log.write(channel.topic, data, message.log_time)
            log.write_view(view_of(builder, channel.topic, data), epoch)
            raw += 1
        log.close()
    n_view = sum(n for topic, n in log.counts.items() if topic.startswith("/"))
    vehicles = builder.vehicles if isinstance(builder, FleetViewBuilder) else ()
    return Converted(raw, n_view, vehicles)


def _int_or_none(text: str | None) -> int | None:
    try:
        return None if text is None else int(text)
    except ValueError:
        return None
