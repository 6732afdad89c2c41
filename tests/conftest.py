"""Shared fixtures: multi-process runs in a temporary folder, always cleaned up."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from hil.harness.scenario import Scenario, load_scenario

if TYPE_CHECKING:
    from hil.harness.run_record import RunRecord


def _descendants() -> set[int]:
    """PIDs of every live process whose parent chain leads to this test process."""
    me = os.getpid()
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="utf-8") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] == "Z":
            continue
        children.setdefault(int(fields[1]), []).append(int(entry))
    out: set[int] = set()
    stack = [me]
    while stack:
        for c in children.get(stack.pop(), []):
            if c not in out:
                out.add(c)
                stack.append(c)
    return out


def service_pids() -> set[int]:
    """PIDs of live `python -m services.*` processes started from this test session."""
    pids = set()
    for pid in _descendants():
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().split(b"\0")
        except OSError:
            continue
        if b"-m" in cmd and any(c.startswith(b"services.") for c in cmd):
            pids.add(pid)
    return pids


@pytest.fixture
def no_orphans() -> Iterator[None]:
    """Fail the test if it leaves a service process alive (and kill any it left)."""
    yield
    left = service_pids()
    for pid in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    assert not left, f"service processes left alive: {sorted(left)}"


def scenario(name: str = "nominal", **changes: object) -> Scenario:
    """A built-in scenario with top-level fields replaced."""
    return replace(load_scenario(name), **changes)  # type: ignore[arg-type]


@pytest.fixture
def out_dir(tmp_path: Path) -> Path:
    return tmp_path / "run"


class CliRun:
    """A ``hil`` command started in the background (``cwd``), its output kept in files."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.args = [sys.executable, "-m", "hil", *args]
        self._stdout, self._stderr = cwd / "stdout.txt", cwd / "stderr.txt"
        with open(self._stdout, "wb") as out, open(self._stderr, "wb") as err:
            self.proc = subprocess.Popen(self.args, cwd=cwd, stdout=out, stderr=err)

    def completed(self, timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
        """Wait for it (killed after ``timeout_s``) and return what it did."""
        try:
            self.proc.wait(timeout=timeout_s)
        finally:
            self.stop()
        read = lambda p: p.read_text(encoding="utf-8", errors="replace")  # noqa: E731
        return subprocess.CompletedProcess(
            self.args, self.proc.returncode, read(self._stdout), read(self._stderr)
        )

    def stop(self) -> None:
        if self.proc.poll() is None:  # its services follow it (PR_SET_PDEATHSIG)
            self.proc.kill()
            self.proc.wait()


@pytest.fixture(scope="session")
def nominal_cli_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[CliRun, Path]]:
    """``hil run nominal --controller pd`` (100 s, lockstep) as a user types it, started once,
    in the background, for the tests that judge it (its results, and the behaviour digests,
    which run their own beside it); (the run, OUT)."""
    cwd = tmp_path_factory.mktemp("nominal_cli")
    out = cwd / "nominal"
    run = CliRun(["run", "nominal", "--controller", "pd", "--out", str(out)], cwd)
    yield run, out
    run.stop()


@dataclass(frozen=True)
class CleanRun:
    """:func:`clean_nominal_2s`: the run's folder (metrics.json, series.csv as ``hil run``
    writes them), its record, its metrics document and its series.csv."""

    out: Path
    rec: RunRecord
    doc: dict[str, Any]
    series_csv: bytes


@pytest.fixture(scope="session")
def clean_nominal_2s(tmp_path_factory: pytest.TempPathFactory) -> CleanRun:
    """The reference of the tests that attack a run from outside (test_untrusted.py,
    test_forged_lockstep.py, test_control_auth.py): ``nominal``, 2 s, plain lockstep, with
    nobody else on the bus, run once for all of them (they only read it); results written
    into its folder with :func:`hil.results.document.write_results`, as ``hil run`` does."""
    from hil.harness.launcher import run_scenario
    from hil.harness.options import RunOptions
    from hil.results.document import write_results

    out = tmp_path_factory.mktemp("clean_nominal_2s")
    sc = scenario("nominal", duration_s=2.0)
    rec = run_scenario(sc, RunOptions(out_dir=out, progress=False))
    write_results(sc, rec, out)
    doc = json.loads((out / "metrics.json").read_text())
    assert isinstance(doc, dict)
    return CleanRun(out, rec, doc, (out / "series.csv").read_bytes())


class FakeBus:
    """Stands in for :class:`shared.bus.Bus` in a Runner built without Zenoh: records the keys
    subscribed to (``instances[-1].subscribed``) and publishes nowhere."""

    instances: list[FakeBus] = []  # noqa: RUF012 - a test-local registry, reset by each test

    class _Counters:
        def __init__(self) -> None:
            self.deadline_misses = 0
            self.extra: dict[str, int] = {}
            self.received: Counter[str] = Counter()

    def __init__(self, cfg: object, name: str) -> None:
        self.cfg = cfg
        self.name = name
        self.counters = FakeBus._Counters()
        self.status_extra = None
        self.flush = None
        self.next_due = None
        self.now_s: float | None = None
        self.subscribed: list[str] = []
        FakeBus.instances.append(self)

    def subscribe(self, key: str, tag: str, inbox: object = None) -> None:
        self.subscribed.append(key)

    def subscribe_direct(self, key: str, tag: str, handler: object) -> None:
        self.subscribed.append(key)

    def publisher(self, topic: object) -> object:
        return object()

    def put_key(self, key: str, payload: bytes) -> None:
        pass

    def reject(self, topic: str, code: str, detail: str = "") -> None:
        raise AssertionError(f"FakeBus: a message on {topic} was rejected: {code}: {detail}")

    def announce(self) -> None:
        pass

    def close(self) -> None:
        pass


# -- pytest-xdist, as `make test` runs it: `-n 2 --dist loadscope --no-loadscope-reorder` ----------
SHARED_SCOPES = {
    # nominal_cli_run (session): the 100 s `hil run nominal` both judge, started once.
    "tests/test_behaviour_digests.py": "nominal_cli_run",
    "tests/test_run_multiproc.py": "nominal_cli_run",
    # clean_nominal_2s (session): the clean reference run of the attacks.
    "tests/test_control_auth.py": "clean_nominal_2s",
    "tests/test_forged_lockstep.py": "clean_nominal_2s",
    "tests/test_untrusted.py": "clean_nominal_2s",
}
"""Test files whose session-scoped fixture would otherwise be made on each worker."""


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config: pytest.Config, log: Any) -> Any:
    """With ``--dist loadscope``: one test file to one worker (its module-scoped fixtures are
    made once), and the files of :data:`SHARED_SCOPES` together (their session fixture too)."""
    if config.getvalue("dist") != "loadscope":
        return None
    from xdist.scheduler import LoadScopeScheduling

    class SharedScopes(LoadScopeScheduling):
        def _split_scope(self, nodeid: str) -> str:
            path = nodeid.split("::", 1)[0]
            return SHARED_SCOPES.get(path, path)

    return SharedScopes(config, log)
