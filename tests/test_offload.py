"""The offload's workload, storage, adapters and accounting without processes (in-process run,
fake statuses), and the scenario section's validation."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hil.bringup.form import check_acks
from hil.harness.inproc import run_inproc
from hil.harness.scenario import load_scenario, service_config
from services.modem.arq import KIND_SYNTHETIC, FrameOut
from services.modem.offload import (
    OffloadConfig,
    OffloadSender,
    ack_entries,
    ack_message,
    batches,
)
from shared.config import ConfigError, from_mapping
from shared.protocol import FrameAck, decode


def test_full_storage_refuses_and_counts_never_silently() -> None:
    cfg = OffloadConfig(
        enabled=True, rate_bps=8e6, total_bytes=3_000_000, transfer_bytes=1_000_000,
        storage_limit_bytes=1_500_000, frame_bytes=10_000,
    )
    snd = OffloadSender(cfg, seed=1)
    for k in range(0, 80):  # 4 s at 1 MB/s; the link is dead (root gap 0): nothing leaves
        snd.step(k * 0.05, k, 0.05, root_gap=0.0)
    st = snd.status()
    assert st["frames_sent"] == 0
    assert st["offered_bytes"] == 1_500_000  # what fits
    assert st["storage_overflow_bytes"] == 3_000_000 - 1_500_000  # the rest, counted
    assert st["backlog_peak_bytes"] == 1_500_000
    tx = snd.tx
    assert [tr.closed for tr in tx.transfers.values()] == [True, True, True]
    assert [tr.size for tr in tx.transfers.values()] == [1_000_000, 500_000, 0]
    assert all(tr.kind == KIND_SYNTHETIC for tr in tx.transfers.values())


def test_ack_message_round_trip() -> None:
    entries = [(0, 7, 0, [(9, 12), (14, 15)]), (1, 3, 1, [])]
    msg = decode(ack_message(entries, 2.0).encode(), FrameAck)
    assert ack_entries(msg) == entries


def test_check_acks_fails_a_receiver_that_forgets() -> None:
    good = [(0.0, ack_message([(0, n, 0, [])], float(n))) for n in (1, 4, 4, 9)]
    assert check_acks(good)[0].ok
    bad = [*good, (5.0, ack_message([(0, 2, 0, [])], 10.0))]  # went back: forgot frames
    assert not check_acks(bad)[0].ok
    undone = [(0.0, ack_message([(0, 3, 1, [])], 1.0)), (1.0, ack_message([(0, 3, 0, [])], 2.0))]
    assert not check_acks(undone)[0].ok


def test_offload_section_is_validated_with_its_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="offload: frame_bytes: must be in"):
        from_mapping(type(load_scenario("nominal")), {"offload": {"frame_bytes": 0}}, "s.yaml")
    with pytest.raises(ConfigError, match="offload: file_path: no such file"):
        from_mapping(
            type(load_scenario("nominal")),
            {"offload": {"enabled": True, "source": "file", "file_path": str(tmp_path / "no")}},
            "s.yaml",
        )
    with pytest.raises(ConfigError, match="windw_frames"):
        from_mapping(type(load_scenario("nominal")), {"offload": {"windw_frames": 4}}, "s.yaml")


def test_both_modems_get_the_offload_section(tmp_path: Path) -> None:
    sc = load_scenario("offload")
    modem = service_config(sc, "modem", tmp_path)
    ship = service_config(sc, "ship_modem", tmp_path)
    assert modem.offload == ship.offload == replace(sc.offload, journal_dir=str(tmp_path))
    assert modem.optical == sc.modem.optical


def test_inproc_offload_delivers_and_verifies_every_transfer() -> None:
    sc = load_scenario("offload")
    sc = replace(
        sc,
        duration_s=9.0,
        faults=replace(sc.faults, services={}),
        offload=replace(sc.offload, start_s=5.0, total_bytes=3_000_000, transfer_bytes=1_000_000,
                        rate_bps=8e6),
    )
    rec = run_inproc(sc)
    tx, rx = rec.statuses["modem"]["offload"], rec.statuses["ship_modem"]["offload"]
    assert tx["offered_bytes"] == 3_000_000 and tx["storage_overflow_bytes"] == 0
    assert rx["delivered_bytes"] == 3_000_000 and rx["transfers_verified"] == 3
    assert rx["transfers_failed"] == 0 and tx["storage_bytes"] == 0
    assert tx["transfers_verified_acked"] == 3  # the verdicts came back over the acoustic link
    # the same seed gives the same link layer, bit for bit
    again = run_inproc(sc)
    assert again.statuses["modem"]["offload"] == tx
    assert np.isfinite(tx["line_rate_bps"])


def test_frames_are_batched_by_count_and_payload() -> None:
    def frame(i: int, n: int, carry: bool) -> FrameOut:
        return FrameOut(0, i, bytes(n), 0, 0.0, False, carry)

    small = [frame(i, 100, False) for i in range(10)]
    assert [len(b) for b in batches(small, 4)] == [4, 4, 2]
    big = [frame(i, 400_000, True) for i in range(5)]  # 1 MiB holds two of them
    assert [len(b) for b in batches(big, 256)] == [2, 2, 1]
    assert batches([], 4) == []
