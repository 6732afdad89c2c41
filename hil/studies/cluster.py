"""Sweeps on a Dask cluster (`hil sweep --cluster local[:N]`, `--scheduler tcp://HOST:8786`,
`--cluster slurm`): each grid point is one Dask task, a whole `hil run` on its worker.

A task (:func:`run_on_worker`) gets plain data (the point's scenario mapping, its label, the
`hil run` options) and returns plain data (its status, metrics.json, series.csv and, when
asked, figure.png), so a worker needs only the project installed, never the client's files.
On the worker, the run has its own router on the worker's loopback, its own key prefix and a
folder of its own made for this attempt (a rerun after a worker died never shares one). The
`hil run` process asks the kernel for SIGTERM when the worker's thread dies
(``PR_SET_PDEATHSIG``), and its services do the same for it: a worker killed with SIGKILL
takes its runs along, and the scheduler gives the task to another worker (Dask's
``distributed.scheduler.allowed-failures``, 3 by default; beyond that the row says so). A run
that fails on its own merits returns its reason as a row, never raises: no retry storm.

The client writes each finished run into ``OUT/runs/<label>/`` as `hil sweep --jobs` does, so
the tables are made by the same code from the same files (:mod:`hil.studies.sweep`), and a
resumed sweep reuses what is there. Workers must run the same project: each one's
:func:`project_fingerprint` is compared with the client's before anything is submitted, and
again inside each task (a worker that joins later).

Dask moves tasks and results with its own serialisation (pickle) between the client, the
scheduler and the workers: a scheduler must be reachable only from the lab's trusted machines
(or use Dask's TLS), as anyone who can submit to it can run code on the workers
(docs/cluster.md).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

PROJECT_ROOT = Path(__file__).resolve().parents[2]
SOURCE_DIRS = ("hil", "services", "shared")


def project_fingerprint() -> str:
    """``VERSION+sha256[:12]`` of the project's own code (every ``*.py`` and ``*.yaml`` under
    ``hil/``, ``services/``, ``shared/``, by relative path): two installs that would run the
    same code give the same text, whatever the folder they live in."""
    from importlib.metadata import PackageNotFoundError, version

    h = hashlib.sha256()
    for d in SOURCE_DIRS:
        for path in sorted((PROJECT_ROOT / d).rglob("*")):
            if path.suffix in (".py", ".yaml", ".xml") and "__pycache__" not in path.parts:
                h.update(path.relative_to(PROJECT_ROOT).as_posix().encode())
                h.update(b"\0")
                h.update(path.read_bytes())
    try:
        v = version("auv-hil")
    except PackageNotFoundError:
        v = "unknown"
    return f"{v}+{h.hexdigest()[:12]}"


def _die_with_parent() -> None:
    """In the `hil run` child, before exec: SIGTERM when the worker's thread that started it
    dies (a SIGKILLed worker), so that no run outlives its worker."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@dataclass(frozen=True)
class Task:
    """One grid point as a worker gets it (plain data; :meth:`as_dict` is what is sent)."""

    label: str
    scenario: dict[str, Any]
    prefix: str
    run_args: tuple[str, ...]
    fingerprint: str
    figure: bool = False

    def as_dict(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "scenario": self.scenario,
            "prefix": self.prefix,
            "run_args": list(self.run_args),
            "fingerprint": self.fingerprint,
            "figure": self.figure,
        }


def run_on_worker(task: dict[str, Any]) -> dict[str, Any]:
    """Run one grid point as `hil run` on this machine (see the module docstring).

    Parameters
    ----------
    task : dict
        :meth:`Task.as_dict`.

    Returns
    -------
    dict
        ``status`` ("ok" or why not), ``metrics`` (metrics.json's text or ""), ``series``
        (series.csv's text or ""), ``figure`` (figure.png's bytes or b""), ``log`` (the last
        lines of the run's output), ``worker`` (host and pid), ``wall_s``.
    """
    import socket

    t0 = time.monotonic()
    where = f"{socket.gethostname()} pid {os.getpid()}"
    out: dict[str, Any] = {"status": "", "metrics": "", "series": "", "figure": b"",
                           "log": "", "worker": where, "wall_s": 0.0}  # fmt: skip
    mine = project_fingerprint()
    if mine != task["fingerprint"]:
        out["status"] = (
            f"refused: worker {where} runs project {mine}, the sweep {task['fingerprint']}"
        )
        return out
    tmp = Path(tempfile.mkdtemp(prefix=f"hil-sweep-{task['label'][:40]}-"))
    try:
        point = tmp / "point.json"
        point.write_text(json.dumps(task["scenario"]), encoding="utf-8")
        run_dir = tmp / "run"
        cmd = [sys.executable, "-m", "hil", "run", str(point), "--out", str(run_dir),
               "--prefix", task["prefix"], *task["run_args"], "--quiet"]  # fmt: skip
        with open(tmp / "hil.log", "wb") as log:
            code = subprocess.call(
                cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                cwd=tmp, preexec_fn=_die_with_parent,  # prctl only: safe between fork and exec
            )  # fmt: skip
        tail = (tmp / "hil.log").read_text(errors="replace").strip().splitlines()
        out["log"] = "\n".join(tail[-20:])
        for key, name in (("metrics", "metrics.json"), ("series", "series.csv")):
            with contextlib.suppress(OSError):
                out[key] = (run_dir / name).read_text(encoding="utf-8")
        if task.get("figure"):
            with contextlib.suppress(OSError):
                out["figure"] = (run_dir / "figure.png").read_bytes()
        if code == 0:
            out["status"] = "ok" if out["metrics"] else "no metrics.json"
        else:
            out["status"] = f"failed (exit {code}): {tail[-1] if tail else ''}"
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        out["wall_s"] = time.monotonic() - t0
    return out


@dataclass(frozen=True)
class ClusterSpec:
    """Where the tasks go: ``scheduler`` (an address, ``tcp://HOST:8786``), or ``cluster``:
    ``local`` (a LocalCluster of ``workers`` processes, one thread each, on 127.0.0.1) or
    ``slurm`` (dask-jobqueue's SLURMCluster of ``workers`` jobs, configured by the user's
    jobqueue.yaml)."""

    scheduler: str | None = None
    cluster: str | None = None
    workers: int = 2
    figure: bool = False


def parse_cluster(text: str) -> tuple[str, int]:
    """``local[:N]`` (N worker processes, default the CPU count) or ``slurm[:N]`` (N SLURM
    jobs, default 1, each sized by jobqueue.yaml) -> (kind, N); ValueError naming the text."""
    kind, _, n = text.partition(":")
    if kind not in ("local", "slurm"):
        raise ValueError(f"--cluster {text!r}: local, local:N, slurm or slurm:N")
    default = (os.cpu_count() or 1) if kind == "local" else 1
    try:
        workers = int(n) if n else default
    except ValueError:
        raise ValueError(f"--cluster {text!r}: N must be a whole number") from None
    if workers < 1:
        raise ValueError(f"--cluster {text!r}: N must be >= 1")
    return kind, workers


class ClusterError(RuntimeError):
    """The cluster cannot take the sweep (unreachable, wrong project version, no dask)."""


def _client(spec: ClusterSpec, say: Callable[[str], None]) -> tuple[Any, Any]:
    """A Dask client (and the cluster it started, or None)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ClusterError(
            "Dask is not installed: pip install -e '.[cluster]' (dask[distributed])"
        ) from None
    if spec.scheduler:
        try:
            return Client(spec.scheduler, timeout=10), None
        except OSError as exc:
            raise ClusterError(f"no Dask scheduler answers at {spec.scheduler}: {exc}") from None
    if spec.cluster == "slurm":
        try:
            from dask_jobqueue import SLURMCluster
        except ImportError:
            raise ClusterError(
                "--cluster slurm needs dask-jobqueue: pip install dask-jobqueue"
            ) from None
        slurm = SLURMCluster()
        slurm.scale(jobs=spec.workers)
        return Client(slurm), slurm
    say(f"sweep: starting a LocalCluster of {spec.workers} workers on 127.0.0.1")
    import dask

    # The workers share the machine with the runs: Dask's own sampling (a profiler every
    # 10 ms, memory and system monitors) took CPU the runs wanted.
    with dask.config.set(LOCAL_QUIET):
        local = LocalCluster(
            n_workers=spec.workers,
            threads_per_worker=1,  # one run per worker: a run's services want the cores
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",
        )
    return Client(local), local


LOCAL_QUIET = {
    # Forked from the sweep's process (no Zenoh session or other thread of ours is open then)
    # instead of spawned: 0.1 s to start two workers instead of 0.7, 0.04 s to close instead
    # of 0.2 (measured here), which a short sweep's wall time shows.
    "distributed.worker.multiprocessing-method": "fork",
    "distributed.worker.profile.enabled": False,
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.admin.system-monitor.gil.enabled": False,
}
"""Dask settings of the LocalCluster a sweep starts: its sampling off or slowed down."""


def check_workers(client: Any, fingerprint: str) -> int:
    """Every worker's :func:`project_fingerprint` against ``fingerprint``; returns the number
    of workers. Raises :class:`ClusterError` naming each worker that differs."""
    theirs: dict[str, str] = client.run(project_fingerprint)
    wrong = {w: f for w, f in theirs.items() if f != fingerprint}
    if wrong:
        lines = "; ".join(f"{w} runs {f}" for w, f in sorted(wrong.items()))
        raise ClusterError(
            f"workers with another project version (this sweep is {fingerprint}): {lines}; "
            "install the same checkout on them (docs/cluster.md)"
        )
    return len(theirs)


class Progress:
    """One line per finished run: done / running / failed, and the ETA."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.enabled = total, enabled
        self.done = self.failed = 0
        self.t0 = time.monotonic()

    def finished(self, label: str, status: str, running: int, where: str) -> None:
        self.done += 1
        self.failed += status != "ok"
        if not self.enabled:
            return
        elapsed = time.monotonic() - self.t0
        left = self.total - self.done
        eta = f", ETA {elapsed / self.done * left:.0f} s" if left else ""
        bar = "#" * round(20 * self.done / self.total)
        print(
            f"  [{bar:<20}] {self.done}/{self.total} done, {running} running, "
            f"{self.failed} failed{eta}  {label}: {status} ({where})",
            file=sys.stderr,
            flush=True,
        )


def run_tasks(
    tasks: Sequence[Task],
    spec: ClusterSpec,
    on_result: Callable[[Task, dict[str, Any]], None],
    progress: bool,
) -> None:
    """Submit every task, call ``on_result(task, result)`` as each finishes (in the order
    they finish). A task whose workers kept dying gives a result whose status says so.
    KeyboardInterrupt: the client stops waiting and closes (a LocalCluster stops its
    workers, and with them their runs), then the interrupt goes on."""

    def say(text: str) -> None:
        if progress:
            print(text, file=sys.stderr, flush=True)

    client, cluster = _client(spec, say)
    try:
        from distributed import as_completed

        n = check_workers(client, tasks[0].fingerprint) if tasks else 0
        link = getattr(client, "dashboard_link", None)
        say(f"sweep: {len(tasks)} runs on {n} Dask workers ({client.scheduler.address})"
            + (f"; dashboard {link}" if link else ""))  # fmt: skip
        bar = Progress(len(tasks), progress)
        by_key = {}
        for t in tasks:
            # pure=False and a key of its own: the same point resubmitted (a resume) is a new
            # task, never a cached result of a dead attempt.
            f = client.submit(run_on_worker, t.as_dict(), pure=False, retries=0,
                              key=f"hil-run-{t.label}-{os.urandom(4).hex()}")  # fmt: skip
            by_key[f.key] = (f, t)
        for f in as_completed([f for f, _ in by_key.values()]):
            t = by_key[f.key][1]
            if f.status == "finished":
                res: dict[str, Any] = f.result()
            else:
                exc = f.exception()
                res = {"status": f"failed ({type(exc).__name__}: {exc})", "metrics": "",
                       "series": "", "figure": b"", "log": "", "worker": "?"}  # fmt: skip
            on_result(t, res)
            running = sum(1 for g, _ in by_key.values() if g.status == "pending")
            bar.finished(t.label, res["status"], min(running, n), res.get("worker", "?"))
    finally:
        with contextlib.suppress(Exception):
            client.close(timeout=10)
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close(timeout=10)
