"""Raw payloads and keys, read without decoding the message: the key's parts, the message
type a key carries, and the header's time and sequence number (``docs/protocol.md``).

Used by every tool that sees the wire as it is (``hil monitor``, ``hil echo``, the recorder,
replay), where a payload may be damaged or of a type this build does not know.
"""

from __future__ import annotations

import math

from shared.protocol import HEADER, HEADER_SIZE, MAGIC, TOPICS, Done, Message

_BY_SUFFIX: dict[str, type[Message]] = {t.suffix: t.message for t in TOPICS.values()}
DONE_PREFIX = "clock/done/"
"""Key suffix of the services' dones, before the service name."""

def split_key(key: str) -> tuple[str, str, str]:
    """``prefix/vehicle/suffix`` -> its three parts (suffix may contain slashes)."""
    parts = key.split("/", 2)
    if len(parts) < 3:
        return "", "", key
    return parts[0], parts[1], parts[2]


def message_class_for(suffix: str) -> type[Message] | None:
    """The message type a key suffix carries (``acq/buffer`` -> AcqBuffer), if it is known."""
    if suffix.startswith(DONE_PREFIX):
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
