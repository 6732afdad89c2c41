"""A recording as a rosbag2 folder of standard ROS 2 messages (``hil export --rosbag2``).

The raw channels of an MCAP recording (:mod:`hil.observe.mcap`) are decoded and turned into
the ROS 2 messages the live bridge publishes (:data:`services.ros2.convert.STREAMS`, under
``/VEHICLE/``), plus ``/clock`` from the lockstep ticks; each is serialized to CDR by rclpy
and written with rosbags' rosbag2 writer (MCAP storage), dated by its header stamp (the run's
simulated time: ROS time = project time, as the bridge does in lockstep). ``ros2 bag play``
and Foxglove open the folder.

The recording is read as a stream, record by record, so that a file cut short (a recorder
that was killed) still gives what was written before the damage, and a chunk whose content is
damaged costs only its own messages, each with a note saying where; a payload that does not
decode (an injected fault, a damaged message) is skipped and counted.

Importing this module needs the ``ros2`` extra (rclpy's message packages and rosbags).
"""

from __future__ import annotations

import re
import shutil
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Final

from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk
from rclpy.serialization import serialize_message
from rosbags.interfaces import Connection
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from hil.observe.mcap import ENCODING
from hil.observe.wire import DONE_PREFIX, message_class_for, split_key
from services.ros2.convert import CLOCK_TOPIC, STREAMS, Names, Stream, clock
from shared.protocol import TOPICS, ClockTick, DecodeError, decode

STORE = Stores.ROS2_KILTED
"""The rosbags type store whose message definitions and RIHS01 hashes go into the bag.

The ros2 extra installs rclpy 9.x, i.e. ROS 2 Kilted. For every type written here
(nav_msgs/Odometry, geometry_msgs/PoseWithCovarianceStamped, TwistWithCovarianceStamped,
WrenchStamped, sensor_msgs/Image, diagnostic_msgs/DiagnosticArray, rosgraph_msgs/Clock) the
hash rosbags computes from this store equals the one the installed rclpy reports for a live
publisher (``Node.get_publishers_info_by_topic(...)[0].topic_type_hash``) and the one in the
installed ``share/PKG/msg/NAME.json``; tests/test_rosbag2_export.py checks the latter."""

BAG_VERSION: Final = 9
"""rosbag2 metadata version written: the newest rosbags writes, the one of the ROS 2
distributions whose type hashes :data:`STORE` holds."""

MCAP_MAGIC = b"\x89MCAP0\r\n"

_ROS_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
"""One token of a ROS name (the vehicle's namespace): ``ros2 bag play`` refuses others."""

_BUILD_ERRORS = (ValueError, TypeError, OverflowError, AssertionError)
"""What a builder or rclpy's serializer raises for a value a ROS field cannot hold (rclpy's
field setters assert their types and ranges)."""

NOTHING_WHY: dict[str, str] = {
    "fix": "invalid fixes (a ROS pose has no validity flag)",
    "fix/velocity": "fixes not smoothed",
}
"""Stream topic -> what its source messages that gave no ROS message were (the builders'
rules in :data:`STREAMS`), for the summary the CLI prints."""

_PROGRESS_EVERY = 256
"""Source messages between two progress calls."""


class ExportError(ValueError):
    """A recording that cannot be exported, or a destination that cannot be written; the text
    names the path."""


@dataclass
class TopicCount:
    """One ROS topic of the bag: its type and how many messages were written to it."""

    ros_type: str
    written: int = 0


@dataclass
class ExportSummary:
    """What :func:`export_rosbag2` wrote and what it left out.

    Attributes
    ----------
    recording, bag : Path
        The source MCAP file and the rosbag2 folder written.
    storage : str
        The bag's storage plugin (``mcap`` or ``sqlite3``).
    prefix, vehicle, clock : str
        The run the messages belong to (``clock``: ``lockstep``, ``realtime`` or ``""``).
    topics : dict
        ROS topic -> :class:`TopicCount`, ``/clock`` first then :data:`STREAMS` order; topics
        that got no message are listed with 0 (the bag has no connection for them).
    skipped : Counter
        ``(project topic, reason)`` -> source messages (or builds) left out.
    examples : dict
        ``(project topic, reason)`` -> the first such message's detail (the decoder's reason).
    nothing_to_publish : Counter
        ROS topic -> source messages whose builder gave nothing (an invalid fix for ``fix``, a
        fix that is not smoothed for ``fix/velocity``).
    not_exported : Counter
        Key suffix (or whole key, for another run's) -> messages of keys with no ROS stream
        (beacon, dones, modem data, ...).
    source_messages : int
        Raw messages read from the recording.
    notes : list of str
        Things the user should know (no run metadata, a damaged file).
    """

    recording: Path
    bag: Path
    storage: str
    prefix: str
    vehicle: str
    clock: str
    topics: dict[str, TopicCount] = field(default_factory=dict)
    skipped: Counter[tuple[str, str]] = field(default_factory=Counter)
    examples: dict[tuple[str, str], str] = field(default_factory=dict)
    nothing_to_publish: Counter[str] = field(default_factory=Counter)
    not_exported: Counter[str] = field(default_factory=Counter)
    source_messages: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def written(self) -> int:
        return sum(t.written for t in self.topics.values())

    def nothing_why(self, topic: str) -> str:
        """What the source messages of ROS topic ``topic`` that gave no message were."""
        stream_topic = topic.removeprefix(f"/{self.vehicle}/")
        return NOTHING_WHY.get(stream_topic, "messages with nothing to publish")


Progress = Callable[[float, int], None]
"""Called as ``progress(fraction of the file read, messages written)``."""


# ---------------------------------------------------------------------------------------------
# The recording: where it is, and which run it holds


@dataclass
class _Survey:
    """What is known of a recording before its messages are read: its metadata records and
    its raw channels (id -> key)."""

    metadata: dict[str, dict[str, str]]
    channels: dict[int, str]

    @property
    def keys(self) -> set[str]:
        return set(self.channels.values())


@dataclass(frozen=True)
class _Damage:
    """Bytes of the recording that could not be read: at byte ``where``, ``error``; either
    reading stopped there, or only the chunk starting there was lost."""

    where: int
    error: BaseException
    stopped: bool


def _check_paths(recording: Path, out: Path) -> None:
    if not recording.exists():
        raise ExportError(f"no such recording: {recording}")
    if not recording.is_file():
        raise ExportError(f"{recording} is not a file")
    with open(recording, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise ExportError(
                f"{recording} is not an MCAP file (it does not start with MCAP's magic)"
            )
    if out.exists() and not out.is_dir():
        raise ExportError(f"{out} exists and is not a folder (rosbag2 writes a folder)")
    if out.is_dir() and any(out.iterdir()):
        raise ExportError(f"{out} exists and is not empty: give a new or empty folder")


def _from_summary(recording: Path) -> _Survey | None:
    with open(recording, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            return None
        channels = {
            c.id: c.topic for c in summary.channels.values() if c.message_encoding == ENCODING
        }
        return _Survey({m.name: dict(m.metadata) for m in reader.iter_metadata()}, channels)


def _survey(recording: Path) -> _Survey:
    """Metadata and raw channels from the file's summary; from a scan of its records when it
    has none (a file cut short: the scan stops at the damage, which the export reports)."""
    try:
        survey = _from_summary(recording)
    except Exception:  # a summary that cannot be read (cut short) is the scan's case
        survey = None
    if survey is not None:
        return survey
    survey = _Survey({}, {})
    with open(recording, "rb") as f:
        for rec in _records(f, recording.stat().st_size, []):
            if isinstance(rec, Metadata):
                survey.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Channel) and rec.message_encoding == ENCODING:
                survey.channels[rec.id] = rec.topic
    return survey


def _target(recording: Path, survey: _Survey) -> tuple[str, str, str, list[str]]:
    """``(prefix, vehicle, clock, notes)`` of the run in the recording: from its ``run``
    metadata, else from its keys when they name one run only."""
    run = survey.metadata.get("run", {})
    prefix, vehicle = run.get("prefix", ""), run.get("vehicle", "")
    notes: list[str] = []
    if not (prefix and vehicle):
        runs = sorted(
            {
                (p, v)
                for p, v, suffix in (split_key(k) for k in survey.keys)
                if p and message_class_for(suffix) is not None
            }
        )
        if not runs:
            raise ExportError(f"{recording} has no run metadata and no key of a known topic")
        if len(runs) > 1:
            names = ", ".join(f"{p}/{v}" for p, v in runs)
            raise ExportError(
                f"{recording} has no run metadata and its keys belong to several runs ({names})"
            )
        prefix, vehicle = runs[0]
        notes.append(f"no run metadata in {recording}: prefix {prefix!r} and vehicle "
                     f"{vehicle!r} taken from its keys")  # fmt: skip
    if not _ROS_NAME.match(vehicle):
        raise ExportError(
            f"vehicle {vehicle!r} of {recording} is not a ROS name (letters, digits and _, not "
            f"starting with a digit): its topics /{vehicle}/... could not be played"
        )
    clock_kind = run.get("clock", "")
    if not clock_kind:
        # Services publish dones only in lockstep (a realtime run's ticks are the clock
        # master's 1 s time beacons), so their keys say which clock ran when the recording
        # does not (`hil record` of a deployment may not know it).
        done_prefix = f"{prefix}/{vehicle}/{DONE_PREFIX}"
        lockstep = any(k.startswith(done_prefix) for k in survey.keys)
        clock_kind = "lockstep" if lockstep else ""
        notes.append(
            "the recording does not say which clock the run used: "
            + ("its dones make it lockstep" if lockstep else "no dones, so no /clock written")
        )
    return prefix, vehicle, clock_kind, notes


def _records(f: IO[bytes], size: int, damage: list[_Damage]) -> Iterator[object]:
    """The MCAP records of ``f`` in file order, chunks opened, up to the end or to the first
    record that cannot be read; a chunk whose content is damaged (its CRC, its compression)
    is left out and reading goes on after it. Each is appended to ``damage``."""
    # No record is longer than the file: a damaged length field then fails here instead of
    # asking for gigabytes.
    it = iter(StreamReader(f, emit_chunks=True, record_size_limit=size).records)
    while True:
        where = f.tell()
        try:
            rec = next(it)
        except StopIteration:
            return
        except Exception as exc:  # the parser and struct each raise their own error type
            # for damaged bytes: every one means "the records stop making sense here"
            damage.append(_Damage(where, exc, stopped=True))
            return
        if not isinstance(rec, Chunk):
            yield rec
            continue
        try:
            inner = breakup_chunk(rec, validate_crc=True)
        except Exception as exc:  # the CRC check or a decompressor (zstd, lz4: their own
            # error types); the chunk's length was sound, so the next record can be read
            damage.append(_Damage(where, exc, stopped=False))
            continue
        yield from inner


# ---------------------------------------------------------------------------------------------
# The conversion


class _Converter:
    """Decodes the recorded messages of one run and writes their ROS messages to the bag."""

    def __init__(self, writer: Writer, summary: ExportSummary) -> None:
        self.writer = writer
        self.summary = summary
        self.names = Names(summary.vehicle)
        self.typestore = get_typestore(STORE)
        self.lockstep = summary.clock == "lockstep"
        self.streams: dict[str, list[Stream]] = {}
        for s in STREAMS:
            self.streams.setdefault(TOPICS[s.source].suffix, []).append(s)
        self.tick_suffix = TOPICS["tick"].suffix
        self.connections: dict[str, Connection] = {}
        self.last_stamp_ns = 0
        if self.lockstep:
            summary.topics[CLOCK_TOPIC] = TopicCount("rosgraph_msgs/msg/Clock")
        for s in STREAMS:
            summary.topics[self.ros_topic(s)] = TopicCount(s.ros_type)

    def ros_topic(self, s: Stream) -> str:
        return f"/{self.summary.vehicle}/{s.topic}"

    def add(self, key: str, payload: bytes) -> None:
        """Convert and write one recorded message (or count why it is not written)."""
        sm = self.summary
        prefix, vehicle, suffix = split_key(key)
        if (prefix, vehicle) != (sm.prefix, sm.vehicle):
            sm.not_exported[key] += 1
            return
        if suffix == self.tick_suffix and self.lockstep:
            self._tick(payload)
            return
        streams = self.streams.get(suffix)
        if streams is None:
            sm.not_exported[suffix] += 1
            return
        source = streams[0].source
        try:
            msg = decode(payload, message_class_for(suffix))
        except DecodeError as exc:
            self._skip(source, "does not decode", str(exc))
            return
        for s in streams:
            topic = self.ros_topic(s)
            try:
                ros = s.build(msg, self.names, 0.0)
                if ros is None:
                    sm.nothing_to_publish[topic] += 1
                    continue
                data = serialize_message(ros)
            except _BUILD_ERRORS as exc:
                self._skip(source, f"cannot be a {s.ros_type}", f"{type(exc).__name__}: {exc}")
                continue
            stamp = ros.header.stamp  # type: ignore[attr-defined]
            self._write(topic, s.ros_type, stamp.sec * 1_000_000_000 + stamp.nanosec, data, source)

    def _tick(self, payload: bytes) -> None:
        try:
            tick = decode(payload, ClockTick)
        except DecodeError as exc:
            self._skip("tick", "does not decode", str(exc))
            return
        ros = clock(tick.t_s)
        ns = ros.clock.sec * 1_000_000_000 + ros.clock.nanosec
        self._write(CLOCK_TOPIC, "rosgraph_msgs/msg/Clock", ns, serialize_message(ros), "tick")

    def _write(self, topic: str, ros_type: str, stamp_ns: int, data: bytes, source: str) -> None:
        if stamp_ns < 0:  # a bag's timestamps are unsigned
            self._skip(source, "dated before t = 0", f"stamp {stamp_ns} ns on {topic}")
            return
        conn = self.connections.get(topic)
        if conn is None:
            # Connections are made as topics appear: a topic with no message is not in the bag.
            conn = self.connections[topic] = self.writer.add_connection(
                topic, ros_type, typestore=self.typestore
            )
        self.writer.write(conn, stamp_ns, data)
        self.summary.topics[topic].written += 1
        self.last_stamp_ns = max(self.last_stamp_ns, stamp_ns)

    def _skip(self, source: str, reason: str, detail: str) -> None:
        what = (source, reason)
        self.summary.skipped[what] += 1
        self.summary.examples.setdefault(what, detail)


def _convert(
    recording: Path, channels: dict[int, str], converter: _Converter, progress: Progress | None
) -> list[_Damage]:
    """Feed every raw message of ``recording`` to ``converter`` (``channels``: the raw
    channels known beforehand, id -> key); what could not be read."""
    size = recording.stat().st_size
    damage: list[_Damage] = []
    channels = dict(channels)
    sm = converter.summary
    with open(recording, "rb") as f:
        for rec in _records(f, size, damage):
            if isinstance(rec, Channel):
                if rec.message_encoding == ENCODING:
                    channels[rec.id] = rec.topic
                continue
            if not isinstance(rec, Message):
                continue
            key = channels.get(rec.channel_id)
            if key is None:
                continue  # a decoded view channel (hil.observe.foxglove), not a wire message
            sm.source_messages += 1
            converter.add(key, bytes(rec.data))
            if progress is not None and sm.source_messages % _PROGRESS_EVERY == 0:
                progress(f.tell() / size, sm.written)
    return damage


def _damage_text(recording: Path, d: _Damage) -> str:
    exc = d.error
    if isinstance(exc, EndOfFile):
        reason = "the file ends inside a record"
    elif isinstance(exc, RecordLengthLimitExceeded):
        reason = "a record is longer than the rest of the file"  # the limit is the file's size
    else:
        reason = f"{type(exc).__name__}: {exc}".rstrip(": ")
    size = recording.stat().st_size
    if d.stopped:
        return (
            f"{recording} is damaged or cut short: reading stopped at byte {d.where} of {size} "
            f"({reason})"
        )
    return (
        f"{recording} is damaged: the chunk at byte {d.where} of {size} cannot be read ({reason})"
    )


def _damage_notes(recording: Path, damage: list[_Damage], written: int, last_ns: int) -> list[str]:
    notes = []
    for d in damage:
        text = _damage_text(recording, d)
        if d.stopped:
            notes.append(f"{text}; the {written} messages before it were exported (up to t = "
                         f"{last_ns / 1e9:.3f} s), what follows is lost")  # fmt: skip
        else:
            notes.append(f"{text}; the messages it held are lost, the rest was exported")
    return notes


def export_rosbag2(recording: Path, out: Path, progress: Progress | None = None) -> ExportSummary:
    """Write the ROS 2 messages of a recording's run into a new rosbag2 folder.

    Parameters
    ----------
    recording : Path
        An MCAP file written by ``hil run --record`` or ``hil record``.
    out : Path
        The rosbag2 folder to create; it must not exist, or be empty.
    progress : callable, optional
        Called now and then as ``progress(fraction of the file read, messages written)``.

    Returns
    -------
    ExportSummary
        Per ROS topic the messages written; what was skipped and why; notes (a damaged file
        whose readable part was exported, a recording without run metadata).

    Raises
    ------
    ExportError
        A missing or non-MCAP recording, one whose run cannot be told, one of which nothing
        could be exported, or an ``out`` that exists and is not an empty folder. Nothing is
        left at ``out`` then.
    """
    recording, out = Path(recording), Path(out)
    _check_paths(recording, out)
    survey = _survey(recording)
    prefix, vehicle, clock_kind, notes = _target(recording, survey)
    # MCAP storage lets Foxglove open the bag's file; a rosbags without it writes sqlite3.
    plugin = getattr(StoragePlugin, "MCAP", StoragePlugin.SQLITE3)
    summary = ExportSummary(
        recording, out, plugin.name.lower(), prefix, vehicle, clock_kind, notes=list(notes)
    )
    existed = out.is_dir()
    if existed:
        out.rmdir()  # empty (checked above); rosbags' writer creates the folder itself
    try:
        with Writer(out, version=BAG_VERSION, storage_plugin=plugin) as writer:
            converter = _Converter(writer, summary)
            damage = _convert(recording, survey.channels, converter, progress)
        if progress is not None:
            progress(1.0, summary.written)
        if summary.written == 0:
            if damage:
                texts = "; ".join(_damage_text(recording, d) for d in damage)
                raise ExportError(f"{texts}; no message could be read")
            raise ExportError(f"{recording} holds no message of {prefix}/{vehicle} to export")
        summary.notes += _damage_notes(recording, damage, summary.written, converter.last_stamp_ns)
    except BaseException:
        # A half-written bag would block the next attempt (the folder must be new or empty).
        shutil.rmtree(out, ignore_errors=True)
        if existed:
            out.mkdir()
        raise
    return summary
