"""The run's folder, ``OUT/``: what the harness writes there and reads back.

* ``run.json``: how tools and devices join the run (router locator, prefix, vehicle, clock;
  written as soon as the router is up, :mod:`hil.harness.launcher`), marked ``finished`` when
  the run is over (:func:`mark_run_json`); :func:`hil.harness.join.read_run_json` reads it;
* ``config/NAME.json``: each service's config file (:mod:`hil.harness.spawner`), from which
  :func:`scenario_of_run_dir` rebuilds the run's scenario for the checks;
* ``logs/NAME.log``: each process's output (:func:`log_tail` quotes the end of one).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

from hil.harness.scenario import Scenario
from shared.config import ConfigError, from_mapping
from shared.names import SERVICES


def dump_json(path: Path, data: Any) -> None:
    """``data`` as indented JSON at ``path`` (replaced)."""
    path.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n", encoding="utf-8")


def default_out(name: str, suffix: str = "") -> Path:
    """``runs/NAME[SUFFIX]-YYYYmmdd-HHMMSS``: a run's folder when none is given."""
    return Path("runs") / f"{name}{suffix}-{time.strftime('%Y%m%d-%H%M%S')}"


def mark_run_json(out_dir: Path, complete: bool, reason: str) -> None:
    """Record in OUT/run.json that the run is over (tools stop looking for its router)."""
    path = out_dir / "run.json"
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        info = {}
    if not isinstance(info, dict):
        info = {}
    info.update(finished=True, complete=complete, reason=reason, pid=None, ended=time.time())
    dump_json(path, info)


def log_tail(out_dir: Path, name: str, lines: int = 8) -> str:
    """The last ``lines`` lines of ``OUT/logs/NAME.log``, indented ("" when there is none)."""
    path = out_dir / "logs" / f"{name}.log"
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return "\n".join("    " + s for s in text[-lines:])


def scenario_of_run_dir(run_dir: Path | None) -> Scenario:
    """The run's configs from ``OUT/config/*.json`` (what the launcher wrote), else defaults."""
    base = Scenario()
    if run_dir is None:
        return base
    changes: dict[str, object] = {}
    for name in SERVICES:
        if not hasattr(base, name):  # ship_modem: configured by the scenario's offload section
            continue
        path = run_dir / "config" / f"{name}.json"
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            cls = type(getattr(base, name))
            changes[name] = from_mapping(cls, data.get("service") or {}, str(path), "service")
            rt = data.get("runtime") or {}
            changes["seed"] = int(rt.get("seed", base.seed))
            changes["dt_s"] = float(rt.get("dt_s", base.dt_s))
            changes["clock"] = str(rt.get("clock", base.clock))
        except (OSError, ValueError, ConfigError, TypeError):
            continue
    try:
        return dataclasses.replace(base, **changes)  # type: ignore[arg-type]
    except (ValueError, TypeError):
        return base


def resume_offload(sc: Scenario) -> Scenario:
    """``sc`` with the offload's ``time_offset_s`` set when its ``journal_dir`` already holds an
    earlier run's journals (docs/offload.md, "Resuming"): the journals' clock then goes on
    from where they end (plus one period), so this run's latencies and windows are right.

    A run into ``OUT/offload`` (an empty ``journal_dir``) never resumes: ``hil run`` clears it.
    """
    off = sc.offload
    if not (off.enabled and off.journal_dir):
        return sc
    from services.modem.arq import journal_end_time, read_records  # only offload runs pay

    jdir = Path(off.journal_dir)
    end = max(
        (journal_end_time(read_records(jdir / f"{n}.journal")) for n in ("modem", "ship_modem")),
        default=0.0,
    )
    if end <= 0.0:
        return sc
    offload = dataclasses.replace(off, time_offset_s=round(end + sc.dt_s, 9))
    return dataclasses.replace(sc, offload=offload)
