"""docs/hil_protocol.h: equal to what shared.c_header generates, and C built on it speaks the
wire format of shared.protocol.

Two C programs are generated from the protocol table, so that every message type (and each
sample type of AcqBuffer) is covered without a line here per type: one fills each message's
struct and variable parts with the same deterministic values as a Python message and writes
its bytes, which must equal ``Message.encode``; the other decodes ``Message.encode``'s bytes
and prints every field, which must equal the Python values. Integers fill all their bytes and
floats their mantissas (so a swapped byte order or a wrong offset shows), count fields are
small and distinct, and floats are printed with ``%a`` (exact).
"""

from __future__ import annotations

import math
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from shared import c_header
from shared.c_header import F32, F64, HEADER_PATH, Field, Layout, Scalar, header_fields, layout
from shared.protocol import MAGIC, MESSAGE_TYPES, PROTOCOL_VERSION, Message

CC = shutil.which("cc")
CFLAGS = (
    "-std=c11", "-Wall", "-Wextra", "-Werror", "-pedantic", "-Wconversion", "-Wsign-conversion",
    "-Wshadow", "-Wcast-align", "-Wpadded", "-O1",
)  # fmt: skip
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler: shutil.which('cc') is None")


@dataclass(frozen=True)
class Case:
    """One message to encode and decode in C: ``name`` is its C identifier."""

    name: str
    msg: Message
    lay: Layout
    selector: int | None


# ---------------------------------------------------------------------------------------------
# Deterministic values: integers over all their bytes, floats that are not short binary fractions


def _int(scalar: Scalar, seed: int) -> int:
    bits = 8 * scalar.size
    u = (0x0123456789ABCDEF * (seed + 1) + 0x9E3779B97F4A7C15 * seed) % (1 << bits)
    signed = scalar.helper.startswith("i")
    return u - (1 << bits) if signed and u >= 1 << (bits - 1) else u


def _float(scalar: Scalar, seed: int) -> float:
    v = (-1) ** seed * (seed / 7 + 0.3)
    return float(np.float32(v)) if scalar is F32 else v


def _value(scalar: Scalar, seed: int) -> int | float:
    return _float(scalar, seed) if scalar in (F32, F64) else _int(scalar, seed)


def _field_value(f: Field, seed: int) -> Any:
    if f.length:
        return bytes((seed * 31 + 7 * k + 1) & 0xFF for k in range(f.length))
    if f.code == "?":
        return True  # the codec packs a bool as 0/1
    return _value(f.scalar, seed)


def _elements(scalar: Scalar, n: int, seed: int) -> list[int | float]:
    return [_value(scalar, 1000 * seed + k) for k in range(n)]


def _message(lay: Layout, selector: int | None) -> Message:
    cls, t = lay.cls, lay.cls.TYPE_ID
    tail = lay.tail
    sel_name = tail.selector if tail is not None else None
    counts = {p: 2 + i for i, p in enumerate(q for q in lay.params if q != sel_name)}
    kwargs: dict[str, Any] = {"seq": _int(c_header.U32, t), "t_s": _float(F64, t)}
    for i, f in enumerate(lay.fields):
        if f.name in counts:
            kwargs[f.name] = counts[f.name]
        elif f.name == sel_name:
            kwargs[f.name] = selector
        else:
            kwargs[f.name] = _field_value(f, 100 * t + i)
    for j, a in enumerate(lay.arrays):
        shape = tuple(counts[s] if isinstance(s, str) else s for s in a.shape)
        values = _elements(a.scalar, math.prod(shape), 100 * t + 50 + j)
        kwargs[a.name] = np.array(values, dtype=a.dtype).reshape(shape)
    if tail is not None:
        shape = tuple(counts[c] for c in tail.counts)
        elem = tail.element(selector)
        values = _elements(elem, math.prod(shape), 100 * t + 90)
        if isinstance(getattr(cls(seq=0, t_s=0.0), tail.name), bytes):
            kwargs[tail.name] = bytes(int(v) for v in values)
        else:
            kwargs[tail.name] = np.array(values, dtype=tail.dtype_of(selector)).reshape(shape)
    return cls(**kwargs)


def cases() -> list[Case]:
    """One case per message type, and one per element type of a tail that has a choice."""
    out = []
    for cls in MESSAGE_TYPES.values():
        lay = layout(cls)
        t = lay.tail
        if t is None or t.selector is None:
            out.append(Case(lay.snake, _message(lay, None), lay, None))
            continue
        for value, _dtype in t.dtypes:
            out.append(Case(f"{lay.snake}_{t.selector}{value}", _message(lay, value), lay, value))
    return out


def _flat(value: Any) -> list[Any]:
    if isinstance(value, bytes):
        return list(value)
    return [v.item() for v in np.asarray(value).reshape(-1)]


def expected(case: Case) -> list[tuple[str, str, Any]]:
    """What the decoder must print for ``case``: (case, path, value) in its order."""
    m, lay = case.msg, case.lay
    rows: list[tuple[str, Any]] = [
        ("header.magic", MAGIC),
        ("header.version", PROTOCOL_VERSION),
        ("header.type", lay.cls.TYPE_ID),
        ("header.seq", m.seq),
        ("header.t_s", m.t_s),
    ]
    for f in lay.fields:
        v = getattr(m, f.name)
        rows.append((f.name, int(v) if f.code == "?" else v))
    parts = [a.name for a in lay.arrays] + ([lay.tail.name] if lay.tail else [])
    for name in parts:
        rows += [(f"{name}[{k}]", v) for k, v in enumerate(_flat(getattr(m, name)))]
    rows.append(("size", len(m.encode())))
    return [(case.name, path, v) for path, v in rows]


# ---------------------------------------------------------------------------------------------
# C source


def _c_literal(scalar: Scalar, v: int | float) -> str:
    if scalar in (F32, F64):
        return float(v).hex() + ("f" if scalar is F32 else "")
    v = int(v)
    if v < 0:  # INT64_MIN has no literal: write it as -(n - 1) - 1
        return f"({scalar.ctype})(-INT64_C({-v - 1}) - 1)"
    if scalar.helper.startswith("i"):
        return f"INT64_C({v})" if scalar.size == 8 else str(v)
    return f"UINT64_C({v})" if scalar.size == 8 else f"{v}u"


def _c_bytes(data: bytes) -> str:
    return "{" + ", ".join(f"0x{b:02x}" for b in data) + "}"


def _args(lay: Layout) -> str:
    return lay.call([f"m.{p}" for p in lay.params])


def _parts(case: Case) -> list[tuple[str, Scalar, list[Any]]]:
    lay, m = case.lay, case.msg
    out = [(a.name, a.scalar, _flat(getattr(m, a.name))) for a in lay.arrays]
    if lay.tail is not None:
        t = lay.tail
        out.append((t.name, t.element(case.selector), _flat(getattr(m, t.name))))
    return out


def encoder_source(all_cases: list[Case]) -> str:
    """A C program printing ``name hexbytes`` for each case, encoded with the header."""
    out = [
        "#include <inttypes.h>",
        "#include <stdio.h>",
        '#include "hil_protocol.h"',
        "",
        "static uint8_t buf[1 << 16];",
        "",
    ]
    for c in all_cases:
        lay, m = c.lay, c.msg
        out += [
            f"static size_t enc_{c.name}(uint8_t *out) {{",
            f"    {lay.struct_name} m;",
            f"    hil_{lay.snake}_init(&m, {_c_literal(c_header.U32, m.seq)}, "
            f"{_c_literal(F64, m.t_s)});",
        ]
        for f in lay.fields:
            v = getattr(m, f.name)
            if f.length:
                out.append(f"    memcpy(m.{f.name}, (const uint8_t[]){_c_bytes(v)}, {f.length});")
            else:
                out.append(
                    f"    m.{f.name} = {_c_literal(f.scalar, int(v) if f.code == '?' else v)};"
                )
        out.append(f"    hil_{lay.snake}_pack(&m, out);")
        for name, scalar, values in _parts(c):
            macro = f"{lay.macro}_{name.upper()}"
            items = ", ".join(_c_literal(scalar, v) for v in values)
            out += [
                "    {",
                f"        static const {scalar.ctype} v[] = {{{items}}};",
                f"        if (sizeof v / sizeof v[0] != {macro}_COUNT{_args(lay)}) return 0;",
                "        for (size_t k = 0; k < sizeof v / sizeof v[0]; ++k) {",
                f"            hil_put_{scalar.helper}(out + {macro}_OFFSET{_args(lay)} "
                "+ k * sizeof v[0], v[k]);",
                "        }",
                "    }",
            ]
        out += [f"    return {lay.macro}_SIZE{_args(lay)};", "}", ""]
    out += [
        "static void dump(const char *name, size_t n) {",
        '    printf("%s ", name);',
        '    for (size_t i = 0; i < n; ++i) printf("%02x", (unsigned)buf[i]);',
        '    printf("\\n");',
        "}",
        "",
        "int main(void) {",
        "    size_t n;",
    ]
    for c in all_cases:
        out += [
            f"    n = enc_{c.name}(buf);",
            "    if (n == 0 || n > sizeof buf) return 1;",
            f'    dump("{c.name}", n);',
        ]
    out += ["    return 0;", "}", ""]
    return "\n".join(out)


def _print(case: str, path: str, scalar: Scalar, expr: str, index: str = "") -> str:
    """A C statement printing one value as ``case path value``."""
    where = f'"{case}", "{path}", {index or "-1L"}'
    if scalar in (F32, F64):
        return f"pf({where}, (double)({expr}));"
    if scalar.helper.startswith("i"):
        return f"pi({where}, (int64_t)({expr}));"
    return f"pu({where}, (uint64_t)({expr}));"


def decoder_source(all_cases: list[Case]) -> str:
    """A C program decoding each case's Python bytes and printing every value."""
    out = [
        "#include <inttypes.h>",
        "#include <stdio.h>",
        '#include "hil_protocol.h"',
        "",
        "static void label(const char *c, const char *f, long k) {",
        '    if (k < 0) printf("%s %s ", c, f); else printf("%s %s[%ld] ", c, f, k);',
        "}",
        "static void pu(const char *c, const char *f, long k, uint64_t v) {",
        '    label(c, f, k); printf("%" PRIu64 "\\n", v);',
        "}",
        "static void pi(const char *c, const char *f, long k, int64_t v) {",
        '    label(c, f, k); printf("%" PRId64 "\\n", v);',
        "}",
        "static void pf(const char *c, const char *f, long k, double v) {",
        '    label(c, f, k); printf("%a\\n", v);',
        "}",
        "static void pb(const char *c, const char *f, const uint8_t *p, size_t n) {",
        "    label(c, f, -1);",
        '    for (size_t i = 0; i < n; ++i) printf("%02x", (unsigned)p[i]);',
        '    printf("\\n");',
        "}",
        "",
    ]
    for c in all_cases:
        lay = c.lay
        out += [
            f"static const uint8_t in_{c.name}[] = {_c_bytes(c.msg.encode())};",
            f"static int dec_{c.name}(void) {{",
            f"    const uint8_t *in = in_{c.name};",
            f"    {lay.struct_name} m;",
            f"    if (sizeof in_{c.name} < {lay.macro}_FIXED_SIZE) return 1;",
            f"    if (hil_peek_type(in, sizeof in_{c.name}) != (int){lay.macro}_TYPE_ID) return 2;",
            f"    hil_{lay.snake}_unpack(in, &m);",
            "#if HIL_HOST_LITTLE_ENDIAN",
            "    {  /* the memcpy path of a little-endian host reads the same */",
            f"        {lay.struct_name} raw;",
            "        memcpy(&raw, in, sizeof raw);",
            "        if (memcmp(&raw, &m, sizeof m) != 0) return 3;",
            "    }",
            "#endif",
        ]
        for f in header_fields():
            if f.length:
                out.append(f'    pb("{c.name}", "header.{f.name}", m.header.{f.name}, {f.length});')
            else:
                out.append(
                    "    " + _print(c.name, f"header.{f.name}", f.scalar, f"m.header.{f.name}")
                )
        for f in lay.fields:
            if f.length:
                out.append(f'    pb("{c.name}", "{f.name}", m.{f.name}, {f.length});')
            else:
                out.append("    " + _print(c.name, f.name, f.scalar, f"m.{f.name}"))
        for a in lay.arrays:
            out += _read_loop(c, a.name, a.scalar)
        t = lay.tail
        if t is not None and t.selector is None:
            out += _read_loop(c, t.name, t.element())
        elif t is not None:
            for value, _dtype in t.dtypes:
                out.append(f"    if (m.{t.selector} == {value}) {{")
                out += ["    " + line for line in _read_loop(c, t.name, t.element(value))]
                out.append("    }")
        out += [
            f'    printf("{c.name} size %zu\\n", (size_t){lay.macro}_SIZE{_args(lay)});',
            "    return 0;",
            "}",
            "",
        ]
    out += ["int main(void) {", "    int rc;"]
    for c in all_cases:
        out += [
            f"    rc = dec_{c.name}();",
            "    if (rc != 0) {",
            f'        fprintf(stderr, "{c.name}: check %d failed\\n", rc);',
            "        return 1;",
            "    }",
        ]
    out += ["    return 0;", "}", ""]
    return "\n".join(out)


def _read_loop(c: Case, name: str, scalar: Scalar) -> list[str]:
    lay = c.lay
    macro = f"{lay.macro}_{name.upper()}"
    at = f"in + {macro}_OFFSET{_args(lay)} + k * sizeof({scalar.ctype})"
    value = f"hil_get_{scalar.helper}({at})"
    return [
        f"    for (size_t k = 0; k < {macro}_COUNT{_args(lay)}; ++k) {{",
        "        " + _print(c.name, name, scalar, value, "(long)k"),
        "    }",
    ]


def _build_and_run(tmp_path: Path, name: str, source: str) -> str:
    shutil.copy(HEADER_PATH, tmp_path / "hil_protocol.h")
    src = tmp_path / f"{name}.c"
    src.write_text(source, encoding="utf-8")
    exe = tmp_path / name
    assert CC is not None
    cc = subprocess.run(
        [CC, *CFLAGS, "-I", str(tmp_path), "-o", str(exe), str(src)],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert cc.returncode == 0, f"{name}.c does not compile:\n{cc.stderr}"
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60, check=False)
    assert run.returncode == 0, f"{name} failed: {run.stderr}"
    return run.stdout


def _parse(value: str, like: Any) -> Any:
    if isinstance(like, bytes):
        return bytes.fromhex(value)
    if isinstance(like, float):
        return float.fromhex(value)
    return int(value)


# ---------------------------------------------------------------------------------------------
# Tests


def test_committed_header_is_generated() -> None:
    assert HEADER_PATH.read_text(encoding="utf-8") == c_header.generate(), (
        "docs/hil_protocol.h is stale: run python -m shared.c_header"
    )


def test_check_option(tmp_path: Path) -> None:
    path = tmp_path / "hil_protocol.h"
    assert c_header.main(["--check", "--out", str(path)]) == 1  # missing
    assert c_header.main(["--out", str(path)]) == 0
    assert c_header.main(["--check", "--out", str(path)]) == 0
    path.write_text(path.read_text(encoding="utf-8") + "\n", encoding="utf-8")
    assert c_header.main(["--check", "--out", str(path)]) == 1


def test_every_message_type_is_covered() -> None:
    """Cases come from the protocol table, so a new type is in them (or layout() refuses it)."""
    all_cases = cases()
    assert {type(c.msg) for c in all_cases} == set(MESSAGE_TYPES.values())
    assert len({c.name for c in all_cases}) == len(all_cases)
    text = HEADER_PATH.read_text(encoding="utf-8")
    for c in all_cases:
        assert f"}} {c.lay.struct_name};" in text
        assert f"{c.lay.macro}_TYPE_ID {c.lay.cls.TYPE_ID}u" in text


def test_a_tail_must_be_described() -> None:
    """A message that writes bytes after its arrays without a TAILS entry is refused."""

    @dataclass(frozen=True)
    class Odd(Message):
        TYPE_ID = 250
        FIELDS = (("n", "I"),)
        n: int = 0

        def encode(self) -> bytes:
            return Message.encode(self) + b"x"

    with pytest.raises(ValueError, match="describe its tail"):
        layout(Odd)


@needs_cc
def test_c_encoder_matches_python(tmp_path: Path) -> None:
    all_cases = cases()
    stdout = _build_and_run(tmp_path, "encode", encoder_source(all_cases))
    got = dict(line.split(" ", 1) for line in stdout.splitlines())
    assert list(got) == [c.name for c in all_cases]
    for c in all_cases:
        assert bytes.fromhex(got[c.name]) == c.msg.encode(), c.name


@needs_cc
def test_c_decoder_reads_python(tmp_path: Path) -> None:
    all_cases = cases()
    stdout = _build_and_run(tmp_path, "decode", decoder_source(all_cases))
    want = [row for c in all_cases for row in expected(c)]
    lines = [line.split(" ", 2) for line in stdout.splitlines()]
    assert [(c, p) for c, p, _ in lines] == [(c, p) for c, p, _ in want]
    got = [(c, p, _parse(v, like)) for (c, p, v), (_, _, like) in zip(lines, want, strict=True)]
    assert got == want
