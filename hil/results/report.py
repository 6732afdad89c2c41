"""`hil report REC.mcap --out DIR`: the metrics, series and figure of `hil run`, from a recording.

Any MCAP file with the harness's topics (``ship/truth``, ``auv/truth``, ``loc/fix``,
``ctrl/thrust``, ``modem/link``, ...) is enough: a ``hil run --record`` file, a compose
deployment or a lab session recorded with ``hil record --connect L --for S``. The recording's
messages are decoded into the same per-topic lists the launcher collects, and
:func:`hil.results.document.write_results` (the function ``hil run`` itself ends with) writes
metrics.json, series.csv and figure.png, so a run's own recording gives that run's figures.

The scenario (metric windows, disturbance time, optical parameters) is the one the recording
carries (``hil run --record`` stores it in the ``run`` metadata); otherwise the one given, or
the built-in ``nominal`` one with the recording's clock.

A recording that starts after t = 0 (``hil record`` joined a run already going) holds only
part of the run, and the metrics are those of that part: :func:`late_start_notes` says, per
metric, what that does (metrics.json ``recording_starts_s`` and ``late_start_notes``).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from hil.harness.run_record import RECORDED, RunRecord
from hil.harness.scenario import Scenario, load_scenario
from hil.observe.mcap import Recording, load_json_meta, read_mcap
from hil.observe.wire import split_key
from shared.config import from_mapping
from shared.names import SHARED_TOPICS, member_id
from shared.protocol import TOPICS, DecodeError, decode


class ReportError(RuntimeError):
    """The recording cannot be evaluated; the message says what is missing and where."""


@dataclass(frozen=True)
class ReportSource:
    """Where the report's scenario came from, and what the recording held."""

    scenario_from: str
    n_messages: int
    undecodable: int


def scenario_for(rec: Recording, path: Path, scenario: str | None) -> tuple[Scenario, str]:
    """The scenario to evaluate ``rec`` with, and a phrase saying where it came from."""
    if scenario is not None:
        sc = load_scenario(scenario)
        clock = rec.run.get("clock") or recorded_clock(rec)
        if clock in ("lockstep", "realtime") and clock != sc.clock:
            sc = replace(sc, clock=clock)  # type: ignore[arg-type]
        return sc, f"scenario {scenario!r} (given)"
    stored = load_json_meta(rec, "scenario")
    if isinstance(stored, dict):
        return from_mapping(Scenario, stored, f"{path} (metadata 'run.scenario')"), (
            "the scenario stored in the recording"
        )
    sc, _ = scenario_for(rec, path, "nominal")
    return sc, "the built-in 'nominal' scenario (the recording stores none; see --scenario)"


def recorded_clock(rec: Recording) -> str:
    """The clock a recording was made under when its metadata does not say (``hil record
    --connect``): lockstep runs carry the services' dones, realtime ones do not."""
    if any(m.suffix.startswith("clock/done/") for m in rec.messages):
        return "lockstep"
    return "realtime"


def decode_recorded(
    rec: Recording, vehicle: str | None = None, shared_id: str = ""
) -> tuple[dict[str, list[Any]], int]:
    """The harness's topics of ``rec`` decoded, per topic name, in recorded order (as the
    launcher collects them), and the number of payloads that did not decode. With
    ``vehicle`` (a fleet's, docs/fleet.md), only that vehicle's keys and the shared ship's
    (under ``shared_id``)."""
    suffix_to_name = {TOPICS[n].suffix: n for n in RECORDED}
    messages: dict[str, list[Any]] = {n: [] for n in RECORDED}
    bad = 0
    for m in rec.messages:
        name = suffix_to_name.get(m.suffix)
        if name is None:
            continue
        if vehicle is not None:
            where = split_key(m.key)[1]
            if where != (shared_id if name in SHARED_TOPICS else vehicle):
                continue
        try:
            messages[name].append(decode(m.data, TOPICS[name].message))
        except DecodeError:
            bad += 1
    return messages, bad


def record_from_recording(sc: Scenario, rec: Recording) -> tuple[RunRecord, int]:
    """A :class:`RunRecord` holding what ``rec`` recorded. Service counters come from the
    recording itself (messages per publisher); pids and received counts are unknown (0)."""
    messages: dict[str, list[Any]] = {}
    per_vehicle: dict[str, dict[str, list[Any]]] = {}
    if sc.is_fleet:  # each vehicle's record: its keys and the shared ship's
        bad = 0
        for vid in sc.vehicle_ids:
            per_vehicle[vid], n_bad = decode_recorded(rec, vid, sc.fleet.shared_id)
            bad += n_bad
    else:
        messages, bad = decode_recorded(rec)
    published: Counter[str] = Counter()
    for m in rec.messages:
        topic = next((t for t in TOPICS.values() if t.suffix == m.suffix), None)
        if topic is not None:
            # A fleet's counts per member (plant@auv2), as its statuses are keyed.
            who = topic.publisher
            if sc.is_fleet:
                who = member_id(who, split_key(m.key)[1], sc.fleet.shared_id)
            published[who] += 1
    statuses = {name: {"published": n} for name, n in published.items()}
    log_ns = [m.log_time_ns for m in rec.messages]
    wall_s = (max(log_ns) - min(log_ns)) / 1e9 if log_ns else 0.0
    first = messages or next(iter(per_vehicle.values()))
    ts = [m.t_s for m in first["auv_truth"]]
    stored = load_json_meta(rec, "scenario")
    sim_s = sc.duration_s if isinstance(stored, dict) else (max(ts) - min(ts) if ts else 0.0)
    return (
        RunRecord(
            messages=messages,
            statuses=statuses,
            pids={},
            wall_s=wall_s,
            sim_s=sim_s,
            ticks=len(ts),
            router_locator=rec.run.get("locator", ""),
            rejected_by_harness=bad,
            vehicle_messages=per_vehicle,
        ),
        bad,
    )


def report(path: Path, out_dir: Path, scenario: str | None = None) -> tuple[dict[str, Any], str]:
    """Write metrics.json, series.csv and figure.png of the recording ``path`` into ``out_dir``.

    Returns the metrics document and where its scenario came from. Raises
    :class:`ReportError` naming the file when it cannot be read or holds no AUV state.
    """
    from hil.results.document import write_results

    try:
        rec = read_mcap(path)
    except FileNotFoundError:
        raise ReportError(f"{path}: no such file") from None
    except Exception as exc:  # the mcap reader raises several types on a damaged file
        raise ReportError(f"{path}: not a readable MCAP recording ({exc})") from None
    sc, where = scenario_for(rec, path, scenario)
    run_rec, _bad = record_from_recording(sc, rec)
    states = (
        [m for v in run_rec.vehicle_messages.values() for m in v["auv_truth"]]
        if sc.is_fleet
        else run_rec.messages["auv_truth"]
    )
    if not states:
        present = ", ".join(rec.suffixes()[:12]) or "nothing"
        raise ReportError(
            f"{path}: no {TOPICS['auv_truth'].suffix} message was recorded "
            f"(the recording holds {present}); nothing to evaluate"
        )
    extra: dict[str, Any] = {"report_of": str(path), "scenario_from": where, "undecodable": _bad}
    start_s = min(m.t_s for m in states)  # realtime: arrival order
    notes = late_start_notes(sc, start_s)
    if notes:
        extra.update(recording_starts_s=start_s, late_start_notes=notes)
    if sc.is_fleet:
        from hil.results.fleet_document import write_fleet_results

        return write_fleet_results(sc, run_rec, out_dir, extra=extra), where
    return write_results(sc, run_rec, out_dir, extra=extra), where


LATE_START_S = 0.1
"""A recording whose first AUV state is later than this (two control periods) did not see
the run's start: a run's own recording starts at t = 0 or t = T_c."""


def late_start_notes(sc: Scenario, start_s: float) -> list[str]:
    """What a recording that starts at ``start_s`` (its first AUV state's time) does to each
    metric of Section IV (docs/results.md), in the words the report prints; empty when it
    starts with the run.

    Parameters
    ----------
    sc : Scenario
        The scenario evaluated with (RMSE window, disturbance time).
    start_s : float
        Header time of the first recorded AUV state (s).
    """
    if start_s <= LATE_START_S:
        return []
    t0 = f"t = {start_s:.2f} s"
    notes = [
        f"the recording starts at {t0}, not t = 0: every metric is of the recorded part",
        f"t_a is the first time inside the cone after {t0}: if the AUV had entered before, "
        "the true t_a is earlier and unknown here",
        f"t_b (inside to the end) is {t0} or later; if the AUV was inside from the start of the "
        "recording it reads as the start, and the true t_b is unknown",
    ]
    dist = sc.disturbance_t_s
    if dist is not None:
        if dist < start_s:
            notes.append(
                f"the disturbance at t = {dist:.2f} s came before the recording: the restore "
                "time (from leaving the cone after it to re-entering for good) is unknown, "
                "and any value shown is measured from the recording's first exit instead"
            )
        else:
            notes.append(f"restore time is unaffected (the disturbance is at t = {dist:.2f} s)")
    lo = sc.metrics.rmse_from_s
    if lo < start_s:
        hi = sc.metrics.rmse_to_s
        end = "the end" if hi is None else f"{hi:g} s"
        notes.append(
            f"RMSE (and the localisation RMSE) over [{start_s:.2f} s, {end}] instead of "
            f"[{lo:g} s, {end}]: a shorter window that leaves out the approach"
        )
    notes.append(
        f"bits are counted from {t0}: those delivered before are missing from bits_delivered, "
        "and the mean bit rate and time in cone are over the recorded time only"
    )
    return notes
