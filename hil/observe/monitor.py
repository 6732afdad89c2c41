"""`hil monitor`: a live table of every topic of a run, and of who is alive.

Per key: messages, rate and jitter (over the last few seconds), payload size, sequence gaps
(and sequence numbers that went back: duplicates or reordering), decode errors with the last
reason; plus which services hold a liveliness token. Refreshes every second until Ctrl-C;
``--once S`` listens S seconds, prints one table (or JSON with ``--json``) and exits.

Warnings (realtime, :func:`health_warnings`): services that disagree on the run's epoch (each
one's status ``t_now_s`` against this process's clock), and keys whose data is stale (its
header time lags the run's clock when it arrives) or that went silent. From the status
counters (:func:`counter_warnings`, either clock): acquisition buffers made past the end of the
truth they came from (``extrapolated``: the states of the window's end had not arrived) and
realtime timer steps that fell behind (``deadline_misses``), each with how many came while
this monitor watched.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from hil.harness.join import Target
from hil.harness.status import MAX_TEXT, check_status
from hil.observe.wire import header_seq, header_time_s, message_class_for, split_key
from shared.bus import query_json
from shared.protocol import TOPICS, DecodeError, Message, decode

EPOCH_TOLERANCE_S = 0.2
"""Services whose epochs differ by more than this are named (beacon delays are ~ms)."""
STALE_S = 1.0
"""Data whose header time lags the run's clock by more than this on arrival is stale."""


@dataclass
class KeyStats:
    """What arrived on one key."""

    key: str
    expect: type[Message] | None
    count: int = 0
    bytes_total: int = 0
    last_size: int = 0
    last_seq: int | None = None
    gaps: int = 0
    missing: int = 0
    backwards: int = 0
    errors: int = 0
    last_error: str = ""
    arrivals: deque[float] = field(default_factory=lambda: deque(maxlen=4096))
    last_t_s: float | None = None  # header time of the newest message
    last_arrival: float | None = None  # time.monotonic() when it arrived

    def add(self, payload: bytes, t_mono: float) -> None:
        self.count += 1
        self.last_t_s = header_time_s(payload)
        self.last_arrival = t_mono
        self.last_size = len(payload)
        self.bytes_total += len(payload)
        self.arrivals.append(t_mono)
        try:
            decode(payload, self.expect)
        except DecodeError as exc:
            self.errors += 1
            self.last_error = str(exc)
            return
        seq = header_seq(payload)
        if self.last_seq is not None:
            if seq > self.last_seq + 1:
                self.gaps += 1
                self.missing += seq - self.last_seq - 1
            elif seq <= self.last_seq:
                self.backwards += 1
        self.last_seq = seq if self.last_seq is None else max(seq, self.last_seq)

    def rate_jitter(self, now: float, window_s: float) -> tuple[float | None, float | None]:
        """Messages per second and std of the arrival intervals (s) over the last window."""
        t = np.array([a for a in self.arrivals if a >= now - window_s])
        if len(t) < 2 or t[-1] <= t[0]:
            return None, None
        dt = np.diff(t)
        return (len(t) - 1) / float(t[-1] - t[0]), float(np.std(dt)) if len(dt) > 1 else 0.0


class Monitor:
    """Listens to ``key_expr`` and to the liveliness tokens of a run; see the module docstring."""

    def __init__(self, session: zenoh.Session, target: Target, key_expr: str) -> None:
        self.target = target
        self.stats: dict[str, KeyStats] = {}
        self.alive: set[str] = set()
        self.t0 = time.monotonic()
        self._q: queue.SimpleQueue[tuple[str, bytes, float]] = queue.SimpleQueue()
        put = self._q.put

        def on_sample(sample: zenoh.Sample) -> None:
            put((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))

        self._lock = threading.Lock()
        self.session = session
        self.epochs: dict[str, float] = {}  # service -> its t = 0 on this process's clock
        self.clocks: dict[str, str] = {}
        self.beacon_epoch: float | None = None  # from the clock master's beacons
        # Each service's status counters (counter_warnings): the first answer and the last.
        self.first_counters: dict[str, dict[str, float]] = {}
        self.counters: dict[str, dict[str, float]] = {}
        self._sub = session.declare_subscriber(key_expr, on_sample)
        self._alive_sub = session.liveliness().declare_subscriber(
            f"{target.base}/alive/*", self._on_alive, history=True
        )

    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)

    def pump(self, until: float) -> None:
        """Take in what arrived, until ``until`` (monotonic)."""
        while True:
            timeout = until - time.monotonic()
            if timeout <= 0:
                timeout = 0.0
            try:
                key, payload, t = self._q.get(timeout=timeout) if timeout else self._q.get_nowait()
            except queue.Empty:
                return
            st = self.stats.get(key)
            if st is None:
                _p, _v, suffix = split_key(key)
                st = self.stats[key] = KeyStats(key, message_class_for(suffix))
            st.add(payload, t)
            if key.endswith("/clock/tick") and st.last_t_s is not None:
                est = t - st.last_t_s  # minimum-delay filter, as the services take t = 0
                if self.beacon_epoch is None or est < self.beacon_epoch:
                    self.beacon_epoch = est

    def check_epochs(self, timeout_s: float = 0.3) -> None:
        """Ask every service for its time (status ``t_now_s``) and its clock."""
        t_sent = time.monotonic()
        for reply in query_json(self.session, f"{self.target.base}/status/*", timeout_s):
            # The wildcard's answers name themselves; any answer is checked like the
            # launcher's (hil/harness/status.py): a t_now_s of NaN, a bool or a string
            # would make every key of that service look stale, or crash the table.
            who = reply.get("name")
            name = who if isinstance(who, str) and len(who) <= MAX_TEXT else "?"
            st, _refused = check_status(name, reply)
            self.clocks[name] = str(st.get("clock", ""))
            self.counters[name] = status_counters(st)
            self.first_counters.setdefault(name, self.counters[name])
            t_now = st.get("t_now_s")
            if t_now is not None:
                # The answer left the service between t_sent and now: take the middle.
                self.epochs[name] = (t_sent + time.monotonic()) / 2 - float(t_now)

    def snapshot(self, window_s: float) -> dict[str, Any]:
        now = time.monotonic()
        rows = []
        for key in sorted(self.stats):
            st = self.stats[key]
            rate, jitter = st.rate_jitter(now, window_s)
            _p, _v, suffix = split_key(key)
            nominal = next((t.rate_hz for t in TOPICS.values() if t.suffix == suffix), None)
            rows.append(
                {
                    "key": key,
                    "type": st.expect.__name__ if st.expect else "?",
                    "count": st.count,
                    "rate_hz": rate,
                    "nominal_hz": nominal,
                    "jitter_ms": None if jitter is None else 1000 * jitter,
                    "size_b": st.last_size,
                    "gaps": st.gaps,
                    "missing": st.missing,
                    "backwards": st.backwards,
                    "errors": st.errors,
                    "last_error": st.last_error,
                }
            )
        with self._lock:
            alive = sorted(self.alive)
        realtime = self.target.clock == "realtime" or "realtime" in self.clocks.values()
        run_epoch = self.beacon_epoch
        if run_epoch is None and self.epochs:
            run_epoch = float(np.median(list(self.epochs.values())))
        warnings = (
            health_warnings(self.epochs, list(self.stats.values()), run_epoch, now, realtime)
            if realtime
            else []
        )
        warnings += counter_warnings(self.first_counters, self.counters)
        return {
            "warnings": warnings,
            "epoch_offsets_ms": {
                n: round(1e3 * (e - run_epoch), 1) for n, e in sorted(self.epochs.items())
            }
            if run_epoch is not None
            else {},
            "connect": list(self.target.connect),
            "prefix": self.target.prefix,
            "vehicle": self.target.vehicle,
            "listened_s": now - self.t0,
            "alive": alive,
            "missing": [s for s in self.target.services_here if s not in alive],
            "topics": rows,
        }

    def close(self) -> None:
        self._sub.undeclare()
        self._alive_sub.undeclare()


def health_warnings(
    epochs: dict[str, float],
    stats: list[KeyStats],
    run_epoch: float | None,
    now: float,
    realtime: bool,
    tolerance_s: float = EPOCH_TOLERANCE_S,
    stale_s: float = STALE_S,
) -> list[str]:
    """What looks wrong in a realtime run.

    Parameters
    ----------
    epochs : dict
        Each service's t = 0 as ``time.monotonic()`` of this process (s).
    stats : list of KeyStats
        What arrived per key.
    run_epoch : float or None
        The run's t = 0 on the same clock (from the beacons, else the services' median).
    now : float
        ``time.monotonic()`` now (s).
    realtime : bool
        Lockstep times are simulated: nothing is checked then.
    """
    out: list[str] = []
    if not realtime:
        return out
    if len(epochs) >= 2:
        lo, hi = min(epochs.values()), max(epochs.values())
        if hi - lo > tolerance_s:
            mid = float(np.median(list(epochs.values())))
            offs = ", ".join(f"{n} {e - mid:+.2f} s" for n, e in sorted(epochs.items()))
            out.append(f"services disagree on the run's epoch by {hi - lo:.2f} s ({offs})")
    for st in sorted(stats, key=lambda s: s.key):
        _p, _v, suffix = split_key(st.key)
        if not suffix or suffix.startswith(("clock/", "status/", "alive/")):
            continue
        if st.last_arrival is None:
            continue
        if run_epoch is not None and st.last_t_s is not None:
            lag = (st.last_arrival - run_epoch) - st.last_t_s
            if lag > stale_s:
                out.append(f"{st.key}: stale data, {lag:.1f} s behind the run's clock on arrival")
        nominal = next((t.rate_hz for t in TOPICS.values() if t.suffix == suffix), None)
        quiet = now - st.last_arrival
        if nominal and quiet > max(3.0 / nominal, 2.0):
            out.append(f"{st.key}: nothing for {quiet:.1f} s (nominal {nominal:g} Hz)")
    return out


def status_counters(status: dict[str, Any]) -> dict[str, float]:
    """The counters of a (checked) status answer that :func:`counter_warnings` reads:
    ``deadline_misses`` (every service) and the acquisition's ``extrapolated`` buffers and
    their largest lead over the truth (ms); absent ones are left out."""
    out: dict[str, float] = {}
    misses = status.get("deadline_misses")
    if isinstance(misses, int):
        out["deadline_misses"] = float(misses)
    extra = status.get("extrapolated")
    if isinstance(extra, dict):
        for field_name in ("buffers", "max_ms"):
            v = extra.get(field_name)
            if isinstance(v, int | float) and math.isfinite(v):
                out[f"extrapolated_{field_name}"] = float(v)
    return out


def counter_warnings(
    first: dict[str, dict[str, float]], last: dict[str, dict[str, float]]
) -> list[str]:
    """What the services' status counters say went wrong (``last``: each one's newest
    :func:`status_counters`; ``first``: its first answer to this monitor, so the warning says
    how many came while it watched).

    Parameters
    ----------
    first, last : dict
        Service name -> counters, as :func:`status_counters` returns them.
    """
    out: list[str] = []
    for name in sorted(last):
        now, then = last[name], first.get(name, {})
        grew = {k: v - then.get(k, 0.0) for k, v in now.items() if v > then.get(k, 0.0)}
        n = now.get("extrapolated_buffers", 0.0)
        if n > 0:
            lead = now.get("extrapolated_max_ms", 0.0)
            seen = _while_watched(grew, "extrapolated_buffers")
            out.append(
                f"{name}: {n:.0f} buffer(s) extrapolated past the truth they are made from "
                f"(by up to {lead:.1f} ms{seen}): the states of the window's end arrived "
                "after the window was made"
            )
        misses = now.get("deadline_misses", 0.0)
        if misses > 0:
            out.append(
                f"{name}: {misses:.0f} deadline miss(es){_while_watched(grew, 'deadline_misses')}: "
                "its realtime timer fell behind (an overloaded CPU, or a step slower than its "
                "period)"
            )
    return out


def _while_watched(grew: dict[str, float], key: str) -> str:
    return f", {grew[key]:.0f} while watched" if key in grew else ""


def _num(v: float | None, fmt: str) -> str:
    return "-" if v is None or not math.isfinite(v) else format(v, fmt)


def render(snap: dict[str, Any]) -> str:
    """The table as text."""
    base = f"{snap['prefix']}/{snap['vehicle']}/"
    lines = [
        f"hil monitor  {', '.join(snap['connect'])}  {base}**  "
        f"({snap['listened_s']:.0f} s)  {time.strftime('%H:%M:%S')}",
        "alive: "
        + (", ".join(snap["alive"]) or "nobody")
        + (f"   not alive: {', '.join(snap['missing'])}" if snap["missing"] else ""),
        "",
        f"{'key':<26} {'type':<13} {'msgs':>7} {'rate Hz':>8} {'nom':>5} {'jit ms':>7} "
        f"{'size B':>7} {'gaps':>5} {'back':>5} {'errors':>6}  last error",
    ]
    for r in snap["topics"]:
        key = r["key"][len(base) :] if r["key"].startswith(base) else r["key"]
        nom = "-" if not r["nominal_hz"] else f"{r['nominal_hz']:g}"
        lines.append(
            f"{key:<26} {r['type']:<13} {r['count']:>7} {_num(r['rate_hz'], '.1f'):>8} {nom:>5} "
            f"{_num(r['jitter_ms'], '.1f'):>7} {r['size_b']:>7} {r['gaps']:>5} "
            f"{r['backwards']:>5} {r['errors']:>6}  {r['last_error'][:60]}"
        )
    if not snap["topics"]:
        lines.append("(no message yet)")
    for w in snap.get("warnings", []):
        lines.append(f"WARNING: {w}")
    return "\n".join(lines)
