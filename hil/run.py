"""`hil run SCENARIO`: one full multi-process run, with metrics, series and a figure."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

from hil.launcher import RunError, RunOptions, RunRecord, dump_json, run_scenario
from hil.record import recording_run
from hil.results import build_series, compute_metrics, plot_runs, write_series_csv
from hil.scenario import Scenario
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


def execute(
    sc: Scenario,
    out_dir: Path,
    *,
    progress: bool = True,
    external: tuple[str, ...] = (),
    wait_s: float | None = None,
    record: Path | None = None,
    listen: tuple[str, ...] = (),
) -> dict[str, Any]:
    """Run ``sc``, write metrics.json, series.csv, figure.png and scenario.json into out_dir;
    with ``record``, every message of the run to that MCAP file (hil/record.py)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    dump_json(out_dir / "scenario.json", to_mapping(sc))
    opts = RunOptions(out_dir=out_dir, progress=progress, external=external, wait_external_s=wait_s)
    if listen:
        opts = replace(opts, listen=(*opts.listen, *listen))  # plus the loopback default
    meta = {"scenario": json.dumps(to_mapping(sc)), "clock": sc.clock, "recorded_by": "hil run"}
    try:
        with recording_run(record, opts, meta) as rec_opts:
            rec = run_scenario(sc, rec_opts)
        doc, series = metrics_document(sc, rec)
    except BaseException as exc:  # cut short (signal, stall, crash): say so, then go on failing
        reason = cut_short_reason(exc)
        dump_json(out_dir / "metrics.json", incomplete_document(sc, reason))
        mark_run_json(out_dir, False, reason)
        raise
    for s in doc["services"]:  # an outside device may not answer the status query: zeros
        s["external"] = s["name"] in external
    dump_json(out_dir / "metrics.json", doc)
    mark_run_json(out_dir, doc["complete"], doc["reason"])
    write_series_csv(out_dir / "series.csv", series)
    plot_runs(
        out_dir / "figure.png",
        {sc.controller.law: series},
        sc,
        title=f"{sc.name}: {sc.controller.law}, {sc.clock}, seed {sc.seed}",
    )
    return doc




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


