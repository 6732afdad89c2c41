"""Generate ``docs/hil_protocol.h``, the wire protocol as a C header, from the message classes.

``python -m shared.c_header`` writes the header; ``python -m shared.c_header --check`` exits 1
when the committed file differs from what the code generates (``tests/test_c_header.py`` checks
the same and compiles C programs against it that must agree byte for byte with
:meth:`shared.protocol.Message.encode`).

The header holds, for a firmware engineer who has nothing but it and a Zenoh library: the
constants, type ids, codes and topic keys; one ``#pragma pack(1)`` struct per message for its
fixed part (header and fixed fields) with ``_Static_assert`` on its size and every offset;
little-endian ``hil_put_*``/``hil_get_*`` helpers and per-message ``pack``/``unpack`` functions
that work on any host; and offset/size macros for the variable parts (the arrays, then the
tail), which follow the fixed part unaligned and so are read element by element.

A message's arrays are declared in ``ARRAYS``; its tail (bytes after the arrays, written by an
``encode`` override and read by ``shared.protocol._decode_tail``) is not declared anywhere in
``shared.protocol``, so :data:`TAILS` states it here, and :func:`layout` refuses a message
class that overrides ``encode`` without an entry (a new tail must be described, not guessed).
"""

from __future__ import annotations

import argparse
import enum
import inspect
import math
import re
import struct
import sys
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np

from shared import protocol
from shared.bus import MAX_MESSAGE_BYTES, BusConfig
from shared.protocol import (
    HEADER,
    HEADER_SIZE,
    MAGIC,
    MESSAGE_TYPES,
    TOPICS,
    AcqBuffer,
    DataChunk,
    Message,
    OpticalFrames,
    alive_key,
    control_key,
    done_key,
    run_key,
    status_key,
)

HEADER_PATH = Path(__file__).resolve().parents[1] / "docs" / "hil_protocol.h"


@dataclass(frozen=True)
class Scalar:
    """A C scalar type: its name, the suffix of its ``hil_put_*``/``hil_get_*`` helpers, size."""

    ctype: str
    helper: str
    size: int


U8 = Scalar("uint8_t", "u8", 1)
I8 = Scalar("int8_t", "i8", 1)
U16 = Scalar("uint16_t", "u16", 2)
I16 = Scalar("int16_t", "i16", 2)
U32 = Scalar("uint32_t", "u32", 4)
I32 = Scalar("int32_t", "i32", 4)
U64 = Scalar("uint64_t", "u64", 8)
I64 = Scalar("int64_t", "i64", 8)
F32 = Scalar("float", "f32", 4)
F64 = Scalar("double", "f64", 8)
SCALARS = (U8, I8, U16, I16, U32, I32, U64, I64, F32, F64)

# struct codes of the fixed fields ("<" order, so no padding) and numpy dtypes of the arrays
_BY_CODE = MappingProxyType(
    dict(zip("B?bHhIiQqfd", (U8, U8, I8, U16, I16, U32, I32, U64, I64, F32, F64), strict=True))
)
_BY_DTYPE = MappingProxyType(  # numpy dtype.str: "<u4", "|u1", ...
    {f"{'|' if s.size == 1 else '<'}{s.helper[0]}{s.size}": s for s in SCALARS}
)
_BYTES_CODE = re.compile(r"^(\d+)s$")

# The header's fields; the generator checks them against shared.protocol.HEADER's format.
_HEADER_FIELDS = (("magic", "2s"), ("version", "B"), ("type", "B"), ("seq", "I"), ("t_s", "d"))

_C_KEYWORDS_TEXT = """auto break case char const continue default do double else enum extern float
for goto if inline int long register restrict return short signed sizeof static struct switch
typedef union unsigned void volatile while"""
_C_KEYWORDS = frozenset(_C_KEYWORDS_TEXT.split())


@dataclass(frozen=True)
class Tail:
    """The bytes after a message's arrays, up to the end of the payload.

    ``counts`` are the fixed fields whose product is the number of elements; the element type
    is ``dtype``, or, when ``selector`` names a fixed field, ``dtypes[value of selector]``.
    """

    name: str
    counts: tuple[str, ...]
    doc: str
    dtype: str = "|u1"
    selector: str | None = None
    dtypes: tuple[tuple[int, str], ...] = ()

    def dtype_of(self, selector_value: int | None = None) -> str:
        """The numpy dtype of an element (for the selector's value when there is a selector)."""
        if self.selector is None:
            return self.dtype
        if selector_value is None:
            raise ValueError(f"tail {self.name}: the element type depends on {self.selector}")
        return dict(self.dtypes)[selector_value]

    def element(self, selector_value: int | None = None) -> Scalar:
        """The C element type (for the selector's value when there is a selector)."""
        return _dtype_scalar(self.dtype_of(selector_value))


TAILS: MappingProxyType[type[Message], Tail] = MappingProxyType(
    {
        AcqBuffer: Tail(
            "samples",
            ("n_channels", "n_samples"),
            "channel-major: all n_samples of channel 1, then of channel 2, and so on",
            selector="sample_type",
            # the codec's own table, so that the header cannot name another sample type
            dtypes=tuple((int(k), v.str) for k, v in protocol._SAMPLE_DTYPE.items()),
        ),
        DataChunk: Tail("data", ("n_bytes",), "the chunk's bytes"),
        OpticalFrames: Tail(
            "payload",
            ("payload_bytes",),
            "the payloads of the frames whose flags have FRAME_FLAG_PAYLOAD, in row order",
        ),
    }
)
"""Every message with bytes after its arrays (see the module docstring)."""


@dataclass(frozen=True)
class Field:
    """A fixed field: its C type (``length`` > 0: a ``uint8_t[length]`` byte string)."""

    name: str
    code: str
    offset: int
    scalar: Scalar
    length: int = 0

    @property
    def size(self) -> int:
        return self.length or self.scalar.size


@dataclass(frozen=True)
class Array:
    """A declared array; ``shape`` items that are strings name count fields."""

    name: str
    dtype: str
    shape: tuple[str | int, ...]
    scalar: Scalar


@dataclass(frozen=True)
class Layout:
    """How one message class is laid out on the wire, with the C names the header uses."""

    cls: type[Message]
    fields: tuple[Field, ...]
    arrays: tuple[Array, ...]
    tail: Tail | None
    params: tuple[str, ...]
    """The fixed fields the sizes of the variable parts depend on, in field order."""

    @property
    def snake(self) -> str:
        return re.sub(r"(?<!^)(?=[A-Z])", "_", self.cls.__name__).lower()

    @property
    def struct_name(self) -> str:
        return f"hil_{self.snake}_t"

    @property
    def macro(self) -> str:
        return f"HIL_{self.snake.upper()}"

    @property
    def fixed_size(self) -> int:
        return HEADER_SIZE + self.cls._BODY.size

    @property
    def variable(self) -> bool:
        return bool(self.arrays) or self.tail is not None

    def call(self, args: Sequence[str] | None = None) -> str:
        """``(p1, p2)`` for a size macro, with ``args`` in place of the parameter names."""
        if not self.params:
            return ""
        return "(" + ", ".join(args if args is not None else self.params) + ")"


def _dtype_scalar(spec: str) -> Scalar:
    key = np.dtype(spec).str
    if key not in _BY_DTYPE:
        raise ValueError(f"dtype {spec!r} has no little-endian C type in shared.c_header")
    return _BY_DTYPE[key]


def _field(name: str, code: str, offset: int) -> Field:
    if name in _C_KEYWORDS:
        raise ValueError(f"field {name!r} is a C keyword")
    match = _BYTES_CODE.match(code)
    if match:
        return Field(name, code, offset, U8, int(match.group(1)))
    if code not in _BY_CODE:
        raise ValueError(f"struct code {code!r} of field {name!r} has no C type")
    return Field(name, code, offset, _BY_CODE[code])


def _fields(pairs: Sequence[tuple[str, str]], start: int) -> tuple[Field, ...]:
    out = []
    offset = start
    for name, code in pairs:
        out.append(_field(name, code, offset))
        offset += struct.calcsize("<" + code)  # "<": packed, as the codec packs them
    return tuple(out)


def header_fields() -> tuple[Field, ...]:
    """The 16-byte header's fields, checked against :data:`shared.protocol.HEADER`."""
    if "<" + "".join(code for _, code in _HEADER_FIELDS) != HEADER.format:
        raise ValueError(f"shared.protocol.HEADER is {HEADER.format!r}: update _HEADER_FIELDS")
    return _fields(_HEADER_FIELDS, 0)


def layout(cls: type[Message]) -> Layout:
    """The wire layout of ``cls``.

    Raises
    ------
    ValueError
        When a field or dtype has no C type, a shape names no count field, or ``cls`` writes a
        tail (overrides ``encode``) that :data:`TAILS` does not describe.
    """
    fields = _fields(cls.FIELDS, HEADER_SIZE)
    if any(f.name == "header" for f in fields):
        raise ValueError(f"{cls.__name__}: a field named header clashes with the struct's header")
    if sum(f.size for f in fields) != cls._BODY.size:
        raise ValueError(f"{cls.__name__}: field sizes do not add up to its body")
    integer = {f.name for f in fields if not f.length and f.scalar not in (F32, F64)}
    arrays = tuple(Array(n, d, tuple(s), _dtype_scalar(d)) for n, d, s in cls.ARRAYS)
    tail = TAILS.get(cls)
    if tail is None and cls.encode is not Message.encode:
        raise ValueError(f"{cls.__name__} overrides encode: describe its tail in TAILS")
    used = [s for a in arrays for s in a.shape if isinstance(s, str)]
    if tail is not None:
        used += [*tail.counts, *([tail.selector] if tail.selector else [])]
    for name in used:
        if name not in integer:
            raise ValueError(f"{cls.__name__}: {name!r} is not an integer field")
    params = tuple(f.name for f in fields if f.name in used)
    return Layout(cls, fields, arrays, tail, params)


# ---------------------------------------------------------------------------------------------
# Text


def _comment(text: str, indent: str = "", width: int = 96) -> list[str]:
    """A C block comment of ``text`` (paragraphs split on blank lines)."""
    text = text.replace("``", "`").replace("*/", "* /").replace("/*", "/ *")
    lines = [f"{indent}/*"]
    for i, para in enumerate(text.strip().split("\n\n")):
        if i:
            lines.append(f"{indent} *")
        lines += textwrap.wrap(
            " ".join(para.split()),
            width,
            initial_indent=f"{indent} * ",
            subsequent_indent=f"{indent} * ",
            break_on_hyphens=False,
        )
    lines.append(f"{indent} */")
    return lines


def _define(name: str, value: str, note: str = "") -> str:
    line = f"#define {name} {value}"
    if len(line) > 96:  # a long one is continued on the next line, its note above it
        line = f"#define {name} \\\n    {value}"
        return f"/* {note} */\n{line}" if note else line
    if not note:
        return line
    padded = f"{line:<56} /* {note} */"
    return padded if len(padded) <= 100 else f"{line} /* {note} */"


_PREAMBLE = """\
hil_protocol.h: the wire protocol of the AUV hardware-in-the-loop emulator, for C devices.

GENERATED by `python -m shared.c_header` from shared/protocol.py: do not edit; regenerate.
tests/test_c_header.py compiles programs against it that must agree byte for byte with the
Python codec. Prose, validation rules and units: docs/protocol.md.

Byte order: every number on the wire is LITTLE-ENDIAN, floats are IEEE-754 (binary64 `double`
unless stated), and there is NO padding anywhere. A message is one Zenoh payload: the 16-byte
header, the fixed fields of its type, then its variable parts (arrays, then a tail), nothing
after.

The structs below are the fixed parts, `#pragma pack(push, 1)`, members in host byte order.
`hil_<msg>_pack` / `hil_<msg>_unpack` convert between a struct and wire bytes on any host (they
use the hil_put_* / hil_get_* helpers, byte by byte). On a little-endian host (x86, ARM and
RISC-V as usually configured: HIL_HOST_LITTLE_ENDIAN is 1) a plain memcpy between the struct and
the bytes does the same. Nothing is aligned: fixed fields sit at odd offsets too (Fix's doubles
start at 23), so use the members themselves, never a pointer to one; the variable parts follow
the fixed part, so read and write their elements with the helpers (or memcpy), never through a
cast pointer (unaligned access faults on many MCUs). Requires C11 (_Static_assert) and 8-byte
IEEE-754 doubles."""


def _preamble() -> list[str]:
    return [
        *_comment(_PREAMBLE, width=96),
        "#ifndef HIL_PROTOCOL_H",
        "#define HIL_PROTOCOL_H",
        "",
        "#include <stddef.h>",
        "#include <stdint.h>",
        "#include <string.h>",
        "",
        "/* Override with -DHIL_HOST_LITTLE_ENDIAN=0/1 where the compiler does not say. */",
        "#ifndef HIL_HOST_LITTLE_ENDIAN",
        "#if defined(__BYTE_ORDER__) && defined(__ORDER_LITTLE_ENDIAN__)",
        "#define HIL_HOST_LITTLE_ENDIAN (__BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__)",
        "#else",
        "#define HIL_HOST_LITTLE_ENDIAN 0 /* unknown: only the pack/unpack functions are safe */",
        "#endif",
        "#endif",
        "",
        '_Static_assert(sizeof(double) == 8, "the wire carries 8-byte IEEE-754 doubles");',
        '_Static_assert(sizeof(float) == 4, "the wire carries 4-byte IEEE-754 floats");',
    ]


def _module_ints() -> list[tuple[str, int]]:
    """The protocol's integer constants (upper-case module globals, enums excluded)."""
    out = []
    for name, value in vars(protocol).items():
        if name.isupper() and type(value) is int and name != "HEADER_SIZE":
            out.append((name, value))
    return out


def _constants() -> list[str]:
    lines = ["", "/* ---- Constants ---- */", ""]
    lines.append(_define("HIL_PROTOCOL_VERSION", f"{protocol.PROTOCOL_VERSION}u", "header byte 2"))
    lines.append(_define("HIL_MAGIC", '"' + MAGIC.decode("ascii") + '"', "header bytes 0-1"))
    for i, b in enumerate(MAGIC):
        lines.append(_define(f"HIL_MAGIC_{i}", f"0x{b:02X}u"))
    lines.append(_define("HIL_HEADER_SIZE", f"{HEADER_SIZE}u"))
    lines.append(
        _define("HIL_MAX_MESSAGE_BYTES", f"{MAX_MESSAGE_BYTES}u", "a receiving link drops more")
    )
    notes = {
        "MAX_TRACK": "upper bound of the first count of every array",
        "MAX_CHANNELS": "AcqBuffer.n_channels <=",
        "MAX_SAMPLES": "AcqBuffer.n_samples <=",
        "MAX_CHUNK_BYTES": "DataChunk.n_bytes <=",
        "FLAG_CLIPPED": "AcqBuffer.flags bit: the ADC clipped",
        "MAX_FRAMES": "OpticalFrames.n_frames <=",
        "MAX_FRAME_PAYLOAD_BYTES": "a frame's n_bytes, TransferInfo.frame_bytes <=",
        "FRAME_FLAG_PAYLOAD": "OpticalFrames frames[i][3] bit: payload follows",
        "TRANSFER_FILE": "TransferInfo.kind",
        "TRANSFER_SYNTHETIC": "TransferInfo.kind",
        "ACK_OPEN": "FrameAck entries[i][2]",
        "ACK_VERIFIED": "FrameAck entries[i][2]",
        "ACK_FAILED": "FrameAck entries[i][2]",
    }
    for name, value in _module_ints():
        if name != "PROTOCOL_VERSION":
            lines.append(_define(f"HIL_{name}", f"{value}u", notes.get(name, "")))
    return lines


def _enums() -> list[str]:
    lines = ["", "/* ---- Codes ---- */"]
    for name, value in vars(protocol).items():
        if (
            isinstance(value, type)
            and issubclass(value, enum.IntEnum)
            and value.__module__ == protocol.__name__
        ):
            prefix = "HIL_" + re.sub(r"(?<!^)(?=[A-Z])", "_", name).upper()
            lines += ["", *_comment(f"{name}: {inspect.getdoc(value) or ''}")]
            lines += [_define(f"{prefix}_{m.name}", str(int(m))) for m in value]
    return lines


def _topics(layouts: dict[type[Message], Layout]) -> list[str]:
    cfg = BusConfig()
    lines = ["", "/* ---- Type ids (header byte 3) ---- */", ""]
    lines += [_define(f"{lay.macro}_TYPE_ID", f"{tid}u") for tid, lay in _by_id(layouts)]
    lines += [
        "",
        *_comment(
            "Topics: a key is PREFIX/VEHICLE/KEY (one chunk each for PREFIX and VEHICLE), e.g. "
            f"HIL_KEY(HIL_DEFAULT_PREFIX, HIL_DEFAULT_VEHICLE, HIL_TOPIC_BUFFER_KEY) = "
            f'"{TOPICS["buffer"].key(cfg.prefix, cfg.vehicle)}". _ID is the topic id a Done '
            "counts it under; _TYPE_ID the message it carries."
        ),
        _define("HIL_DEFAULT_PREFIX", f'"{cfg.prefix}"'),
        _define("HIL_DEFAULT_VEHICLE", f'"{cfg.vehicle}"'),
        _define("HIL_KEY(prefix, vehicle, key)", 'prefix "/" vehicle "/" key', "literals"),
    ]
    for t in TOPICS.values():
        m = f"HIL_TOPIC_{t.name.upper()}"
        rate = f"{t.rate_hz:g} Hz" if t.rate_hz else "on demand"
        truth = ", truth" if t.truth else ""
        lines += [
            "",
            _define(f"{m}_ID", f"{t.id}u", f"{t.message.__name__}: {t.publisher}, {rate}{truth}"),
            _define(f"{m}_KEY", f'"{t.suffix}"'),
            _define(f"{m}_TYPE_ID", f"{layouts[t.message].macro}_TYPE_ID"),
        ]
    lines += [
        "",
        "/* Keys outside the topic table: printf formats of PREFIX, VEHICLE, NAME. */",
        _define("HIL_DONE_KEY_FMT", f'"{done_key("%s", "%s", "%s")}"', "Done of service NAME"),
        _define("HIL_ALIVE_KEY_FMT", f'"{alive_key("%s", "%s", "%s")}"', "liveliness token"),
        _define("HIL_RUN_KEY_FMT", f'"{run_key("%s", "%s")}"', "the harness's run token"),
        _define("HIL_STATUS_KEY_FMT", f'"{status_key("%s", "%s", "%s")}"', "JSON status query"),
        _define("HIL_CONTROL_KEY_FMT", f'"{control_key("%s", "%s", "%s")}"', "run control"),
    ]
    return lines


def _by_id(layouts: dict[type[Message], Layout]) -> list[tuple[int, Layout]]:
    return [(tid, layouts[cls]) for tid, cls in MESSAGE_TYPES.items()]


_HELPERS = """
/* ---- Little-endian helpers: correct on any host, no alignment needed ---- */

static inline void hil_put_u8(uint8_t *p, uint8_t v) { p[0] = v; }
static inline void hil_put_u16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}
static inline void hil_put_u32(uint8_t *p, uint32_t v) {
    for (unsigned i = 0; i < 4u; ++i) p[i] = (uint8_t)((v >> (8u * i)) & 0xFFu);
}
static inline void hil_put_u64(uint8_t *p, uint64_t v) {
    for (unsigned i = 0; i < 8u; ++i) p[i] = (uint8_t)((v >> (8u * i)) & 0xFFu);
}
static inline uint8_t hil_get_u8(const uint8_t *p) { return p[0]; }
static inline uint16_t hil_get_u16(const uint8_t *p) {
    return (uint16_t)((unsigned)p[0] | ((unsigned)p[1] << 8));
}
static inline uint32_t hil_get_u32(const uint8_t *p) {
    uint32_t v = 0;
    for (unsigned i = 0; i < 4u; ++i) v |= (uint32_t)p[i] << (8u * i);
    return v;
}
static inline uint64_t hil_get_u64(const uint8_t *p) {
    uint64_t v = 0;
    for (unsigned i = 0; i < 8u; ++i) v |= (uint64_t)p[i] << (8u * i);
    return v;
}
/* Signed and floating types go through memcpy: the bit pattern, without conversion. */
static inline void hil_put_i8(uint8_t *p, int8_t v) { memcpy(p, &v, 1); }
static inline int8_t hil_get_i8(const uint8_t *p) {
    int8_t v;
    memcpy(&v, p, 1);
    return v;
}
static inline void hil_put_i16(uint8_t *p, int16_t v) {
    uint16_t u;
    memcpy(&u, &v, 2);
    hil_put_u16(p, u);
}
static inline int16_t hil_get_i16(const uint8_t *p) {
    uint16_t u = hil_get_u16(p);
    int16_t v;
    memcpy(&v, &u, 2);
    return v;
}
static inline void hil_put_i32(uint8_t *p, int32_t v) {
    uint32_t u;
    memcpy(&u, &v, 4);
    hil_put_u32(p, u);
}
static inline int32_t hil_get_i32(const uint8_t *p) {
    uint32_t u = hil_get_u32(p);
    int32_t v;
    memcpy(&v, &u, 4);
    return v;
}
static inline void hil_put_i64(uint8_t *p, int64_t v) {
    uint64_t u;
    memcpy(&u, &v, 8);
    hil_put_u64(p, u);
}
static inline int64_t hil_get_i64(const uint8_t *p) {
    uint64_t u = hil_get_u64(p);
    int64_t v;
    memcpy(&v, &u, 8);
    return v;
}
static inline void hil_put_f32(uint8_t *p, float v) {
    uint32_t u;
    memcpy(&u, &v, 4);
    hil_put_u32(p, u);
}
static inline float hil_get_f32(const uint8_t *p) {
    uint32_t u = hil_get_u32(p);
    float v;
    memcpy(&v, &u, 4);
    return v;
}
static inline void hil_put_f64(uint8_t *p, double v) {
    uint64_t u;
    memcpy(&u, &v, 8);
    hil_put_u64(p, u);
}
static inline double hil_get_f64(const uint8_t *p) {
    uint64_t u = hil_get_u64(p);
    double v;
    memcpy(&v, &u, 8);
    return v;
}
"""


def _assert(condition: str, message: str) -> str:
    line = f'_Static_assert({condition}, "{message}");'
    if len(line) <= 100:
        return line
    return f'_Static_assert({condition},\n               "{message}");'


def _member(f: Field) -> str:
    decl = f"    {f.scalar.ctype} {f.name}" + (f"[{f.length}]" if f.length else "") + ";"
    return f"{decl:<40} /* offset {f.offset} */"


def _put(f: Field, src: str, dst: str) -> str:
    if f.length:
        return f"    memcpy({dst} + {f.offset}, {src}{f.name}, {f.length});"
    return f"    hil_put_{f.scalar.helper}({dst} + {f.offset}, {src}{f.name});"


def _get(f: Field, src: str, dst: str) -> str:
    at = f"{src} + {f.offset}"
    if f.length:
        return f"    memcpy({dst}{f.name}, {at}, {f.length});"
    return f"    {dst}{f.name} = hil_get_{f.scalar.helper}({at});"


def _header_block() -> list[str]:
    fields = header_fields()
    lines = [
        "",
        "/* ---- Header (every message starts with it) ---- */",
        "",
        "#pragma pack(push, 1)",
        "typedef struct {",
        *(_member(f) for f in fields),
        "} hil_header_t;",
        "#pragma pack(pop)",
        _assert(f"sizeof(hil_header_t) == {HEADER_SIZE}", f"header is {HEADER_SIZE} bytes"),
    ]
    lines += [
        _assert(f"offsetof(hil_header_t, {f.name}) == {f.offset}", f"header.{f.name} at {f.offset}")
        for f in fields
    ]
    lines += [
        "",
        "/* Fill a header for a message of type_id (magic and version set). */",
        "static inline void hil_header_init(hil_header_t *h, uint8_t type_id, uint32_t seq, "
        "double t_s) {",
        "    h->magic[0] = HIL_MAGIC_0;",
        "    h->magic[1] = HIL_MAGIC_1;",
        "    h->version = HIL_PROTOCOL_VERSION;",
        "    h->type = type_id;",
        "    h->seq = seq;",
        "    h->t_s = t_s;",
        "}",
        "static inline void hil_header_pack(const hil_header_t *h, uint8_t *out) {",
        *(_put(f, "h->", "out") for f in fields),
        "}",
        "static inline void hil_header_unpack(const uint8_t *in, hil_header_t *h) {",
        *(_get(f, "in", "h->") for f in fields),
        "}",
        "/* The type id of a payload of len bytes, or -1 if it is short or has a wrong magic or",
        " * version. The type's own checks (exact length, finite floats, ranges) are the",
        " * receiver's: docs/protocol.md, Validation. */",
        "static inline int hil_peek_type(const uint8_t *in, size_t len) {",
        "    if (len < HIL_HEADER_SIZE || in[0] != HIL_MAGIC_0 || in[1] != HIL_MAGIC_1 ||",
        "        in[2] != HIL_PROTOCOL_VERSION) {",
        "        return -1;",
        "    }",
        "    return (int)in[3];",
        "}",
    ]
    return lines


def _bytes_expr(count: Sequence[str | int], elem_size: int | str) -> str:
    """C expression of the bytes of ``prod(count)`` elements (constant factors folded)."""
    const = math.prod(c for c in count if isinstance(c, int))
    names = [f"(size_t)({c})" for c in count if isinstance(c, str)]
    if isinstance(elem_size, str):
        return " * ".join([*names, *([f"{const}u"] if const != 1 else []), elem_size])
    return " * ".join([*names, *([f"{const * elem_size}u"] if const * elem_size != 1 else [])])


def _parts(lay: Layout) -> list[tuple[str, Sequence[str | int], int | str]]:
    """The variable parts in wire order: name, element count, element size (or a macro)."""
    parts: list[tuple[str, Sequence[str | int], int | str]] = [
        (a.name, a.shape, a.scalar.size) for a in lay.arrays
    ]
    t = lay.tail
    if t is not None:
        elem: int | str = (
            t.element().size
            if t.selector is None
            else f"{lay.macro}_{t.name.upper()}_ELEM_SIZE({t.selector})"
        )
        parts.append((t.name, t.counts, elem))
    return parts


def _variable_macros(lay: Layout) -> list[str]:
    """Offset, element-count and size macros of the variable parts, and the whole size."""
    call = lay.call()
    lines: list[str] = []
    t = lay.tail
    if t is not None and t.selector is not None:
        choices = "".join(
            f"({t.selector}) == {v} ? {_dtype_scalar(d).size}u : " for v, d in t.dtypes
        )
        lines.append(
            _define(
                f"{lay.macro}_{t.name.upper()}_ELEM_SIZE({t.selector})",
                f"({choices}0u)",
                f"bytes per element by {t.selector}; 0: unknown",
            )
        )
    end = f"(size_t){lay.macro}_FIXED_SIZE"
    for name, count, elem in _parts(lay):
        m = f"{lay.macro}_{name.upper()}"
        lines.append(_define(f"{m}_OFFSET{call}", f"({end})"))
        counts = [f"(size_t)({c})" if isinstance(c, str) else f"{c}u" for c in count]
        lines.append(_define(f"{m}_COUNT{call}", f"({' * '.join(counts)})"))
        end = f"{m}_OFFSET{call} + {_bytes_expr(count, elem)}"
    lines.append(_define(f"{lay.macro}_SIZE{call}", f"({end})"))
    return lines


def _variable_doc(lay: Layout) -> str:
    rows = []
    for a in lay.arrays:
        dims = "".join(f"[{s}]" for s in a.shape)
        rows.append(f"{a.scalar.ctype} {a.name}{dims}")
    if lay.tail is not None:
        t = lay.tail
        if t.selector is None:
            kind = t.element().ctype
        else:
            kind = " or ".join(f"{_dtype_scalar(d).ctype} ({t.selector} {v})" for v, d in t.dtypes)
        dims = "".join(f"[{c}]" for c in t.counts)
        rows.append(f"{kind} {t.name}{dims} ({t.doc})")
    limit = " Each array's first count is at most HIL_MAX_TRACK." if lay.arrays else ""
    return (
        f"After the {lay.fixed_size}-byte fixed part, in this order, row-major and unaligned: "
        + "; ".join(rows)
        + f". Each part starts at its {lay.macro}_<PART>_OFFSET{lay.call()} and has "
        f"{lay.macro}_<PART>_COUNT{lay.call()} elements; the message is "
        f"{lay.macro}_SIZE{lay.call()} bytes, exactly.{limit}"
    )


def _message_block(lay: Layout) -> list[str]:
    cls, s, m = lay.cls, lay.struct_name, lay.macro
    carried = [t.suffix for t in TOPICS.values() if t.message is cls]
    where = ", ".join(f"`{k}`" for k in carried) or "its own key (see the _KEY_FMT macros)"
    doc = f"{cls.__name__} (type id {cls.TYPE_ID}), on {where}.\n\n" + inspect.cleandoc(
        cls.__doc__ or ""
    )
    if lay.variable:
        doc += "\n\n" + _variable_doc(lay)
    lines = ["", "", *_comment(doc), "#pragma pack(push, 1)", "typedef struct {"]
    lines.append(f"{'    hil_header_t header;':<40} /* offset 0 */")
    lines += [_member(f) for f in lay.fields]
    lines += [f"}} {s};", "#pragma pack(pop)"]
    n = lay.fixed_size
    lines.append(_assert(f"sizeof({s}) == {n}", f"{cls.__name__} fixed part is {n} bytes"))
    lines += [
        _assert(f"offsetof({s}, {f.name}) == {f.offset}", f"{cls.__name__}.{f.name} at {f.offset}")
        for f in lay.fields
    ]
    lines.append(_define(f"{m}_FIXED_SIZE", f"{n}u"))
    if lay.variable:
        lines += _variable_macros(lay)
    else:
        lines.append(_define(f"{m}_SIZE", f"{m}_FIXED_SIZE", "the whole message"))
    lines += [
        f"static inline void hil_{lay.snake}_init({s} *m, uint32_t seq, double t_s) {{",
        "    memset(m, 0, sizeof *m);",
        f"    hil_header_init(&m->header, (uint8_t){m}_TYPE_ID, seq, t_s);",
        "}",
        f"/* Write the fixed part, {m}_FIXED_SIZE bytes. */",
        f"static inline void hil_{lay.snake}_pack(const {s} *m, uint8_t *out) {{",
        "    hil_header_pack(&m->header, out);",
        *(_put(f, "m->", "out") for f in lay.fields),
        "}",
        f"/* Read the fixed part from in[0 .. {m}_FIXED_SIZE) (check the length first). */",
        f"static inline void hil_{lay.snake}_unpack(const uint8_t *in, {s} *m) {{",
        "    hil_header_unpack(in, &m->header);",
        *(_get(f, "in", "m->") for f in lay.fields),
        "}",
    ]
    return lines


def generate() -> str:
    """The text of ``docs/hil_protocol.h``."""
    layouts = {cls: layout(cls) for cls in MESSAGE_TYPES.values()}
    lines = [*_preamble(), *_constants(), *_enums(), *_topics(layouts)]
    lines += _HELPERS.rstrip("\n").split("\n")
    lines += _header_block()
    for lay in layouts.values():
        lines += _message_block(lay)
    lines += ["", "#endif /* HIL_PROTOCOL_H */"]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Write the header (or, with ``--check``, return 1 when the file on disk differs)."""
    parser = argparse.ArgumentParser(prog="python -m shared.c_header", description=__doc__)
    parser.add_argument("--out", type=Path, default=HEADER_PATH, help="the header's path")
    parser.add_argument(
        "--check", action="store_true", help="exit 1 if the file differs from the generated one"
    )
    args = parser.parse_args(argv)
    text = generate()
    if args.check:
        current = args.out.read_text(encoding="utf-8") if args.out.exists() else None
        if current != text:
            print(f"{args.out} is stale: run python -m shared.c_header", file=sys.stderr)
            return 1
        return 0
    args.out.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
