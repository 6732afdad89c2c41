"""The checks of form of `hil check NAME`: is what claims to be service NAME right by the protocol?

The topics checked are the service's declared ``OUTPUTS`` (``services/NAME/service.py``) with
the rates of the ``TOPICS`` table (``shared/protocol.py``). For each output topic:

* ``received``  at least one message in the listening window (topics without a fixed rate may
  stay silent);
* ``decode``    every message decodes and validates as the topic's type;
* ``rate``      the mean rate is within ``--tolerance`` of the nominal one (wall clock in
  realtime; simulated time, from the headers, in lockstep);
* ``seq``       sequence numbers go up by exactly one (no gap, no duplicate, no reordering);
* ``time``      header times strictly increase;

for acquisition buffers also ``shape`` (channels x samples), ``sample rate`` and ``windows``
(``t_s = t0 + n / fs`` and each window starts where the previous ended); and for the service:
``alive`` (liveliness token), ``status`` (optional JSON status answer), ``clock`` (realtime:
buffers arrive no later than the localizer accepts, measured against the run's time beacons)
and ``done`` (lockstep: a Done for every tick). Then the checks of meaning
(:mod:`hil.bringup.meaning`): the outputs against the run's truth and the emulated twin. One
PASS/FAIL/SKIP line per check with the reason; the exit status is 1 when any check fails.

This module holds the checks, pure functions of what was collected; :mod:`hil.bringup.live`
listens to a run for them, :mod:`hil.bringup.offline` reads them from a recording.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path

from shared.protocol import (
    AcqBuffer,
    ClockTick,
    DecodeError,
    Done,
    FrameAck,
    Message,
    Topic,
    decode,
)


@dataclass(frozen=True)
class Check:
    """One line of the report: ``ok`` True (PASS), False (FAIL) or None (SKIP).

    ``info``: a line that judges nothing (``ok`` None), printed INFO: what the device chose
    where the contract leaves a choice, or how far it is from the project's own model.
    """

    ok: bool | None
    what: str
    reason: str
    info: bool = False

    def line(self) -> str:
        word = "INFO" if self.info else {True: "PASS", False: "FAIL", None: "SKIP"}[self.ok]
        return f"{word}  {self.what:<24} {self.reason}"


def info(what: str, reason: str) -> Check:
    """An INFO line (judges nothing)."""
    return Check(None, what, reason, info=True)


RATE_AT_MOST = frozenset({"thrust"})
"""Topics whose nominal rate is the most they may carry, not what they must: a controller
commands on each valid fix (or every tick), so with fixes lost its rate is lower
(docs/contracts/controller.md); a rate above the nominal one still fails."""


@dataclass(frozen=True)
class Expect:
    """What an acquisition buffer must look like."""

    n_channels: int = 4
    n_samples: int = 500
    fs_hz: float = 10_000.0
    max_age_s: float = 0.5


# ---------------------------------------------------------------------------------------------
# The checks (pure functions of what was collected)


def _decoded(
    topic: Topic, items: list[tuple[float, bytes]]
) -> tuple[list[tuple[float, Message]], list[str]]:
    ok, bad = [], []
    for t, payload in items:
        try:
            ok.append((t, decode(payload, topic.message)))
        except DecodeError as exc:
            bad.append(str(exc))
    return ok, bad


def clock_mode(ticks: list[tuple[float, bytes]]) -> tuple[str, float | None]:
    """('lockstep' | 'realtime' | 'none', epoch estimate) from the clock topic."""
    decoded = []
    for t, p in ticks:
        try:
            decoded.append((t, decode(p, ClockTick)))
        except DecodeError:
            continue
    if not decoded:
        return "none", None
    if len(decoded) >= 3:
        spans = [b.t_s - a.t_s for (_, a), (_, b) in itertools.pairwise(decoded)]
        if max(spans) < 0.5:
            return "lockstep", None
    # Realtime time beacons carry the run's time at publication: epoch = arrival - t_s.
    return "realtime", min(t - m.t_s for t, m in decoded)


def check_topic(
    topic: Topic,
    items: list[tuple[float, bytes]],
    clock: str,
    listened_s: float,
    tolerance: float,
) -> tuple[list[Check], list[tuple[float, Message]]]:
    """The generic checks of one output topic."""
    key = topic.suffix
    if not items:
        return [_check_received(topic, listened_s)], []
    good, bad = _decoded(topic, items)
    out = [_check_decode(topic, len(items), bad)]
    if topic.rate_hz > 0:
        out.append(_check_rate(topic, items, good, clock, tolerance))
    seqs = [m.seq for _, m in good]
    out.append(_check_seq(key, seqs))
    out.append(_check_time(key, [m.t_s for _, m in good], seqs))
    return out, good


def _check_received(topic: Topic, listened_s: float) -> Check:
    """``received`` when nothing came: a FAIL for a topic with a rate, else a SKIP."""
    key = topic.suffix
    if topic.rate_hz > 0:
        return Check(False, f"{key} received", f"no message in {listened_s:.1f} s")
    return Check(None, f"{key} received", "none (sent on demand only)")


def _check_decode(topic: Topic, n: int, bad: list[str]) -> Check:
    """``decode``: all ``n`` messages decode, or how many did not (``bad``: their errors)."""
    key, name = topic.suffix, topic.message.__name__
    if bad:
        return Check(
            False, f"{key} decode", f"{len(bad)} of {n} rejected as {name}; last: {bad[-1]}"
        )
    return Check(True, f"{key} decode", f"{n} of {n} decode as {name}")


def _check_rate(
    topic: Topic,
    items: list[tuple[float, bytes]],
    good: list[tuple[float, Message]],
    clock: str,
    tolerance: float,
) -> Check:
    """``rate``: the mean rate against the nominal one, over the headers' simulated time in
    lockstep (a lockstep run goes as fast as it can, so arrival times say nothing of the rate)
    and over arrival times in realtime."""
    key = topic.suffix
    if clock == "lockstep":
        times = [m.t_s for _, m in good]
        basis = "simulated time (lockstep)"
    else:
        times = [t for t, _ in items]
        basis = "wall clock"
    min_n = max(3, math.ceil(topic.rate_hz) + 1)
    if len(times) < min_n or times[-1] <= times[0]:
        return Check(
            None, f"{key} rate", f"{len(times)} messages: too few to measure (listen longer)"
        )
    rate = (len(times) - 1) / (times[-1] - times[0])
    err = (rate - topic.rate_hz) / topic.rate_hz
    if topic.name in RATE_AT_MOST:
        text = (
            f"{rate:.2f} Hz ({basis}), at most {topic.rate_hz:g} Hz + {100 * tolerance:.0f} % "
            "(one a period at most; fewer when fixes are invalid)"
        )
        return Check(err <= tolerance, f"{key} rate", text)
    text = f"{rate:.2f} Hz ({basis}), nominal {topic.rate_hz:g} Hz ± {100 * tolerance:.0f} %"
    return Check(abs(err) <= tolerance, f"{key} rate", text)


def _check_seq(key: str, seqs: list[int]) -> Check:
    """``seq``: sequence numbers go up by exactly one (gaps, repeats and reordering fail)."""
    gaps = [(a, b) for a, b in itertools.pairwise(seqs) if b > a + 1]
    back = [(a, b) for a, b in itertools.pairwise(seqs) if b <= a]
    if not seqs:
        return Check(None, f"{key} seq", "nothing decoded")
    if gaps or back:
        parts = []
        if gaps:
            lost = sum(b - a - 1 for a, b in gaps)
            parts.append(
                f"{len(gaps)} gap(s), {lost} number(s) missing, first {gaps[0][0]} -> {gaps[0][1]}"
            )
        if back:
            parts.append(f"{len(back)} went back or repeated, first {back[0][0]} -> {back[0][1]}")
        return Check(False, f"{key} seq", "; ".join(parts))
    return Check(True, f"{key} seq", f"{seqs[0]} .. {seqs[-1]}, consecutive")


def _check_time(key: str, ts: list[float], seqs: list[int]) -> Check:
    """``time``: header times ``ts`` strictly increase (``seqs``, the same messages' numbers,
    name the first offender)."""
    stuck = [i for i in range(1, len(ts)) if ts[i] <= ts[i - 1]]
    if not ts:
        return Check(None, f"{key} time", "nothing decoded")
    if stuck:
        i = stuck[0]
        return Check(
            False,
            f"{key} time",
            f"{len(stuck)} not increasing; first t_s {ts[i - 1]:.6f} -> {ts[i]:.6f} "
            f"(seq {seqs[i]})",
        )
    return Check(True, f"{key} time", f"t_s {ts[0]:.3f} .. {ts[-1]:.3f} s, increasing")


def check_buffers(good: list[tuple[float, Message]], expect: Expect) -> list[Check]:
    """Shape, sample rate and window continuity of acquisition buffers."""
    bufs = [m for _, m in good if isinstance(m, AcqBuffer)]
    if not bufs:
        return []
    out = []
    wrong = [
        b for b in bufs if (b.n_channels, b.n_samples) != (expect.n_channels, expect.n_samples)
    ]
    want = f"{expect.n_channels} x {expect.n_samples}"
    if wrong:
        shapes = sorted({f"{b.n_channels} x {b.n_samples}" for b in wrong})
        out.append(
            Check(
                False,
                "acq/buffer shape",
                f"{len(wrong)} of {len(bufs)} buffers are {', '.join(shapes)}, expected {want}",
            )
        )
    else:
        out.append(Check(True, "acq/buffer shape", f"all {len(bufs)} buffers are {want}"))
    bad_fs = [b.fs_hz for b in bufs if abs(b.fs_hz - expect.fs_hz) > 1e-6 * expect.fs_hz]
    if bad_fs:
        out.append(
            Check(
                False,
                "acq/buffer sample rate",
                f"{len(bad_fs)} buffers at {bad_fs[0]:g} Hz, expected {expect.fs_hz:g} Hz",
            )
        )
    else:
        out.append(Check(True, "acq/buffer sample rate", f"{expect.fs_hz:g} Hz"))
    problems = []
    for b in bufs:
        end = b.t0_s + b.n_samples / b.fs_hz
        if abs(b.t_s - end) > 1e-6:
            problems.append(f"seq {b.seq}: t_s {b.t_s:.6f} is not t0 + n/fs = {end:.6f}")
            break
    for a, b in itertools.pairwise(bufs):
        if b.seq <= a.seq:
            continue
        expected = a.t0_s + (b.seq - a.seq) * a.n_samples / a.fs_hz
        if abs(b.t0_s - expected) > 1e-6:
            problems.append(
                f"seq {b.seq}: window starts at {b.t0_s:.6f} s, the previous ended at "
                f"{a.t0_s + a.n_samples / a.fs_hz:.6f} s"
            )
            break
    if problems:
        out.append(Check(False, "acq/buffer windows", "; ".join(problems)))
    else:
        out.append(Check(True, "acq/buffer windows", "t_s = t0 + n/fs, windows contiguous"))
    return out


def check_acks(good: list[tuple[float, Message]]) -> list[Check]:
    """Offload acknowledgements (ship modem): a receiver's state only moves forward. Per
    transfer, ``next_index`` never goes down and a verdict (verified, failed) is never taken
    back: a modem that forgets what it acknowledged, e.g. after a restart, fails here."""
    acks = [m for _, m in good if isinstance(m, FrameAck)]
    if not acks:
        return []
    last: dict[int, tuple[int, int]] = {}
    for m in acks:
        for tid, nxt, state, _n in m.entries.tolist():
            prev = last.get(tid)
            if prev is not None and (nxt < prev[0] or (prev[1] != 0 and state != prev[1])):
                return [
                    Check(
                        False,
                        "modem/ack progress",
                        f"seq {m.seq}: transfer {tid} went from next_index {prev[0]} state "
                        f"{prev[1]} to {nxt} state {state}",
                    )
                ]
            last[tid] = (nxt, state)
    return [
        Check(
            True,
            "modem/ack progress",
            f"{len(acks)} acks, {len(last)} transfer(s): next_index and verdicts only advance",
        )
    ]


def check_age(
    good: list[tuple[float, Message]], epoch: float | None, max_age_s: float, key: str
) -> Check:
    """Realtime: how late messages arrive relative to the time they carry."""
    if epoch is None or not good:
        return Check(None, f"{key} clock", "no realtime run clock seen (no time beacon)")
    ages = [t - epoch - m.t_s for t, m in good]
    worst, first = max(ages), min(ages)
    text = (
        f"arrive {1000 * first:.0f} .. {1000 * worst:.0f} ms after their t_s "
        f"(accepted up to {1000 * max_age_s:.0f} ms)"
    )
    return Check(first > -0.1 and worst <= max_age_s, f"{key} clock", text)


def check_dones(dones: list[tuple[float, bytes]], name: str) -> Check:
    ds = []
    for _, p in dones:
        try:
            ds.append(decode(p, Done))
        except DecodeError as exc:
            return Check(False, "done", f"a Done of {name} does not decode: {exc}")
    if not ds:
        return Check(False, "done", f"lockstep ticks run but {name} published no Done")
    ticks = [d.tick for d in ds]
    skipped = [(a, b) for a, b in itertools.pairwise(ticks) if b != a + 1]
    if skipped:
        return Check(False, "done", f"ticks not consecutive: {skipped[0][0]} -> {skipped[0][1]}")
    for a, b in itertools.pairwise(ds):
        ca, cb = a.counts(), b.counts()
        if any(cb.get(k, 0) < v for k, v in ca.items()):
            return Check(False, "done", f"put counts went down at tick {b.tick}")
    return Check(
        True,
        "done",
        f"ticks {ticks[0]} .. {ticks[-1]}, counts non-decreasing; header seq {_done_seq_rule(ds)}"
        " (the contract leaves the numbering of a Done's seq to the device)",
    )


def _done_seq_rule(ds: list[Done]) -> str:
    """How a service numbers its Dones' header ``seq``, in words (a choice of the device)."""
    if all(d.seq == d.tick for d in ds):
        return "= tick (from 0, as the emulated services)"
    if all(d.seq == d.tick + 1 for d in ds):
        return "= tick + 1 (from 1, as its data topics)"
    seqs = [d.seq for d in ds]
    if all(b == a + 1 for a, b in itertools.pairwise(seqs)):
        return f"consecutive from {seqs[0]}"
    return f"{seqs[0]} .. {seqs[-1]}, not consecutive"


def expect_from_run(run_dir: Path | None, base: Expect) -> Expect:
    """Buffer shape and rate from the run's acquisition config, when the run folder has it."""
    if run_dir is None:
        return base
    try:
        data = json.loads((run_dir / "config" / "acquisition.json").read_text(encoding="utf-8"))
        ch = data["service"]["channel"]
        return Expect(
            n_channels=len(ch["hydrophones_m"]),
            n_samples=int(ch["n_samples"]),
            fs_hz=float(ch["fs_hz"]),
            max_age_s=base.max_age_s,
        )
    except (OSError, ValueError, KeyError, TypeError):
        return base
