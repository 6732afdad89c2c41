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

- the sender journals transfers (open, growth, close with SHA-256) and the acks it applied;
  frames in flight when it died are simply sent again (the receiver suppresses them);
- the receiver journals each frame it accepts (with its payload, for files) and each delivery;
  delivery records are the application's log, so a frame delivered before a crash is never
  delivered again, and a frame acked is always in the journal.

Nothing here does I/O except through the journal and the output-sink interfaces, and nothing
reads a clock: times are passed in.
"""

from __future__ import annotations

import hashlib
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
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
R_DELIVER = 7  # receiver: a frame delivered in order to the application
R_VERDICT = 8  # receiver: a transfer verified (1) or failed (2)

_OPEN = struct.Struct("<IBIQd")  # tid, kind, frame_bytes, seed, t_open
_GROW = struct.Struct("<IQQQd")  # tid, size, source position, overflow total, t
_CLOSE = struct.Struct("<IQ32s")  # tid, size, sha256
_ACKED = struct.Struct("<III")  # tid, first, end
_MANIFEST = struct.Struct("<IBBIQQd32s")  # tid, kind, closed, frame_bytes, size, seed, t, sha
_FRAME = struct.Struct("<IIIQd")  # tid, idx, n_bytes, digest, t_avail
_DELIVER = struct.Struct("<IIIdd")  # tid, idx, n_bytes, t_avail, t_deliver
_VERDICT = struct.Struct("<IBd32s")  # tid, state, t, sha computed
_REC_HEAD = struct.Struct("<IB")  # body length, type
_REC_TAIL = struct.Struct("<I")  # crc32 of type + body


# ---------------------------------------------------------------------------------------------
# Content and digests


def synthetic_frame(seed: int, tid: int, idx: int, n_bytes: int) -> bytes:
    """Bytes of frame ``idx`` of a synthetic transfer: ``default_rng([seed, tid, idx])``.

    Random bytes (incompressible, like sonar data) defined frame by frame, so either end can
    make any frame without making the ones before it.
    """
    return np.random.default_rng([seed, tid, idx]).bytes(n_bytes)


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


def read_records(path: Path) -> Iterator[tuple[int, bytes]]:
    """Records of a journal file in order; a torn or damaged tail (a crash mid-write) ends it."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return
    off, n = 0, len(data)
    while off + _REC_HEAD.size + _REC_TAIL.size <= n:
        length, rtype = _REC_HEAD.unpack_from(data, off)
        end = off + _REC_HEAD.size + length
        if end + _REC_TAIL.size > n:
            return
        body = data[off + _REC_HEAD.size : end]
        (crc,) = _REC_TAIL.unpack_from(data, end)
        if crc != zlib.crc32(data[off + 4 : off + 5] + body):
            return
        yield rtype, body
        off = end + _REC_TAIL.size


class FileJournal:
    """A journal file. ``flush`` hands the records to the kernel (they survive a SIGKILL of the
    process); with ``fsync`` it also waits for the disk (they survive a power cut)."""

    def __init__(self, path: Path, fsync: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fsync = fsync
        valid = sum(_REC_HEAD.size + len(b) + _REC_TAIL.size for _, b in read_records(self.path))
        self._fh = open(self.path, "ab")  # noqa: SIM115 - held for the process's life
        if self._fh.tell() != valid:  # cut a torn tail so new records follow good ones
            self._fh.truncate(valid)
            self._fh.seek(valid)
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
    """One transfer in the AUV's storage (sender side)."""

    tid: int
    kind: int
    frame_bytes: int
    seed: int
    t_open_s: float
    size: int = 0
    closed: bool = False
    sha256: bytes = bytes(32)
    acked: npt.NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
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

    def _grow_arrays(self) -> None:
        n = self.n_frames()
        if n > self.acked.size:
            extra = n - self.acked.size
            self.acked = np.concatenate([self.acked, np.zeros(extra, bool)])
            self.t_sent = np.concatenate([self.t_sent, np.full(extra, np.nan)])
            self.t_avail = np.concatenate([self.t_avail, np.zeros(extra)])

    def unacked_bytes(self) -> int:
        """Bytes of this transfer still held in storage (not acknowledged)."""
        n = self.acked.size
        held = self.size - n * self.frame_bytes if not self.closed else 0
        if n == 0:
            return self.size
        lens = np.full(n, self.frame_bytes, np.int64)
        if self.closed:
            lens[-1] = self.frame_len(n - 1)
        return int(lens[~self.acked].sum()) + max(held, 0)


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
        Most frames in flight (sent, not yet acknowledged) at once.
    read_file : callable, optional
        ``read_file(tid, offset, n) -> bytes`` for file transfers (the AUV's storage).
    """

    def __init__(
        self,
        journal: Journal,
        rto_s: float,
        window_frames: int,
        read_file: Callable[[int, int, int], bytes] | None = None,
    ) -> None:
        self.journal = journal
        self.rto_s = rto_s
        self.window_frames = window_frames
        self.read_file = read_file
        self.transfers: dict[int, TxTransfer] = {}
        self.source_pos = 0
        self.overflow_bytes = 0
        self.counts = {
            "frames_sent": 0,
            "frames_retransmitted": 0,
            "retransmitted_bytes": 0,
            "sent_bytes": 0,
            "acks_applied": 0,
            "acked_bytes": 0,
            "fast_retransmits": 0,
        }
        self.backlog_peak_bytes = 0
        self._replay()

    # -- journal replay -----------------------------------------------------------------------
    def _replay(self) -> None:
        last_t: dict[int, float] = {}
        for rtype, body in self.journal.records():
            if rtype == R_OPEN:
                tid, kind, fb, seed, t = _OPEN.unpack(body)
                self.transfers[tid] = TxTransfer(tid, kind, fb, seed, t)
            elif rtype == R_GROW:
                tid, size, pos, overflow, t = _GROW.unpack(body)
                self._apply_grow(self.transfers[tid], size, t)
                self.source_pos, self.overflow_bytes = pos, overflow
                last_t[tid] = t
            elif rtype == R_CLOSE:
                tid, size, sha = _CLOSE.unpack(body)
                tr = self.transfers[tid]
                tr.size, tr.closed, tr.sha256 = size, True, sha
                n0 = tr.acked.size
                tr._grow_arrays()
                tr.t_avail[n0:] = last_t.get(tid, tr.t_open_s)
            elif rtype == R_ACKED:
                tid, a, b = _ACKED.unpack(body)
                tr = self.transfers[tid]
                tr.acked[a:b] = True
        for tr in self.transfers.values():
            self._hash_ready(tr)
            tr.check_complete()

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
        while tr.hashed_frames < tr.n_frames():
            tr.hasher.update(self.frame_bytes_of(tr, tr.hashed_frames))
            tr.hashed_frames += 1

    def frame_bytes_of(self, tr: TxTransfer, idx: int) -> bytes:
        n = tr.frame_len(idx)
        if tr.kind == KIND_SYNTHETIC:
            return synthetic_frame(tr.seed, tr.tid, idx, n)
        if self.read_file is None:
            raise RuntimeError("file transfer without a read_file callback")
        return self.read_file(tr.tid, idx * tr.frame_bytes, n)

    def active(self) -> list[TxTransfer]:
        """Transfers with something left to send or to be acknowledged (a long mission makes
        many transfers: the finished ones cost nothing per period)."""
        return [tr for tr in self.transfers.values() if not tr.complete]

    def storage_bytes(self) -> int:
        """Bytes held in the AUV's storage: offered, not yet acknowledged."""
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
        transfer. Returns the number of frames newly acknowledged.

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
            for a, b in [(0, nxt), *ranges]:
                a, b = max(a, 0), min(b, n)
                if a >= b:
                    continue
                fresh = ~tr.acked[a:b]
                k = int(fresh.sum())
                if k == 0:
                    continue
                new += k
                idx = np.flatnonzero(fresh) + a
                self.counts["acked_bytes"] += int(sum(tr.frame_len(int(i)) for i in idx))
                tr.acked[a:b] = True
                self.journal.append(R_ACKED, _ACKED.pack(tid, a, b))
            if t_ack_s is not None:
                covered = min(max([nxt, *(b for _a, b in ranges)]), n)
                gone = ~tr.acked[:covered] & (tr.t_sent[:covered] <= t_ack_s - loss_detect_s)
                k = int(gone.sum())
                if k:
                    tr.t_sent[:covered][gone] = -np.inf  # due now (select takes the oldest)
                    self.counts["fast_retransmits"] += k
            tr.check_complete()
        return new

    # -- sending ------------------------------------------------------------------------------
    def in_flight(self) -> int:
        return sum(
            int(np.count_nonzero(~tr.acked & ~np.isnan(tr.t_sent))) for tr in self.active()
        )

    def sendable(self, t_s: float) -> int:
        """How many frames :meth:`select` would send now given unlimited slots."""
        due = fresh = 0
        for tr in self.active():
            unacked = ~tr.acked
            never = np.isnan(tr.t_sent)
            due += int(np.count_nonzero(unacked & ~never & (tr.t_sent <= t_s - self.rto_s)))
            fresh += int(np.count_nonzero(unacked & never))
        return due + min(fresh, max(self.window_frames - self.in_flight(), 0))

    def select(self, t_s: float, n_slots: int, carry_payload: bool = True) -> list[FrameOut]:
        """Frames for ``n_slots`` slots of this period: timed-out retransmissions first (oldest
        send first), then new frames in order while the window allows."""
        picks: list[tuple[int, int, bool]] = []
        if n_slots <= 0:
            return []
        due: list[tuple[float, int, int]] = []
        active = self.active()
        for tr in active:
            sent = ~np.isnan(tr.t_sent)
            late = np.flatnonzero(~tr.acked & sent & (tr.t_sent <= t_s - self.rto_s))
            due.extend((float(tr.t_sent[i]), tr.tid, int(i)) for i in late[: n_slots])
        due.sort()
        for _, tid, i in due[:n_slots]:
            picks.append((tid, i, True))
        room = max(self.window_frames - self.in_flight(), 0)
        left = min(n_slots - len(picks), room)
        for tr in active:
            if left <= 0:
                break
            fresh = np.flatnonzero(np.isnan(tr.t_sent) & ~tr.acked)[:left]
            picks.extend((tr.tid, int(i), False) for i in fresh)
            left -= fresh.size
        out = []
        for tid, i, again in picks:
            tr = self.transfers[tid]
            data = self.frame_bytes_of(tr, i)
            tr.t_sent[i] = t_s
            self.counts["frames_sent"] += 1
            self.counts["sent_bytes"] += len(data)
            if again:
                self.counts["frames_retransmitted"] += 1
                self.counts["retransmitted_bytes"] += len(data)
            out.append(
                FrameOut(
                    tid, i, data, frame_digest(data), float(tr.t_avail[i]), again,
                    carry_payload and tr.kind == KIND_FILE,
                )
            )
        return out

    def note_backlog(self) -> int:
        b = self.storage_bytes()
        self.backlog_peak_bytes = max(self.backlog_peak_bytes, b)
        return b

    def flush(self) -> None:
        self.journal.flush()

    def done(self) -> bool:
        """Every transfer closed and every frame acknowledged."""
        return not self.active()


# ---------------------------------------------------------------------------------------------
# Receiver


class OutputSink(Protocol):
    """Where delivered file bytes go (the ship's storage); writes are idempotent."""

    def write(self, tid: int, offset: int, data: bytes) -> None: ...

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

    def read_all(self, tid: int) -> bytes:
        return bytes(self.files.get(tid, b""))

    def finish(self, tid: int, ok: bool) -> None:
        self.finished[tid] = ok


class DirSink:
    """Output sink in a directory: ``transfer_<tid>.part``, renamed ``transfer_<tid>.bin`` once
    verified (``.failed`` if the SHA-256 does not match)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def _part(self, tid: int) -> Path:
        return self.root / f"transfer_{tid}.part"

    def write(self, tid: int, offset: int, data: bytes) -> None:
        path = self._part(tid)
        with open(path, "r+b" if path.exists() else "wb") as fh:
            fh.seek(offset)
            fh.write(data)

    def read_all(self, tid: int) -> bytes:
        for p in (self._part(tid), self.root / f"transfer_{tid}.bin"):
            if p.exists():
                return p.read_bytes()
        return b""

    def finish(self, tid: int, ok: bool) -> None:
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
        self.deliveries: list[tuple[int, int, int, float, float]] = []
        self._replay()

    # -- replay -------------------------------------------------------------------------------
    def _replay(self) -> None:
        for rtype, body in self.journal.records():
            if rtype == R_MANIFEST:
                self._apply_manifest(*_MANIFEST.unpack(body))
            elif rtype == R_FRAME:
                tid, idx, n, dig, ta = _FRAME.unpack_from(body)
                payload = body[_FRAME.size :] or None
                tr = self._tr(tid)
                if idx >= tr.next_idx:
                    tr.held[idx] = (n, dig, ta, payload)
            elif rtype == R_DELIVER:
                tid, idx, n, _ta, _td = _DELIVER.unpack(body)
                tr = self._tr(tid)
                tr.held.pop(idx, None)
                tr.next_idx = max(tr.next_idx, idx + 1)
                tr.delivered_bytes += n
                self.counts["frames_delivered"] += 1
                self.counts["delivered_bytes"] += n
            elif rtype == R_VERDICT:
                tid, state, _t, _sha = _VERDICT.unpack(body)
                self._tr(tid).state = state
                key = "transfers_verified" if state == STATE_VERIFIED else "transfers_failed"
                self.counts[key] += 1
        for tr in self.transfers.values():  # the running hash of what was delivered
            if tr.state != STATE_OPEN or not tr.known or tr.next_idx == 0:
                continue
            if tr.kind == KIND_FILE:
                tr.hasher.update(self.sink.read_all(tr.tid)[: tr.delivered_bytes])
            else:
                for i in range(tr.next_idx):  # every frame before the last is a full one
                    n = min(tr.frame_bytes, tr.delivered_bytes - i * tr.frame_bytes)
                    tr.hasher.update(synthetic_frame(tr.seed, tr.tid, i, n))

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
            return
        body = _MANIFEST.pack(tid, kind, int(closed), frame_bytes, size, seed, t_open_s, sha256)
        self.journal.append(R_MANIFEST, body)
        self._apply_manifest(tid, kind, int(closed), frame_bytes, size, seed, t_open_s, sha256)
        self._deliver(tr, t_s)

    def on_frame(self, f: FrameIn, t_s: float) -> bool:
        """One frame off the channel. Returns True when it was new and accepted."""
        tr = self._tr(f.tid)
        if f.idx < tr.next_idx or f.idx in tr.held or tr.state != STATE_OPEN:
            self.counts["duplicates_suppressed"] += 1
            return False
        if f.data is not None:
            if len(f.data) != f.n_bytes or frame_digest(f.data) != f.digest:
                self.counts["frames_corrupt"] += 1
                return False
        elif not tr.known:
            # A synthetic frame can only be checked against the manifest's seed: drop it
            # unacknowledged (it is sent again) until the manifest is here.
            self.counts["frames_unknown"] += 1
            return False
        elif frame_digest(synthetic_frame(tr.seed, f.tid, f.idx, f.n_bytes)) != f.digest:
            self.counts["frames_corrupt"] += 1
            return False
        self.journal.append(
            R_FRAME, _FRAME.pack(f.tid, f.idx, f.n_bytes, f.digest, f.t_avail_s) + (f.data or b"")
        )
        tr.held[f.idx] = (f.n_bytes, f.digest, f.t_avail_s, f.data)
        self.counts["frames_accepted"] += 1
        self._deliver(tr, t_s)
        return True

    def _content(self, tr: RxTransfer, idx: int, n: int, data: bytes | None = None) -> bytes:
        if data is not None:
            return data
        if tr.kind == KIND_SYNTHETIC:
            return synthetic_frame(tr.seed, tr.tid, idx, n)
        whole = self.sink.read_all(tr.tid)
        return whole[idx * tr.frame_bytes : idx * tr.frame_bytes + n]

    def _deliver(self, tr: RxTransfer, t_s: float) -> None:
        if not tr.known:
            return  # order and content are checked against the manifest: wait for it
        while tr.next_idx in tr.held:
            idx = tr.next_idx
            n, _dig, t_avail, data = tr.held.pop(idx)
            content = self._content(tr, idx, n, data)
            if tr.kind == KIND_FILE:
                self.sink.write(tr.tid, idx * tr.frame_bytes, content)
            tr.hasher.update(content)
            self.journal.append(R_DELIVER, _DELIVER.pack(tr.tid, idx, n, t_avail, t_s))
            self.deliveries.append((tr.tid, idx, n, t_avail, t_s))
            tr.next_idx += 1
            tr.delivered_bytes += n
            self.counts["frames_delivered"] += 1
            self.counts["delivered_bytes"] += n
        if tr.closed and tr.state == STATE_OPEN and tr.delivered_bytes >= tr.size:
            sha = tr.hasher.digest()
            tr.state = STATE_VERIFIED if sha == tr.sha256 else STATE_FAILED
            self.journal.append(R_VERDICT, _VERDICT.pack(tr.tid, tr.state, t_s, sha))
            key = "transfers_verified" if tr.state == STATE_VERIFIED else "transfers_failed"
            self.counts[key] += 1
            if tr.kind == KIND_FILE:
                self.sink.finish(tr.tid, tr.state == STATE_VERIFIED)

    # -- output -------------------------------------------------------------------------------
    def ack(self) -> list[tuple[int, int, int, list[tuple[int, int]]]]:
        """Make the journal durable, then say what it holds: per transfer
        ``(tid, next_index, state, ranges held beyond next_index)``. Call this before sending
        an ack: a frame is acknowledged only once its record is durable."""
        self.journal.flush()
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


def sender_log(records: Iterable[tuple[int, bytes]]) -> dict[str, object]:
    """What a sender journal says: transfers (size, frames acked), growth over time."""
    transfers: dict[int, dict[str, object]] = {}
    growth: list[tuple[float, int]] = []
    acked: dict[int, set[int]] = {}
    overflow = 0
    sizes: dict[int, int] = {}
    for rtype, body in records:
        if rtype == R_OPEN:
            tid, kind, fb, _seed, t = _OPEN.unpack(body)
            transfers[tid] = {"kind": kind, "frame_bytes": fb, "t_open_s": t, "closed": False}
            sizes[tid] = 0
        elif rtype == R_GROW:
            tid, size, _pos, overflow, t = _GROW.unpack(body)
            sizes[tid] = size
            growth.append((t, sum(sizes.values())))
        elif rtype == R_CLOSE:
            tid, size, sha = _CLOSE.unpack(body)
            sizes[tid] = size
            transfers[tid].update(closed=True, sha256=sha.hex())
        elif rtype == R_ACKED:
            tid, a, b = _ACKED.unpack(body)
            acked.setdefault(tid, set()).update(range(a, b))
    for tid, tr in transfers.items():
        tr["size"] = sizes[tid]
    return {"transfers": transfers, "growth": growth, "acked": acked, "overflow": overflow}


def receiver_log(records: Iterable[tuple[int, bytes]]) -> dict[str, object]:
    """What a receiver journal says: every delivery (duplicates included), held frames,
    verdicts."""
    deliveries: list[tuple[int, int, int, float, float]] = []
    held: dict[int, set[int]] = {}
    verdicts: dict[int, int] = {}
    for rtype, body in records:
        if rtype == R_FRAME:
            tid, idx, *_ = _FRAME.unpack_from(body)
            held.setdefault(tid, set()).add(idx)
        elif rtype == R_DELIVER:
            deliveries.append(_DELIVER.unpack(body))
        elif rtype == R_VERDICT:
            tid, state, _t, _sha = _VERDICT.unpack(body)
            verdicts[tid] = state
    return {"deliveries": deliveries, "held": held, "verdicts": verdicts}
