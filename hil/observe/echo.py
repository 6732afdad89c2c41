"""`hil echo` and `hil pub`: decoded messages of one key, and hand-made messages for a device.

* :func:`resolve_key` turns ``fix``, ``loc/fix`` or ``hil/auv1/loc/fix`` (or a key expression
  with ``*``, e.g. ``clock/done/*``) into a full key expression of the run.
* :func:`message_dict` / :func:`format_block` / :func:`format_json` render a decoded message;
  an undecodable payload is shown with the decoder's reason, never dropped.
* :func:`build_message` makes a message from ``FIELD=VALUE`` pairs, validated as a receiver
  would (encode, then decode).
"""

from __future__ import annotations

import dataclasses
import fnmatch
import json
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hil.observe.mcap import read_mcap
from hil.observe.wire import message_class_for, split_key
from shared.protocol import TOPICS, DataChunk, DecodeError, Message, Topic, decode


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
