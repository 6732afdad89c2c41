"""`hil bench --json --quick` runs end to end and prints every key (no timing assertions)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.bench_cmd import CONTEXT_KEYS, KEYS, e2e_from_traces, table


def test_e2e_from_traces_pairs_buffers_and_commands() -> None:
    pub = [(10.0 + 0.05 * i, i + 1) for i in range(10)]  # seq 1..10 every 50 ms
    rx = [(10.0 + 0.05 * i + 0.002, i + 1) for i in range(10) if i != 4]  # seq 5 gets none
    rx[6] = (10.0 + 0.05 * 7 + 0.07, 8)  # seq 8 arrives after buffer 9
    rx.append((10.0 + 0.05 * 8 + 0.04, 8))  # a repeat (watchdog) of seq 8 is not a command
    e = e2e_from_traces(pub, rx, warmup_s=0.075)  # buffers 1 and 2 are the warm-up
    assert e["periods"] == 7  # buffers 3..9 (10 has no next buffer)
    assert e["missing"] == 1 and e["late"] == 1
    assert np.allclose(sorted(e["e2e_s"]), [0.002] * 5 + [0.07])


@pytest.mark.multiproc
def test_hil_bench_quick_json_prints_every_key(tmp_path: Path, no_orphans: None) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "bench", "--json", "--quick", "--out", str(tmp_path / "b")],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(KEYS) <= set(doc), set(KEYS) - set(doc)
    assert doc["quick"] is True
    for key in (*KEYS, *CONTEXT_KEYS):
        if key.startswith("cpu_s_per_sim_s"):
            assert set(doc[key]) >= {
                "ship",
                "plant",
                "acquisition",
                "localizer",
                "controller",
                "modem",
                "launcher",
            }
        elif key.startswith("deadline_miss_frac"):
            assert doc[key] is not None and 0.0 <= doc[key] <= 1.0
        else:
            assert isinstance(doc[key], float) and doc[key] > 0.0, key
    plat = doc["platform"]
    assert plat["stall_ms_max"] > 0.0 and plat["stalls_over_5ms_per_s"] >= 0.0
    assert doc["e2e_detail"]["acquisition_lag_ms"] == 5.0
    text = table(doc)
    assert all(k in text for k in (*KEYS, *CONTEXT_KEYS))
