"""`hil sweep --cluster local:N`: the grid as Dask tasks, each a whole `hil run` on its worker.

Real processes: a Dask LocalCluster on 127.0.0.1 (worker processes), and on each worker the
runs' own routers and services over Zenoh on loopback. The reference is the same 2 x 2 x 2
grid with `--jobs 1`, made once for the module: the cluster's sweep.csv must equal it in every
column but ``wall_s`` and ``dir``, also when a worker is killed mid-sweep and when an
interrupted sweep is resumed.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests.bringup_util import REPO, hil_cmd, run_hil, stop, wait_text
from tests.conftest import _descendants
from tests.test_sweep_jobs import _rows  # all columns but wall_s and dir

pytestmark = pytest.mark.multiproc

SETS = (
    "nominal",
    "--set", "faults.topics.buffer.drop_p=0,0.3",
    "--set", "faults.topics.fix.latency_ms=0,40",
    "--duration", "2",
)  # fmt: skip
GRID = (*SETS, "--seeds", "2")
POINTS = 8
SMALL = (*SETS, "--seeds", "1")
"""The grid's first seed only (4 points): the tests that kill or interrupt a sweep, checked
against the reference's rows of that seed."""
SMALL_POINTS = 4


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, str]]:
    out = tmp_path_factory.mktemp("jobs1") / "sweep"
    r = run_hil("sweep", *GRID, "--jobs", "1", "--out", str(out), "--quiet", timeout=900)
    assert r.returncode == 0, r.stderr
    rows = _rows(out / "sweep.csv")
    assert len(rows) == POINTS and {r["status"] for r in rows} == {"ok"}
    assert len({r["loc_rmse_m"] for r in rows}) > 1  # the points differ from each other
    return rows


def _first_seed(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    first = rows[0]["seed"]
    return [r for r in rows if r["seed"] == first]


def _sweep(log: Path, *args: str) -> subprocess.Popen[bytes]:
    with open(log, "wb") as f:
        return subprocess.Popen(
            hil_cmd("sweep", *args), cwd=REPO, stdout=f, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )  # fmt: skip


def _cmdline(pid: int) -> list[str]:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return [a.decode(errors="replace") for a in f.read().split(b"\0") if a]
    except OSError:
        return []


def _parent(pid: int) -> int:
    with open(f"/proc/{pid}/stat", encoding="utf-8") as f:
        return int(f.read().rsplit(")", 1)[1].split()[1])


def _alive(pids: set[int]) -> set[int]:
    out = set()
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat", encoding="utf-8") as f:
                if f.read().rsplit(")", 1)[1].split()[0] != "Z":
                    out.add(pid)
        except OSError:
            pass
    return out


def test_a_local_cluster_gives_the_sweep_of_jobs_1(
    reference: list[dict[str, str]], tmp_path: Path, no_orphans: None
) -> None:
    out = tmp_path / "sweep"
    log = tmp_path / "sweep.log"
    p = _sweep(log, *GRID, "--cluster", "local:2", "--figures", "--out", str(out))
    try:
        assert p.wait(timeout=900) == 0, log.read_text()
    finally:
        stop(p)
    assert _rows(out / "sweep.csv") == reference
    text = log.read_text()
    assert "on 2 Dask workers" in text and "dashboard http://127.0.0.1:" in text
    assert f"{POINTS}/{POINTS} done, 0 running, 0 failed" in text
    runs = sorted((out / "runs").iterdir())
    assert len(runs) == POINTS and all((r / "figure.png").stat().st_size > 0 for r in runs)
    assert all((r / "series.csv").is_file() and (r / "metrics.json").is_file() for r in runs)


def test_a_worker_killed_mid_sweep_loses_no_point_and_leaves_no_run(
    reference: list[dict[str, str]], tmp_path: Path, no_orphans: None
) -> None:
    out = tmp_path / "sweep"
    log = tmp_path / "sweep.log"
    p = _sweep(log, *SMALL, "--cluster", "local:2", "--out", str(out))
    try:
        wait_text(log, f"1/{SMALL_POINTS} done", 600, p)
        # A worker with a run going: the parent of a `hil run` below the sweep.
        victim, run_tree = 0, set()
        deadline = time.monotonic() + 120
        while not victim and time.monotonic() < deadline:
            for pid in _descendants():
                cmd = _cmdline(pid)
                if cmd[1:4] == ["-m", "hil", "run"]:
                    victim = _parent(pid)
                    run_tree = {pid} | {d for d in _descendants() if _is_below(d, pid)}
                    break
            time.sleep(0.05)
        assert victim, "no run found on a worker"
        os.kill(victim, signal.SIGKILL)
        assert p.wait(timeout=900) == 0, log.read_text()
    finally:
        stop(p)
    assert _rows(out / "sweep.csv") == _first_seed(reference)  # every point once, none lost
    # The dead worker's run (its launcher and services) went with it.
    deadline = time.monotonic() + 30
    while _alive(run_tree) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(run_tree), {pid: _cmdline(pid) for pid in _alive(run_tree)}


def _is_below(pid: int, ancestor: int) -> bool:
    try:
        while pid > 1:
            pid = _parent(pid)
            if pid == ancestor:
                return True
    except OSError:
        return False
    return False


def test_resume_after_sigint_submits_only_the_missing_points(
    reference: list[dict[str, str]], tmp_path: Path, no_orphans: None
) -> None:
    out = tmp_path / "sweep"
    log = tmp_path / "sweep.log"
    p = _sweep(log, *SMALL, "--cluster", "local:2", "--out", str(out))
    try:
        wait_text(log, f"2/{SMALL_POINTS} done", 600, p)
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=120) == 130, log.read_text()
    finally:
        stop(p)
    assert f"hil sweep --resume {out}" in log.read_text()
    finished = {d.name: (d / "metrics.json").stat().st_mtime_ns
                for d in (out / "runs").iterdir() if (d / "metrics.json").is_file()}  # fmt: skip
    assert 2 <= len(finished) < SMALL_POINTS
    log2 = tmp_path / "resume.log"
    p2 = _sweep(log2, "--resume", str(out), "--cluster", "local:2")
    try:
        assert p2.wait(timeout=900) == 0, log2.read_text()
    finally:
        stop(p2)
    text = log2.read_text()
    kept = len(finished)
    left = SMALL_POINTS - kept
    assert f"{kept} finished before (kept), submitting {left}" in text
    assert f"{left}/{left} done" in text  # only those ran
    assert _rows(out / "sweep.csv") == _first_seed(reference)
    for name, mtime in finished.items():  # the kept runs were not run again
        assert (out / "runs" / name / "metrics.json").stat().st_mtime_ns == mtime


def test_a_run_that_fails_on_its_own_is_a_row_not_a_retry(
    tmp_path: Path, no_orphans: None
) -> None:
    # The second point puts a service with a kill fault in a process group: `hil run` refuses
    # it (exit 1), on every worker alike.
    out = tmp_path / "sweep"
    log = tmp_path / "sweep.log"
    p = _sweep(log, "nominal", "--set", "processes.groups=[],[[localizer,controller]]",
               "--set", "faults.services.localizer.kill_at_s=[1.0]", "--duration", "2",
               "--cluster", "local:2", "--out", str(out))  # fmt: skip
    try:
        assert p.wait(timeout=600) == 1, log.read_text()  # a failed row fails the sweep
    finally:
        stop(p)
    with (out / "sweep.csv").open(encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert rows[0]["status"] == "ok" and rows[0]["complete"] == "True"
    assert rows[1]["complete"] == "False"
    assert rows[1]["status"].startswith("failed (exit 1)") and "service faults" in rows[1]["status"]
    text = log.read_text()
    assert text.count(" done, ") == 2 and "2/2 done, 0 running, 1 failed" in text  # ran once


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--cluster", "local:0"), "N must be >= 1"),
        (("--cluster", "pbs"), "local, local:N, slurm or slurm:N"),
        (("--cluster", "local", "--scheduler", "tcp://127.0.0.1:9"), "choose one"),
        (("--scheduler", "127.0.0.1:8786"), "an address like tcp://HOST:8786"),
        (("--figures",), "--figures is for --cluster/--scheduler"),
    ],
)
def test_bad_cluster_options_are_named(args: tuple[str, ...], message: str) -> None:
    r = run_hil("sweep", *GRID, *args, "--quiet")
    assert r.returncode == 2 and message in r.stderr, r.stderr


def test_resume_of_a_folder_that_is_no_sweep_is_named(tmp_path: Path) -> None:
    r = run_hil("sweep", "--resume", str(tmp_path))
    assert r.returncode == 2 and "sweep-plan.json does not exist" in r.stderr, r.stderr


def test_an_unreachable_scheduler_is_named(tmp_path: Path) -> None:
    r = run_hil("sweep", *GRID, "--scheduler", "tcp://127.0.0.1:9", "--out", str(tmp_path),
                "--quiet", timeout=180)  # fmt: skip
    assert r.returncode == 1 and "no Dask scheduler answers at tcp://127.0.0.1:9" in r.stderr


def test_a_worker_with_another_project_version_is_refused_by_name() -> None:
    from distributed import Client, LocalCluster

    from hil.studies.cluster import ClusterError, check_workers, project_fingerprint

    with (
        # In this process (inproc transport: no address, no port).
        LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                     dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):  # fmt: skip
        assert check_workers(client, project_fingerprint()) == 1
        with pytest.raises(ClusterError, match=r"runs 0\.1\.0\+[0-9a-f]{12}") as err:
            check_workers(client, "0.0.0+000000000000")
        assert "this sweep is 0.0.0+000000000000" in str(err.value)
