"""`hil run SCENARIO`: one full multi-process run, with metrics, series and a figure."""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

from hil.foxglove_view import ViewBuilder, geometry_from_scenario, planned_events
from hil.launcher import RunError, RunOptions, RunRecord, dump_json, run_scenario
from hil.record import recording_run
from hil.results import build_series, compute_metrics, plot_runs, write_series_csv
from hil.scenario import Scenario
from hil.view import viewing_run
from shared.config import to_mapping
from shared.faults import aggregate_fault_counts, link_outage_s
from shared.names import SERVICES

METRIC_KEYS = (
    "t_a_s",
    "t_b_s",
    "restore_s",
    "rmse_x_m",
    "rmse_y_m",
    "rmse_theta_rad",
    "time_in_cone_frac",
    "bits_delivered",
    "mean_bitrate_bps",
    "loc_rmse_m",
    "controller",
    "clock",
    "seed",
    "sim_s",
    "wall_s",
    "services",
)


def apply_cli(
    sc: Scenario,
    controller: Literal["pd", "mpc"] | None,
    clock: Literal["lockstep", "realtime"] | None,
    seed: int | None,
    duration: float | None,
) -> Scenario:
    """Scenario with the command-line overrides applied (validated again)."""
    changes: dict[str, Any] = {}
    if controller is not None:
        changes["controller"] = replace(sc.controller, law=controller)
    if clock is not None:
        changes["clock"] = clock
    if seed is not None:
        changes["seed"] = seed
    if duration is not None:
        changes["duration_s"] = duration
    return replace(sc, **changes) if changes else sc


def metrics_document(sc: Scenario, rec: RunRecord) -> tuple[dict[str, Any], Any]:
    """metrics.json content (keys :data:`METRIC_KEYS` plus issue-specific extras) and series."""
    series = build_series(rec.messages)
    m = compute_metrics(sc, series, rec.messages)
    services = []
    for name in SERVICES:
        st = rec.statuses.get(name, {})
        services.append(
            {
                "name": name,
                "pid": rec.pids.get(name, st.get("pid")),
                "published": int(st.get("published", 0)),
                "received": int(st.get("received", 0)),
                "rejected": int(st.get("rejected", 0)),
            }
        )
    ctrl = rec.statuses.get("controller", {})
    doc: dict[str, Any] = {
        "t_a_s": m["t_a_s"],
        "t_b_s": m["t_b_s"],
        "restore_s": m["restore_s"],
        "rmse_x_m": m["rmse_x_m"],
        "rmse_y_m": m["rmse_y_m"],
        "rmse_theta_rad": m["rmse_theta_rad"],
        "time_in_cone_frac": m["time_in_cone_frac"],
        "bits_delivered": m["bits_delivered"],
        "mean_bitrate_bps": m["mean_bitrate_bps"],
        "loc_rmse_m": m["loc_rmse_m"],
        "controller": sc.controller.law,
        "clock": sc.clock,
        "seed": sc.seed,
        "sim_s": rec.sim_s,
        "wall_s": rec.wall_s,
        "services": services,
        "mpc_failures": int(ctrl.get("mpc_failures", 0)),
    }
    doc.update(fault_metrics(rec, series))
    doc.update(untrusted_metrics(rec))
    complete, reason = completeness(sc, series)
    doc["complete"] = complete
    doc["reason"] = reason
    return doc, series


def untrusted_metrics(rec: RunRecord) -> dict[str, Any]:
    """Implausible messages refused during the run, per topic (shared/plausibility.py): by
    every service (every incarnation) and by the harness itself. Without --secure these are
    the forgeries and floods that were caught; plausible forgeries are not (docs/security.md)."""
    statuses = [*rec.statuses.values(), *(s for v in rec.retired_statuses.values() for s in v)]
    per_topic: dict[str, int] = dict(rec.untrusted_by_harness)
    for st in statuses:
        for topic, n in (st.get("untrusted_by_topic") or {}).items():
            per_topic[str(topic)] = per_topic.get(str(topic), 0) + int(n)
    total = sum(per_topic.values())
    return {"untrusted": dict(sorted(per_topic.items())), "untrusted_total": total}


def completeness(sc: Scenario, series: Any) -> tuple[bool, str]:
    """(True, "") when the recorded series reaches the end of the run, else (False, why): a
    run whose series stops early must not pass for a finished one."""
    t = series.t
    last = float(t[-1]) if len(t) else 0.0
    slack = sc.dt_s / 2 if sc.clock == "lockstep" else 1.0
    if last < sc.duration_s - slack:
        return False, f"truncated series: AUV states end at t = {last:.2f} s of {sc.duration_s:g} s"
    return True, ""


def incomplete_document(sc: Scenario, reason: str) -> dict[str, Any]:
    """metrics.json of a run cut short before any result could be collected."""
    return {
        "complete": False,
        "reason": reason,
        "scenario": sc.name,
        "controller": sc.controller.law,
        "clock": sc.clock,
        "seed": sc.seed,
        "sim_s": sc.duration_s,
    }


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


def fault_metrics(rec: RunRecord, series: Any) -> dict[str, Any]:
    """Fault accounting of metrics.json (docs/faults.md): per-topic impairment counters
    (summed over every service and every incarnation of a restarted one), watchdog trips,
    restarts, and the time the link was down after the first cone arrival."""
    statuses = [*rec.statuses.values(), *(s for v in rec.retired_statuses.values() for s in v)]
    ctrl = [s for s in statuses if s.get("name") == "controller"]
    return {
        "faults": aggregate_fault_counts(statuses),
        "watchdog_trips": sum(int(s.get("watchdog_trips", 0)) for s in ctrl),
        "restarts": sum(rec.restarts.values()),
        "restarts_by_service": dict(rec.restarts),
        "link_outage_s": link_outage_s(series.t, series["in_cone"] > 0.5, series["link_up"] > 0.5),
        "service_events": list(rec.service_events),
        "fault_events": [e for s in statuses for e in s.get("fault_events", [])],
    }


def summary_table(doc: dict[str, Any]) -> str:
    """Human-readable end-of-run summary."""

    def fmt(v: Any, unit: str = "") -> str:
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.4g}{unit}"
        return f"{v}{unit}"

    rows = [
        ("controller / clock / seed", f"{doc['controller']} / {doc['clock']} / {doc['seed']}"),
        ("cone arrival t_a", fmt(doc["t_a_s"], " s")),
        ("link established t_b", fmt(doc["t_b_s"], " s")),
        ("restore time", fmt(doc["restore_s"], " s")),
        (
            "RMSE x / y / theta",
            f"{fmt(doc['rmse_x_m'])} m / {fmt(doc['rmse_y_m'])} m / "
            f"{fmt(doc['rmse_theta_rad'])} rad",
        ),
        ("time in cone", fmt(100 * doc["time_in_cone_frac"], " %")),
        ("bits delivered", fmt(doc["bits_delivered"], " bit")),
        ("mean bit rate", fmt(doc["mean_bitrate_bps"] / 1e6, " Mbit/s")),
        ("localisation RMSE", fmt(doc["loc_rmse_m"], " m")),
        (
            "restarts / watchdog trips",
            f"{fmt(doc.get('restarts'))} / {fmt(doc.get('watchdog_trips'))}",
        ),
        ("link outage after t_a", fmt(doc.get("link_outage_s"), " s")),
        (
            "untrusted (refused)",
            f"{doc.get('untrusted_total', 0)}"
            + "".join(f", {k} {v}" for k, v in sorted(doc.get("untrusted", {}).items())),
        ),
        (
            "simulated / wall",
            f"{doc['sim_s']:g} s / {doc['wall_s']:.2f} s "
            f"(x{doc['sim_s'] / max(doc['wall_s'], 1e-9):.1f})",
        ),
    ]
    if doc.get("data"):
        from hil.offload import summary_line

        rows.append(("data offload", summary_line(doc["data"]) or "-"))
    if not doc.get("complete", True):
        rows.insert(0, ("INCOMPLETE RUN", str(doc.get("reason", ""))))
    w = max(len(r[0]) for r in rows)
    lines = [f"  {k:<{w}}  {v}" for k, v in rows]
    lines.append(f"  {'service':<12} {'pid':>8} {'published':>10} {'received':>10} {'rejected':>9}")
    for s in doc["services"]:
        lines.append(
            f"  {s['name']:<12} {s['pid'] or 0:>8} {s['published']:>10} {s['received']:>10} "
            f"{s['rejected']:>9}"
        )
    return "\n".join(lines)


@contextlib.contextmanager
def _shadowed(shadow: bool, external: tuple[str, ...], opts: RunOptions) -> Iterator[RunOptions]:
    """``opts`` with the emulated twins of the external services attached (``--shadow``)."""
    if not (shadow and external):
        yield opts
        return
    from hil.shadow import shadow_run  # only then: it loads the checks' machinery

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
) -> dict[str, Any]:
    """Run ``sc``, write metrics.json, series.csv, figure.png and scenario.json into out_dir;
    with ``record``, every message of the run to that MCAP file (hil/record.py); ``secure``:
    mutual TLS and access control, with the enrolled key folder ``keys`` or an ephemeral set
    (docs/security.md); with ``view_port``, the run live over the Foxglove WebSocket protocol
    (hil/view.py); with ``shadow``, the emulated twin of each external service beside it
    (hil/shadow.py)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    dump_json(out_dir / "scenario.json", to_mapping(sc))
    opts = RunOptions(
        out_dir=out_dir,
        progress=progress,
        external=external,
        wait_external_s=wait_s,
        groups=groups,
    )
    if prefix:
        opts = replace(opts, prefix=prefix)
    if listen:
        opts = replace(opts, listen=(*opts.listen, *listen))  # plus the loopback default
    if secure:
        opts = replace(opts, secure=True, keys_dir=keys)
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
        doc = write_results(sc, rec, out_dir, external, extra={"secure": secure})
    except BaseException as exc:  # cut short (signal, stall, crash): say so, then go on failing
        reason = cut_short_reason(exc)
        dump_json(out_dir / "metrics.json", incomplete_document(sc, reason))
        mark_run_json(out_dir, False, reason)
        raise
    mark_run_json(out_dir, doc["complete"], doc["reason"])
    return doc


def write_results(
    sc: Scenario,
    rec: RunRecord,
    out_dir: Path,
    external: tuple[str, ...] = (),
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """metrics.json, series.csv and figure.png of one run into ``out_dir``; returns the
    metrics document. ``hil run`` calls it on what its launcher collected, ``hil report`` on
    what a recording holds (hil/report.py), so both compute the same figures."""
    out_dir.mkdir(parents=True, exist_ok=True)
    doc, series = metrics_document(sc, rec)
    offload = offload_accounting(sc, rec, series, out_dir)
    if offload is not None:
        doc["data"] = offload[0]
    for s in doc["services"]:  # an outside device may not answer the status query: zeros
        s["external"] = s["name"] in external
    doc.update(extra or {})
    dump_json(out_dir / "metrics.json", doc)
    write_series_csv(out_dir / "series.csv", series)
    plot_runs(
        out_dir / "figure.png",
        {sc.controller.law: series},
        sc,
        title=f"{sc.name}: {sc.controller.law}, {sc.clock}, seed {sc.seed}",
        events=rec.service_events,
        data=offload,
    )
    return doc


def offload_accounting(
    sc: Scenario, rec: RunRecord, series: Any, out_dir: Path
) -> tuple[dict[str, Any], dict[str, Any]] | None:
    """metrics.json ``data`` and the figure's data series of an offload run (hil/offload.py)."""
    if not sc.offload.enabled:
        return None
    from hil.offload import data_metrics, data_series

    jdir = Path(sc.offload.journal_dir) if sc.offload.journal_dir else out_dir / "offload"
    if not jdir.is_dir():  # hil report of a recording: the journals stay with the modems
        return None
    data = data_metrics(
        jdir, rec.statuses, rec.retired_statuses, series.t, series["bitrate_bps"]
    )
    return data, data_series(jdir)


def cut_short_reason(exc: BaseException) -> str:
    """One line saying why a run ended early."""
    if isinstance(exc, KeyboardInterrupt):
        return f"interrupted ({exc})" if str(exc) else "interrupted"
    text = str(exc).strip().splitlines()
    head = text[0] if text else ""
    return f"{type(exc).__name__}: {head}" if not isinstance(exc, RunError) else head


def parse_external(text: str | None) -> tuple[str, ...]:
    """``acquisition,modem`` -> ("acquisition", "modem"); raises ValueError on unknown names."""
    names = tuple(n.strip() for n in (text or "").split(",") if n.strip())
    unknown = [n for n in names if n not in SERVICES]
    if unknown:
        raise ValueError(f"unknown service {', '.join(unknown)}; one of {', '.join(SERVICES)}")
    return names


def default_out(name: str, suffix: str = "") -> Path:
    return Path("runs") / f"{name}{suffix}-{time.strftime('%Y%m%d-%H%M%S')}"


