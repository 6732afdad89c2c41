"""Recording runs to MCAP and reading them back: writer, live recorder, reader, comparison.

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
  recording was made by ``hil run --record``.

Payloads that are not valid messages (injected faults, a device in bring-up) are recorded too,
on their key's channel, with ``publish_time`` 0 when their header cannot be read.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import queue
import threading
import time
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import zenoh
from mcap.reader import make_reader
from mcap.writer import Writer

from hil.launcher import RunOptions
from shared.bus import BusConfig, query_json, zenoh_config
from shared.protocol import (
    HEADER,
    HEADER_SIZE,
    MAGIC,
    MESSAGE_TYPES,
    TOPICS,
    TOPICS_BY_ID,
    DecodeError,
    Done,
    Message,
    decode,
)
from shared.protocol_doc import message_table

ENCODING = "hil-binary-v1"
"""Schema and message encoding name of this project's binary format, protocol version 1."""

LIBRARY = "auv-hil recorder (mcap-python)"
_BY_SUFFIX: dict[str, type[Message]] = {t.suffix: t.message for t in TOPICS.values()}
_DONE_PREFIX = "clock/done/"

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


def split_key(key: str) -> tuple[str, str, str]:
    """``prefix/vehicle/suffix`` -> its three parts (suffix may contain slashes)."""
    parts = key.split("/", 2)
    if len(parts) < 3:
        return "", "", key
    return parts[0], parts[1], parts[2]


def message_class_for(suffix: str) -> type[Message] | None:
    """The message type a key suffix carries (``acq/buffer`` -> AcqBuffer), if it is known."""
    if suffix.startswith(_DONE_PREFIX):
        return Done
    return _BY_SUFFIX.get(suffix)


def header_time_s(payload: bytes) -> float | None:
    """The header's ``t_s`` when the payload starts with a readable header, else None."""
    if len(payload) < HEADER_SIZE:
        return None
    magic, _version, _type, _seq, t_s = HEADER.unpack_from(payload, 0)
    if magic != MAGIC or not math.isfinite(t_s):
        return None
    return float(t_s)


def header_seq(payload: bytes) -> int:
    if len(payload) < HEADER_SIZE:
        return 0
    return int(HEADER.unpack_from(payload, 0)[3])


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

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def close(self) -> None:
        if not self.closed:
            self._writer.finish()
            self.closed = True


class Recorder:
    """Records a live run to MCAP from its own Zenoh session (client of the run's router).

    Parameters
    ----------
    path : Path
        The ``.mcap`` file to write (replaced if it exists).
    connect : sequence of str
        Zenoh locators of the run (``tcp/127.0.0.1:PORT`` from ``OUT/run.json``).
    prefix, vehicle : str
        Key prefix of the run; everything under ``prefix/vehicle/**`` is recorded.
    metadata : dict, optional
        Extra entries of the ``run`` metadata record (e.g. ``scenario`` as JSON).
    key_expr : str, optional
        What to record instead of ``prefix/vehicle/**``.
    """

    def __init__(
        self,
        path: Path,
        connect: Sequence[str],
        prefix: str = "hil",
        vehicle: str = "auv1",
        metadata: dict[str, str] | None = None,
        key_expr: str | None = None,
    ) -> None:
        self.path = Path(path)
        self.connect = tuple(connect)
        self.prefix = prefix
        self.vehicle = vehicle
        self.key_expr = key_expr or f"{prefix}/{vehicle}/**"
        self.meta = {"prefix": prefix, "vehicle": vehicle, "locator": ",".join(self.connect)}
        self.meta.update(metadata or {})
        self._q: queue.SimpleQueue[tuple[str, bytes, int] | None] = queue.SimpleQueue()
        self._session: zenoh.Session | None = None
        self._sub: Any = None
        self._thread: threading.Thread | None = None
        self._stream: IO[bytes] | None = None
        self._log: McapLog | None = None
        self._lock = threading.Lock()
        self._received = 0
        self._last_rx = time.monotonic()
        self._dones: dict[str, Done] = {}
        self._key_counts: Counter[str] = Counter()
        self.error: BaseException | None = None

    @property
    def received(self) -> int:
        return self._received

    def start(self) -> None:
        """Connect, subscribe, and make sure the router routes to us before returning."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = open(self.path, "wb")  # noqa: SIM115 - closed in stop()
        self._log = McapLog(self._stream)
        self._log.metadata("run", self.meta)
        # Peer mode: reaches a run's router and a device that listens itself (hil/join.py).
        cfg = BusConfig(prefix=self.prefix, vehicle=self.vehicle, mode="peer", connect=self.connect)
        self._session = zenoh.open(zenoh_config(cfg))
        deadline = time.monotonic() + 3.0
        info = self._session.info
        while not (list(info.routers_zid()) or list(info.peers_zid())):
            if time.monotonic() > deadline:  # a peer session retries silently
                raise RuntimeError(f"nothing answers at {', '.join(self.connect)}")
            time.sleep(0.01)
        put = self._q.put

        def on_sample(sample: zenoh.Sample) -> None:
            put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

        self._sub = self._session.declare_subscriber(self.key_expr, on_sample)
        self._barrier()
        self._status_barrier()
        self._thread = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)
        self._thread.start()

    def _barrier(self) -> None:
        """A round trip to the router: it has processed our subscription when it answers."""
        assert self._session is not None
        for zid in self._session.info.routers_zid():
            for _reply in self._session.get(f"@/{zid}/router", timeout=2.0):
                pass

    def _status_barrier(self) -> None:
        """Ask every service of the run for its status. The router forwards the query on the
        same link, after the subscription it passed on to that service, so each answer means
        that service knows of this recorder: its next message reaches it. (Without this, the
        first tick's messages of a service could leave before it knew, under load.)"""
        assert self._session is not None
        query_json(self._session, f"{self.prefix}/{self.vehicle}/status/*", 2.0)

    def _write_loop(self) -> None:
        assert self._log is not None
        log = self._log
        while True:
            item = self._q.get()
            if item is None:
                return
            key, payload, t_ns = item
            try:
                log.write(key, payload, t_ns)
            except Exception as exc:  # keep the run going; stop() reports it
                self.error = exc
                return
            with self._lock:
                self._received += 1
                self._last_rx = time.monotonic()
                self._key_counts[key] += 1
                _p, _v, suffix = split_key(key)
                if suffix.startswith(_DONE_PREFIX):
                    with contextlib.suppress(DecodeError):
                        self._dones[suffix[len(_DONE_PREFIX) :]] = decode(payload, Done)

    def complete(self) -> bool:
        """True when every message the last recorded dones account for has been recorded."""
        with self._lock:
            if not self._dones:
                return time.monotonic() - self._last_rx > 0.3
            if len({d.tick for d in self._dones.values()}) > 1:
                return False
            for d in self._dones.values():
                for tid, count in d.counts().items():
                    topic = TOPICS_BY_ID.get(tid)
                    if topic is None:
                        continue
                    key = topic.key(self.prefix, self.vehicle)
                    if self._key_counts[key] < count:
                        return False
            return True

    def settle(self, timeout_s: float = 3.0) -> bool:
        """Wait until :meth:`complete` (or the timeout); returns whether it completed."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.complete():
                return True
            time.sleep(0.02)
        return self.complete()

    def stop(self) -> int:
        """Stop receiving, write everything queued, close the file; returns the message count."""
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        if self._thread is not None:
            self._q.put(None)
            self._thread.join(timeout=30.0)
            self._thread = None
        if self._log is not None:
            self._log.close()
        if self._stream is not None:
            self._stream.close()
            self._stream = None
        if self._session is not None:
            self._session.close()
            self._session = None
        return self._received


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
# Comparing


@dataclass
class TopicDiff:
    """How one key's messages in a new run differ from a reference recording."""

    suffix: str
    n_ref: int
    n_new: int
    n_compared: int = 0
    n_differ: int = 0
    first_diff: dict[str, Any] | None = None
    max_abs: dict[str, float] = field(default_factory=dict)

    @property
    def identical(self) -> bool:
        return self.n_ref == self.n_new and self.n_differ == 0

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["identical"] = self.identical
        d["max_abs"] = {k: (v if math.isfinite(v) else "inf") for k, v in self.max_abs.items()}
        return d


def _decoded(payload: bytes, cls: type[Message] | None) -> Message | None:
    try:
        return decode(payload, cls)
    except DecodeError:
        return None


def _field_diffs(a: Message, b: Message) -> dict[str, float]:
    """Max abs difference of every numeric field (arrays: over elements; shape change: inf)."""
    out: dict[str, float] = {}
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            xa, ya = np.asarray(x), np.asarray(y)
            if xa.shape != ya.shape:
                out[f.name] = math.inf
            elif xa.size and (xa.dtype.kind in "iuf") and (ya.dtype.kind in "iuf"):
                d = float(np.max(np.abs(xa.astype(np.float64) - ya.astype(np.float64))))
                if d > 0:
                    out[f.name] = d
        elif isinstance(x, bytes | bytearray):
            if x != y:
                out[f.name] = math.inf
        elif isinstance(x, int | float) and isinstance(y, int | float):
            d = abs(float(x) - float(y))
            if d > 0:
                out[f.name] = d
    return out


def compare_messages(suffix: str, ref: Sequence[bytes], new: Sequence[bytes]) -> TopicDiff:
    """Compare two runs' messages of one key, aligned by arrival order."""
    cls = message_class_for(suffix)
    diff = TopicDiff(suffix=suffix, n_ref=len(ref), n_new=len(new))
    for i, (a, b) in enumerate(zip(ref, new, strict=False)):
        diff.n_compared += 1
        if a == b:
            continue
        diff.n_differ += 1
        ma, mb = _decoded(a, cls), _decoded(b, cls)
        if ma is None or mb is None or type(ma) is not type(mb):
            fields = {"payload": math.inf}
        else:
            fields = _field_diffs(ma, mb)
        for k, v in fields.items():
            diff.max_abs[k] = max(diff.max_abs.get(k, 0.0), v)
        if diff.first_diff is None:
            diff.first_diff = {
                "index": i,
                "seq": header_seq(a),
                "t_s": header_time_s(a),
                "fields": sorted(fields),
            }
    return diff


def compare_recordings(
    ref: Recording, new: Recording, suffixes: Iterable[str] | None = None
) -> list[TopicDiff]:
    """Per data topic (or the given key suffixes): counts, first difference, max abs diffs."""
    if suffixes is None:
        present = set(ref.suffixes()) | set(new.suffixes())
        suffixes = [t.suffix for t in TOPICS.values() if t.suffix in present]
    out = []
    for s in suffixes:
        out.append(
            compare_messages(
                s, [m.data for m in ref.by_suffix(s)], [m.data for m in new.by_suffix(s)]
            )
        )
    return out


def diff_table(diffs: Sequence[TopicDiff]) -> str:
    """Human-readable comparison table."""
    lines = [f"  {'topic':<16} {'recorded':>9} {'new':>7}  {'first difference':<34} max |diff|"]
    for d in diffs:
        if d.identical:
            first, worst = "identical", "0"
        elif d.first_diff is None:
            first = f"count differs ({d.n_new - d.n_ref:+d})"
            worst = "-"
        else:
            fd = d.first_diff
            t = "?" if fd["t_s"] is None else f"{fd['t_s']:.3f}"
            first = f"#{fd['index']} (seq {fd['seq']}, t {t} s)"
            top = sorted(d.max_abs.items(), key=lambda kv: -kv[1])[:3]
            worst = ", ".join(f"{k} {v:.3g}" for k, v in top)
        lines.append(f"  {d.suffix:<16} {d.n_ref:>9} {d.n_new:>7}  {first:<34} {worst}")
    return "\n".join(lines)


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


@contextlib.contextmanager
def recording_run(
    path: Path | None, opts: RunOptions, metadata: dict[str, str] | None = None
) -> Iterator[RunOptions]:
    """``opts`` extended to record the run to ``path`` (unchanged when ``path`` is None).

    The recorder joins once every service is alive (``on_ready``) and, before the launcher
    stops anything, waits until it holds every message the last dones account for
    (``before_stop``); the file is finished on every exit path.
    """
    if path is None:
        yield opts
        return
    holder: list[Recorder] = []
    meta = dict(metadata or {})

    def on_ready(locator: str) -> None:
        rec = Recorder(path, (locator,), opts.prefix, opts.vehicle, metadata=meta)
        rec.start()
        holder.append(rec)
        if opts.on_ready is not None:
            opts.on_ready(locator)

    def before_stop() -> None:
        if opts.before_stop is not None:
            opts.before_stop()
        for rec in holder:
            rec.settle(3.0)

    try:
        yield dataclasses.replace(opts, on_ready=on_ready, before_stop=before_stop)
    finally:
        for rec in holder:
            rec.stop()
