"""Optical data offload, AUV side: workload, storage, packet channel and ARQ sender together.

:class:`OffloadSender` is what the modem service (``services/modem/service.py``) calls each
period when the scenario's ``offload`` section is enabled:

1. the **workload** (:class:`Workload`) adds what the source produced since the last period to
   the AUV's storage (a file at ``start_s``, or a synthetic source at ``rate_bps``, cut into
   transfers of ``transfer_bytes``); what does not fit under ``storage_limit_bytes`` is refused
   and counted (``storage_overflow_bytes``), never dropped silently;
2. acknowledgements that have come back over the return channel by now are applied (the
   acoustic return delays each by ``ack_delay_s``; the optical return only works while the
   optical link is up);
3. the **packet channel** (``services.modem.core``): the modem picks its line rate, from a
   continuous range (1 % steps) or a ladder, from the received power: the slowest rate whose
   expected frame goodput carries its queue in this period, or, when none does, the rate with
   the best goodput. Its frame length, unless the scenario sets one, is the one that
   maximises the expected goodput ``R (1 - FER(R, L)) L / (L + H)`` under the same model
   (:func:`services.modem.core.best_frame_bytes`). The frame loss thus follows the same link
   budget as the capacity; the period's frame slots are ``line rate x dt / frame bits``
   (fractions carried over);
4. the **ARQ sender** fills the slots (timed-out retransmissions first, then new frames), and
   each frame is lost with the frame error probability at that rate (seeded per tick, so a
   restart does not change the channel's draws);
5. the frames that got through are put on ``modem/frames`` in messages of at most
   ``max_frames_per_message`` frames and 1 MiB of payload. For synthetic sources only
   descriptors and digests cross the bus (the receiver rebuilds the bytes from the transfer's
   seed), so a 50 MB offload does not mean 50 MB of messages; a file's bytes really cross, and
   verify.

In a fleet sharing the ship's one optical receiver (:mod:`services.modem.slots`), steps 3-5
happen only in the periods the vehicle owns (the source, storage and acks go on), and the
default retransmission timeout waits for the vehicle's turn on the shared acoustic return
(:func:`retransmission_timeout_s`).

Everything is deterministic in lockstep given the scenario seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from services.modem.arq import (
    KIND_FILE,
    KIND_SYNTHETIC,
    STATE_FAILED,
    STATE_VERIFIED,
    ArqSender,
    FileJournal,
    FrameOut,
    Journal,
    MemoryJournal,
)
from services.modem.core import (
    FRAME_BYTES_MAX,
    FRAME_BYTES_MIN,
    LineChoice,
    best_frame_bytes,
    choose_line_rate,
    line_rate_grid,
)
from services.modem.slots import MediumSlots, acoustic_ack_period_s
from shared.config import require
from shared.protocol import (
    FRAME_FLAG_PAYLOAD,
    FrameAck,
    Message,
    OpticalFrames,
    TransferInfo,
)


@dataclass(frozen=True)
class OffloadConfig:
    """The scenario's ``offload`` section: what to send, the AUV's storage, link layer, ARQ.

    Attributes
    ----------
    enabled : bool
        Off by default: the modems then only do the link budget.
    source : {"synthetic", "file"}
        A synthetic source (incompressible bytes defined by the seed) or a file.
    file_path : str
        The file to send (``source: file``), offered whole at ``start_s``.
    rate_bps : float
        Synthetic: rate at which the source produces data, bit/s (a sidescan sonar: 20e6);
        0 puts all of ``total_bytes`` into storage at ``start_s``.
    total_bytes : int
        Synthetic: how much the source produces in all.
    transfer_bytes : int
        Synthetic: the source's output is cut into transfers (files) of this size.
    start_s : float
        When the source starts.
    storage_limit_bytes : int
        The AUV's storage for data not yet acknowledged; beyond it the source is refused.
    frame_bytes : int or None
        Payload per frame; None (the default): the length that maximises the expected
        goodput under the link model, chosen from 256 B to 64 KiB
        (:func:`services.modem.core.best_frame_bytes`; 256 B with a 32 B header).
    frame_header_bytes : int
        Line overhead per frame (header, CRC).
    line_rates_bps : tuple of float or None
        A ladder of rates, for a modem that has one; None (the default): any rate of
        ``line_rate_range_bps``, 1 % apart.
    line_rate_range_bps : (float, float)
        Slowest and fastest line rate, bit/s.
    window_frames : int
        Most frames in flight (sent, neither delivered nor held at the ship). The default is
        larger than the fastest rate times the acoustic ack round trip in frames, so that the
        storage, not the window, bounds what is in flight.
    rto_s : float or None
        Retransmission timeout; None: ``ack_interval_s + ack_delay_s + 1 s`` (acoustic) or
        ``0.5 s`` (optical). In a fleet the acoustic ack period is longer
        (:func:`retransmission_timeout_s`).
    return_channel : {"acoustic", "optical"}
        Where acknowledgements go back: the slow acoustic link (an ack every
        ``ack_interval_s``, arriving ``ack_delay_s`` later) or the optical link (every period,
        no delay, lost while the link is down).
    ack_interval_s, ack_delay_s : float
        Acoustic return: period and delay of acknowledgements.
    ack_max_ranges : int or None
        Most selective ranges per acknowledgement. None (the default): 64 on the acoustic
        return (an acoustic packet is small: 512 B of ranges a second) and 1000, the
        protocol's most, on the optical one.
    manifest_interval_s : float
        Manifests of unverified transfers are repeated this often while the link is up.
    max_frames_per_message : int
        Frames per ``modem/frames`` message (a file source's payload rides in it).
    journal_dir : str
        Where both ends keep their journals and the ship its received files; ``hil run`` sets
        ``OUT/offload``. Empty: journals in memory (a restart then loses the state).
    fsync : bool
        fsync the journals at every flush (survive a power cut, not only a process kill).
        Either way an ack names only frames whose records have been flushed.
    time_offset_s : float
        Added to the run's time in everything the journals hold (set by ``hil run`` when it
        resumes on a ``journal_dir`` that holds an earlier run: the journals' time then goes
        on from where that run ended, so latencies and windows stay right). 0 otherwise.
    """

    enabled: bool = False
    source: Literal["synthetic", "file"] = "synthetic"
    file_path: str = ""
    rate_bps: float = 20e6
    total_bytes: int = 50_000_000
    transfer_bytes: int = 50_000_000
    start_s: float = 0.0
    storage_limit_bytes: int = 64 << 20
    frame_bytes: int | None = None
    frame_header_bytes: int = 32
    line_rates_bps: tuple[float, ...] | None = None
    line_rate_range_bps: tuple[float, float] = (1e6, 1e9)
    window_frames: int = 1 << 22
    rto_s: float | None = None
    return_channel: Literal["acoustic", "optical"] = "acoustic"
    ack_interval_s: float = 1.0
    ack_delay_s: float = 0.5
    ack_max_ranges: int | None = None
    manifest_interval_s: float = 1.0
    max_frames_per_message: int = 256
    journal_dir: str = ""
    fsync: bool = False
    time_offset_s: float = 0.0

    def __post_init__(self) -> None:
        require(self.rate_bps >= 0, "rate_bps", "must be >= 0 bit/s")
        require(self.total_bytes > 0, "total_bytes", "must be > 0")
        require(self.transfer_bytes > 0, "transfer_bytes", "must be > 0")
        require(self.start_s >= 0, "start_s", "must be >= 0 s")
        require(self.storage_limit_bytes > 0, "storage_limit_bytes", "must be > 0")
        require(
            self.frame_bytes is None or 0 < self.frame_bytes <= 1 << 20,
            "frame_bytes",
            "must be in (0, 1 MiB], or null to be chosen for goodput",
        )
        require(self.frame_header_bytes >= 0, "frame_header_bytes", "must be >= 0")
        require(
            self.line_rates_bps is None
            or (len(self.line_rates_bps) > 0 and all(r > 0 for r in self.line_rates_bps)),
            "line_rates_bps",
            "must be a non-empty list of rates > 0 bit/s, or null for the range",
        )
        lo, hi = self.line_rate_range_bps
        require(0 < lo <= hi, "line_rate_range_bps", "must be [low, high] with 0 < low <= high")
        require(self.window_frames > 0, "window_frames", "must be > 0")
        require(self.rto_s is None or self.rto_s > 0, "rto_s", "must be > 0 s or null")
        require(self.ack_interval_s > 0, "ack_interval_s", "must be > 0 s")
        require(self.ack_delay_s >= 0, "ack_delay_s", "must be >= 0 s")
        require(
            self.ack_max_ranges is None or 0 < self.ack_max_ranges <= 1000,
            "ack_max_ranges",
            "must be in [1, 1000], or null for the return channel's default",
        )
        require(self.manifest_interval_s > 0, "manifest_interval_s", "must be > 0 s")
        require(self.time_offset_s >= 0, "time_offset_s", "must be >= 0 s")
        require(
            0 < self.max_frames_per_message <= 1000,
            "max_frames_per_message",
            "must be in [1, 1000]",
        )
        require(
            not (self.enabled and self.source == "file" and not self.file_path),
            "file_path",
            "source: file needs a file_path",
        )
        if self.enabled and self.source == "file":
            path = Path(self.file_path)
            require(path.is_file(), "file_path", f"no such file {self.file_path}")
            size = path.stat().st_size
            require(
                0 < size <= self.storage_limit_bytes,
                "file_path",
                f"{self.file_path} has {size} bytes: must be > 0 and fit the AUV's storage "
                f"(storage_limit_bytes {self.storage_limit_bytes})",
            )

    @property
    def max_ranges(self) -> int:
        """Ranges per acknowledgement in use (``ack_max_ranges`` or the channel's default)."""
        if self.ack_max_ranges is not None:
            return self.ack_max_ranges
        return 64 if self.return_channel == "acoustic" else 1000

    @property
    def payload_bytes(self) -> int:
        """The frame length in use: ``frame_bytes``, or the one chosen for goodput."""
        if self.frame_bytes is not None:
            return self.frame_bytes
        return best_frame_bytes(self.frame_header_bytes, FRAME_BYTES_MIN, FRAME_BYTES_MAX)

    def line_rates(self) -> np.ndarray:
        """The rates the modem can use, bit/s, increasing (the ladder, or the range's grid)."""
        if self.line_rates_bps is not None:
            return np.sort(np.asarray(self.line_rates_bps, dtype=float))
        return line_rate_grid(*self.line_rate_range_bps)

    @property
    def retransmission_timeout_s(self) -> float:
        if self.rto_s is not None:
            return self.rto_s
        if self.return_channel == "optical":
            return 0.5
        return self.ack_interval_s + self.ack_delay_s + 1.0

    def journal(self, name: str) -> Journal:
        """The journal of one end (``modem`` or ``ship_modem``)."""
        if not self.journal_dir:
            return MemoryJournal()
        return FileJournal(Path(self.journal_dir) / f"{name}.journal", self.fsync)


@dataclass
class Workload:
    """The source and the AUV's storage admission (see :class:`OffloadConfig`)."""

    cfg: OffloadConfig
    seed: int
    file_size: int = 0
    notes: list[str] = field(default_factory=list)

    def produced_by(self, t_s: float) -> int:
        """Bytes the source has produced by ``t_s`` (its stream position)."""
        c = self.cfg
        if t_s < c.start_s:
            return 0
        if c.source == "file":
            return self.file_size
        if c.rate_bps == 0:
            return c.total_bytes
        return min(c.total_bytes, int((t_s - c.start_s) * c.rate_bps / 8.0))

    def transfer_size(self) -> int:
        return self.file_size if self.cfg.source == "file" else self.cfg.transfer_bytes

    def advance(self, tx: ArqSender, t_s: float) -> None:
        """Put what the source produced up to ``t_s`` into storage (transfers open, grow,
        close); refuse and count what does not fit."""
        target = self.produced_by(t_s)
        pos, overflow = tx.source_pos, tx.overflow_bytes
        span = max(self.transfer_size(), 1)
        kind = KIND_FILE if self.cfg.source == "file" else KIND_SYNTHETIC
        while pos < target:
            tid = pos // span
            end = min((tid + 1) * span, target)
            if tid not in tx.transfers:
                tx.open_transfer(tid, kind, self.cfg.payload_bytes, self.seed, t_s)
            tr = tx.transfers[tid]
            free = max(self.cfg.storage_limit_bytes - tx.storage_bytes(), 0)
            chunk = end - pos
            admit = min(chunk, free)  # a file fits: OffloadConfig checks it
            overflow += chunk - admit
            pos = end
            tx.grow(tid, tr.size + admit, pos, overflow, t_s)
            at_end = pos == (tid + 1) * span or pos == self._stream_end()
            if at_end and not tr.closed:
                tx.close(tid, t_s)
        for tr in tx.transfers.values():
            # A restart whose journal lost the close record (damaged): the source is past the
            # transfer's end, so it is whole; close it again (its SHA-256 is recomputed).
            if not tr.closed and self._span_end(tr.tid) <= pos:
                tx.close(tr.tid, t_s)

    def _span_end(self, tid: int) -> int:
        return min((tid + 1) * max(self.transfer_size(), 1), self._stream_end())

    def _stream_end(self) -> int:
        return self.file_size if self.cfg.source == "file" else self.cfg.total_bytes


def retransmission_timeout_s(cfg: OffloadConfig, slots: MediumSlots) -> float:
    """The retransmission timeout in use for a vehicle of a fleet, s.

    Parameters
    ----------
    cfg : OffloadConfig
        The offload section (``rto_s``, ``return_channel``, ``ack_interval_s``,
        ``ack_delay_s``).
    slots : MediumSlots
        This vehicle's place in the fleet's slot schedule.

    Returns
    -------
    float
        ``cfg.retransmission_timeout_s`` for one vehicle (``count == 1``) or when ``rto_s`` is
        set or the return is optical; otherwise ``count * ack_interval_s + ack_delay_s + 1 s``:
        the acoustic return takes turns (:mod:`services.modem.slots`), so a frame's ack can
        come up to ``count * ack_interval_s`` after it is sent, plus the acoustic delay.
    """
    if slots.count == 1 or cfg.rto_s is not None or cfg.return_channel == "optical":
        return cfg.retransmission_timeout_s
    return acoustic_ack_period_s(cfg.ack_interval_s, slots) + cfg.ack_delay_s + 1.0


class OffloadSender:
    """AUV side of the offload, called by the modem service (see the module docstring).

    ``slots`` places the vehicle in a fleet (:mod:`services.modem.slots`): it sets the
    retransmission timeout (:func:`retransmission_timeout_s`); the optical turns themselves
    come in as ``owned`` in :meth:`step`.
    """

    #: Counters of this layer, kept in the sender's journal beside the ARQ's own.
    COUNTS = ("frames_lost_channel", "frames_through", "acks_received")

    def __init__(self, cfg: OffloadConfig, seed: int, slots: MediumSlots | None = None) -> None:
        self.cfg = cfg
        self.seed = seed
        self.slots = slots if slots is not None else MediumSlots()
        read_file = None
        file_size = 0
        if cfg.source == "file":
            path = Path(cfg.file_path)
            file_size = path.stat().st_size
            fh = open(path, "rb")  # noqa: SIM115 - held for the process's life

            def read_file(_tid: int, offset: int, n: int) -> bytes:
                fh.seek(offset)
                return fh.read(n)

        self.workload = Workload(cfg, seed, file_size)
        journal = cfg.journal("modem")
        self.tx = ArqSender(
            journal,
            retransmission_timeout_s(cfg, self.slots),
            cfg.window_frames,
            read_file,
            self.COUNTS,
        )
        scan = getattr(journal, "scan", None)
        self.journal_notes = [scan.describe()] if scan is not None and scan.describe() else []
        self.journal_notes += self.tx.replay_notes
        self.frame_bits = 8 * (cfg.payload_bytes + cfg.frame_header_bytes)
        self.rates_bps = cfg.line_rates()
        self.credit_bits = 0.0
        self.pending: list[FrameAck] = []  # off the bus, not yet through the return channel
        self.acks: list[tuple[float, FrameAck]] = []
        self.t_manifest = -math.inf
        self.announced: dict[int, int] = {}  # transfer id -> closed flag last announced
        self.line_rate_bps = 0.0
        self.frame_error_prob = 1.0

    @property
    def counts(self) -> dict[str, int]:
        return self.tx.counts

    def on_ack(self, msg: FrameAck) -> None:
        """An ack came off the bus; :meth:`step` puts it through the return channel."""
        self.tx.counts["acks_received"] += 1
        self.pending.append(msg)

    def _return_channel(self, t_s: float, dt_s: float) -> None:
        """Schedule the acks that arrived since the last period. The acoustic delay is counted
        from when the ship made the ack; whatever the bus added beyond the one period every
        message takes in lockstep (injected latency, a slow network) comes on top."""
        delay = self.cfg.ack_delay_s if self.cfg.return_channel == "acoustic" else 0.0
        for msg in self.pending:
            late_s = max(t_s - msg.t_s - dt_s, 0.0)
            self.acks.append((msg.t_s + delay + late_s, msg))
        self.pending.clear()

    def _apply_acks(self, t_s: float, link_up: bool) -> None:
        due = [(t, a) for t, a in self.acks if t <= t_s + 1e-9]
        self.acks = [(t, a) for t, a in self.acks if t > t_s + 1e-9]
        if self.cfg.return_channel == "optical" and not link_up:
            return  # the optical return is down with the link: these acks are lost
        for _t, ack in due:
            self.tx.on_ack(ack_entries(ack), ack.t_s + self.cfg.time_offset_s)

    def step(
        self, t_s: float, k: int, dt_s: float, root_gap: float, owned: float = 1.0
    ) -> list[tuple[str, Message]]:
        """One period: returns ``(topic, message)`` pairs to publish (their header time is the
        run's ``t_s``; what is journaled is on the journals' clock, ``t_s`` + the offset).

        Parameters
        ----------
        t_s : float
            End of the period, s.
        k : int
            Tick number (negative in realtime: derived from ``t_s``).
        dt_s : float
            Length of the period, s.
        root_gap : float
            ``sqrt(n_s + n_n) - sqrt(n_n)`` at the ship's receiver, sqrt(1/s).
        owned : float
            Fraction of the period in which this vehicle owns the ship's optical receiver
            (:func:`services.modem.slots.owned_fraction`); 1 for a vehicle alone. In a period
            it does not own at all nothing goes on the optical link (no frames, no
            manifests) while the source, the storage, the acks and the journal go on as
            ever; in a part-owned one the frame slots are those of the owned time.
        """
        t_j = t_s + self.cfg.time_offset_s
        self.workload.advance(self.tx, t_j)
        self._return_channel(t_s, dt_s)
        alive = choose_line_rate(root_gap, self.frame_bits, self.rates_bps)
        self._apply_acks(t_s, alive.line_rate_bps > 0)
        if owned <= 0.0:  # another vehicle's optical turn at the ship's one receiver
            self.credit_bits = 0.0  # a frame does not straddle two turns
            self.tx.note_backlog()
            self.tx.flush()
            return []
        air_s = dt_s if owned >= 1.0 else dt_s * owned  # the owned airtime of this period
        # Light load: the slowest rate that still carries the queue in this period (fewer
        # frame errors, so fewer holes that hold up in-order delivery for an ack round trip).
        # Never more losses than the acks can name (the acoustic return is the bottleneck).
        # In a fleet of n both media take turns: n * ack_interval_s between this vehicle's
        # acks, 1/n of it on the air, so losses per second on the air stay ranges/interval.
        demand = self.tx.sendable(t_j) * self.frame_bits / air_s
        ack_every_s = self.cfg.ack_interval_s if self.cfg.return_channel == "acoustic" else dt_s
        choice = choose_line_rate(
            root_gap, self.frame_bits, self.rates_bps, demand_bps=demand,
            max_losses_per_s=self.cfg.max_ranges / ack_every_s,
        )  # fmt: skip
        self.line_rate_bps, self.frame_error_prob = choice.line_rate_bps, choice.frame_error_prob
        out: list[tuple[str, Message]] = []
        if choice.line_rate_bps <= 0:
            self.credit_bits = 0.0
        else:
            out += self._manifests(t_s)
            self.credit_bits += choice.line_rate_bps * air_s
            n_slots = int(self.credit_bits // self.frame_bits)
            self.credit_bits -= n_slots * self.frame_bits
            frames = self.tx.select(t_j, n_slots)
            tick = k if k >= 0 else round(t_s / dt_s)  # realtime steps have no tick number
            rng = np.random.default_rng([self.seed, tick, 0x0F])  # the channel's draws
            lost = rng.random(len(frames)) < choice.frame_error_prob
            self.tx.counts["frames_lost_channel"] += int(lost.sum())
            through = [f for f, gone in zip(frames, lost, strict=True) if not gone]
            self.tx.counts["frames_through"] += len(through)
            for batch in batches(through, self.cfg.max_frames_per_message):
                out.append(("frames", frames_message(batch, t_s, choice)))
        self.tx.note_backlog()
        self.tx.flush()  # the sends are journaled before they are published
        return out

    def _manifests(self, t_s: float) -> list[tuple[str, Message]]:
        out: list[tuple[str, Message]] = []
        repeat = t_s - self.t_manifest >= self.cfg.manifest_interval_s - 1e-9
        for tr in self.tx.transfers.values():
            if tr.verdict in (STATE_VERIFIED, STATE_FAILED):
                continue
            if repeat or self.announced.get(tr.tid) != int(tr.closed):
                self.announced[tr.tid] = int(tr.closed)
                out.append(
                    (
                        "transfer",
                        TransferInfo(
                            seq=0,
                            t_s=t_s,
                            transfer_id=tr.tid,
                            kind=tr.kind,
                            closed=int(tr.closed),
                            frame_bytes=tr.frame_bytes,
                            size_bytes=tr.size,
                            seed=tr.seed,
                            t_open_s=tr.t_open_s,
                            sha256=tr.sha256,
                        ),
                    )
                )
        if repeat:
            self.t_manifest = t_s
        return out

    def status(self) -> dict[str, object]:
        tx = self.tx
        return {
            "offered_bytes": tx.offered_bytes(),
            "storage_bytes": tx.storage_bytes(),
            "storage_overflow_bytes": tx.overflow_bytes,
            "transfers": len(tx.transfers),
            "transfers_verified_acked": sum(
                tr.verdict == STATE_VERIFIED for tr in tx.transfers.values()
            ),
            "line_rate_bps": self.line_rate_bps,
            "frame_error_prob": self.frame_error_prob,
            "frame_bytes": self.cfg.payload_bytes,
            "journal_notes": list(self.journal_notes),
            **tx.counts,
        }


#: Most payload bytes in one ``modem/frames`` message (file sources): no huge Zenoh messages.
MAX_MESSAGE_PAYLOAD_BYTES = 1 << 20


def batches(frames: list[FrameOut], max_frames: int) -> list[list[FrameOut]]:
    """Split one period's frames into messages of at most ``max_frames`` frames and
    :data:`MAX_MESSAGE_PAYLOAD_BYTES` of carried payload (a frame larger than that goes
    alone)."""
    out: list[list[FrameOut]] = []
    cur: list[FrameOut] = []
    size = 0
    for f in frames:
        n = len(f.data) if f.carry_payload else 0
        if cur and (len(cur) >= max_frames or size + n > MAX_MESSAGE_PAYLOAD_BYTES):
            out.append(cur)
            cur, size = [], 0
        cur.append(f)
        size += n
    if cur:
        out.append(cur)
    return out


def frames_message(frames: list[FrameOut], t_s: float, choice: LineChoice) -> OpticalFrames:
    """One ``modem/frames`` message from the frames that crossed the channel."""
    n = len(frames)
    rows = np.zeros((n, 4), np.uint32)
    digest = np.zeros(n, np.uint64)
    t_avail = np.zeros(n)
    payload = []
    for i, f in enumerate(frames):
        flags = FRAME_FLAG_PAYLOAD if f.carry_payload else 0
        rows[i] = (f.tid, f.idx, len(f.data), flags)
        digest[i] = f.digest
        t_avail[i] = f.t_avail_s
        if f.carry_payload:
            payload.append(f.data)
    body = b"".join(payload)
    return OpticalFrames(
        seq=0,
        t_s=t_s,
        n_frames=n,
        payload_bytes=len(body),
        line_rate_bps=choice.line_rate_bps,
        frames=rows,
        digest=digest,
        t_avail_s=t_avail,
        payload=body,
    )


def ack_entries(ack: FrameAck) -> list[tuple[int, int, int, list[tuple[int, int]]]]:
    """The ARQ's view of a FrameAck: ``(tid, next_index, state, ranges)`` per entry."""
    out = []
    j = 0
    for tid, nxt, state, n_r in ack.entries.tolist():
        rng = [(int(a), int(b)) for a, b in ack.ranges[j : j + n_r].tolist()]
        j += n_r
        out.append((int(tid), int(nxt), int(state), rng))
    return out


def ack_message(entries: list[tuple[int, int, int, list[tuple[int, int]]]], t_s: float) -> FrameAck:
    """A FrameAck from the receiver's :meth:`ArqReceiver.ack`."""
    rows = np.array([(t, n, s, len(r)) for t, n, s, r in entries], np.uint32).reshape(-1, 4)
    ranges = np.array([ab for *_x, r in entries for ab in r], np.uint32).reshape(-1, 2)
    return FrameAck(
        seq=0,
        t_s=t_s,
        n_entries=len(rows),
        n_ranges=len(ranges),
        entries=rows,
        ranges=ranges,
    )
