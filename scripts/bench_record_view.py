"""What recording costs a lockstep run: no recording, raw channels only, raw + decoded view.

Runs the same scenario (default nominal, 20 simulated s, lockstep) three ways, in turn, and
prints one JSON object: per mode the run's wall time (the launcher's clock loop), the file
size, the messages written, and for the decoded view the CPU time the recorder's writer
thread spent converting and writing it (``view_cpu_s``, ``view_us_per_tick``). The recorder
runs in the launcher's process, so its work competes with the launcher's Zenoh callbacks
that issue the ticks. Usage::

    python scripts/bench_record_view.py --duration 20 --repeat 2
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

from hil.harness.launcher import run_scenario
from hil.harness.options import RunOptions
from hil.harness.scenario import apply_cli, load_scenario
from hil.observe.foxglove.convert import ViewBuilder
from hil.observe.foxglove.events import planned_events
from hil.observe.foxglove.scene import geometry_from_scenario
from hil.observe.recorder import Recorder, recording_run


def one(sc: Any, out: Path, mode: str) -> dict[str, Any]:
    opts = RunOptions(out_dir=out, progress=False)
    path = out / "rec.mcap" if mode != "none" else None
    view: ViewBuilder | bool = False
    if mode == "view":
        view = ViewBuilder(geometry_from_scenario(sc), planned_events(sc))
    holder: list[Recorder] = []
    with recording_run(path, opts, {}, view=view, holder=holder) as rec_opts:
        rec = run_scenario(sc, rec_opts)
    res: dict[str, Any] = {"wall_s": round(rec.wall_s, 3), "ticks": rec.ticks}
    if path is not None:
        r = holder[0]
        res.update(
            file_mb=round(path.stat().st_size / 1e6, 2),
            messages=r.received,
            view_cpu_s=round(r.view_s, 3),
            view_us_per_tick=round(1e6 * r.view_s / max(rec.ticks, 1), 1),
        )
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="nominal")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    sc = apply_cli(load_scenario(args.scenario), None, "lockstep", None, args.duration)
    out: dict[str, list[dict[str, Any]]] = {"none": [], "raw": [], "view": []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):
            for mode in out:
                out[mode].append(one(sc, Path(tmp) / f"{mode}{i}", mode))
    print(json.dumps({"scenario": sc.name, "sim_s": sc.duration_s, **out}, indent=1))


if __name__ == "__main__":
    main()
