"""Pure plausibility checks (shared/plausibility.py) and bounded reject reasons (shared/bus.py)."""

from __future__ import annotations

import numpy as np

from shared.bus import Counters
from shared.plausibility import (
    BEACON_BOUND_S,
    FUTURE_BOUND_S,
    INTAKE_BURST,
    REJECT_CODES,
    SEQ_BACK_WINDOW,
    SEQ_MAX_COPIES,
    SEQ_RESYNC_RUN,
    UNTRUSTED_CODES,
    IntakeGate,
    SeqWindow,
    beacon_plausible,
    done_plausible,
    future_dated,
    reject_code,
    tick_plausible,
    track_plausible,
)


def test_only_the_next_tick_is_taken() -> None:
    assert tick_plausible(5, 0.25, 0.05, expected=5) is None
    assert tick_plausible(15, 0.75, 0.05, expected=5) == "tick_not_next"
    assert tick_plausible(6, 0.30, 0.05, expected=5) == "tick_not_next"
    assert tick_plausible(4, 0.20, 0.05, expected=5) == ""  # an old one again: ignored
    assert tick_plausible(5, 9.0, 0.05, expected=5) == "tick_inconsistent"


def test_dones_are_bounded_in_tick_and_counts() -> None:
    prev = {7: 10}
    ok = done_plausible(11, 0.55, {7: 11}, 10, prev, max_tick=11, dt_s=0.05)
    assert ok is None
    assert done_plausible(21, 1.05, {7: 11}, 10, prev, 11, 0.05) == "done_future_tick"
    assert done_plausible(3, 0.15, {7: 11}, 10, prev, 11, 0.05) == "done_past_tick"
    assert done_plausible(10, 0.5, {7: 99}, 10, prev, 11, 0.05) == ""  # a repeat: ignored
    assert done_plausible(11, 0.55, {7: 9}, 10, prev, 11, 0.05) == "done_counts"
    assert done_plausible(11, 0.55, {7: 10**6}, 10, prev, 11, 0.05) == "done_counts"
    assert done_plausible(11, 7.0, {7: 11}, 10, prev, 11, 0.05) == "done_inconsistent"
    assert done_plausible(0, 0.0, {7: 3}, None, None, 0, 0.05) is None


def test_beacons_cannot_move_an_established_epoch_ahead() -> None:
    epoch = 1000.0
    assert beacon_plausible(None, 1005.0, 5.0) is None  # the first one sets it
    assert beacon_plausible(None, 1005.0, -3.0) == "beacon_ahead"
    assert beacon_plausible(epoch, 1010.0, 10.0 + BEACON_BOUND_S / 2) is None
    assert beacon_plausible(epoch, 1010.0, 10.0 + BEACON_BOUND_S * 2) == "beacon_ahead"
    assert beacon_plausible(epoch, 1010.0, 1010.0) == "beacon_ahead"  # t + 1000 s
    assert beacon_plausible(epoch, 1010.0, 9.0) is None  # late by a second: plausible
    assert beacon_plausible(epoch, 1010.0, -500.0) == "beacon_behind"


def test_future_dates_and_tracks() -> None:
    assert not future_dated(1.0, None)
    assert not future_dated(1.0 + FUTURE_BOUND_S, 1.0)
    assert future_dated(1.0 + FUTURE_BOUND_S + 1e-6, 1.0)
    track = np.array([[0.9, 0, 0], [0.95, 0, 0], [1.0, 0, 0]])
    assert track_plausible(track, 1.0)
    assert not track_plausible(track, 0.96)  # reaches past its own message
    assert not track_plausible(track[::-1], 1.0)  # not in time order
    assert track_plausible(np.zeros((0, 7)), 1.0)


def test_sequence_window() -> None:
    w = SeqWindow()
    assert all(w.accept(s, 0.05 * s, 0.05 * s) for s in range(1, 40))
    assert w.accept(39 - SEQ_BACK_WINDOW, 2.0, 2.0)  # reordered / held back
    assert not w.accept(39 - SEQ_BACK_WINDOW - 1, 2.0, 2.0)
    assert not w.accept(10**9, 2.0, 2.0)  # a hijack attempt
    assert w.accept(40, 2.0, 2.0)  # the real publisher goes on
    copies = [w.accept(40, 2.0, 2.0) for _ in range(10)]
    assert copies.count(True) == SEQ_MAX_COPIES - 1  # the first one was above
    # A publisher restarted by hand numbers from 1 again: taken after a consecutive run.
    assert all(w.accept(s, 0.05 * s, 0.05 * s) for s in range(41, 300))
    results = [w.accept(s, 16.0, 16.0) for s in range(1, SEQ_RESYNC_RUN + 3)]
    assert results[: SEQ_RESYNC_RUN - 1] == [False] * (SEQ_RESYNC_RUN - 1)
    assert all(results[SEQ_RESYNC_RUN - 1 :])


def test_intake_gate_bounds_a_flood() -> None:
    g = IntakeGate()
    taken = sum(g.allow(10.0 + i * 1e-5) for i in range(10_000))  # 100 kHz for 0.1 s
    assert INTAKE_BURST <= taken <= INTAKE_BURST + 100 + 1
    assert g.allow(20.0)  # a quiet input afterwards passes again


def test_reject_reasons_are_a_bounded_set() -> None:
    c = Counters()
    for i in range(5000):
        code = reject_code(f"field tau_surge_n={1e5 + i} out of range")
        c.reject_reasons[code] += 1
    assert dict(c.reject_reasons) == {"other": 5000}
    assert reject_code("seq_window") == "seq_window"
    assert set(REJECT_CODES) > UNTRUSTED_CODES
    assert "malformed" not in UNTRUSTED_CODES and "future_dated" in UNTRUSTED_CODES
