"""metrics.json: the Section IV metrics of one run, its fault and trust accounting, and the
files every run ends with (:func:`write_results`: metrics.json, series.csv, figure.png).

``hil run`` calls :func:`write_results` on what its launcher collected
(:class:`~hil.harness.run_record.RunRecord`), ``hil report`` on what a recording holds
(:mod:`hil.results.report`), so both compute the same figures. A run cut short gets
:func:`incomplete_document` instead, with :func:`cut_short_reason`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hil.harness.options import RunError
from hil.harness.run_dir import dump_json
from hil.harness.run_record import RunRecord
from hil.harness.scenario import Scenario
from hil.results import metrics
from hil.results.figures import plot_runs
from hil.results.series import Series, build_series, localization_rmse, write_series_csv
from hil.results.status_check import (
    CheckedStatuses,
    check_statuses,
    refusal_counts,
    refusal_metrics,
)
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


def compute_metrics(sc: Scenario, series: Series, messages: dict[str, list[Any]]) -> dict[str, Any]:
    """The Section IV metrics (t_a, t_b, restore, RMSE, time in cone, bits, localisation).

    On a series with gap rows (no AUV state: :attr:`Series.gaps`) the metrics of the AUV's
    state leave those rows out: the RMSE is over the rows with a state, t_a, t_b and the
    restore time are found among them, and a gap's time counts neither in nor out of the cone
    (docs/results.md, "Gaps"). The bits are the modem's, which ran on.
    """
    t = series.t
    known = series.known()
    in_cone = series["in_cone"] > 0.5
    link_up = series["link_up"] > 0.5
    kt, kin = (t, in_cone) if known is None else (t[known], in_cone[known])
    m = sc.metrics
    ship = np.column_stack([series["ship_x_m"], series["ship_y_m"], series["ship_heading_rad"]])
    auv = np.column_stack([series["auv_x_m"], series["auv_y_m"], series["auv_psi_rad"]])
    if known is not None:
        ship, auv = ship[known], auv[known]
    rm = metrics.tracking_rmse(kt, ship, auv, t_from_s=m.rmse_from_s, t_to_s=m.rmse_to_s)
    dist_t = sc.disturbance_t_s
    bits = float(series["bits_delivered"][-1]) if len(t) else 0.0
    duration = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    return {
        "t_a_s": metrics.cone_arrival_time(kt, kin),
        "t_b_s": metrics.established_time(kt, kin),
        "restore_s": None if dist_t is None else metrics.restore_time(kt, kin, dist_t),
        "rmse_x_m": rm["x"],
        "rmse_y_m": rm["y"],
        "rmse_theta_rad": rm["theta"],
        "time_in_cone_frac": metrics.time_in_cone_fraction(t, in_cone, known),
        "bits_delivered": bits,
        "mean_bitrate_bps": bits / duration if duration > 0 else 0.0,
        "loc_rmse_m": localization_rmse(messages),
        "link_up_frac": metrics.time_in_cone_fraction(t, link_up, known),
    }


def series_of(sc: Scenario, rec: RunRecord) -> Series:
    """The run's series, with a NaN row and ``gap`` 1 for each control period without an AUV
    state between the first and the last (a killed plant being restarted), each hole named
    from the run's service events. Lockstep states are exactly one period apart, so any
    missing tick is a hole; in realtime a step may be late under load, and only a hole longer
    than 3 periods is one."""
    max_step_s = 1.5 * sc.dt_s if sc.clock == "lockstep" else 3.0 * sc.dt_s
    return build_series(rec.messages, sc.dt_s, max_step_s, rec.service_events)


def metrics_document(sc: Scenario, rec: RunRecord) -> tuple[dict[str, Any], Any]:
    """metrics.json content (keys :data:`METRIC_KEYS` plus issue-specific extras) and series.

    Every status answer is read checked (:mod:`hil.results.status_check`): a field of the
    wrong type or shape is counted under ``untrusted``, not read."""
    checked = check_statuses(rec.statuses, rec.retired_statuses)
    series = series_of(sc, rec)
    m = compute_metrics(sc, series, rec.messages)
    services = []
    for name in SERVICES:
        st = checked.final.get(name, {})
        services.append(
            {
                "name": name,
                "pid": rec.pids.get(name, st.get("pid")),
                "published": int(st.get("published", 0)),
                "received": int(st.get("received", 0)),
                "rejected": int(st.get("rejected", 0)),
                "deadline_misses": int(st.get("deadline_misses", 0)),
            }
        )
    ctrl = checked.final.get("controller", {})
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
    doc.update(fault_metrics(rec, series, checked))
    doc.update(untrusted_metrics(rec, checked))
    if series.gaps:  # only then: the document of a run without a hole is unchanged
        doc["gaps"] = [g.as_dict() for g in series.gaps]
    complete, reason = completeness(sc, series)
    doc["complete"] = complete
    doc["reason"] = reason
    return doc, series


def untrusted_metrics(rec: RunRecord, checked: CheckedStatuses | None = None) -> dict[str, Any]:
    """Implausible messages refused during the run, per topic (shared/plausibility.py): by
    every service (every incarnation) and by the harness itself. Without --secure these are
    the forgeries and floods that were caught; plausible forgeries are not (docs/security.md).

    The status fields the harness refused (hil/harness/status.py) count here too, as
    ``status/NAME`` (fields refused in NAME's answers), and are listed in
    ``status_fields_refused`` (service, field, why) when there are any."""
    if checked is None:
        checked = check_statuses(rec.statuses, rec.retired_statuses)
    per_topic: dict[str, int] = dict(rec.untrusted_by_harness)
    for st in checked.every():
        for topic, n in (st.get("untrusted_by_topic") or {}).items():
            per_topic[str(topic)] = per_topic.get(str(topic), 0) + int(n)
    for key, n in refusal_counts(checked.refusals).items():
        per_topic[key] = per_topic.get(key, 0) + n
    total = sum(per_topic.values())
    return {
        "untrusted": dict(sorted(per_topic.items())),
        "untrusted_total": total,
        **refusal_metrics(checked.refusals),
        **unauthenticated_metrics(rec, checked),
    }


def unauthenticated_metrics(rec: RunRecord, checked: CheckedStatuses) -> dict[str, Any]:
    """Messages used although they came without a MAC, per topic: those of an external
    device that was given no key (docs/protocol.md, "Message authentication"), summed over
    every receiver. Only when there were some (the document of a run without is unchanged)."""
    per_topic: dict[str, int] = dict(rec.unauthenticated_by_harness)
    for st in checked.every():
        for topic, n in (st.get("unauthenticated_by_topic") or {}).items():
            per_topic[str(topic)] = per_topic.get(str(topic), 0) + int(n)
    if not per_topic:
        return {}
    return {
        "unauthenticated": dict(sorted(per_topic.items())),
        "unauthenticated_total": sum(per_topic.values()),
    }


def completeness(sc: Scenario, series: Any) -> tuple[bool, str]:
    """(True, "") when the recorded series reaches the end of the run, else (False, why): a
    run whose series stops early must not pass for a finished one."""
    t = series.t
    last = float(t[-1]) if len(t) else 0.0
    slack = sc.dt_s / 2 if sc.clock == "lockstep" else 1.0
    if last < sc.duration_s - slack:
        return False, f"truncated series: AUV states end at t = {last:.2f} s of {sc.duration_s:g} s"
    return True, ""


def incomplete_document(
    sc: Scenario, reason: str, partial: RunRecord | None = None
) -> dict[str, Any]:
    """metrics.json of a run cut short before any result could be collected; with
    ``partial`` (what the launcher had counted when it stopped,
    :func:`hil.harness.run_record.partial_of`) its counts too: ``untrusted`` (and
    ``unauthenticated``), each service's published/received/rejected and reject reasons, the
    fault counters, restarts and service events."""
    doc: dict[str, Any] = {
        "complete": False,
        "reason": reason,
        "scenario": sc.name,
        "controller": sc.controller.law,
        "clock": sc.clock,
        "seed": sc.seed,
        "sim_s": sc.duration_s,
    }
    if partial is None:
        return doc
    checked = check_statuses(partial.statuses, partial.retired_statuses)
    services = []
    names = SERVICES
    if sc.is_fleet:  # every member, by its run-wide name (plant@auv2)
        from hil.harness.roster import Roster

        names = Roster(sc.fleet.shared_id, sc.vehicle_ids).names
    for name in names:
        st = checked.final.get(name, {})
        services.append(
            {
                "name": name,
                "pid": partial.pids.get(name, st.get("pid")),
                "published": int(st.get("published", 0)),
                "received": int(st.get("received", 0)),
                "rejected": int(st.get("rejected", 0)),
                "reject_reasons": dict(st.get("reject_reasons") or {}),
            }
        )
    doc["ticks"] = partial.ticks
    doc["services"] = services
    doc["faults"] = aggregate_fault_counts(checked.every())
    doc["restarts"] = sum(partial.restarts.values())
    doc["restarts_by_service"] = dict(partial.restarts)
    doc["service_events"] = list(partial.service_events)
    doc.update(untrusted_metrics(partial, checked))
    return doc


def fault_metrics(rec: RunRecord, series: Any, checked: CheckedStatuses) -> dict[str, Any]:
    """Fault accounting of metrics.json (docs/faults.md): per-topic impairment counters
    (summed over every service and every incarnation of a restarted one), watchdog trips,
    restarts, and the time the link was down after the first cone arrival (a gap's rows,
    without an AUV state, count as neither: not in the cone, not an outage)."""
    statuses = checked.every()
    ctrl = [s for s in statuses if s.get("name") == "controller"]
    in_cone, link_up = series["in_cone"] > 0.5, series["link_up"] > 0.5
    known = series.known()
    if known is not None:
        in_cone, link_up = in_cone & known, link_up | ~known
    return {
        "faults": aggregate_fault_counts(statuses),
        "watchdog_trips": sum(int(s.get("watchdog_trips", 0)) for s in ctrl),
        "restarts": sum(rec.restarts.values()),
        "restarts_by_service": dict(rec.restarts),
        "link_outage_s": link_outage_s(series.t, in_cone, link_up),
        "service_events": list(rec.service_events),
        "fault_events": [e for s in statuses for e in s.get("fault_events", [])],
    }


def write_results(
    sc: Scenario,
    rec: RunRecord,
    out_dir: Path,
    external: tuple[str, ...] = (),
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """metrics.json, series.csv and figure.png of one run into ``out_dir``; returns the
    metrics document. ``hil run`` calls it on what its launcher collected, ``hil report`` on
    what a recording holds (hil/results/report.py), so both compute the same figures."""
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
    """metrics.json ``data`` and the figure's data series of an offload run
    (hil/results/offload.py)."""
    if not sc.offload.enabled:
        return None
    from hil.results.offload import LinkSeries, data_metrics, data_series

    jdir = Path(sc.offload.journal_dir) if sc.offload.journal_dir else out_dir / "offload"
    if not jdir.is_dir():  # hil report of a recording: the journals stay with the modems
        return None
    # The checked answers (hil/results/status_check.py): the counters of a modem that keeps
    # no journal here (a device) come from its statuses, which are input like any other.
    checked = check_statuses(rec.statuses, rec.retired_statuses)
    link = LinkSeries(
        series.t, series["bitrate_bps"], series["link_up"] > 0.5, sc.modem.optical.ber
    )
    data = data_metrics(jdir, checked.final, checked.retired, link, sc.offload)
    return data, data_series(jdir)


def cut_short_reason(exc: BaseException) -> str:
    """One line saying why a run ended early."""
    if isinstance(exc, KeyboardInterrupt):
        return f"interrupted ({exc})" if str(exc) else "interrupted"
    text = str(exc).strip().splitlines()
    head = text[0] if text else ""
    return f"{type(exc).__name__}: {head}" if not isinstance(exc, RunError) else head
