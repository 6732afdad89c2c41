"""The services' status answers (``PREFIX/VEHICLE/status/NAME``, JSON counters): collected at
the end of a run, before a planned kill (the incarnation's last counters), and while waiting
until every service is linked to every other one.

A status answer comes from a service or from an outside device (``--external``), or from
anyone on the run's router without ``--secure``: it is input like any message. Every answer
the harness takes in goes through :func:`check_status` first (:func:`query_status` does it):
each field the harness or its tools read is checked against :data:`STATUS_FIELDS`, a field of
the wrong type or shape is dropped and named in a :class:`Refusal`, and the cleaned answer (a
:class:`CheckedStatus`) carries its refusals to metrics.json (``untrusted``,
``status_fields_refused``) and the summary. Fields not in :data:`STATUS_FIELDS` (a device's own
diagnostics) are kept as they came: nothing in ``hil/`` may read a status field that is not
listed there.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import zenoh

from hil.harness.roster import Member, Roster
from shared.bus import query_json
from shared.protocol import status_key

log = logging.getLogger(__name__)

MAX_INT = 2**63 - 1
"""Largest counter taken (an int64): a bigger one is not a count of anything that happened."""
MAX_TEXT = 256
"""Longest string field (names, zids, reasons) and mapping key, characters."""
MAX_ITEMS = 4096
"""Most entries of one list or mapping field; the rest is refused."""

Problem = tuple[str, str]
"""(dotted field, what was wrong with it), e.g. ``("faults.auv_truth.dropped", "bool, not an
int")``."""
Check = Callable[[Any, str], tuple[Any, list[Problem]]]
"""A field's check: (value, dotted field) -> (the cleaned value or :data:`REFUSED`, problems)."""


class _Refused:
    def __repr__(self) -> str:
        return "REFUSED"


REFUSED: Any = _Refused()
"""What a check returns for a value it refuses as a whole (the field is dropped)."""


@dataclass(frozen=True)
class Refusal:
    """One status field refused: which service answered, which field, what was wrong."""

    service: str
    field: str
    why: str

    def as_dict(self) -> dict[str, str]:
        return {"service": self.service, "field": self.field, "why": self.why}

    def __str__(self) -> str:
        return f"{self.service}.{self.field}: {self.why}"


class CheckedStatus(dict[str, Any]):
    """A status answer after :func:`check_status`: the fields of the expected shape, and what
    was refused (:attr:`refusals`). Its type, not a key a device could send, says that it has
    been checked, so checking it again returns it unchanged with the same refusals."""

    def __init__(self, service: str, fields: Mapping[str, Any], refusals: Iterable[Refusal]):
        super().__init__(fields)
        self.service = service
        self.refusals: tuple[Refusal, ...] = tuple(refusals)


# -- the checks of one value ------------------------------------------------------------------
def _kind(v: Any) -> str:
    return type(v).__name__


def _int_why(v: Any, lo: int) -> str | None:
    """Why ``v`` is not an int in [lo, MAX_INT] (None: it is one). JSON's ``true`` is a bool,
    and Python's bool an int: refused, as is a float such as 3.0 or NaN."""
    if isinstance(v, bool) or not isinstance(v, int):
        return f"{_kind(v)}, not an int"
    if v < lo:
        return f"{v} is negative" if lo == 0 else f"{v} < {lo}"
    if v > MAX_INT:
        return f"an int of {v.bit_length()} bits, larger than 2**63 - 1"
    return None


def _scalar(why: Callable[[Any], str | None]) -> Check:
    def check(v: Any, path: str) -> tuple[Any, list[Problem]]:
        w = why(v)
        return (REFUSED, [(path, w)]) if w else (v, [])

    return check


def _number_why(v: Any, lo: float) -> str | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return f"{_kind(v)}, not a number"
    if isinstance(v, int):
        return _int_why(v, -MAX_INT) if lo < 0 else _int_why(v, 0)
    if not math.isfinite(v):
        return f"{v} is not finite"
    return f"{v} is negative" if v < lo else None


def _text_why(v: Any) -> str | None:
    if not isinstance(v, str):
        return f"{_kind(v)}, not a string"
    return f"a string of {len(v)} characters (at most {MAX_TEXT})" if len(v) > MAX_TEXT else None


count = _scalar(lambda v: _int_why(v, 0))
"""A counter: an int in [0, 2**63 - 1] (not a bool, not a float)."""
integer = _scalar(lambda v: _int_why(v, -MAX_INT))
"""An int of either sign (a tick that may be -1 before the first step)."""
number = _scalar(lambda v: _number_why(v, -math.inf))
"""A finite number (int or float, not a bool, not NaN or infinite)."""
amount = _scalar(lambda v: _number_why(v, 0.0))
"""A finite non-negative number (seconds of CPU, bits, bytes per second)."""
text = _scalar(_text_why)
"""A string of at most :data:`MAX_TEXT` characters."""


def optional(check: Check) -> Check:
    """``check``, or None (JSON null)."""

    def opt(v: Any, path: str) -> tuple[Any, list[Problem]]:
        return (None, []) if v is None else check(v, path)

    return opt


def mapping_of(check: Check) -> Check:
    """A mapping of string keys to values that pass ``check``; a bad entry is dropped alone."""

    def mapping(v: Any, path: str) -> tuple[Any, list[Problem]]:
        if not isinstance(v, Mapping):
            return REFUSED, [(path, f"{_kind(v)}, not a mapping")]
        out: dict[str, Any] = {}
        problems: list[Problem] = []
        for i, (key, item) in enumerate(v.items()):
            if i >= MAX_ITEMS:
                problems.append((path, f"more than {MAX_ITEMS} entries (the rest refused)"))
                break
            if _text_why(key) is not None:
                problems.append((f"{path}[{repr(key)[:40]}]", f"key: {_text_why(key)}"))
                continue
            value, more = check(item, f"{path}.{key}")
            problems += more
            if value is not REFUSED:
                out[key] = value
        return out, problems

    return mapping


def list_of(check: Check) -> Check:
    """A list (or tuple) of values that pass ``check``; a bad element is dropped alone."""

    def items(v: Any, path: str) -> tuple[Any, list[Problem]]:
        if not isinstance(v, list | tuple):
            return REFUSED, [(path, f"{_kind(v)}, not a list")]
        out: list[Any] = []
        problems: list[Problem] = []
        for i, item in enumerate(v):
            if i >= MAX_ITEMS:
                problems.append((path, f"more than {MAX_ITEMS} elements (the rest refused)"))
                break
            value, more = check(item, f"{path}[{i}]")
            problems += more
            if value is not REFUSED:
                out.append(value)
        return out, problems

    return items


def record(fields: Mapping[str, Check], rest: Check) -> Check:
    """A mapping whose keys in ``fields`` pass their own check and every other one ``rest``."""
    others = mapping_of(rest)

    def rec(v: Any, path: str) -> tuple[Any, list[Problem]]:
        if not isinstance(v, Mapping):
            return REFUSED, [(path, f"{_kind(v)}, not a mapping")]
        out, problems = others({k: x for k, x in v.items() if k not in fields}, path)
        for key, check in fields.items():
            if key in v:
                value, more = check(v[key], f"{path}.{key}")
                problems += more
                if value is not REFUSED:
                    out[key] = value
        return out, problems

    return rec


def _pair(v: Any, path: str) -> tuple[Any, list[Problem]]:
    """A trace point: ``[t_s, seq]``, two finite numbers."""
    if not isinstance(v, list | tuple) or len(v) != 2:
        return REFUSED, [(path, f"{_kind(v)}, not a [t, seq] pair")]
    for x in v:
        w = _number_why(x, -math.inf)
        if w:
            return REFUSED, [(path, w)]
    return list(v), []


def _plain(v: Any, path: str, depth: int = 0) -> tuple[Any, list[Problem]]:
    """A JSON value that metrics.json can hold as it is: no NaN, bounded ints, strings and
    depth (a fault event's fields)."""
    if v is None or isinstance(v, bool):
        return v, []
    if isinstance(v, int | float):
        return number(v, path)
    if isinstance(v, str):
        return text(v, path)
    if depth >= 3:
        return REFUSED, [(path, "nested more than 3 levels deep")]
    if isinstance(v, list | tuple):
        return list_of(lambda x, p: _plain(x, p, depth + 1))(v, path)
    if isinstance(v, Mapping):
        return mapping_of(lambda x, p: _plain(x, p, depth + 1))(v, path)
    return REFUSED, [(path, f"{_kind(v)}, not a JSON value")]


counts = mapping_of(count)
"""Counters per topic or per reason: string -> counter."""

OFFLOAD_COUNTS = (
    "retransmitted_bytes",
    "backlog_peak_bytes",
    "frames_sent",
    "frames_retransmitted",
    "frames_lost_channel",
    "duplicates_suppressed",
    "frames_corrupt",
)
"""The offload counters ``hil/results/offload.py`` sums over incarnations (the block's other
entries, rates and notes, need only be plain JSON: no NaN, no huge int)."""

STATUS_FIELDS: dict[str, Check] = {
    # shared/bus.py (every service)
    "name": text,
    "pid": count,
    "zid": text,
    "peers": list_of(text),
    "published": count,
    "received": count,
    "rejected": count,
    "untrusted": count,
    "deadline_misses": count,
    "published_by_topic": counts,
    "received_by_topic": counts,
    "rejected_by_topic": counts,
    "reject_reasons": counts,
    "untrusted_by_topic": counts,
    "unauthenticated_by_topic": counts,
    "last_reject": text,
    # shared/runtime.py
    "tick": integer,
    "clock": text,
    "cpu_s": amount,
    "step_cpu_s": amount,
    "steps": count,
    "epoch_monotonic": optional(number),
    "t_now_s": optional(number),
    "waiting_for": counts,
    # shared/faults.py: per topic, COUNT_KEYS, pending and last_seq
    "faults": mapping_of(counts),
    "fault_events": list_of(mapping_of(_plain)),
    # the services' own counters that hil/ reads (document, summary, hil bench)
    "watchdog_trips": count,
    "mpc_failures": count,
    "fixes": count,
    "valid": count,
    "gated": count,
    "extrapolated": mapping_of(amount),
    "trace_rx": list_of(_pair),
    "trace_pub": list_of(_pair),
    "offload": optional(record(dict.fromkeys(OFFLOAD_COUNTS, count), _plain)),
}
"""The status fields the harness and its tools read, with their checks (the producers: the
module named above each group, ``services/*/service.py`` for the services' own; the common
fields are those of docs/protocol.md, "Status"). Only these are checked: a device may answer
with other fields of its own (kept as they came, never read), and a field read anywhere in
``hil/`` must be listed here first."""


def check_status(service: str, reply: Any) -> tuple[CheckedStatus, list[Refusal]]:
    """Check one status answer of ``service`` against :data:`STATUS_FIELDS`.

    Parameters
    ----------
    service : str
        The service the answer was asked of (its status key's last part): the answer's
        ``name`` must say the same (else it is refused, and the cleaned ``name`` is
        ``service`` either way, so an answer cannot pass for another service's).
    reply : any
        The decoded JSON answer (a mapping; anything else is refused as a whole).

    Returns
    -------
    (CheckedStatus, list of Refusal)
        The answer without the fields of the wrong type or shape (a mapping or list keeps
        its good entries), and one refusal per field or entry dropped. An answer checked
        before (a :class:`CheckedStatus` of ``service``) comes back as it is, with its
        refusals.
    """
    if isinstance(reply, CheckedStatus) and reply.service == service:
        return reply, list(reply.refusals)
    if not isinstance(reply, Mapping):
        refused = [Refusal(service, "(answer)", f"{_kind(reply)}, not a mapping")]
        return CheckedStatus(service, {"name": service}, refused), refused
    fields = {k: v for k, v in reply.items() if isinstance(k, str) and k not in STATUS_FIELDS}
    problems: list[Problem] = []
    for key, check in STATUS_FIELDS.items():
        if key in reply:
            value, more = check(reply[key], key)
            problems += more
            if value is not REFUSED:
                fields[key] = value
    if fields.get("name", service) != service:
        problems.append(("name", f"says {fields['name']!r}, answered as {service!r}"))
    fields["name"] = service
    refused = [Refusal(service, f, why) for f, why in problems]
    return CheckedStatus(service, fields, refused), refused


# -- asking -----------------------------------------------------------------------------------
def query_status(
    session: zenoh.Session, prefix: str, vehicle: str, name: str, timeout_s: float
) -> list[CheckedStatus]:
    """Every status answer of ``name`` within ``timeout_s``, checked (:func:`check_status`:
    a refused field is dropped, and the answer carries the refusal)."""
    key = status_key(prefix, vehicle, name)
    return [check_status(name, r)[0] for r in query_json(session, key, timeout_s)]


def _members(vehicle: str, roster: Roster | None) -> list[Member]:
    """The run's members: ``roster``'s, else the seven services of ``vehicle``."""
    return list((roster or Roster.single(vehicle)).members)


def collect_status(
    session: zenoh.Session, prefix: str, vehicle: str, roster: Roster | None = None
) -> dict[str, dict[str, Any]]:
    """The last status answer of each member (those that answer within 2 s), checked: each
    one a :class:`CheckedStatus` that carries its refusals to metrics.json. Keyed by member
    name (a fleet's ``plant@auv2``, hil/harness/roster.py)."""
    out: dict[str, dict[str, Any]] = {}
    for m in _members(vehicle, roster):
        for reply in query_status(session, prefix, m.vehicle, m.service, 2.0):
            out[m.name] = reply
    for name, st in out.items():
        refused = st.refusals if isinstance(st, CheckedStatus) else ()
        if refused:
            log.warning(
                "status of %s: %d field(s) refused: %s",
                name, len(refused), "; ".join(str(r) for r in refused[:3]),
            )  # fmt: skip
    return out


def wait_mesh(
    session: zenoh.Session,
    prefix: str,
    vehicle: str,
    spawned: Iterable[str],
    raise_if_dead: Callable[[], None],
    timeout_s: float = 5.0,
    roster: Roster | None = None,
) -> None:
    """Wait until every spawned service has a direct link to every other one.

    Until a pair is linked the router brokers its messages, and a sample sent through the
    router just before the link comes up could arrive after one sent on the link: lockstep
    needs each topic in order. After ``timeout_s`` the run goes on (the router still
    delivers everything) with a warning. ``raise_if_dead`` names a service that exits now,
    with its last log lines.
    """
    members = [m for m in _members(vehicle, roster) if m.name in set(spawned)]
    names = [m.name for m in members]
    deadline = time.monotonic() + timeout_s
    while True:
        st: dict[str, dict[str, Any]] = {}
        for m in members:
            for reply in query_status(session, prefix, m.vehicle, m.service, 1.0):
                st[m.name] = reply
        raise_if_dead()
        zids = {n: s.get("zid") for n, s in st.items()}
        if len(zids) == len(names) and all(
            {zids[o] for o in names if zids[o] != zids[n]} <= set(st[n].get("peers", ()))
            for n in names
        ):
            return
        if time.monotonic() > deadline:
            log.warning("services not all linked to each other after %.0f s", timeout_s)
            return
        time.sleep(0.02)
