"""The harness's behaviour, pinned: three lockstep runs give the very bytes they gave before.

The series.csv of ``hil run nominal``, ``hil run faults_drop`` (30 % of the buffers dropped)
and ``hil run offload`` (a 50 MB transfer, both modems killed and restarted) and their
metrics.json (without ``wall_s`` and the pids) were hashed on commit 4658c07, before ``hil/``
was cut into rooms (issue 19), the offload's metrics.json again for issue 20 (its ``data``
changed on purpose), and the three metrics.json for issue 24 (each service's
``deadline_misses`` added, 0 in all three: with that key removed each gives its digest of
before); a change of the harness that moves any of them fails here.
The numbers depend on the numeric stack too: when the digests differ *and* the installed
numpy, scipy, osqp or filterpy is not the one they were made with, the test cannot tell the
harness from the stack and skips, naming both (re-make the digests with that stack:
``python tests/test_behaviour_digests.py OUT/nominal OUT/faults_drop OUT/offload``).
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

from tests.conftest import CliRun

pytestmark = pytest.mark.multiproc

DIGESTS: dict[str, tuple[str, str]] = {  # scenario: (series.csv, metrics.json), SHA-256
    "nominal": (
        "8ab080e226b634a148648b26f52bd2b307ffc628e55975dd2e1c3d8f5c8f8185",
        "628e28442a28782b7b1993264f9add314ef696010d36c9479dc28813a8953701",
    ),
    "faults_drop": (
        "c837f898d6796b84fe605ae1b5235030efd23e639bcdc1c0c9d254b636fba0f6",
        "f8a83b2b85a091e6ce7fa66cea5e02437ca168c6552fa7fd907f018a5e913b0f",
    ),
    "offload": (
        "3b72ef13b1e43b2c97de7e519d8f2f0e0f9ba8d02d3ddc49786ddd6b31a17a5d",
        # metrics.json re-made for issue 20: the offload's data block changed (frames of 256 B
        # chosen for goodput, counters from the journals, the goodput bound); series.csv not
        "93f8138ed0897872f51b3400bbc5cec4f367d763e7e7cab6cf30de4c53dcfea1",
    ),
}
STACK = {"numpy": "2.4.6", "scipy": "1.17.1", "osqp": "1.1.3", "filterpy": "2.0.0"}
"""The numeric stack the digests were made with."""


def digests(out: Path) -> tuple[str, str]:
    """SHA-256 of OUT/series.csv, and of OUT/metrics.json without what differs run to run
    (``wall_s``, ``services[*].pid``), keys sorted."""
    doc = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    doc.pop("wall_s", None)
    for s in doc.get("services", []):
        s.pop("pid", None)
    canonical = json.dumps(doc, sort_keys=True).encode()
    series = (out / "series.csv").read_bytes()
    return hashlib.sha256(series).hexdigest(), hashlib.sha256(canonical).hexdigest()


def _stack_changes() -> list[str]:
    return [f"{n} {v} (digests made with {STACK[n]})" for n, v in
            ((n, version(n)) for n in STACK) if v != STACK[n]]  # fmt: skip


def test_three_lockstep_runs_give_the_same_bytes(
    nominal_cli_run: tuple[CliRun, Path],
    tmp_path: Path,
    no_orphans: None,
) -> None:
    # The two other runs beside the nominal one (started by its fixture): each keeps about
    # one core busy (lockstep), so on two cores the three take less than two runs' time.
    # Their output goes to files (a pipe nobody reads while waiting for another could fill).
    procs = {}
    for name in ("faults_drop", "offload"):
        with open(tmp_path / f"{name}.log", "wb") as log:
            cmd = [sys.executable, "-m", "hil", "run", name, "--out", str(tmp_path / name)]
            procs[name] = subprocess.Popen(cmd, cwd=tmp_path, stdout=log, stderr=log)
    try:
        for p in procs.values():
            p.wait(timeout=600.0)
    finally:
        for p in procs.values():  # a launcher that outlived the wait takes its services along
            if p.poll() is None:
                p.kill()
                p.wait()
    run, nominal_out = nominal_cli_run
    proc = run.completed()
    assert proc.returncode == 0, proc.stderr
    for name, p in procs.items():
        log = (tmp_path / f"{name}.log").read_text(errors="replace")
        assert p.returncode == 0, f"hil run {name}: {log[-2000:]}"
    got = {"nominal": digests(nominal_out)}
    got.update({name: digests(tmp_path / name) for name in procs})
    differ = {n: got[n] for n in DIGESTS if got[n] != DIGESTS[n]}
    if differ and _stack_changes():
        pytest.skip(f"digests differ under another numeric stack: {', '.join(_stack_changes())}")
    assert not differ, f"series.csv / metrics.json changed: {differ}"


if __name__ == "__main__":  # re-make the digests from run folders: OUT/nominal ...
    for arg in sys.argv[1:]:
        print(f'    "{Path(arg).name}": {digests(Path(arg))},')
