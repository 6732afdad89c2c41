"""Optical data offload end to end: real modem processes, a file that really crosses, and a
kill/restart of each modem end in the middle of the transfer (lockstep, a few seconds)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.studies.run import execute
from services.modem.offload import OffloadConfig
from shared.faults import parse_spec
from tests.conftest import scenario

pytestmark = pytest.mark.multiproc


def _faults(blackout: list[float], modem_kill_s: float, ship_kill_s: float) -> Any:
    """A blackout of the frames and one kill of each modem, restarted 0.5 s later."""
    return parse_spec(
        {
            "topics": {"frames": {"blackouts": [blackout]}},
            "services": {
                "modem": {"kill_at_s": [modem_kill_s], "restart_delay_s": 0.5},
                "ship_modem": {"kill_at_s": [ship_kill_s], "restart_delay_s": 0.5},
            },
        }
    )


def _delivered_once(doc: dict[str, Any], data: bytes, out: Path) -> dict[str, Any]:
    """The run restarted each modem once and delivered ``data`` exactly once, byte-equal;
    returns its metrics.json ``data``."""
    d: dict[str, Any] = doc["data"]
    assert doc["restarts_by_service"] == {"modem": 1, "ship_modem": 1}
    assert d["offered_bytes"] == len(data)
    assert d["delivered_bytes"] == len(data), d
    assert d["lost_bytes"] == 0 and d["duplicates_delivered"] == 0
    assert d["transfers_verified"] == 1 and d["transfers_failed"] == 0
    assert d["transfers_truncated"] == 0
    assert (out / "offload" / "received" / "transfer_0.bin").read_bytes() == data
    return d


def test_file_offload_survives_both_modems_restarting(tmp_path: Path, no_orphans: None) -> None:
    data = np.random.default_rng(14).bytes(1_500_000 + 123)  # made here, never committed
    src = tmp_path / "survey.bin"
    src.write_bytes(data)
    sc = scenario(
        "nominal",
        duration_s=12.0,
        offload=OffloadConfig(
            enabled=True,
            source="file",
            file_path=str(src),
            start_s=5.0,  # in the cone from about 4.6 s
            frame_bytes=8192,
            line_rates_bps=(2e6, 5e6),  # slow enough that both kills land mid-transfer
            ack_interval_s=0.5,
            ack_delay_s=0.25,
        ),
        faults=_faults([5.5, 6.0], 6.5, 7.5),
    )
    out = tmp_path / "run"
    doc = execute(sc, out, progress=False)
    d = _delivered_once(doc, data, out)
    assert 5.0 + d["window_s"] > 8.0  # still under way when the ship's modem came back
    assert d["retransmitted_bytes"] > 0  # the blackout and the kills cost retransmissions
    assert d["goodput_bps"] is not None and 0 < d["goodput_bps"] <= d["capacity_bps"]
    assert json.loads((out / "metrics.json").read_text())["data"] == d


def test_30_mb_file_at_line_rate_with_kills_and_a_blackout(
    tmp_path: Path, no_orphans: None
) -> None:
    """The issue's case: a user's 30 MB file through the default offload settings (frames and
    rates chosen for goodput, hundreds of Mbit/s, 1 MiB messages), both modems killed once
    mid-transfer and a blackout: delivered exactly once, byte-equal to the source."""
    data = np.random.default_rng(20).bytes(30_000_000)
    src = tmp_path / "survey.bin"
    src.write_bytes(data)
    sc = scenario(
        "nominal",
        duration_s=12.0,
        offload=OffloadConfig(enabled=True, source="file", file_path=str(src), start_s=5.0),
        faults=_faults([5.2, 6.0], 5.4, 6.2),
    )
    out = tmp_path / "run"
    d = _delivered_once(execute(sc, out, progress=False), data, out)
    assert d["frames_retransmitted"] > 0  # the blackout and the kills cost retransmissions
    assert d["frame_bytes"] == [256]  # chosen for goodput under the link model
