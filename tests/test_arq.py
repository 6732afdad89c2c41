"""The offload ARQ core (services/modem/arq.py) under loss, duplication, reordering, restarts.

No processes: a sender and a receiver are driven period by period over an emulated channel
whose impairments hypothesis chooses; either end may "crash" (lose what it had not flushed)
and be rebuilt from its journal. Whatever happens, every frame is delivered exactly once, in
order, and every transfer's SHA-256 verifies.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.modem.arq import (
    KIND_FILE,
    KIND_SYNTHETIC,
    STATE_VERIFIED,
    ArqReceiver,
    ArqSender,
    DirSink,
    FileJournal,
    FrameIn,
    MemoryJournal,
    MemorySink,
    read_records,
    receiver_log,
    sender_log,
    synthetic_bytes,
)

FRAME = 64


def _file_bytes(n: int) -> bytes:
    return np.random.default_rng(7).bytes(n)


class Link:
    """Sender, receiver and the channel between them, stepped in periods of 1 s."""

    def __init__(self, seed: int, rto_s: float = 3.0, window: int = 32) -> None:
        self.rng = np.random.default_rng(seed)
        self.sj, self.rj = MemoryJournal(), MemoryJournal()
        self.sink = MemorySink()
        self.files: dict[int, bytes] = {}
        self.rto_s, self.window = rto_s, window
        self.tx = self._sender()
        self.rx = ArqReceiver(self.rj, self.sink, max_ranges=4)
        self.in_transit: list[tuple[int, FrameIn]] = []  # (due period, frame)
        self.acks: list[tuple[int, list, float]] = []

    def _sender(self) -> ArqSender:
        return ArqSender(self.sj, self.rto_s, self.window, lambda t, o, n: self.files[t][o : o + n])

    def crash_sender(self) -> None:
        self.sj.crash()
        self.tx = self._sender()

    def crash_receiver(self) -> None:
        self.rj.crash()
        self.rx = ArqReceiver(self.rj, self.sink, max_ranges=4)

    def manifests(self, t: float) -> None:
        for tr in self.tx.transfers.values():
            self.rx.on_manifest(
                tr.tid, tr.kind, tr.closed, tr.frame_bytes, tr.size, tr.seed, tr.t_open_s,
                tr.sha256, t,
            )

    def step(self, k: int, slots: int, loss: float, dup: float, reorder: float) -> None:
        t = float(k)
        for _due, entries, t_made in [a for a in self.acks if a[0] <= k]:
            # frames still in transit when the ack was made are taken as lost (then
            # retransmitted: the receiver must suppress the copies)
            self.tx.on_ack(entries, t_made, loss_detect_s=0.5)
        self.acks = [a for a in self.acks if a[0] > k]
        for f in self.tx.select(t, slots):
            if self.rng.random() < loss:
                continue
            fin = FrameIn(f.tid, f.idx, len(f.data), f.digest, f.t_avail_s,
                          f.data if f.carry_payload else None)
            delay = int(self.rng.integers(1, 4)) if self.rng.random() < reorder else 0
            copies = 2 if self.rng.random() < dup else 1
            self.in_transit += [(k + delay, fin)] * copies
        self.tx.flush()
        if k % 2 == 0:
            self.manifests(t)
        now = [f for d, f in self.in_transit if d <= k]
        self.in_transit = [(d, f) for d, f in self.in_transit if d > k]
        self.rng.shuffle(now)  # type: ignore[arg-type]
        for fin in now:
            self.rx.on_frame(fin, t)
        if self.rng.random() > loss:  # the ack itself may be lost, and arrives 1-2 periods on
            self.acks.append((k + int(self.rng.integers(1, 3)), self.rx.ack(), t))
        else:
            self.rx.journal.flush()


def _delivered_exactly_once(link: Link) -> None:
    log = receiver_log(link.rj.records())
    seen: dict[int, list[int]] = {}
    for tid, idx, *_ in log["deliveries"]:  # type: ignore[attr-defined]
        seen.setdefault(tid, []).append(idx)
    for tid, tr in link.tx.transfers.items():
        assert seen.get(tid) == list(range(tr.n_frames())), f"transfer {tid}: {seen.get(tid)}"
        assert link.rx.transfers[tid].state == STATE_VERIFIED
        if tr.kind == KIND_FILE:
            assert link.sink.files[tid] == link.files[tid]
            assert link.sink.finished[tid] is True


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**16),
    loss=st.floats(0.0, 0.5),
    dup=st.floats(0.0, 0.3),
    reorder=st.floats(0.0, 0.5),
    crashes=st.lists(st.tuples(st.integers(0, 60), st.booleans()), max_size=4),
    sizes=st.lists(st.integers(1, 40 * FRAME), min_size=1, max_size=3),
)
def test_arq_exactly_once_in_order(
    seed: int, loss: float, dup: float, reorder: float,
    crashes: list[tuple[int, bool]], sizes: list[int],
) -> None:
    link = Link(seed)
    for tid, size in enumerate(sizes):
        kind = KIND_FILE if tid % 2 == 0 else KIND_SYNTHETIC
        if kind == KIND_FILE:
            link.files[tid] = _file_bytes(size)
        link.tx.open_transfer(tid, kind, FRAME, 11, 0.0)
        # grows in three steps, as a source at a rate does
        for part in (size // 3, 2 * size // 3, size):
            link.tx.grow(tid, part, part, 0, 0.0)
        link.tx.close(tid, 0.0)
    link.tx.flush()
    crash_at = dict(crashes)
    for k in range(400):
        if k in crash_at:
            if crash_at[k]:
                link.crash_sender()
            else:
                link.crash_receiver()
        link.step(k, slots=6, loss=loss, dup=dup, reorder=reorder)
        if link.tx.done() and not link.in_transit and all(
            tr.state == STATE_VERIFIED for tr in link.rx.transfers.values()
        ):
            break
    _delivered_exactly_once(link)
    assert link.tx.storage_bytes() == 0


def test_fast_retransmit_of_a_hole_named_by_an_ack() -> None:
    tx = ArqSender(MemoryJournal(), rto_s=100.0, window_frames=16)
    tx.open_transfer(0, KIND_SYNTHETIC, FRAME, 1, 0.0)
    tx.grow(0, 4 * FRAME, 4 * FRAME, 0, 0.0)
    assert [f.idx for f in tx.select(0.0, 4)] == [0, 1, 2, 3]
    assert tx.select(1.0, 4) == []  # nothing due before the timeout
    tx.on_ack([(0, 1, 0, [(2, 4)])], t_ack_s=1.0)  # frame 1 is a hole
    assert [(f.idx, f.retransmission) for f in tx.select(2.0, 4)] == [(1, True)]
    assert tx.counts["fast_retransmits"] == 1


def test_synthetic_sha_matches_a_direct_hash() -> None:
    link = Link(3)
    link.tx.open_transfer(5, KIND_SYNTHETIC, FRAME, 99, 0.0)
    link.tx.grow(5, 1000, 1000, 0, 0.0)
    link.tx.close(5, 0.0)
    direct = hashlib.sha256(
        b"".join(synthetic_bytes(99, 5, i * FRAME, min(FRAME, 1000 - i * FRAME)) for i in range(16))
    ).digest()
    assert link.tx.transfers[5].sha256 == direct


def test_receiver_rejects_a_corrupt_frame_and_accepts_it_again() -> None:
    rx = ArqReceiver(MemoryJournal(), MemorySink())
    rx.on_manifest(1, KIND_FILE, True, 4, 8, 0, 0.0, hashlib.sha256(b"abcdefgh").digest(), 0.0)
    from services.modem.arq import frame_digest

    bad = FrameIn(1, 0, 4, frame_digest(b"abcd"), 0.0, b"abcX")
    assert not rx.on_frame(bad, 0.0) and rx.counts["frames_corrupt"] == 1
    assert rx.on_frame(FrameIn(1, 1, 4, frame_digest(b"efgh"), 0.0, b"efgh"), 0.0)
    assert rx.ack() == [(1, 0, 0, [(1, 2)])]  # held beyond a hole
    assert rx.on_frame(FrameIn(1, 0, 4, frame_digest(b"abcd"), 0.0, b"abcd"), 1.0)
    assert rx.ack() == [(1, 2, STATE_VERIFIED, [])]
    assert not rx.on_frame(FrameIn(1, 0, 4, frame_digest(b"abcd"), 0.0, b"abcd"), 2.0)
    assert rx.counts["duplicates_suppressed"] == 1 and rx.counts["frames_delivered"] == 2


def test_file_journal_survives_a_torn_tail(tmp_path: Path) -> None:
    j = FileJournal(tmp_path / "j")
    tx = ArqSender(j, 1.0, 8)
    tx.open_transfer(0, KIND_SYNTHETIC, FRAME, 1, 0.0)
    tx.grow(0, 300, 300, 0, 0.5)
    tx.close(0, 1.0)
    j.close()
    with open(tmp_path / "j", "ab") as fh:
        fh.write(b"\x40\x00\x00\x00\x02partial")  # a record cut short by a crash
    j2 = FileJournal(tmp_path / "j")
    tx2 = ArqSender(j2, 1.0, 8)
    assert tx2.transfers[0].closed and tx2.transfers[0].size == 300
    assert tx2.transfers[0].sha256 == tx.transfers[0].sha256
    tx2.on_ack([(0, 5, 1, [])])
    j2.close()
    log = sender_log(read_records(tmp_path / "j"))
    assert log["acked"] == {0: {0, 1, 2, 3, 4}}


def test_dir_sink_renames_verified_file(tmp_path: Path) -> None:
    data = _file_bytes(200)
    rx = ArqReceiver(FileJournal(tmp_path / "rx.journal"), DirSink(tmp_path / "out"))
    rx.on_manifest(2, KIND_FILE, True, FRAME, 200, 0, 0.0, hashlib.sha256(data).digest(), 0.0)
    from services.modem.arq import frame_digest

    for i in reversed(range(4)):
        chunk = data[i * FRAME : (i + 1) * FRAME]
        rx.on_frame(FrameIn(2, i, len(chunk), frame_digest(chunk), 0.0, chunk), 1.0)
    assert (tmp_path / "out" / "transfer_2.bin").read_bytes() == data
    rx.journal.flush()
    # a restarted receiver knows it is done: nothing delivered twice
    rx2 = ArqReceiver(FileJournal(tmp_path / "rx.journal"), DirSink(tmp_path / "out"))
    assert rx2.transfers[2].state == STATE_VERIFIED and rx2.transfers[2].next_idx == 4


@pytest.mark.parametrize("crash", ["sender", "receiver"])
def test_restart_mid_transfer_file_journals(tmp_path: Path, crash: str) -> None:
    """A restart with real journal files, half-way through a file transfer."""
    data = _file_bytes(50 * FRAME + 17)

    def sender() -> ArqSender:
        return ArqSender(FileJournal(tmp_path / "tx"), 2.0, 16, lambda t, o, n: data[o : o + n])

    def receiver() -> ArqReceiver:
        return ArqReceiver(FileJournal(tmp_path / "rx"), DirSink(tmp_path / "out"), 8)

    tx, rx = sender(), receiver()
    tx.open_transfer(0, KIND_FILE, FRAME, 0, 0.0)
    tx.grow(0, len(data), len(data), 0, 0.0)
    tx.close(0, 0.0)
    rng = np.random.default_rng(1)
    for k in range(200):
        if k == 5:
            if crash == "sender":
                tx = sender()  # its unflushed records of this period are lost with it
            else:
                rx = receiver()
        t = float(k)
        frames = tx.select(t, 4)
        tr = tx.transfers[0]
        rx.on_manifest(0, KIND_FILE, True, FRAME, tr.size, 0, 0.0, tr.sha256, t)
        for f in frames:
            if rng.random() < 0.2:
                continue
            rx.on_frame(FrameIn(0, f.idx, len(f.data), f.digest, 0.0, f.data), t)
        tx.on_ack(rx.ack())
        tx.flush()
        if tx.done():
            break
    assert tx.done()
    assert (tmp_path / "out" / "transfer_0.bin").read_bytes() == data
    log = receiver_log(read_records(tmp_path / "rx"))
    idx = [d[1] for d in log["deliveries"]]  # type: ignore[attr-defined]
    assert idx == list(range(51))


def test_acks_stay_small_over_many_transfers() -> None:
    rx = ArqReceiver(MemoryJournal(), MemorySink())
    for tid in range(40):
        rx.on_manifest(tid, KIND_SYNTHETIC, True, FRAME, 10, 3, 0.0, bytes(32), 0.0)
        data = synthetic_bytes(3, tid, 0, 10)
        from services.modem.arq import frame_digest

        rx.on_frame(FrameIn(tid, 0, 10, frame_digest(data), 0.0, None), 0.0)
    assert all(tr.state != STATE_VERIFIED for tr in rx.transfers.values())  # sha was zeros
    sizes = [len(rx.ack()) for _ in range(12)]
    assert sizes[0] == 40 and sizes[-1] == 0  # verdicts repeated, then dropped
    rx.on_manifest(99, KIND_SYNTHETIC, False, FRAME, 0, 3, 0.0, bytes(32), 0.0)
    assert [e[0] for e in rx.ack()] == [99]  # an open transfer is always named


def test_finished_transfers_leave_the_senders_work() -> None:
    tx = ArqSender(MemoryJournal(), 1.0, 16)
    for tid in range(3):
        tx.open_transfer(tid, KIND_SYNTHETIC, FRAME, 1, 0.0)
        tx.grow(tid, 2 * FRAME, 2 * FRAME, 0, 0.0)
        tx.close(tid, 0.0)
    tx.select(0.0, 6)
    tx.on_ack([(0, 2, 1, []), (1, 2, 1, [])])
    assert [tr.tid for tr in tx.active()] == [2] and not tx.done()
    tx.on_ack([(2, 2, 1, [])])
    assert tx.done() and tx.storage_bytes() == 0 and tx.sendable(5.0) == 0
