"""`hil run SCENARIO`: one full multi-process run, with metrics, series and a figure.

:func:`execute` is the whole of it: the launch (:mod:`hil.harness.launcher`) wrapped in what
the options ask for (a recording, a live view, shadow twins), then the results
(:mod:`hil.results.document`) and ``run.json`` marked finished; a run cut short still leaves a
metrics.json that says why.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

from hil.harness.launcher import run_scenario
from hil.harness.options import RunOptions
from hil.harness.run_dir import dump_json, mark_run_json, resume_offload
from hil.harness.run_record import partial_of
from hil.harness.scenario import Scenario
from hil.observe.foxglove.convert import ViewBuilder
from hil.observe.foxglove.events import planned_events
from hil.observe.foxglove.live import viewing_run
from hil.observe.foxglove.scene import geometry_from_scenario
from hil.observe.recorder import recording_run
from hil.results.document import cut_short_reason, incomplete_document, write_results
from shared.config import to_mapping


@contextlib.contextmanager
def _shadowed(shadow: bool, external: tuple[str, ...], opts: RunOptions) -> Iterator[RunOptions]:
    """``opts`` with the emulated twins of the external services attached (``--shadow``)."""
    if not (shadow and external):
        yield opts
        return
    from hil.bringup.shadow import shadow_run  # only then: it loads the checks' machinery

    with shadow_run(opts, external) as (run_opts, _):
        yield run_opts


def execute(
    sc: Scenario,
    out_dir: Path,
    *,
    progress: bool = True,
    external: tuple[str, ...] = (),
    wait_s: float | None = None,
    record: Path | None = None,
    listen: tuple[str, ...] = (),
    secure: bool = False,
    keys: Path | None = None,
    view_port: int | None = None,
    view_host: str = "127.0.0.1",
    shadow: bool = False,
    groups: tuple[tuple[str, ...], ...] | None = None,
    prefix: str | None = None,
    ros2: bool = False,
    ros2_front: tuple[str, ...] = (),
) -> dict[str, Any]:
    """Run ``sc``, write metrics.json, series.csv, figure.png and scenario.json into out_dir;
    with ``record``, every message of the run to that MCAP file (hil/observe/recorder.py);
    ``secure``:
    mutual TLS and access control, with the enrolled key folder ``keys`` or an ephemeral set
    (docs/security.md); with ``view_port``, the run live over the Foxglove WebSocket protocol
    (hil/observe/foxglove/live.py); with ``shadow``, the emulated twin of each external service
    beside it (hil/bringup/shadow.py); with ``ros2``, the ROS 2 bridge, in front of each
    service of ``ros2_front`` (docs/ros2.md)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    sc = resume_offload(sc)
    dump_json(out_dir / "scenario.json", to_mapping(sc))
    opts = RunOptions(
        out_dir=out_dir,
        progress=progress,
        external=external,
        wait_external_s=wait_s,
        groups=groups,
        ros2=ros2 or bool(ros2_front),
        ros2_front=ros2_front,
    )
    if prefix:
        opts = replace(opts, prefix=prefix)
    if len(sc.vehicles) == 1:  # a one-entry `vehicles:` list: one vehicle, under its id
        opts = replace(opts, vehicle=sc.vehicles[0].id)
    if listen:
        opts = replace(opts, listen=(*opts.listen, *listen))  # plus the loopback default
    if secure:
        opts = replace(opts, secure=True, keys_dir=keys)
    if sc.is_fleet:
        opts = replace(opts, vehicle=sc.fleet.shared_id, fleet=sc.vehicle_ids)
        return _execute_fleet(sc, opts, record, view_port, view_host, shadow)
    meta = {"scenario": json.dumps(to_mapping(sc)), "clock": sc.clock, "recorded_by": "hil run"}
    view = ViewBuilder(geometry_from_scenario(sc), planned_events(sc))
    live = ViewBuilder(geometry_from_scenario(sc), planned_events(sc))
    try:
        with (
            recording_run(record, opts, meta, view=view) as rec_opts,
            viewing_run(view_port, rec_opts, live, view_host) as view_opts,
            _shadowed(shadow, external, view_opts) as run_opts,
        ):
            rec = run_scenario(sc, run_opts)
        extra: dict[str, Any] = {"secure": secure}
        if ros2 or ros2_front:  # which services a ROS 2 node stood in for (docs/ros2.md)
            extra["ros2"] = {"observer": not ros2_front, "front": list(ros2_front)}
        doc = write_results(sc, rec, out_dir, external, extra=extra)
    except BaseException as exc:  # cut short (signal, stall, crash): say so, then go on failing
        reason = cut_short_reason(exc)
        dump_json(out_dir / "metrics.json", incomplete_document(sc, reason, partial_of(exc)))
        mark_run_json(out_dir, False, reason)
        raise
    mark_run_json(out_dir, doc["complete"], doc["reason"])
    return doc


def _execute_fleet(
    sc: Scenario,
    opts: RunOptions,
    record: Path | None,
    view_port: int | None,
    view_host: str,
    shadow: bool,
) -> dict[str, Any]:
    """A fleet run (docs/fleet.md): the launch, recorded (``record``) and served live
    (``view_port``) with every vehicle and the shared ship as :func:`execute` does for one
    vehicle, then each vehicle's results and the fleet's (hil/results/fleet_document.py)."""
    from hil.harness.options import RunError
    from hil.observe.foxglove.fleet import view_builder_for
    from hil.results.fleet_document import write_fleet_results

    if shadow:
        raise RunError("--shadow is not supported in a fleet run yet (docs/fleet.md)")
    meta = {"scenario": json.dumps(to_mapping(sc)), "clock": sc.clock, "recorded_by": "hil run"}
    try:
        with (
            recording_run(record, opts, meta, view=view_builder_for(sc)) as rec_opts,
            viewing_run(view_port, rec_opts, view_builder_for(sc), view_host) as run_opts,
        ):
            rec = run_scenario(sc, run_opts)
        doc = write_fleet_results(sc, rec, opts.out_dir, extra={"secure": opts.secure})
    except BaseException as exc:  # cut short: say so, then go on failing
        reason = cut_short_reason(exc)
        dump_json(opts.out_dir / "metrics.json", incomplete_document(sc, reason, partial_of(exc)))
        mark_run_json(opts.out_dir, False, reason)
        raise
    mark_run_json(opts.out_dir, doc["complete"], doc["reason"])
    return doc
