"""`hil bench --json --quick` runs end to end and prints every key (no timing assertions)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.studies.bench import CONTEXT_KEYS, KEYS, e2e_from_traces, e2e_stages, table
from shared.names import SERVICES


def test_e2e_from_traces_pairs_buffers_and_commands() -> None:
    pub = [(10.0 + 0.05 * i, i + 1) for i in range(10)]  # seq 1..10 every 50 ms
    rx = [(10.0 + 0.05 * i + 0.002, i + 1) for i in range(10) if i != 4]  # seq 5 gets none
    rx[6] = (10.0 + 0.05 * 7 + 0.07, 8)  # seq 8 arrives after buffer 9
    rx.append((10.0 + 0.05 * 8 + 0.04, 8))  # a repeat (watchdog) of seq 8 is not a command
    e = e2e_from_traces(pub, rx, warmup_s=0.075)  # buffers 1 and 2 are the warm-up
    assert e["periods"] == 7  # buffers 3..9 (10 has no next buffer)
    assert e["missing"] == 1 and e["late"] == 1
    assert np.allclose(sorted(e["e2e_s"]), [0.002] * 5 + [0.07])


def test_e2e_stages_cut_the_chain_at_each_trace_point() -> None:
    # Buffer q published at 10 + 0.05 q; each point a fixed delay later; q = 4 never reaches
    # the controller (an invalid fix) and is left out; q = 0 is in the warm-up.
    delays = {"acq_pub": 0.0, "loc_rx": 0.0003, "loc_pub": 0.0009, "ctrl_rx": 0.0012,
              "ctrl_pub": 0.0013, "plant_rx": 0.0017}
    points = {
        name: [(10.0 + 0.05 * q + d, q) for q in range(10) if not (q == 4 and name[0] in "cp")]
        for name, d in delays.items()
    }
    points["ctrl_pub"].append((10.0 + 0.05 * 3 + 0.04, 3))  # a later watchdog repeat of seq 3
    st = e2e_stages(points, warmup_s=0.01)
    assert st["n"] == 8
    expect = {"acquisition_to_localizer": 0.3, "localizer": 0.6, "localizer_to_controller": 0.3,
              "controller": 0.1, "controller_to_plant": 0.4}
    for stage, ms in expect.items():
        assert st[stage]["p50_ms"] == pytest.approx(ms, abs=1e-6), stage
        assert st[stage]["p99_ms"] == pytest.approx(ms, abs=1e-6), stage
    assert e2e_stages({"acq_pub": []}, 1.0) == {"n": 0}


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
        elif key.startswith("hop_netns") and doc["hop_netns_skipped"] is not None:
            assert doc[key] is None  # no namespaces here: the reason is given instead
        elif key.startswith("deadline_miss_frac"):
            assert doc[key] is not None and 0.0 <= doc[key] <= 1.0
        else:
            assert isinstance(doc[key], float) and doc[key] > 0.0, key
    plat = doc["platform"]
    assert plat["stall_ms_max"] > 0.0 and plat["stalls_over_5ms_per_s"] >= 0.0
    assert doc["e2e_detail"]["acquisition_lag_ms"] == 5.0
    stages = doc["e2e_detail"]["stages_ms"]
    assert stages["n"] > 0 and all(stages[s]["p50_ms"] > 0.0 for s in ("localizer", "controller"))
    assert doc["bench_machine_loop_ns"] > 0.0 and doc["bench_machine_loop_ns_end"] > 0.0
    breakdown = doc["tick_breakdown"]
    assert set(breakdown) == {"separate", "grouped", "all"}
    for name, b in breakdown.items():
        assert b["wall_ms"] > 0.0 and b["inproc_ms"] > 0.0, name
        launcher = b["processes"]["launcher"]
        # every service's done of every tick reaches the clock, one tick goes out per tick
        assert launcher["messages_in"] >= len(SERVICES) and launcher["messages_out"] == 1.0
        assert b["cpu_ms"]["services_steps"] > 0.0 and b["cpu_ms"]["harness"] > 0.0, name
        assert len(b["processes"]) == {"separate": 7, "grouped": 5, "all": 1}[name] + 1
    text = table(doc)
    assert all(k in text for k in (*KEYS, *CONTEXT_KEYS))
    assert "lockstep tick (PD), per tick" in text
