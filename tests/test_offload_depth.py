"""The offload under real use, without processes (issue 20): damaged journals, storage freed
only on delivery, counters that survive a kill, truncated transfers named as such, the acks'
bus latency on top of the acoustic delay, resuming on a journal folder, and goodput against
the link model's bound with a full backlog."""

from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.harness.run_dir import resume_offload
from hil.harness.scenario import load_scenario
from hil.results.offload import LinkSeries, data_metrics, summary_line
from services.modem.arq import (
    KIND_FILE,
    KIND_SYNTHETIC,
    R_FRAME,
    STATE_VERIFIED,
    ArqReceiver,
    ArqSender,
    DirSink,
    FileJournal,
    FrameIn,
    JournalScan,
    MemoryJournal,
    MemorySink,
    encode_record,
    read_records,
    scan_records,
)
from services.modem.core import best_frame_bytes, q_factor
from services.modem.offload import OffloadConfig, OffloadSender, ack_message
from services.ship_modem.service import ShipModemConfig, ShipModemService
from shared.protocol import FrameAck, Message
from shared.runtime import RuntimeConfig

FRAME = 64


def _records(n: int) -> list[tuple[int, bytes]]:
    return [(1 + i % 8, bytes([i % 251]) * (10 + i % 7)) for i in range(n)]


def test_a_flipped_byte_costs_one_record_and_every_later_one_is_kept() -> None:
    recs = _records(50)
    blob = bytearray(b"".join(encode_record(t, b) for t, b in recs))
    starts = np.cumsum([0] + [9 + len(b) for _t, b in recs])
    blob[starts[20] + 7] ^= 0x10  # in record 20's body
    scan = JournalScan()
    got = list(scan_records(bytes(blob), scan))
    assert got == recs[:20] + recs[21:]
    assert scan.damaged == 1 and scan.tail_bytes == 0 and scan.valid_end == len(blob)


def test_a_damaged_length_field_is_resynchronised() -> None:
    recs = _records(30)
    blob = bytearray(b"".join(encode_record(t, b) for t, b in recs))
    starts = np.cumsum([0] + [9 + len(b) for _t, b in recs])
    blob[starts[10] + 1] ^= 0xFF  # record 10's length is now about 65 kB: not a record
    scan = JournalScan()
    got = list(scan_records(bytes(blob), scan))
    assert got == recs[:10] + recs[11:]
    assert scan.damaged == 1 and scan.skipped_bytes == 9 + len(recs[10][1])


def test_a_torn_tail_is_cut_and_new_records_follow_the_last_good_one(tmp_path: Path) -> None:
    path = tmp_path / "j"
    path.write_bytes(b"".join(encode_record(t, b) for t, b in _records(5)) + b"\x40\x00\x00")
    j = FileJournal(path)
    assert j.scan.tail_bytes == 3 and j.scan.damaged == 0
    j.append(3, b"next")
    j.close()
    assert list(read_records(path))[-1] == (3, b"next") and len(list(read_records(path))) == 6


def _file_transfer(tmp_path: Path, data: bytes) -> tuple[ArqSender, Any, Any]:
    def sender() -> ArqSender:
        return ArqSender(FileJournal(tmp_path / "tx"), 2.0, 64, lambda t, o, n: data[o : o + n])

    def receiver() -> ArqReceiver:
        return ArqReceiver(FileJournal(tmp_path / "rx"), DirSink(tmp_path / "out"), 8)

    return sender(), sender, receiver


def _exchange(tx: ArqSender, rx: ArqReceiver, t: float, drop: set[int] = frozenset()) -> None:  # type: ignore[assignment]
    tr = tx.transfers[0]
    rx.on_manifest(0, tr.kind, tr.closed, tr.frame_bytes, tr.size, tr.seed, 0.0, tr.sha256, t)
    for f in tx.select(t, 64):
        if f.idx in drop:
            continue
        rx.on_frame(FrameIn(0, f.idx, len(f.data), f.digest, f.t_avail_s, f.data), t)
    tx.on_ack(rx.ack(), t_ack_s=t, loss_detect_s=0.0)
    tx.flush()


def test_a_flipped_byte_in_a_stopped_ship_journal_is_resent_and_verifies(tmp_path: Path) -> None:
    """A frame held out of order, acknowledged selectively, then lost with its damaged record
    while the ship's modem was stopped: the AUV still has it (storage is freed only on
    delivery), the next ack leaves it out, it is sent again, the transfer verifies."""
    data = np.random.default_rng(3).bytes(40 * FRAME + 5)
    tx, _sender, receiver = _file_transfer(tmp_path, data)
    tx.open_transfer(0, KIND_FILE, FRAME, 0, 0.0)
    tx.grow(0, len(data), len(data), 0, 0.0)
    tx.close(0, 0.0)
    rx = receiver()
    _exchange(tx, rx, 1.0, drop={0})  # frame 0 lost: 1..40 held, nothing delivered
    assert tx.transfers[0].sacked[1:].all() and tx.storage_bytes() == len(data)
    rx.journal.close()  # the ship's modem stops; one byte of frame 7's record flips
    blob = bytearray((tmp_path / "rx").read_bytes())
    off = 0
    while True:
        length, rtype = int.from_bytes(blob[off : off + 4], "little"), blob[off + 4]
        if rtype == R_FRAME and int.from_bytes(blob[off + 9 : off + 13], "little") == 7:
            blob[off + 40] ^= 0x01
            break
        off += 9 + length
    (tmp_path / "rx").write_bytes(bytes(blob))
    rx = receiver()
    assert rx.journal.scan.damaged == 1  # type: ignore[attr-defined]
    assert 7 not in rx.transfers[0].held and 8 in rx.transfers[0].held
    sent_before = tx.counts["frames_sent"]
    for k in range(2, 10):
        _exchange(tx, rx, float(k))
        if tx.done():
            break
    assert tx.done() and rx.transfers[0].state == STATE_VERIFIED
    assert tx.counts["frames_sent"] - sent_before == 2  # frame 0, and frame 7 again
    assert (tmp_path / "out" / "transfer_0.bin").read_bytes() == data


def test_counters_and_in_flight_frames_survive_a_kill(tmp_path: Path) -> None:
    data = np.random.default_rng(4).bytes(20 * FRAME)
    tx, sender, _receiver = _file_transfer(tmp_path, data)
    tx.open_transfer(0, KIND_FILE, FRAME, 0, 0.0)
    tx.grow(0, len(data), len(data), 0, 0.0)
    tx.close(0, 0.0)
    assert len(tx.select(0.0, 12)) == 12
    tx.note_backlog()
    tx.flush()
    tx.select(0.05, 3)  # sent, never flushed: lost with the process, as its counts are
    tx2 = sender()  # SIGKILL and restart
    assert tx2.counts["frames_sent"] == 12 and tx2.counts["backlog_peak_bytes"] == len(data)
    again = tx2.select(10.0, 20)  # the 12 in flight are due (timeout), then the 8 never sent
    assert sum(f.retransmission for f in again) == 12 and len(again) == 20
    assert tx2.counts["frames_retransmitted"] == 12


def test_storage_is_freed_by_delivery_not_by_a_selective_ack() -> None:
    tx = ArqSender(MemoryJournal(), rto_s=100.0, window_frames=16)
    tx.open_transfer(0, KIND_SYNTHETIC, FRAME, 1, 0.0)
    tx.grow(0, 4 * FRAME, 4 * FRAME, 0, 0.0)
    tx.close(0, 0.0)
    tx.select(0.0, 4)
    tx.on_ack([(0, 1, 0, [(2, 4)])], t_ack_s=1.0)
    assert tx.storage_bytes() == 3 * FRAME  # 1, 2, 3: held at the ship is not delivered
    assert [f.idx for f in tx.select(2.0, 4)] == [1]  # only the hole is sent again
    tx.on_ack([(0, 2, 0, [(3, 4)])], t_ack_s=3.0)  # 1 came; the ship lost 2 (a restart)
    assert [f.idx for f in tx.select(4.0, 4)] == [2]
    tx.on_ack([(0, 4, 1, [])], t_ack_s=5.0)
    assert tx.storage_bytes() == 0 and tx.done()


def _empty_link() -> LinkSeries:
    return LinkSeries(np.zeros(0), np.zeros(0), np.zeros(0, bool), 1e-4)


def test_full_storage_gives_truncated_transfers_never_verified(tmp_path: Path) -> None:
    cfg = OffloadConfig(
        enabled=True, rate_bps=8e6, total_bytes=3_000_000, transfer_bytes=1_000_000,
        storage_limit_bytes=1_500_000, journal_dir=str(tmp_path),
    )  # fmt: skip
    snd = OffloadSender(cfg, seed=1)
    for k in range(80):  # a dead link: the storage fills, the source is refused
        snd.step(k * 0.05, k, 0.05, root_gap=0.0)
    d = data_metrics(tmp_path, {}, {}, _empty_link(), cfg)
    assert d["storage_overflow_bytes"] == 1_500_000
    assert d["transfers_truncated"] == 2 and d["transfers_verified"] == 0  # 500 kB, and empty
    assert d["truncated_refused_bytes"] == 1_500_000
    line = summary_line(d)
    assert line is not None and "2 truncated" in line and "1.50 MB refused" in line


def test_a_status_of_the_wrong_shape_is_not_counted(tmp_path: Path) -> None:
    cfg = OffloadConfig(enabled=True, journal_dir=str(tmp_path / "none"))
    statuses = {"modem": {"offload": "lots"}, "ship_modem": {"offload": {"frames_corrupt": "x"}}}
    retired = {"modem": [{"offload": {"frames_sent": 5, "retransmitted_bytes": -3}}, "junk"]}
    d = data_metrics(tmp_path / "none", statuses, retired, _empty_link(), cfg)  # type: ignore[arg-type]
    assert d["frames_sent"] == 5 and d["retransmitted_bytes"] == 0 and d["frames_corrupt"] == 0


class _Out:
    def __init__(self) -> None:
        self.sent: list[tuple[str, Message]] = []

    def publish(self, topic: str, msg: Message) -> Message:
        self.sent.append((topic, msg))
        return msg


def test_bus_latency_on_acks_adds_to_the_acoustic_delay() -> None:
    snd = OffloadSender(OffloadConfig(enabled=True), seed=1)
    ack = ack_message([], 1.0)
    snd.on_ack(ack)
    snd._return_channel(1.05, 0.05)  # the next period: the usual one-period hop
    snd.on_ack(ack_message([], 2.0))
    snd._return_channel(2.55, 0.05)  # 0.5 s late on the bus
    assert [round(t, 9) for t, _a in snd.acks] == [1.5, 3.0]


def _offload_loop(cfg: OffloadConfig, root_gap: float, duration_s: float) -> OffloadSender:
    """The two modems' cores in lockstep, on one geometry, acks one period late."""
    snd = OffloadSender(cfg, seed=5)
    out = _Out()
    ship = ShipModemService(ShipModemConfig(offload=cfg), RuntimeConfig(seed=5), out)  # type: ignore[arg-type]
    dt = 0.05
    for k in range(round(duration_s / dt)):
        t = k * dt
        for _topic, msg in out.sent:
            assert isinstance(msg, FrameAck)
            snd.on_ack(msg)
        out.sent.clear()
        for topic, msg in snd.step(t, k, dt, root_gap):
            ship.on_message(topic, msg)
        ship.step(t, k)
    return snd


@pytest.mark.parametrize(("channel", "floor"), [("optical", 0.9), ("acoustic", 0.75)])
def test_goodput_with_a_full_backlog_against_the_bound(
    tmp_path: Path, channel: str, floor: float
) -> None:
    """A source faster than the link for the whole run (storage full): the goodput while the
    link is up against the best the link model allows (rate range and frame lengths).

    With acks on the optical return (every period) the ARQ reaches at least 0.9 of it. On the
    acoustic return one ack a second names at most ``ack_max_ranges`` holes, so the modem
    keeps its losses to what the acks can name (a slower rate): about 0.8 of the bound
    (docs/offload.md, "What bounds the goodput")."""
    cap_bps = 20e6  # the capacity at BER 1e-4 on this geometry: B = root_gap^2 / Q^2
    gap = q_factor(1e-4) * np.sqrt(cap_bps)
    cfg = OffloadConfig(
        enabled=True, rate_bps=100e6, total_bytes=400_000_000, transfer_bytes=400_000_000,
        storage_limit_bytes=32 << 20, journal_dir=str(tmp_path),
        return_channel=channel,  # type: ignore[arg-type]
    )  # fmt: skip
    duration = 20.0
    snd = _offload_loop(cfg, gap, duration)
    assert snd.cfg.payload_bytes == best_frame_bytes(32) == 256
    assert snd.line_rate_bps < cap_bps
    t = np.arange(0.0, duration, 0.05)
    link = LinkSeries(t, np.full(t.size, cap_bps), np.ones(t.size, bool), 1e-4)
    d = data_metrics(tmp_path, {}, {}, link, cfg)
    assert d["lost_bytes"] == 0 and d["duplicates_delivered"] == 0
    assert d["storage_overflow_bytes"] > 0  # the backlog stayed full
    ratio = d["goodput_link_up_bps"] / d["goodput_bound_bps"]
    assert floor <= ratio <= 1.0, (ratio, d)
    assert d["goodput_bound_bps"] == pytest.approx(0.724 * cap_bps, rel=0.01)


def test_resuming_on_a_journal_folder_keeps_latency_and_goodput_right(tmp_path: Path) -> None:
    """Run 1 stops half-way; run 2 on the same journal_dir (hil run sets the journals' clock
    to go on): the transfer completes once, latencies are >= 0, goodput is run 2's."""
    sc = load_scenario("nominal")
    cfg = OffloadConfig(
        enabled=True, rate_bps=0.0, total_bytes=12_000_000, transfer_bytes=12_000_000,
        journal_dir=str(tmp_path),
    )  # fmt: skip
    gap = q_factor(1e-4) * np.sqrt(20e6)
    _offload_loop(cfg, gap, 3.0)  # 12 MB at ~18 Mbit/s of goodput: not done in 3 s
    resumed = resume_offload(replace(sc, offload=cfg)).offload
    assert resumed.time_offset_s == pytest.approx(2.95 + 0.05)
    snd = _offload_loop(resumed, gap, 10.0)
    assert snd.tx.done()
    t = np.arange(0.0, 10.0, 0.05)
    link = LinkSeries(t, np.full(t.size, 20e6), np.ones(t.size, bool), 1e-4)
    d = data_metrics(tmp_path, {}, {}, link, resumed)
    assert d["delivered_bytes"] == 12_000_000 and d["duplicates_delivered"] == 0
    assert d["transfers_verified"] == 1 and d["journal_time_offset_s"] == resumed.time_offset_s
    assert d["latency_s_p50"] >= 0.0 and d["goodput_bps"] is not None
    assert d["goodput_bps"] < 20e6  # this run's bytes over this run's window


def test_receiver_replay_from_next_index_survives_a_damaged_delivery_record() -> None:
    j = MemoryJournal()
    rx = ArqReceiver(j, MemorySink())
    rx.on_manifest(1, KIND_FILE, True, 4, 12, 0, 0.0, hashlib.sha256(b"abcdefghijkl").digest(), 0)
    from services.modem.arq import R_DELIVERED, frame_digest

    for i, part in enumerate((b"abcd", b"efgh", b"ijkl")):
        rx.on_frame(FrameIn(1, i, 4, frame_digest(part), 0.0, part), 1.0)
    rx.flush()
    first_delivery = next(i for i, (t, _b) in enumerate(j.items) if t == R_DELIVERED)
    del j.items[first_delivery]  # as if skipped for its CRC
    rx2 = ArqReceiver(j, MemorySink())
    assert rx2.transfers[1].next_idx == 3 and rx2.counts["delivered_bytes"] == 12
