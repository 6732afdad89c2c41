"""`hil echo` and `hil pub`: decoded messages of one key, and hand-made messages for a device.

* :func:`resolve_key` turns ``fix``, ``loc/fix`` or ``hil/auv1/loc/fix`` (or a key expression
  with ``*``, e.g. ``clock/done/*``) into a full key expression of the run.
* :func:`message_dict` / :func:`format_block` / :func:`format_json` render a decoded message;
  an undecodable payload is shown with the decoder's reason, never dropped.
* :func:`build_message` makes a message from ``FIELD=VALUE`` pairs, validated as a receiver
  would (encode, then decode).
* :func:`last_on_topic` / :func:`last_from_owner` learn where a topic's numbering stands, so
  that ``hil pub`` continues it (a receiver refuses numbers far from the newest it took,
  ``seq_window`` in shared/plausibility.py); :func:`statuses` and :func:`refusals` compare
  the receivers' status counters before and after publishing.
* :func:`suggest_topic` names the topic nearest to a misspelled one.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import json
import math
import queue
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hil.observe.mcap import read_mcap
from hil.observe.wire import header_seq, header_time_s, message_class_for, split_key
from shared.protocol import TOPICS, DataChunk, DecodeError, Message, Topic, decode

if TYPE_CHECKING:
    import zenoh


def topic_for(ref: str) -> Topic | None:
    """The protocol topic named by ``ref`` (name ``fix``, suffix ``loc/fix`` or a full key)."""
    for t in TOPICS.values():
        if ref in (t.name, t.suffix) or ref.endswith("/" + t.suffix):
            return t
    return None


def resolve_key(ref: str, prefix: str, vehicle: str) -> str:
    """Full key expression of ``ref`` in the run ``prefix/vehicle``."""
    t = topic_for(ref)
    if t is not None and "*" not in ref:
        return t.key(prefix, vehicle)
    base = f"{prefix}/{vehicle}/"
    return ref if ref.startswith(base) else base + ref


OTHER_KEYS = ("clock/done/", "alive/", "status/", "control/")
"""Key suffixes (after ``PREFIX/VEHICLE/``) that carry no data topic but are keys of a run
all the same: dones, liveliness tokens, status and control queryables."""


def unknown_ref(ref: str, prefix: str, vehicle: str) -> bool:
    """Whether ``ref`` names nothing of a run: not a topic (by name, suffix or full key), not
    an expression with ``*``, and not one of the :data:`OTHER_KEYS`."""
    if "*" in ref or topic_for(ref) is not None:
        return False
    base = f"{prefix}/{vehicle}/"
    suffix = ref[len(base) :] if ref.startswith(base) else ref
    if suffix.startswith("shadow/"):  # a shadow twin's outputs: PREFIX/VEHICLE/shadow/SUFFIX
        suffix = suffix[len("shadow/") :]
    return not suffix.startswith(OTHER_KEYS)


def suggest_topic(ref: str) -> str | None:
    """The topic name or key suffix nearest to ``ref`` (:func:`difflib.get_close_matches`
    over every topic's name and suffix), None when none is close."""
    import difflib

    words = [w for t in TOPICS.values() for w in (t.name, t.suffix)]
    tail = ref.rsplit("/", 2)
    # A full key is compared by its last one or two chunks, the part a suffix has.
    candidates = [ref, "/".join(tail[-2:])] if "/" in ref else [ref]
    for c in candidates:
        close = difflib.get_close_matches(c, words, n=1, cutoff=0.6)
        if close:
            return close[0]
    return None


def key_matches(expr: str, key: str) -> bool:
    """Whether ``key`` matches the key expression ``expr`` (``*`` one chunk, ``**`` any)."""
    if "*" not in expr:
        return key == expr
    pattern = expr.replace("**", "\x00").replace("*", "[!/]*").replace("\x00", "*")
    return fnmatch.fnmatchcase(key, pattern)


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, bytes | bytearray):
        return bytes(v).hex()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, np.generic):
        return v.item()
    return v


def message_dict(msg: Message) -> dict[str, Any]:
    """Every field of ``msg`` as plain JSON values (arrays as nested lists, bytes as hex)."""
    return {f.name: _plain(getattr(msg, f.name)) for f in dataclasses.fields(msg)}


def decode_any(key: str, payload: bytes) -> tuple[Message | None, str]:
    """The decoded message on ``key`` and ``""``, or None and the decoder's reason."""
    _p, _v, suffix = split_key(key)
    try:
        return decode(payload, message_class_for(suffix)), ""
    except DecodeError as exc:
        return None, str(exc)


def _short(v: Any) -> str:
    if isinstance(v, np.ndarray):
        flat = v.ravel()
        head = ", ".join(f"{x:.4g}" for x in flat[:6])
        more = ", ..." if flat.size > 6 else ""
        return f"{v.dtype}{list(v.shape)} [{head}{more}]"
    if isinstance(v, bytes | bytearray):
        return f"{len(v)} bytes {bytes(v[:16]).hex()}{'...' if len(v) > 16 else ''}"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def format_block(key: str, payload: bytes) -> str:
    """One readable block: the key, type, seq and time, then one field a line."""
    msg, err = decode_any(key, payload)
    if msg is None:
        return f"{key}  UNDECODABLE ({len(payload)} bytes): {err}\n"
    lines = [f"{key}  {type(msg).__name__}  seq {msg.seq}  t {msg.t_s:.3f} s"]
    for f in dataclasses.fields(msg):
        if f.name in ("seq", "t_s"):
            continue
        lines.append(f"  {f.name}: {_short(getattr(msg, f.name))}")
    return "\n".join(lines) + "\n"


def format_json(key: str, payload: bytes) -> str:
    """One JSON line: ``key``, ``type`` and the fields (or ``error`` and ``size``)."""
    msg, err = decode_any(key, payload)
    if msg is None:
        return json.dumps({"key": key, "error": err, "size": len(payload)})
    return json.dumps({"key": key, "type": type(msg).__name__, **message_dict(msg)})


def recorded(path: Path, expr: str) -> Iterator[tuple[str, bytes]]:
    """``(key, payload)`` of a recording's raw messages whose key matches ``expr``."""
    for m in read_mcap(path).messages:
        if key_matches(expr, m.key):
            yield m.key, m.data


# ---------------------------------------------------------------------------------------------
# pub


def _value(text: str, current: Any, name: str) -> Any:
    if isinstance(current, bytes | bytearray):
        return text.encode("utf-8")
    if isinstance(current, np.ndarray):
        try:
            arr = np.asarray(json.loads(text), dtype=current.dtype)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{name}: {text!r} is not a JSON array of numbers ({exc})") from None
        return arr
    try:
        if isinstance(current, bool | int) and not isinstance(current, float):
            return int(text, 0)
        return float(text)
    except ValueError:
        kind = "an integer" if isinstance(current, int) else "a number"
        raise ValueError(f"{name}: {text!r} is not {kind}") from None


def build_message(topic: Topic, assignments: Sequence[str], seq: int, t_s: float) -> Message:
    """A validated ``topic.message`` from ``FIELD=VALUE`` strings (other fields: defaults).

    ``seq`` and ``t_s`` are used unless assigned. A ``DataChunk``'s ``n_bytes`` follows its
    ``data``. Raises ValueError naming the field on an unknown field, a bad value, or a message
    a receiver would reject.
    """
    cls = topic.message
    base = cls(seq=seq, t_s=t_s)
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(cls)}
    changes: dict[str, Any] = {}
    for item in assignments:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep:
            raise ValueError(f"{item!r}: expected FIELD=VALUE")
        if name not in fields:
            raise ValueError(f"{cls.__name__} has no field {name!r}; fields: {', '.join(fields)}")
        changes[name] = _value(text.strip(), fields[name], name)
    if cls is DataChunk and "data" in changes and "n_bytes" not in changes:
        changes["n_bytes"] = len(changes["data"])
    msg = dataclasses.replace(base, **changes)
    try:
        decode(msg.encode(), cls)  # what a receiver would do with it
    except (DecodeError, ValueError) as exc:
        raise ValueError(f"a receiver would reject this {cls.__name__}: {exc}") from None
    return msg


# ---------------------------------------------------------------------------------------------
# pub: where a topic's numbering stands, and what its receivers made of ours


@dataclass(frozen=True)
class LastSeen:
    """The newest header of a topic known before publishing into it: ``seq`` and ``t_s``
    (None when only the count is known), and where they came from (for the user)."""

    seq: int
    t_s: float | None
    source: str


def last_on_topic(session: zenoh.Session, key: str, listen_s: float) -> LastSeen | None:
    """The highest header seq (and its time) heard on ``key`` within ``listen_s``; None when
    nothing decodable arrived. Stops 0.2 s after the first message: a receiver accepts up to
    :data:`shared.plausibility.SEQ_BACK_WINDOW` behind its newest, so "about the last" is
    enough, and a 20 Hz topic need not hold the tool for the whole window."""
    got: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    sub = session.declare_subscriber(key, lambda s: got.put(s.payload.to_bytes()))
    best: tuple[int, float] | None = None
    deadline = time.monotonic() + listen_s
    try:
        while (left := deadline - time.monotonic()) > 0:
            try:
                payload = got.get(timeout=left)
            except queue.Empty:
                break
            t_s = header_time_s(payload)
            if t_s is None:
                continue  # not a message of the protocol: says nothing of the numbering
            seq = header_seq(payload)
            if best is None:
                deadline = min(deadline, time.monotonic() + 0.2)
            if best is None or seq > best[0]:
                best = (seq, t_s)
    finally:
        sub.undeclare()
    return None if best is None else LastSeen(best[0], best[1], f"heard on {key}")


def last_from_owner(status: Mapping[str, Any] | None, topic: Topic) -> LastSeen | None:
    """The owner's own account of ``topic`` in its status answer: its fault layer's
    ``last_seq`` for the topic, else how many it has published (an emulated service numbers a
    topic 1, 2, 3, ..., so the count is the last number when nothing was dropped)."""
    if not status:
        return None
    faults = status.get("faults")
    entry = faults.get(topic.name) if isinstance(faults, Mapping) else None
    if isinstance(entry, Mapping) and isinstance(entry.get("last_seq"), int):
        return LastSeen(int(entry["last_seq"]), None, f"{topic.publisher}'s status (faults)")
    published = status.get("published_by_topic")
    n = published.get(topic.name) if isinstance(published, Mapping) else None
    if isinstance(n, int) and n > 0:
        return LastSeen(n, None, f"{topic.publisher}'s status (published)")
    return None


@dataclass(frozen=True)
class TopicCounts:
    """One service's counters of one topic (its status answer)."""

    received: int
    rejected: int
    reasons: dict[str, int]


def statuses(session: zenoh.Session, base: str, timeout_s: float) -> dict[str, dict[str, Any]]:
    """Every service's status answer under ``base`` (``PREFIX/VEHICLE``), checked as the
    launcher checks them (a field of the wrong type is dropped); by service name."""
    # Imported here: `hil echo --recording` needs neither Zenoh nor the status checks.
    from hil.harness.status import MAX_TEXT, check_status
    from shared.bus import query_json

    out: dict[str, dict[str, Any]] = {}
    for reply in query_json(session, f"{base}/status/*", timeout_s):
        who = reply.get("name")
        if not isinstance(who, str) or len(who) > MAX_TEXT or "error" in reply:
            continue  # a refusal (no valid MAC) or an answer that does not name itself
        out[who] = dict(check_status(who, reply)[0])
    return out


def topic_counts(status: Mapping[str, Any], topic_name: str) -> TopicCounts:
    """What ``status`` says of ``topic_name``: received, refused, and refusals by reason (the
    reasons are the service's totals over every input: a status has no reasons per topic)."""

    def count_in(field: str) -> int:
        m = status.get(field)
        v = m.get(topic_name, 0) if isinstance(m, Mapping) else 0
        return int(v) if isinstance(v, int) else 0

    reasons = status.get("reject_reasons")
    by_code = {str(k): int(v) for k, v in reasons.items()} if isinstance(reasons, Mapping) else {}
    return TopicCounts(count_in("received_by_topic"), count_in("rejected_by_topic"), by_code)


@dataclass(frozen=True)
class Refused:
    """How many of the messages a receiver refused while we published, and why."""

    service: str
    n: int
    reasons: dict[str, int]

    def describe(self, sent: int) -> str:
        why = ", ".join(f"{code} {k}" if k != self.n else code for code, k in self.reasons.items())
        return f"{self.n} of {sent} refused by {self.service}" + (f" ({why})" if why else "")


def refusals(
    before: Mapping[str, Mapping[str, Any]], after: Mapping[str, Mapping[str, Any]], topic: Topic
) -> tuple[list[str], list[Refused]]:
    """The receivers of ``topic`` (services whose status counts it, received or refused) and
    those that refused some between ``before`` and ``after`` (status answers by service).

    A receiver's counters also move with the owner's own messages sent meanwhile: a refusal
    of those is counted here too (the owner's are normally taken), and nothing is said of
    how many of ours were taken, since the owner's fill the same counter."""
    receivers: list[str] = []
    out: list[Refused] = []
    for name in sorted(after):
        if name == topic.publisher:
            continue
        a = topic_counts(after[name], topic.name)
        b = topic_counts(before.get(name, {}), topic.name)
        if a.received == a.rejected == 0:
            continue  # not a reader of this topic
        receivers.append(name)
        n = a.rejected - b.rejected
        if n > 0:
            reasons = {
                code: k - b.reasons.get(code, 0)
                for code, k in sorted(a.reasons.items())
                if k > b.reasons.get(code, 0)
            }
            out.append(Refused(name, n, reasons))
    return receivers, out
