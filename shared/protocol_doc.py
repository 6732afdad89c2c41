"""Generate the byte-layout tables of ``docs/protocol.md`` from the message classes.

``python -m shared.protocol_doc`` prints them; a test checks that the document contains exactly
this text, so the document cannot drift from the code.
"""

from __future__ import annotations

import struct

from shared.protocol import HEADER_SIZE, MESSAGE_TYPES, TOPICS, Message

_C_TYPES = {
    "B": "uint8", "H": "uint16", "I": "uint32", "Q": "uint64", "d": "float64",
    "<u4": "uint32", "<f8": "float64", "<i2": "int16", "<f4": "float32",
    "<u8": "uint64", "32s": "uint8[32]",
}

_TRAILERS = {
    "AcqBuffer": (
        "| 46 | samples | int16 or float32 (by `sample_type`) | n_channels x n_samples, "
        "channel-major: all of hydrophone 1, then 2, 3, 4 |"
    ),
    "DataChunk": "| 24 | data | uint8 | n_bytes bytes |",
    "OpticalFrames": (
        "| next | payload | uint8 | payload_bytes bytes: the frames with flags bit 0, in row "
        "order |"
    ),
}


def message_table(cls: type[Message]) -> str:
    """Markdown table of one message's body, offsets counted from the start of the message."""
    lines = [
        f"#### {cls.__name__} (type id {cls.TYPE_ID})",
        "",
        " ".join((cls.__doc__ or "").strip().split("\n\n")[0].split()).replace("``", "`"),
        "",
        "| offset | field | type | notes |",
        "|---|---|---|---|",
    ]
    off = HEADER_SIZE
    for name, code in cls.FIELDS:
        lines.append(f"| {off} | {name} | {_C_TYPES[code]} | |")
        off += struct.calcsize("<" + code)
    for name, dtype, shape in cls.ARRAYS:
        dims = " x ".join(str(s) for s in shape)
        where = str(off) if off >= 0 else "next"
        lines.append(f"| {where} | {name} | {_C_TYPES[dtype]}[{dims}] | row-major |")
        off = -1  # later offsets depend on the counts
    if cls.__name__ in _TRAILERS:
        lines.append(_TRAILERS[cls.__name__])
    lines.append("")
    lines.append(
        f"Fixed part: {HEADER_SIZE + cls._BODY.size} bytes"
        + (" plus the arrays." if cls.ARRAYS or cls.__name__ in _TRAILERS else ".")
    )
    return "\n".join(lines)


def topic_table() -> str:
    """Markdown table of every topic."""
    lines = [
        "| id | key (after `PREFIX/VEHICLE/`) | message | publisher | rate (Hz) | truth |",
        "|---|---|---|---|---|---|",
    ]
    for t in TOPICS.values():
        rate = f"{t.rate_hz:g}" if t.rate_hz else "on demand"
        lines.append(
            f"| {t.id} | `{t.suffix}` | {t.message.__name__} | {t.publisher} | {rate} | "
            f"{'yes' if t.truth else 'no'} |"
        )
    return "\n".join(lines)


def generated() -> str:
    """The generated part of docs/protocol.md (between its BEGIN/END GENERATED markers)."""
    parts = ["### Topics", "", topic_table(), "", "### Message bodies", ""]
    for cls in MESSAGE_TYPES.values():
        parts += [message_table(cls), ""]
    return "\n".join(parts).rstrip() + "\n"


if __name__ == "__main__":
    print(generated(), end="")
