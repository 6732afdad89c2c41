"""Plausibility of what arrives on the bus: the checks that keep one forged or flooded message
from derailing a run when there is no publisher identity (without ``--secure``).

Zenoh without TLS says nothing about who put a sample (``Sample.source_info`` is empty unless
the sender fills it in), so a receiver judges a message by what it claims: a lockstep tick must
be the next one, a done may not be for a tick that cannot have been issued yet nor go back, a
time beacon may not move an established epoch by more than :data:`BEACON_BOUND_S`, a message
may not be dated more than :data:`FUTURE_BOUND_S` beyond the present, a track may not reach past
its own message's time, and sequence numbers are kept per topic (each topic has one publisher)
within a window. Messages that fail are refused, counted as *untrusted* per topic (status
``untrusted_by_topic``, metrics.json ``untrusted``) and logged (rate-limited) with the value;
the counters are keyed by the bounded codes of :data:`REJECT_CODES` only. A forgery that is
plausible (the right next tick, a done for the current tick) passes: only ``--secure`` stops it
(docs/security.md).

Everything here is pure (no I/O); :class:`SeqWindow` keeps a little state per topic.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

FUTURE_BOUND_S = 0.5
"""A message dated more than this beyond the receiver's present is refused (``future_dated``).
The present is the tick being waited for in lockstep, the wall clock since the epoch in
realtime; ten control periods leave room for any honest clock offset on loopback or a LAN."""

BEACON_BOUND_S = 1.5
"""A realtime time beacon may imply a t = 0 earlier than the one first established by at most
this much (the minimum-delay filter corrects a first beacon held up by a stall at start-up,
measured up to ~1 s on a loaded machine); a beacon claiming a later time is refused. Judged
against the first epoch, so a series of forged beacons cannot walk the clock."""

BEACON_LATE_S = 30.0
"""A beacon this much later than the epoch predicts is not a delayed beacon but a forgery."""

MAX_RUN_S = 86400.0
"""The longest run (``Scenario.duration_s``): a first beacon claiming more is refused."""

MAX_PUTS_PER_TICK = 64
"""A done may claim at most this many new messages per topic per tick since the last one
accepted from that service (the first one is bounded only by its tick)."""

SEQ_BACK_WINDOW = 64
"""A sequence number this far behind the newest one accepted is still taken (a reordered or
held-back message, ``shared/faults.py``); farther back it is refused."""

SEQ_SLACK = 64
"""Sequence numbers a topic may advance beyond what :data:`SEQ_RATE_HZ` allows."""

SEQ_RATE_HZ = 1000.0
"""Fastest a topic's sequence number may advance on average (50x the fastest topic)."""

SEQ_MAX_COPIES = 4
"""Copies of one sequence number accepted (the fault layer duplicates; a flood repeats)."""

SEQ_RESYNC_RUN = 20
"""Consecutive sequence numbers (n, n+1, ...) that are accepted as a restarted publisher's new
numbering although they fall outside the window (a device restarted by hand starts at 1)."""

REJECT_CODES: tuple[str, ...] = (
    # malformed or unusable (not counted as untrusted: a damaged link makes them too)
    "malformed",
    "unusable",
    "handler_error",
    "runtime_error",
    # implausible: refused and counted as untrusted
    "tick_not_next",
    "tick_inconsistent",
    "done_future_tick",
    "done_past_tick",
    "done_inconsistent",
    "done_counts",
    "beacon_ahead",
    "beacon_behind",
    "future_dated",
    "track_future",
    "seq_window",
    "flood",
    # no valid MAC in a run with keys (docs/protocol.md, "Message authentication")
    "unattributed",
    "other",
)
"""Every reason a received message is refused; status counters use these keys only."""

UNTRUSTED_CODES: frozenset[str] = frozenset(REJECT_CODES[4:]) - {"other"}
"""The codes that mean "implausible": counted as untrusted as well as rejected."""


INTAKE_RATE_HZ = 1000.0
"""Messages per second one input (topic, tick or done key) takes in on average: 50 times the
fastest topic's rate, so a lockstep run at 50x real time still passes; beyond it, a flood."""

INTAKE_BURST = 200
"""Messages one input may take in at once above :data:`INTAKE_RATE_HZ`."""


def reject_code(code: str) -> str:
    """``code`` if it is one of :data:`REJECT_CODES`, else ``"other"`` (keeps keys bounded)."""
    return code if code in REJECT_CODES else "other"


def beacon_plausible(
    epoch_monotonic: float | None, received_monotonic: float, t_s: float
) -> str | None:
    """Judge a realtime time beacon against the established epoch.

    Parameters
    ----------
    epoch_monotonic : float or None
        ``time.monotonic()`` of t = 0 as first established (by the first beacon, or given);
        None before the first beacon.
    received_monotonic : float
        ``time.monotonic()`` when the beacon arrived.
    t_s : float
        The time the beacon says it is, s since the epoch.

    Returns
    -------
    str or None
        None when the beacon may be used; else the reject code: ``beacon_ahead`` (it would
        move t = 0 earlier by more than :data:`BEACON_BOUND_S`, i.e. claims a time the run
        cannot have reached; a first beacon claiming less than 0 or more than
        :data:`MAX_RUN_S`) or ``beacon_behind`` (later than any stall explains,
        :data:`BEACON_LATE_S`). A beacon that is merely late is plausible (and not used by the
        minimum-delay filter).
    """
    if epoch_monotonic is None:
        return None if 0.0 <= t_s <= MAX_RUN_S else "beacon_ahead"
    est = received_monotonic - t_s  # the epoch this beacon implies
    if est < epoch_monotonic - BEACON_BOUND_S:
        return "beacon_ahead"
    if est > epoch_monotonic + BEACON_LATE_S:
        return "beacon_behind"
    return None


def tick_plausible(tick: int, t_s: float, dt_s: float, expected: int) -> str | None:
    """A lockstep tick: only the next one (``expected``) at ``t_s = tick * dt_s``.

    Returns None when it may be used, ``""`` for a harmless repeat of an older tick (ignored,
    not counted), or the reject code."""
    if tick < expected:
        return ""
    if tick != expected:
        return "tick_not_next"
    if abs(t_s - tick * dt_s) > 1e-6 * max(1.0, abs(t_s)):
        return "tick_inconsistent"
    return None


def done_plausible(
    tick: int,
    t_s: float,
    counts: dict[int, int],
    prev_tick: int | None,
    prev_counts: dict[int, int] | None,
    max_tick: int,
    dt_s: float,
) -> str | None:
    """A lockstep done: for a tick that can exist, not going back, with plausible put counts.

    Parameters
    ----------
    tick, t_s, counts :
        The done's tick, time and cumulative put counts (topic id -> count).
    prev_tick, prev_counts :
        The last done accepted from the same service (None: none yet).
    max_tick : int
        The latest tick such a done can be for (the receiver's next tick in a service, the
        last issued tick in the harness).
    dt_s : float
        Control period (a done for tick k is dated k * dt_s).

    Returns
    -------
    str or None
        None when it may be used, ``""`` for a repeat of the last accepted tick (ignored), or
        the reject code.
    """
    if prev_tick is not None and tick == prev_tick:
        return ""
    if tick > max_tick:
        return "done_future_tick"
    if prev_tick is not None and tick < prev_tick:
        return "done_past_tick"
    if abs(t_s - tick * dt_s) > 1e-6 * max(1.0, abs(t_s)):
        return "done_inconsistent"
    if prev_counts is not None and prev_tick is not None:
        allowed = MAX_PUTS_PER_TICK * (tick - prev_tick)
        for tid, n in counts.items():
            before = prev_counts.get(tid, 0)
            if n < before or n - before > allowed:
                return "done_counts"
    return None


def future_dated(t_s: float, present_s: float | None) -> bool:
    """True when a message dated ``t_s`` lies more than :data:`FUTURE_BOUND_S` beyond the
    receiver's present (None: the receiver does not know it yet, nothing is refused)."""
    return present_s is not None and t_s > present_s + FUTURE_BOUND_S


def track_plausible(track: np.ndarray, t_s: float) -> bool:
    """A state's track (rows ``[t_s, ...]``) must be in time order and end no later than the
    state itself (``t_s``): a track reaching into the future would be taken as truth ahead of
    time by the acoustic channel."""
    if track.shape[0] == 0:
        return True
    t = track[:, 0]
    return bool(t[-1] <= t_s + 1e-9 and (track.shape[0] < 2 or np.all(np.diff(t) >= 0.0)))


@dataclass
class SeqWindow:
    """Sequence numbers of one topic (one publisher): what a receiver accepts.

    A number may go back at most :data:`SEQ_BACK_WINDOW` (reordered, held back) and go forward
    no faster than :data:`SEQ_RATE_HZ` over the message times since the first one accepted,
    plus :data:`SEQ_SLACK` (a fault layer may drop any number of messages, but never more than
    the publisher put). Up to :data:`SEQ_MAX_COPIES` copies of one number are accepted (the
    fault layer duplicates; the services drop repeats). :data:`SEQ_RESYNC_RUN` consecutive numbers
    outside the window start a new numbering (a publisher restarted by hand).
    """

    first_seq: int | None = None
    first_t_s: float = 0.0
    last_seq: int = 0
    _run_seq: int = -2
    _run_len: int = 0
    _copies: OrderedDict[int, int] = field(default_factory=OrderedDict)

    def accept(self, seq: int, t_s: float, present_s: float | None) -> bool:
        """True when ``seq`` (of a message dated ``t_s``) is plausible; updates the window.

        ``present_s`` (the receiver's present) bounds how far numbers may have advanced."""
        if self.first_seq is None:
            self._start(seq, t_s)
            return self._count(seq)
        if self.last_seq - SEQ_BACK_WINDOW <= seq <= self.last_seq:
            return self._count(seq)
        if seq > self.last_seq:
            now = max(t_s if present_s is None else min(t_s, present_s), self.first_t_s)
            allowed = self.first_seq + SEQ_SLACK + SEQ_RATE_HZ * (now - self.first_t_s)
            if seq <= allowed:
                self.last_seq = seq
                return self._count(seq)
        # Outside the window: a new numbering once it has run consecutively for a while.
        self._run_len = self._run_len + 1 if seq == self._run_seq + 1 else 1
        self._run_seq = seq
        if self._run_len >= SEQ_RESYNC_RUN:
            self._start(seq, t_s)
            return self._count(seq)
        return False

    def _count(self, seq: int) -> bool:
        n = self._copies.get(seq, 0)
        if n >= SEQ_MAX_COPIES:
            return False
        self._copies[seq] = n + 1
        if len(self._copies) > 2 * SEQ_BACK_WINDOW:
            self._copies.popitem(last=False)
        return True

    def _start(self, seq: int, t_s: float) -> None:
        self.first_seq = self.last_seq = seq
        self.first_t_s = t_s
        self._run_seq, self._run_len = -2, 0
        self._copies.clear()


@dataclass
class IntakeGate:
    """Bounded intake of one input: a token bucket of :data:`INTAKE_BURST` messages refilled
    at :data:`INTAKE_RATE_HZ` (wall time). A flood beyond it is dropped before it is decoded,
    so the receive thread stays free for the real inputs and for Zenoh's own keep-alives (a
    saturated thread let links expire and lose a lockstep done)."""

    rate_hz: float = INTAKE_RATE_HZ
    burst: float = INTAKE_BURST
    _tokens: float = INTAKE_BURST
    _t_last: float | None = None

    def allow(self, now_s: float) -> bool:
        """True when a message arriving at ``now_s`` (monotonic seconds) may be taken in."""
        if self._t_last is not None:
            self._tokens = min(self.burst, self._tokens + (now_s - self._t_last) * self.rate_hz)
        self._t_last = now_s
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False


def _output_ids() -> dict[str, frozenset[int]]:
    from shared.protocol import TOPICS

    return {
        who: frozenset(t.id for t in TOPICS.values() if t.publisher == who)
        for who in {t.publisher for t in TOPICS.values()}
    }


OUTPUT_IDS: dict[str, frozenset[int]] = _output_ids()
"""Which topic ids each publisher's done may count (the topics it publishes)."""


def done_code(who: str, done: Any, prev: Any, max_tick: int, dt_s: float) -> str | None:
    """:func:`done_plausible` for a decoded Done from ``who`` (``prev``: the last one accepted
    from it, or None), plus: it counts only topics ``who`` publishes. The one check that both
    the services (shared/runtime.py) and the harness (hil/trust/guard.py) apply."""
    counts = done.counts()
    code = done_plausible(
        done.tick,
        done.t_s,
        counts,
        None if prev is None else prev.tick,
        None if prev is None else prev.counts(),
        max_tick,
        dt_s,
    )
    if not set(counts) <= OUTPUT_IDS.get(who, frozenset()):
        code = "done_inconsistent"  # even as a repeat: that service never sent it
    return code
