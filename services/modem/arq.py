"""Selective-repeat ARQ for the optical data offload: a pure sender and a pure receiver.

The AUV's modem (:class:`ArqSender`) holds transfers (a file, or a synthetic source growing at
a rate) in the AUV's storage, cut into frames of ``frame_bytes``: frame ``i`` of transfer ``t``
is bytes ``[i F, i F + n)``, so a frame is named by ``(t, i)`` and needs no sequence table.
Each period it is given a number of frame slots (the optical channel's capacity) and fills
them with frames whose retransmission timeout has run out (oldest first), then new frames
within the window. The ship's modem (:class:`ArqReceiver`) journals every new, intact frame
before it acknowledges it, suppresses duplicates, delivers each transfer's frames in order
exactly once, and verifies the transfer's SHA-256 once it is closed and complete. Its acks
(selective: per transfer the next index it needs plus ranges held beyond it) go back on the
return channel; the sender frees a frame's storage once acked.

Durability. Both ends write every state change to a :class:`Journal` (an append-only record
log; :class:`FileJournal` on disk, :class:`MemoryJournal` in tests) and rebuild their state by
replaying it, so a restart of either end loses nothing:

- the sender journals transfers (open, growth, close with SHA-256), the frames it sent each
  period and the cumulative acks it applied, so a restarted sender knows what is in flight
  (a resend counts as a retransmission) and frees nothing it was not told was delivered;
- the receiver journals each frame it accepts (with its payload, for files) and each delivery;
  delivery records are the application's log, so a frame delivered before a crash is never
  delivered again, and a frame acked is always in the journal;
- both ends journal their counters, so they survive a kill of the process.

Storage is freed only by the cumulative part of an ack (every frame below ``next_index`` has
been delivered to the ship's application); the selective ranges only stop retransmissions. A
frame that the ship held out of order and then lost (a damaged journal record) is thus still
in the AUV's storage, and the next ack that does not name it has it sent again.

A damaged record (its CRC fails) is skipped, counted and reported (:class:`JournalScan`); the
records after it are kept. Only a torn tail (a write cut short by a crash) is cut.

Nothing here does I/O except through the journal and the output-sink interfaces, and nothing
reads a clock: times are passed in.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

KIND_FILE = 1
KIND_SYNTHETIC = 2
STATE_OPEN = 0
STATE_VERIFIED = 1
STATE_FAILED = 2

# Journal record types (one byte each).
R_OPEN = 1  # sender: transfer opened
R_GROW = 2  # sender: transfer grew (admitted size, source position, overflow so far)
R_CLOSE = 3  # sender: transfer closed (final size, SHA-256)
R_ACKED = 4  # sender: frames [a, b) of a transfer acknowledged
R_MANIFEST = 5  # receiver: a transfer's manifest
R_FRAME = 6  # receiver: a frame accepted (payload follows for files)
R_DELIVER = 7  # receiver: a frame delivered in order (read only: R_DELIVERED replaces it)
R_VERDICT = 8  # receiver: a transfer verified (1) or failed (2)
R_SENT = 9  # sender: frames of a transfer put on the channel in one period
R_COUNTS = 10  # either end: its counters (a JSON object), as of this flush
R_DELIVERED = 11  # receiver: frames [first, end) of a transfer delivered in order at once
R_MAX = R_DELIVERED

_OPEN = struct.Struct("<IBIQd")  # tid, kind, frame_bytes, seed, t_open
_GROW = struct.Struct("<IQQQd")  # tid, size, source position, overflow total, t
_CLOSE = struct.Struct("<IQ32s")  # tid, size, sha256
_ACKED = struct.Struct("<III")  # tid, first, end
_MANIFEST = struct.Struct("<IBBIQQd32s")  # tid, kind, closed, frame_bytes, size, seed, t, sha
_FRAME = struct.Struct("<IIIQd")  # tid, idx, n_bytes, digest, t_avail
_DELIVER = struct.Struct("<IIIdd")  # tid, idx, n_bytes, t_avail, t_deliver
_VERDICT = struct.Struct("<IBd32s")  # tid, state, t, sha computed
_SENT = struct.Struct("<Id")  # tid, t; then u32 frame indices
_DELIVERED = struct.Struct("<IIIIId")  # tid, first, end, frame_bytes, last n, t; f64 t_avail
_REC_HEAD = struct.Struct("<IB")  # body length, type
_REC_TAIL = struct.Struct("<I")  # crc32 of type + body
#: No record is longer (a frame of at most 1 MiB with its descriptor, or a period's sends):
#: a longer length field is damage, not a record.
MAX_RECORD_BODY = 8 << 20


# ---------------------------------------------------------------------------------------------
# Content and digests


#: A synthetic transfer's bytes are made in chunks of this size (one generator per chunk), so
#: a frame of any length costs a slice, not a generator of its own.
SYNTHETIC_CHUNK_BYTES = 1 << 16


@lru_cache(maxsize=64)
def _synthetic_chunk(seed: int, tid: int, chunk: int) -> bytes:
    return np.random.default_rng([seed, tid, chunk]).bytes(SYNTHETIC_CHUNK_BYTES)


def synthetic_bytes(seed: int, tid: int, offset: int, n_bytes: int) -> bytes:
    """Bytes ``[offset, offset + n_bytes)`` of a synthetic transfer.

    The transfer's stream is chunk ``c`` = ``default_rng([seed, tid, c]).bytes(64 KiB)``, one
    after another: random bytes (incompressible, like sonar data) that either end can make
    anywhere without making what comes before, whatever the frame length.
    """
    c, o = divmod(offset, SYNTHETIC_CHUNK_BYTES)
    if o + n_bytes <= SYNTHETIC_CHUNK_BYTES:  # a frame inside one chunk: one slice
        return _synthetic_chunk(seed, tid, c)[o : o + n_bytes]
    out = []
    end = offset + n_bytes
    while offset < end:
        c, o = divmod(offset, SYNTHETIC_CHUNK_BYTES)
        take = min(SYNTHETIC_CHUNK_BYTES - o, end - offset)
        out.append(_synthetic_chunk(seed, tid, c)[o : o + take])
        offset += take
    return b"".join(out)


def frame_digest(data: bytes) -> int:
    """BLAKE2b-64 of one frame's bytes (the per-frame check on the wire)."""
    return int.from_bytes(hashlib.blake2b(data, digest_size=8).digest(), "little")


# ---------------------------------------------------------------------------------------------
# Journal


class Journal(Protocol):
    """An append-only log of records that survives the process (the ARQ's only I/O)."""

    def append(self, rtype: int, body: bytes) -> None: ...

    def flush(self) -> None: ...

    def records(self) -> Iterator[tuple[int, bytes]]: ...


class MemoryJournal:
    """A journal in memory: tests restart a sender or receiver from it."""

    def __init__(self) -> None:
        self.items: list[tuple[int, bytes]] = []
        self.pending: list[tuple[int, bytes]] = []

    def append(self, rtype: int, body: bytes) -> None:
        self.pending.append((rtype, bytes(body)))

    def flush(self) -> None:
        self.items.extend(self.pending)
        self.pending.clear()

    def crash(self) -> None:
        """Lose what was appended since the last flush (a process killed before flushing)."""
        self.pending.clear()

    def records(self) -> Iterator[tuple[int, bytes]]:
        return iter(list(self.items))


def encode_record(rtype: int, body: bytes) -> bytes:
    """``u32 length | u8 type | body | u32 crc32(type, body)``."""
    head = _REC_HEAD.pack(len(body), rtype)
    return head + body + _REC_TAIL.pack(zlib.crc32(head[4:] + body))


@dataclass
class JournalScan:
    """What reading a journal file found besides its good records.

    Attributes
    ----------
    damaged : int
        Stretches whose CRC (or length) failed, each skipped; the good records after them are
        kept. A flipped byte in a record's body costs that one record.
    skipped_bytes : int
        Bytes passed over in those stretches.
    tail_bytes : int
        A torn or damaged tail after the last good record (a write cut short by a crash).
    valid_end : int
        Offset just after the last good record (where new records go).
    """

    damaged: int = 0
    skipped_bytes: int = 0
    tail_bytes: int = 0
    valid_end: int = 0

    def describe(self) -> str:
        """One line for a log, empty when the journal was whole."""
        parts = []
        if self.damaged:
            parts.append(
                f"{self.damaged} damaged record(s) skipped ({self.skipped_bytes} bytes; the "
                "records after them are kept)"
            )
        if self.tail_bytes:
            parts.append(f"a torn tail of {self.tail_bytes} bytes cut")
        return "; ".join(parts)


def _good_record_at(data: bytes, off: int) -> int:
    """End offset of a good record starting at ``off``, or -1."""
    n = len(data)
    if off + _REC_HEAD.size + _REC_TAIL.size > n:
        return -1
    length, rtype = _REC_HEAD.unpack_from(data, off)
    if not 1 <= rtype <= R_MAX or length > MAX_RECORD_BODY:
        return -1
    end = off + _REC_HEAD.size + length
    if end + _REC_TAIL.size > n:
        return -1
    (crc,) = _REC_TAIL.unpack_from(data, end)
    if crc != zlib.crc32(data[off + 4 : end]):
        return -1
    return end + _REC_TAIL.size


def scan_records(data: bytes, scan: JournalScan | None = None) -> Iterator[tuple[int, bytes]]:
    """The good records of a journal's bytes, in order.

    A stretch that is not a good record is skipped: when its length field is intact the next
    good record starts right after it (one record lost); otherwise the scan moves on byte by
    byte to the next offset where a good record starts (a CRC-32 match by chance is 2^-32 per
    offset tried). What no good record follows is a torn tail.
    """
    scan = scan if scan is not None else JournalScan()
    off, n = 0, len(data)
    while off < n:
        end = _good_record_at(data, off)
        if end > 0:
            length, rtype = _REC_HEAD.unpack_from(data, off)
            yield rtype, data[off + _REC_HEAD.size : off + _REC_HEAD.size + length]
            off = scan.valid_end = end
            continue
        nxt = -1
        if off + _REC_HEAD.size <= n:
            length, _ = _REC_HEAD.unpack_from(data, off)
            guess = off + _REC_HEAD.size + length + _REC_TAIL.size
            if length <= MAX_RECORD_BODY and guess < n and _good_record_at(data, guess) > 0:
                nxt = guess
        p = off + 1
        while nxt < 0 and p < n:
            if _good_record_at(data, p) > 0:
                nxt = p
            p += 1
        if nxt < 0:
            scan.tail_bytes = n - off
            return
        scan.damaged += 1
        scan.skipped_bytes += nxt - off
        off = nxt


def read_records(path: Path, scan: JournalScan | None = None) -> Iterator[tuple[int, bytes]]:
    """Good records of a journal file in order (:func:`scan_records`); nothing if absent."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return iter(())
    return scan_records(data, scan)


class FileJournal:
    """A journal file. ``flush`` hands the records to the kernel (they survive a SIGKILL of the
    process); with ``fsync`` it also waits for the disk (they survive a power cut).

    Opening it cuts a torn tail and notes damage in :attr:`scan` (the owner logs it); damaged
    records in the middle stay in the file and every reader skips them.
    """

    def __init__(self, path: Path, fsync: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fsync = fsync
        self.scan = JournalScan()
        for _ in read_records(self.path, self.scan):
            pass
        self._fh = open(self.path, "ab")  # noqa: SIM115 - held for the process's life
        if self._fh.tell() != self.scan.valid_end:  # new records follow the last good one
            self._fh.truncate(self.scan.valid_end)
            self._fh.seek(self.scan.valid_end)
        self._buf: list[bytes] = []

    def append(self, rtype: int, body: bytes) -> None:
        self._buf.append(encode_record(rtype, body))

    def flush(self) -> None:
        if self._buf:
            self._fh.write(b"".join(self._buf))
            self._buf.clear()
        self._fh.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())

    def records(self) -> Iterator[tuple[int, bytes]]:
        self.flush()
        return read_records(self.path)

    def close(self) -> None:
        self.flush()
        self._fh.close()


# ---------------------------------------------------------------------------------------------
# Sender


@dataclass
class TxTransfer:
    """One transfer in the AUV's storage (sender side).

    Per frame: ``acked`` (delivered at the ship: the storage is freed), ``sacked`` (held at
    the ship out of order, as the latest ack says: not sent again, but not freed either),
    ``t_sent`` (last send, NaN never, -inf due at once) and ``t_avail`` (last byte stored).
    """

    tid: int
    kind: int
    frame_bytes: int
    seed: int
    t_open_s: float
    size: int = 0
    closed: bool = False
    sha256: bytes = bytes(32)
    acked: npt.NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    sacked: npt.NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    t_sent: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    t_avail: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    verdict: int = STATE_OPEN
    hasher: Any = field(default_factory=hashlib.sha256)
    hashed_frames: int = 0
    complete: bool = False  # closed and every frame acknowledged: nothing left to do

    def check_complete(self) -> bool:
        self.complete = self.closed and bool(self.acked.all())
        return self.complete

    def n_frames(self) -> int:
        """Frames that exist so far (complete ones; the last partial one once closed)."""
        full = self.size // self.frame_bytes
        return full + (1 if self.closed and self.size % self.frame_bytes else 0)

    def frame_len(self, idx: int) -> int:
        return min(self.frame_bytes, self.size - idx * self.frame_bytes)

    def frame_lens(self, idx: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        return np.minimum(self.frame_bytes, self.size - idx * self.frame_bytes)

    def _grow_arrays(self) -> None:
        n = self.n_frames()
        if n > self.acked.size:
            extra = n - self.acked.size
            self.acked = np.concatenate([self.acked, np.zeros(extra, bool)])
            self.sacked = np.concatenate([self.sacked, np.zeros(extra, bool)])
            self.t_sent = np.concatenate([self.t_sent, np.full(extra, np.nan)])
            self.t_avail = np.concatenate([self.t_avail, np.zeros(extra)])

    def unacked_bytes(self) -> int:
        """Bytes of this transfer still held in storage (not delivered at the ship)."""
        n = self.acked.size
        held = self.size - n * self.frame_bytes if not self.closed else 0
        if n == 0:
            return self.size
        lens = np.full(n, self.frame_bytes, np.int64)
        if self.closed:
            lens[-1] = self.frame_len(n - 1)
        return int(lens[~self.acked].sum()) + max(held, 0)

    def open_mask(self) -> npt.NDArray[np.bool_]:
        """Frames whose fate the sender does not know (neither delivered nor held)."""
        return ~self.acked & ~self.sacked


@dataclass(frozen=True)
class FrameOut:
    """A frame to put on the optical channel."""

    tid: int
    idx: int
    data: bytes
    digest: int
    t_avail_s: float
    retransmission: bool
    carry_payload: bool


#: Sender counters kept in its journal (``R_COUNTS``): they survive a kill of the process.
SENDER_COUNTS = (
    "frames_sent",
    "frames_retransmitted",
    "retransmitted_bytes",
    "sent_bytes",
    "acks_applied",
    "acked_bytes",
    "fast_retransmits",
    "backlog_peak_bytes",
)


class ArqSender:
    """AUV side of the ARQ (see the module docstring).

    Parameters
    ----------
    journal : Journal
        Replayed on construction: a sender built on the journal of one that died continues it.
    rto_s : float
        Retransmission timeout: a frame unacknowledged this long after it was sent is sent
        again (about the return channel's ack interval plus its delay, plus a margin).
    window_frames : int
        Most frames in flight (sent, neither delivered nor held at the ship) at once.
    read_file : callable, optional
        ``read_file(tid, offset, n) -> bytes`` for file transfers (the AUV's storage).
    extra_counts : sequence of str
        Counters of the owner (channel losses, ...) kept in the same journal record, so that
        they survive a kill too; :attr:`counts` holds them.
    """

    def __init__(
        self,
        journal: Journal,
        rto_s: float,
        window_frames: int,
        read_file: Callable[[int, int, int], bytes] | None = None,
        extra_counts: Iterable[str] = (),
    ) -> None:
        self.journal = journal
        self.rto_s = rto_s
        self.window_frames = window_frames
        self.read_file = read_file
        self.transfers: dict[int, TxTransfer] = {}
        self.source_pos = 0
        self.overflow_bytes = 0
        self.counts: dict[str, int] = dict.fromkeys((*SENDER_COUNTS, *extra_counts), 0)
        self.replay_notes: list[str] = []
        self._counts_journaled: dict[str, int] = {}
        self._replay()

    @property
    def backlog_peak_bytes(self) -> int:
        return self.counts["backlog_peak_bytes"]

    # -- journal replay -----------------------------------------------------------------------
    def _replay(self) -> None:
        last_t: dict[int, float] = {}
        orphans = 0
        for rtype, body in self.journal.records():
            try:
                if not self._replay_one(rtype, body, last_t):
                    orphans += 1
            except (struct.error, ValueError, KeyError):
                orphans += 1
        if orphans:
            self.replay_notes.append(
                f"{orphans} record(s) about transfers whose opening record is missing or "
                "damaged were ignored"
            )
        for tr in self.transfers.values():
            self._hash_ready(tr)
            tr.check_complete()
        self._counts_journaled = dict(self.counts)

    def _replay_one(self, rtype: int, body: bytes, last_t: dict[int, float]) -> bool:
        """Apply one record; False when it names a transfer this journal never opened."""
        if rtype == R_OPEN:
            tid, kind, fb, seed, t = _OPEN.unpack(body)
            self.transfers[tid] = TxTransfer(tid, kind, fb, seed, t)
            return True
        if rtype == R_COUNTS:
            saved: dict[str, int] = {}
            _last_counts(body, saved)
            self.counts.update((k, v) for k, v in saved.items() if k in self.counts)
            return True
        if rtype not in (R_GROW, R_CLOSE, R_ACKED, R_SENT):
            return True
        tid = struct.unpack_from("<I", body)[0]
        tr = self.transfers.get(tid)
        if tr is None:
            return False
        if rtype == R_GROW:
            _tid, size, pos, overflow, t = _GROW.unpack(body)
            if size >= tr.size and not tr.closed:
                self._apply_grow(tr, size, t)
            self.source_pos = max(self.source_pos, pos)
            self.overflow_bytes = max(self.overflow_bytes, overflow)
            last_t[tid] = t
        elif rtype == R_CLOSE:
            _tid, size, sha = _CLOSE.unpack(body)
            tr.size, tr.closed, tr.sha256 = size, True, sha
            n0 = tr.acked.size
            tr._grow_arrays()
            tr.t_avail[n0:] = last_t.get(tid, tr.t_open_s)
        elif rtype == R_ACKED:
            _tid, a, b = _ACKED.unpack(body)
            tr.acked[a:b] = True
        else:  # R_SENT
            _tid, t = _SENT.unpack_from(body)
            idx = np.frombuffer(body, np.uint32, offset=_SENT.size).astype(np.int64)
            tr.t_sent[idx[idx < tr.t_sent.size]] = t
        return True

    # -- workload -----------------------------------------------------------------------------
    def open_transfer(self, tid: int, kind: int, frame_bytes: int, seed: int, t_s: float) -> None:
        """Start a transfer (empty; :meth:`grow` adds bytes, :meth:`close` ends it)."""
        if tid in self.transfers:
            raise ValueError(f"transfer {tid} exists already")
        self.transfers[tid] = TxTransfer(tid, kind, frame_bytes, seed, t_s)
        self.journal.append(R_OPEN, _OPEN.pack(tid, kind, frame_bytes, seed, t_s))

    def _apply_grow(self, tr: TxTransfer, size: int, t_s: float) -> None:
        n0 = tr.acked.size
        tr.size = size
        tr._grow_arrays()
        tr.t_avail[n0:] = t_s

    def grow(
        self, tid: int, new_size: int, source_pos: int, overflow_bytes: int, t_s: float
    ) -> None:
        """Transfer ``tid`` now holds ``new_size`` bytes (the source is at ``source_pos``, and
        ``overflow_bytes`` were refused so far because storage was full)."""
        tr = self.transfers[tid]
        if tr.closed or new_size < tr.size:
            raise ValueError(f"transfer {tid}: cannot grow a closed transfer or shrink it")
        self._apply_grow(tr, new_size, t_s)
        self.source_pos, self.overflow_bytes = source_pos, overflow_bytes
        self.journal.append(R_GROW, _GROW.pack(tid, new_size, source_pos, overflow_bytes, t_s))
        self._hash_ready(tr)

    def close(self, tid: int, t_s: float) -> None:
        """No more bytes for ``tid``: its last partial frame exists now; SHA-256 is final."""
        tr = self.transfers[tid]
        n0 = tr.acked.size
        tr.closed = True
        tr._grow_arrays()
        tr.t_avail[n0:] = t_s
        self._hash_ready(tr)
        tr.sha256 = tr.hasher.digest()
        self.journal.append(R_CLOSE, _CLOSE.pack(tid, tr.size, tr.sha256))

    def _hash_ready(self, tr: TxTransfer) -> None:
        if tr.closed and tr.sha256 != bytes(32) and tr.hashed_frames == 0:
            return  # replayed: the journal has the final digest, no need to hash again
        n = tr.n_frames()
        if tr.hashed_frames >= n:
            return
        start = tr.hashed_frames * tr.frame_bytes
        end = min(n * tr.frame_bytes, tr.size)
        step = 1 << 22  # hash in large pieces: a C loop, not a Python one per frame
        for off in range(start, end, step):
            tr.hasher.update(self._read(tr, off, min(step, end - off)))
        tr.hashed_frames = n

    def _read(self, tr: TxTransfer, offset: int, n: int) -> bytes:
        if tr.kind == KIND_SYNTHETIC:
            return synthetic_bytes(tr.seed, tr.tid, offset, n)
        if self.read_file is None:
            raise RuntimeError("file transfer without a read_file callback")
        return self.read_file(tr.tid, offset, n)

    def frame_bytes_of(self, tr: TxTransfer, idx: int) -> bytes:
        return self._read(tr, idx * tr.frame_bytes, tr.frame_len(idx))

    def active(self) -> list[TxTransfer]:
        """Transfers with something left to send or to be acknowledged (a long mission makes
        many transfers: the finished ones cost nothing per period)."""
        return [tr for tr in self.transfers.values() if not tr.complete]

    def storage_bytes(self) -> int:
        """Bytes held in the AUV's storage: offered, not yet delivered at the ship."""
        return sum(tr.unacked_bytes() for tr in self.active())

    def offered_bytes(self) -> int:
        return sum(tr.size for tr in self.transfers.values())

    # -- acks ---------------------------------------------------------------------------------
    def on_ack(
        self,
        entries: Iterable[tuple[int, int, int, list[tuple[int, int]]]],
        t_ack_s: float | None = None,
        loss_detect_s: float = 0.1,
    ) -> int:
        """Apply one acknowledgement: ``(tid, next_index, state, [(first, end), ...])`` per
        transfer. Returns the number of frames newly delivered (and freed).

        Everything below ``next_index`` is delivered: freed. The ranges are frames held at the
        ship: they are not sent again while the acks keep naming them (one the ship lost
        comes out of the ranges and is sent again).

        With ``t_ack_s`` (when the receiver made the ack), a frame that the ack covers (index
        below the end of its last range) but does not hold, and that was sent at least
        ``loss_detect_s`` before ``t_ack_s``, is taken as lost and becomes due for
        retransmission at once, without waiting for its timeout (optical frames arrive within
        milliseconds, so such a frame is not late: it is gone)."""
        new = 0
        self.counts["acks_applied"] += 1
        for tid, nxt, state, ranges in entries:
            tr = self.transfers.get(tid)
            if tr is None:
                continue  # an ack for a transfer this sender never had: ignore it
            if state != STATE_OPEN:
                tr.verdict = state
            n = tr.acked.size
            nxt = min(max(nxt, 0), n)
            fresh = np.flatnonzero(~tr.acked[:nxt])
            if fresh.size:
                new += int(fresh.size)
                self.counts["acked_bytes"] += int(tr.frame_lens(fresh).sum())
                tr.acked[:nxt] = True
                self.journal.append(R_ACKED, _ACKED.pack(tid, int(fresh[0]), nxt))
            covered = min(max([nxt, *(b for _a, b in ranges)]), n)
            if covered > nxt:
                held = np.zeros(covered - nxt, bool)
                for a, b in ranges:
                    a, b = max(a, nxt), min(b, covered)
                    if a < b:
                        held[a - nxt : b - nxt] = True
                tr.sacked[nxt:covered] = held
            if t_ack_s is not None and covered:
                t_sent = tr.t_sent[:covered]
                gone = (
                    tr.open_mask()[:covered]
                    & (t_sent <= t_ack_s - loss_detect_s)
                    & (t_sent > -np.inf)
                )
                k = int(gone.sum())
                if k:
                    t_sent[gone] = -np.inf  # due now (select takes the oldest)
                    self.counts["fast_retransmits"] += k
            tr.check_complete()
        return new

    # -- sending ------------------------------------------------------------------------------
    def in_flight(self) -> int:
        return sum(
            int(np.count_nonzero(tr.open_mask() & ~np.isnan(tr.t_sent))) for tr in self.active()
        )

    def sendable(self, t_s: float) -> int:
        """How many frames :meth:`select` would send now given unlimited slots."""
        due = fresh = 0
        for tr in self.active():
            unknown = tr.open_mask()
            never = np.isnan(tr.t_sent)
            due += int(np.count_nonzero(unknown & ~never & (tr.t_sent <= t_s - self.rto_s)))
            fresh += int(np.count_nonzero(unknown & never))
        return due + min(fresh, max(self.window_frames - self.in_flight(), 0))

    def select(self, t_s: float, n_slots: int, carry_payload: bool = True) -> list[FrameOut]:
        """Frames for ``n_slots`` slots of this period: timed-out retransmissions first (oldest
        send first), then new frames in order while the window allows. The sends are
        journaled (a restarted sender knows what it had in flight)."""
        if n_slots <= 0:
            return []
        active = self.active()
        due: list[tuple[float, int, int]] = []
        for tr in active:
            sent = ~np.isnan(tr.t_sent)
            late = np.flatnonzero(tr.open_mask() & sent & (tr.t_sent <= t_s - self.rto_s))
            if late.size > n_slots:
                late = late[np.argsort(tr.t_sent[late], kind="stable")[:n_slots]]
            due.extend(
                zip(tr.t_sent[late].tolist(), [tr.tid] * late.size, late.tolist(), strict=True)
            )
        due.sort()
        picks: list[tuple[int, int, bool]] = [(tid, i, True) for _, tid, i in due[:n_slots]]
        room = max(self.window_frames - self.in_flight(), 0)
        left = min(n_slots - len(picks), room)
        for tr in active:
            if left <= 0:
                break
            fresh = np.flatnonzero(np.isnan(tr.t_sent) & tr.open_mask())[:left]
            picks.extend((tr.tid, i, False) for i in fresh.tolist())
            left -= fresh.size
        return self._emit(picks, t_s, carry_payload)

    def _emit(
        self, picks: list[tuple[int, int, bool]], t_s: float, carry_payload: bool
    ) -> list[FrameOut]:
        out: list[FrameOut] = []
        sent: dict[int, list[int]] = {}
        c = self.counts
        j = 0
        while j < len(picks):
            # A run of consecutive frames of one transfer is read from storage at once, and
            # its bookkeeping is done on arrays (a period carries thousands of frames).
            tid, first, again = picks[j]
            end = j + 1
            while end < len(picks) and picks[end] == (tid, first + end - j, again):
                end += 1
            tr = self.transfers[tid]
            fb, last = tr.frame_bytes, first + end - j
            blob = self._read(tr, first * fb, min(last * fb, tr.size) - first * fb)
            datas = [blob[o : o + fb] for o in range(0, len(blob), fb)]
            n_bytes = len(blob)
            tr.t_sent[first:last] = t_s
            sent.setdefault(tid, []).extend(range(first, last))
            c["frames_sent"] += last - first
            c["sent_bytes"] += n_bytes
            if again:
                c["frames_retransmitted"] += last - first
                c["retransmitted_bytes"] += n_bytes
            carry = carry_payload and tr.kind == KIND_FILE
            out.extend(
                FrameOut(tid, i, d, frame_digest(d), ta, again, carry)
                for i, d, ta in zip(
                    range(first, last), datas, tr.t_avail[first:last].tolist(), strict=True
                )
            )
            j = end
        for tid, idx in sent.items():
            self.journal.append(
                R_SENT, _SENT.pack(tid, t_s) + np.asarray(idx, np.uint32).tobytes()
            )
        return out

    def note_backlog(self) -> int:
        b = self.storage_bytes()
        self.counts["backlog_peak_bytes"] = max(self.counts["backlog_peak_bytes"], b)
        return b

    def flush(self) -> None:
        """Journal the counters (when they changed) and make the journal reach the kernel."""
        if self.counts != self._counts_journaled:
            self.journal.append(R_COUNTS, json.dumps(self.counts).encode())
            self._counts_journaled = dict(self.counts)
        self.journal.flush()

    def done(self) -> bool:
        """Every transfer closed and every frame acknowledged."""
        return not self.active()


# ---------------------------------------------------------------------------------------------
# Receiver


class OutputSink(Protocol):
    """Where delivered file bytes go (the ship's storage); writes are idempotent. ``flush``
    hands what was written to the kernel: the receiver calls it before its journal records a
    delivery durably, so a delivery on record is always in the sink."""

    def write(self, tid: int, offset: int, data: bytes) -> None: ...

    def flush(self) -> None: ...

    def read_all(self, tid: int) -> bytes: ...

    def finish(self, tid: int, ok: bool) -> None: ...


class MemorySink:
    """Output sink in memory (tests)."""

    def __init__(self) -> None:
        self.files: dict[int, bytearray] = {}
        self.finished: dict[int, bool] = {}

    def write(self, tid: int, offset: int, data: bytes) -> None:
        f = self.files.setdefault(tid, bytearray())
        if len(f) < offset + len(data):
            f.extend(bytes(offset + len(data) - len(f)))
        f[offset : offset + len(data)] = data

    def flush(self) -> None:
        pass

    def read_all(self, tid: int) -> bytes:
        return bytes(self.files.get(tid, b""))

    def finish(self, tid: int, ok: bool) -> None:
        self.finished[tid] = ok


class DirSink:
    """Output sink in a directory: ``transfer_<tid>.part``, renamed ``transfer_<tid>.bin`` once
    verified (``.failed`` if the SHA-256 does not match). Each open transfer's file stays open
    (a frame is a few hundred bytes: one open per frame would cost more than the write)."""

    def __init__(self, root: Path, fsync: bool = False) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.fsync = fsync
        self._open: dict[int, Any] = {}

    def _part(self, tid: int) -> Path:
        return self.root / f"transfer_{tid}.part"

    def write(self, tid: int, offset: int, data: bytes) -> None:
        fh = self._open.get(tid)
        if fh is None:
            path = self._part(tid)
            fh = self._open[tid] = open(path, "r+b" if path.exists() else "w+b")  # noqa: SIM115
        fh.seek(offset)
        fh.write(data)

    def flush(self) -> None:
        for fh in self._open.values():
            fh.flush()
            if self.fsync:
                os.fsync(fh.fileno())

    def read_all(self, tid: int) -> bytes:
        self.flush()
        for p in (self._part(tid), self.root / f"transfer_{tid}.bin"):
            if p.exists():
                return p.read_bytes()
        return b""

    def finish(self, tid: int, ok: bool) -> None:
        fh = self._open.pop(tid, None)
        if fh is not None:
            fh.flush()
            if self.fsync:
                os.fsync(fh.fileno())
            fh.close()
        part = self._part(tid)
        if part.exists():
            part.replace(self.root / f"transfer_{tid}.{'bin' if ok else 'failed'}")


@dataclass
class RxTransfer:
    """One transfer at the ship (receiver side)."""

    tid: int
    kind: int = 0
    frame_bytes: int = 0
    seed: int = 0
    size: int = -1  # unknown until the closed manifest
    closed: bool = False
    sha256: bytes = bytes(32)
    t_open_s: float = 0.0
    next_idx: int = 0
    held: dict[int, tuple[int, int, float, bytes | None]] = field(default_factory=dict)
    hasher: Any = field(default_factory=hashlib.sha256)
    delivered_bytes: int = 0
    state: int = STATE_OPEN
    known: bool = False
    verdict_acks: int = 0  # acks that have carried its verdict (it is dropped after a few)


@dataclass(frozen=True)
class FrameIn:
    """A frame as the receiver gets it from the channel."""

    tid: int
    idx: int
    n_bytes: int
    digest: int
    t_avail_s: float
    data: bytes | None  # None: synthetic, rebuilt from the manifest's seed


#: Receiver counters kept in its journal (``R_COUNTS``); the others are rebuilt from the
#: frame, delivery and verdict records.
RECEIVER_JOURNALED_COUNTS = (
    "frames_accepted",
    "duplicates_suppressed",
    "frames_corrupt",
    "frames_unknown",
)


class ArqReceiver:
    """Ship side of the ARQ (see the module docstring).

    Parameters
    ----------
    journal : Journal
        Replayed on construction.
    sink : OutputSink
        Delivered file bytes.
    max_ranges : int
        Most ``[first, end)`` ranges one acknowledgement carries (the return channel is slow).
    """

    #: A verdict is repeated in this many acks, then the transfer leaves the ack (the sender
    #: also knows it is done once every frame is acknowledged).
    VERDICT_REPEATS = 10
    #: Most transfers named in one ack (the oldest open ones first).
    MAX_ENTRIES = 64

    def __init__(self, journal: Journal, sink: OutputSink, max_ranges: int = 64) -> None:
        self.journal = journal
        self.sink = sink
        self.max_ranges = max_ranges
        self.transfers: dict[int, RxTransfer] = {}
        self.counts = {
            "frames_accepted": 0,
            "duplicates_suppressed": 0,
            "frames_corrupt": 0,
            "frames_unknown": 0,
            "frames_delivered": 0,
            "delivered_bytes": 0,
            "transfers_verified": 0,
            "transfers_failed": 0,
        }
        self.replay_notes: list[str] = []
        self._counts_journaled: dict[str, int] = {}
        self._touched: set[int] = set()
        self._replay()

    # -- replay -------------------------------------------------------------------------------
    def _replay(self) -> None:
        bad = 0
        for rtype, body in self.journal.records():
            try:
                self._replay_one(rtype, body)
            except (struct.error, ValueError):
                bad += 1
        if bad:
            self.replay_notes.append(f"{bad} record(s) of the wrong length were ignored")
        for tr in self.transfers.values():
            for idx in [i for i in tr.held if i < tr.next_idx]:
                del tr.held[idx]
            self._rebuild(tr)
            self.counts["frames_delivered"] += tr.next_idx
            self.counts["delivered_bytes"] += tr.delivered_bytes
        self._counts_journaled = dict(self.counts)

    def _rebuild(self, tr: RxTransfer) -> None:
        """Bytes delivered and their running hash, from ``next_idx`` (not from summing
        delivery records: a damaged one in the middle is covered by the ones after it)."""
        if not tr.known or tr.next_idx == 0:
            return
        tr.delivered_bytes = tr.next_idx * tr.frame_bytes
        if tr.closed:
            tr.delivered_bytes = min(tr.delivered_bytes, tr.size)
        if tr.state != STATE_OPEN:
            return
        tr.hasher = hashlib.sha256()
        if tr.kind == KIND_FILE:
            tr.hasher.update(self.sink.read_all(tr.tid)[: tr.delivered_bytes])
            return
        step = 1 << 22
        for off in range(0, tr.delivered_bytes, step):
            n = min(step, tr.delivered_bytes - off)
            tr.hasher.update(synthetic_bytes(tr.seed, tr.tid, off, n))

    def _replay_one(self, rtype: int, body: bytes) -> None:
        if rtype == R_MANIFEST:
            self._apply_manifest(*_MANIFEST.unpack(body))
        elif rtype == R_FRAME:
            tid, idx, n, dig, ta = _FRAME.unpack_from(body)
            payload = body[_FRAME.size :] or None
            tr = self._tr(tid)
            if idx >= tr.next_idx:
                tr.held[idx] = (n, dig, ta, payload)
        elif rtype in (R_DELIVER, R_DELIVERED):
            if rtype == R_DELIVER:  # one frame (journals of earlier versions)
                tid, idx, _n, _ta, _td = _DELIVER.unpack(body)
            else:
                tid, _first, end, *_rest = _DELIVERED.unpack_from(body)
                idx = end - 1
            tr = self._tr(tid)
            tr.held.pop(idx, None)
            tr.next_idx = max(tr.next_idx, idx + 1)
        elif rtype == R_VERDICT:
            tid, state, _t, _sha = _VERDICT.unpack(body)
            tr = self._tr(tid)
            if tr.state == STATE_OPEN:
                tr.state = state
                key = "transfers_verified" if state == STATE_VERIFIED else "transfers_failed"
                self.counts[key] += 1
        elif rtype == R_COUNTS:
            saved: dict[str, int] = {}
            _last_counts(body, saved)
            self.counts.update((k, v) for k, v in saved.items() if k in RECEIVER_JOURNALED_COUNTS)

    def _tr(self, tid: int) -> RxTransfer:
        tr = self.transfers.get(tid)
        if tr is None:
            tr = self.transfers[tid] = RxTransfer(tid)
        return tr

    def _apply_manifest(
        self, tid: int, kind: int, closed: int, fb: int, size: int, seed: int, t: float, sha: bytes
    ) -> None:
        tr = self._tr(tid)
        tr.kind, tr.frame_bytes, tr.seed, tr.t_open_s, tr.known = kind, fb, seed, t, True
        if closed:
            tr.closed, tr.size, tr.sha256 = True, size, sha

    # -- input --------------------------------------------------------------------------------
    def on_manifest(
        self, tid: int, kind: int, closed: bool, frame_bytes: int, size: int, seed: int,
        t_open_s: float, sha256: bytes, t_s: float,
    ) -> None:
        """A transfer's manifest arrived (repeated until acknowledged; only news is kept)."""
        tr = self._tr(tid)
        if tr.known and (tr.closed or not closed):
            self._deliver(tr, t_s)  # a verdict lost with a damaged record is made again
            return
        body = _MANIFEST.pack(tid, kind, int(closed), frame_bytes, size, seed, t_open_s, sha256)
        self.journal.append(R_MANIFEST, body)
        was_known = tr.known
        self._apply_manifest(tid, kind, int(closed), frame_bytes, size, seed, t_open_s, sha256)
        if not was_known and tr.next_idx:  # its manifest record was damaged: delivered before
            self._rebuild(tr)
            self.counts["delivered_bytes"] += tr.delivered_bytes
        self._deliver(tr, t_s)

    def on_frame(self, f: FrameIn, t_s: float, deliver: bool = True) -> bool:
        """One frame off the channel. Returns True when it was new and accepted.

        With ``deliver=False`` what it completes is delivered by :meth:`deliver_all` (once per
        message: one delivery record for the run of frames, not one per frame)."""
        tr = self._tr(f.tid)
        if f.idx < tr.next_idx or f.idx in tr.held or tr.state != STATE_OPEN:
            self.counts["duplicates_suppressed"] += 1
            return False
        made: bytes | None = None
        if f.data is not None:
            if len(f.data) != f.n_bytes or frame_digest(f.data) != f.digest:
                self.counts["frames_corrupt"] += 1
                return False
        elif not tr.known:
            # A synthetic frame can only be checked against the manifest's seed: drop it
            # unacknowledged (it is sent again) until the manifest is here.
            self.counts["frames_unknown"] += 1
            return False
        else:
            made = synthetic_bytes(tr.seed, f.tid, f.idx * tr.frame_bytes, f.n_bytes)
            if frame_digest(made) != f.digest:
                self.counts["frames_corrupt"] += 1
                return False
        self.journal.append(
            R_FRAME, _FRAME.pack(f.tid, f.idx, f.n_bytes, f.digest, f.t_avail_s) + (f.data or b"")
        )
        # Synthetic bytes made for the check are kept until delivery (not journaled).
        tr.held[f.idx] = (f.n_bytes, f.digest, f.t_avail_s, f.data if f.data is not None else made)
        self.counts["frames_accepted"] += 1
        if deliver:
            self._deliver(tr, t_s)
        else:
            self._touched.add(f.tid)
        return True

    def deliver_all(self, t_s: float) -> None:
        """Deliver what the frames taken with ``deliver=False`` completed."""
        for tid in sorted(self._touched):
            self._deliver(self.transfers[tid], t_s)
        self._touched.clear()

    def _content(self, tr: RxTransfer, idx: int, n: int, data: bytes | None = None) -> bytes:
        if data is not None:
            return data
        if tr.kind == KIND_SYNTHETIC:
            return synthetic_bytes(tr.seed, tr.tid, idx * tr.frame_bytes, n)
        whole = self.sink.read_all(tr.tid)
        return whole[idx * tr.frame_bytes : idx * tr.frame_bytes + n]

    def _deliver(self, tr: RxTransfer, t_s: float) -> None:
        if not tr.known:
            return  # order and content are checked against the manifest: wait for it
        first = tr.next_idx
        t_avail_s: list[float] = []
        n = 0
        while tr.next_idx in tr.held:
            idx = tr.next_idx
            n, _dig, t_avail, data = tr.held.pop(idx)
            content = self._content(tr, idx, n, data)
            if tr.kind == KIND_FILE:
                self.sink.write(tr.tid, idx * tr.frame_bytes, content)
            tr.hasher.update(content)
            t_avail_s.append(t_avail)
            tr.next_idx += 1
            tr.delivered_bytes += n
            self.counts["frames_delivered"] += 1
            self.counts["delivered_bytes"] += n
        if t_avail_s:  # one record for the run of frames delivered now
            head = _DELIVERED.pack(tr.tid, first, tr.next_idx, tr.frame_bytes, n, t_s)
            self.journal.append(R_DELIVERED, head + np.asarray(t_avail_s).tobytes())
        if tr.closed and tr.state == STATE_OPEN and tr.delivered_bytes >= tr.size:
            sha = tr.hasher.digest()
            tr.state = STATE_VERIFIED if sha == tr.sha256 else STATE_FAILED
            self.journal.append(R_VERDICT, _VERDICT.pack(tr.tid, tr.state, t_s, sha))
            key = "transfers_verified" if tr.state == STATE_VERIFIED else "transfers_failed"
            self.counts[key] += 1
            if tr.kind == KIND_FILE:
                self.sink.finish(tr.tid, tr.state == STATE_VERIFIED)

    # -- output -------------------------------------------------------------------------------
    def flush(self) -> None:
        """Journal the counters (when they changed) and make the journal reach the kernel
        (and the disk, with ``fsync``)."""
        if self.counts != self._counts_journaled:
            keep = {k: self.counts[k] for k in RECEIVER_JOURNALED_COUNTS}
            self.journal.append(R_COUNTS, json.dumps(keep).encode())
            self._counts_journaled = dict(self.counts)
        self.sink.flush()  # the delivered bytes first, then the records that say so
        self.journal.flush()

    def ack(self) -> list[tuple[int, int, int, list[tuple[int, int]]]]:
        """Make the journal durable, then say what it holds: per transfer
        ``(tid, next_index, state, ranges held beyond next_index)``. Call this before sending
        an ack: a frame is acknowledged only once its record is durable."""
        self.flush()
        out: list[tuple[int, int, int, list[tuple[int, int]]]] = []
        budget = self.max_ranges
        for tid in sorted(self.transfers):
            tr = self.transfers[tid]
            if tr.state != STATE_OPEN:
                if tr.verdict_acks >= self.VERDICT_REPEATS:
                    continue
                tr.verdict_acks += 1
            if len(out) >= self.MAX_ENTRIES:
                break
            ranges: list[tuple[int, int]] = []
            if tr.held and budget > 0:
                idx = np.array(sorted(tr.held), np.int64)
                cut = np.flatnonzero(np.diff(idx) != 1) + 1
                starts = np.concatenate([[idx[0]], idx[cut]])
                ends = np.concatenate([idx[cut - 1], [idx[-1]]]) + 1
                ranges = [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)][:budget]
                budget -= len(ranges)
            out.append((tid, tr.next_idx, tr.state, ranges))
        return out


# ---------------------------------------------------------------------------------------------
# Reading journals (the harness's accounting)


def _last_counts(body: bytes, into: dict[str, int]) -> None:
    """``into`` := the counters of an ``R_COUNTS`` body (non-negative ints only; a body that
    is not a JSON object leaves ``into`` as it was)."""
    try:
        saved = json.loads(body)
    except ValueError:
        return
    if isinstance(saved, dict):
        into.clear()
        into.update(
            (k, v) for k, v in saved.items()
            if isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool) and v >= 0
        )


def sender_log(records: Iterable[tuple[int, bytes]]) -> dict[str, object]:
    """What a sender journal says: transfers (size, bytes refused while it grew, frames
    acked), growth over time, the counters as last journaled (they span every incarnation)."""
    transfers: dict[int, dict[str, object]] = {}
    growth: list[tuple[float, int]] = []
    acked: dict[int, set[int]] = {}
    overflow = 0
    sizes: dict[int, int] = {}
    refused: dict[int, int] = {}
    counts: dict[str, int] = {}
    for rtype, body in records:
        try:
            if rtype == R_OPEN:
                tid, kind, fb, _seed, t = _OPEN.unpack(body)
                transfers[tid] = {"kind": kind, "frame_bytes": fb, "t_open_s": t, "closed": False}
                sizes[tid] = refused[tid] = 0
            elif rtype == R_GROW:
                tid, size, _pos, total, t = _GROW.unpack(body)
                if tid not in transfers:
                    continue
                refused[tid] += max(total - overflow, 0)
                overflow = max(overflow, total)
                sizes[tid] = size
                growth.append((t, sum(sizes.values())))
            elif rtype == R_CLOSE:
                tid, size, sha = _CLOSE.unpack(body)
                if tid in transfers:
                    sizes[tid] = size
                    transfers[tid].update(closed=True, sha256=sha.hex())
            elif rtype == R_ACKED:
                tid, a, b = _ACKED.unpack(body)
                acked.setdefault(tid, set()).update(range(a, b))
            elif rtype == R_COUNTS:
                _last_counts(body, counts)
        except struct.error:
            continue  # a good CRC over a body of the wrong length: not this format's record
    for tid, tr in transfers.items():
        tr["size"] = sizes[tid]
        tr["refused_bytes"] = refused[tid]
    return {
        "transfers": transfers,
        "growth": growth,
        "acked": acked,
        "overflow": overflow,
        "counts": counts,
    }


def receiver_log(records: Iterable[tuple[int, bytes]]) -> dict[str, object]:
    """What a receiver journal says: every delivery (duplicates included), held frames,
    verdicts, the counters as last journaled."""
    deliveries: list[tuple[int, int, int, float, float]] = []
    held: dict[int, set[int]] = {}
    verdicts: dict[int, int] = {}
    counts: dict[str, int] = {}
    for rtype, body in records:
        try:
            if rtype == R_FRAME:
                tid, idx, *_ = _FRAME.unpack_from(body)
                held.setdefault(tid, set()).add(idx)
            elif rtype == R_DELIVER:
                deliveries.append(_DELIVER.unpack(body))
            elif rtype == R_DELIVERED:
                tid, first, end, fb, last_n, t_d = _DELIVERED.unpack_from(body)
                t_avail = np.frombuffer(body, np.float64, offset=_DELIVERED.size)
                if t_avail.size != end - first:
                    continue
                deliveries.extend(
                    (tid, i, fb if i < end - 1 else last_n, ta, t_d)
                    for i, ta in zip(range(first, end), t_avail.tolist(), strict=True)
                )
            elif rtype == R_VERDICT:
                tid, state, _t, _sha = _VERDICT.unpack(body)
                verdicts.setdefault(tid, state)
            elif rtype == R_COUNTS:
                _last_counts(body, counts)
        except struct.error:
            continue
    return {"deliveries": deliveries, "held": held, "verdicts": verdicts, "counts": counts}


def journal_end_time(records: Iterable[tuple[int, bytes]]) -> float:
    """The latest time any record of a journal (either end's) names, s (0 when none)."""
    end = 0.0
    for rtype, body in records:
        try:
            if rtype == R_OPEN:
                end = max(end, _OPEN.unpack(body)[4])
            elif rtype == R_GROW:
                end = max(end, _GROW.unpack(body)[4])
            elif rtype == R_SENT:
                end = max(end, _SENT.unpack_from(body)[1])
            elif rtype == R_MANIFEST:
                end = max(end, _MANIFEST.unpack(body)[6])
            elif rtype == R_DELIVER:
                end = max(end, _DELIVER.unpack(body)[4])
            elif rtype == R_DELIVERED:
                end = max(end, _DELIVERED.unpack_from(body)[5])
            elif rtype == R_VERDICT:
                end = max(end, _VERDICT.unpack(body)[2])
        except struct.error:
            continue
    return end
