"""CPU time, wake-ups and threads of running processes, read from Linux's ``/proc``.

``hil bench`` reads them for the launcher and every service process at the start and the end
of a lockstep run, to cut a tick into harness, services and transport (docs/performance.md,
"Where a lockstep tick goes"). Voluntary context switches (summed over a process's threads)
count its wake-ups: unlike CPU seconds they hardly move with the machine's load, so they tell
a change in the code from a busy day; involuntary ones (``preempted``) are the load's.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


@dataclass(frozen=True)
class ProcSample:
    """One process at one moment."""

    cpu_s: float
    """User + system CPU seconds of all its threads so far."""
    switches: int
    """Voluntary context switches of all its threads so far: each one a wait for something
    (a message, a lock, a timer), so a count of wake-ups that the machine's load hardly moves."""
    threads: int
    preempted: int = 0
    """Involuntary context switches (the scheduler took the CPU away): these follow the load."""


def sample(pid: int) -> ProcSample | None:
    """``pid`` now, or None when it is gone or ``/proc`` cannot be read (not Linux)."""
    base = Path(f"/proc/{pid}")
    try:
        # Fields after the parenthesised command name: utime and stime are the 12th and 13th.
        stat = (base / "stat").read_text().rsplit(")", 1)[1].split()
        cpu_s = (int(stat[11]) + int(stat[12])) / _CLK_TCK
        switches, preempted, threads = 0, 0, 0
        for task in (base / "task").iterdir():
            try:
                text = (task / "status").read_text()
            except OSError:  # a thread that ended meanwhile
                continue
            threads += 1
            for line in text.splitlines():
                if line.startswith("voluntary_ctxt_switches:"):
                    switches += int(line.split(":", 1)[1])
                elif line.startswith("nonvoluntary_ctxt_switches:"):
                    preempted += int(line.split(":", 1)[1])
    except (OSError, ValueError, IndexError):
        return None
    return ProcSample(cpu_s=cpu_s, switches=switches, threads=threads, preempted=preempted)


def children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (empty where ``/proc`` cannot be read)."""
    out = []
    try:
        entries = list(Path("/proc").iterdir())
    except OSError:
        return []
    for entry in entries:
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if ppid == pid:
            out.append(int(entry.name))
    return out


def sample_family(pid: int) -> dict[int, ProcSample]:
    """``pid`` and each of its children now, by pid."""
    out = {}
    for p in (pid, *children(pid)):
        s = sample(p)
        if s is not None:
            out[p] = s
    return out


def sample_all(pids: Mapping[str, int]) -> dict[str, ProcSample]:
    """Every named process that can be read now (a group's members share one pid: it is
    read once, under the first name)."""
    out: dict[str, ProcSample] = {}
    seen: set[int] = set()
    for name, pid in pids.items():
        if pid in seen:
            continue
        seen.add(pid)
        s = sample(pid)
        if s is not None:
            out[name] = s
    return out


def per_tick(
    before: Mapping[str, ProcSample], after: Mapping[str, ProcSample], ticks: int,
    names: Iterable[str] | None = None,
) -> dict[str, dict[str, float]]:
    """Per process: CPU ms and wake-ups per tick between two samples, and its threads."""
    out: dict[str, dict[str, float]] = {}
    for name in names if names is not None else after:
        a, b = before.get(name), after.get(name)
        if a is None or b is None or ticks <= 0:
            continue
        out[name] = {
            "cpu_ms": round((b.cpu_s - a.cpu_s) / ticks * 1e3, 3),
            "wakeups": round((b.switches - a.switches) / ticks, 2),
            "preempted": round((b.preempted - a.preempted) / ticks, 2),
            "threads": b.threads,
        }
    return out


__all__ = ["ProcSample", "children", "per_tick", "sample", "sample_all", "sample_family"]
