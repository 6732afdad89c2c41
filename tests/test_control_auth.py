"""The control channel answers only the harness and the run's own tools (issue 21).

Without ``--secure`` an outside Zenoh client's ``control/faults`` query (drop every fix) was
applied by the localizer and nothing said so. Now every service refuses a query without a
valid MAC (docs/protocol.md, "Message authentication"), counts it under ``untrusted``, and the
run's series is unchanged; ``hil fault --run OUT``, which reads the tools' key through
``OUT/run.json``, is still answered. The queries are made from the run's ``on_ready`` hook,
before the first tick, so the run waits for them.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import zenoh

from hil.harness.launcher import run_scenario
from hil.harness.options import RunOptions
from hil.results.document import write_results
from shared.bus import BusConfig, query_json, zenoh_config
from shared.protocol import control_key
from tests.conftest import CleanRun, scenario

pytestmark = pytest.mark.multiproc

REPO = Path(__file__).resolve().parent.parent
PREFIX, VEHICLE = "hil", "auv1"
DROP_EVERY_FIX = {"op": "set", "topic": "fix", "impairment": {"drop_p": 1.0}}


def _run(out: Path, on_ready: Any = None) -> dict[str, Any]:
    sc = scenario("nominal", duration_s=2.0)
    opts = RunOptions(out_dir=out, progress=False, on_ready=on_ready)
    rec = run_scenario(sc, opts)
    write_results(sc, rec, out)
    doc = json.loads((out / "metrics.json").read_text())
    assert isinstance(doc, dict)
    return doc


def test_an_outsiders_control_query_is_refused_and_counted_and_tools_are_answered(
    tmp_path: Path, clean_nominal_2s: CleanRun, no_orphans: None
) -> None:
    clean = clean_nominal_2s.out  # `_run(clean)`, run once for the session (conftest.py)
    out = tmp_path / "attacked"
    outsider: list[dict[str, Any]] = []
    tool: list[subprocess.CompletedProcess[str]] = []
    private: list[tuple[int, int]] = []
    key_files: list[Path] = []

    def on_ready(locator: str) -> None:
        cfg = BusConfig(prefix=PREFIX, vehicle=VEHICLE, mode="client", connect=(locator,))
        s = zenoh.open(zenoh_config(cfg))
        try:
            key = control_key(PREFIX, VEHICLE, "faults")
            outsider.extend(query_json(s, key, 3.0, payload=json.dumps(DROP_EVERY_FIX).encode()))
        finally:
            s.close()
        info = json.loads((out / "run.json").read_text())
        key_file = Path(info["run_keys"]["tool"])
        key_files.append(key_file)
        modes = (os.stat(key_file).st_mode, os.stat(key_file.parent).st_mode)
        private.append((stat.S_IMODE(modes[0]), stat.S_IMODE(modes[1])))
        cmd = [sys.executable, "-m", "hil", "fault", "--run", str(out), "--json", "list"]
        tool.append(
            subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60, check=False)
        )

    doc = _run(out, on_ready)
    assert outsider, "no service answered the outsider at all"
    assert all("refused" in str(r.get("error", "")) for r in outsider), outsider
    assert doc["untrusted"].get("control/faults", 0) == len(outsider), doc["untrusted"]
    assert doc["complete"] is True
    assert (out / "series.csv").read_bytes() == (clean / "series.csv").read_bytes()
    # The tool, with the run's key: answered by every service, without an error.
    (proc,) = tool
    assert proc.returncode == 0, proc.stderr
    replies = json.loads(proc.stdout)
    assert len(replies) == len(outsider) and not any("error" in r for r in replies), replies
    assert private == [(0o600, 0o700)]
    # The secret never reaches the configs the tools read, and the keys go with the run.
    for cfg in (out / "config").glob("*.json"):
        text = cfg.read_text()
        assert "HIL_RUN_KEY" not in text and "run_keys" not in text
    # The key files live outside OUT, and go with the run.
    assert out.resolve() not in key_files[0].resolve().parents
    assert not key_files[0].parent.exists()
    assert not list(out.rglob("*.key"))
