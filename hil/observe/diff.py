"""Comparing two recordings topic by topic (``hil replay``): counts, the first message that
differs, and the largest difference of each numeric field."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.observe.mcap import Recording
from hil.observe.wire import header_seq, header_time_s, message_class_for
from shared.protocol import TOPICS, DecodeError, Message, decode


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
