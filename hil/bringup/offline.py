"""`hil check NAME --recording FILE.mcap`: the checks of a live `hil check`, on a recording.

Deterministic: everything is judged on the messages' header times (a lockstep recording runs
faster than the wall clock), from the raw wire channels of the file (:mod:`hil.observe.mcap`). The
configs the twins and the signal model need come from the scenario the recording holds
(``hil run --record``), else the defaults.
"""

from __future__ import annotations

from pathlib import Path

from hil.bringup.form import Check, Expect, check_buffers, check_dones, check_topic
from hil.bringup.meaning import Observed, meaning_checks, observe
from hil.harness.scenario import Scenario
from hil.observe.mcap import Recording, load_json_meta, read_mcap
from services.registry import service_class
from shared.config import ConfigError, from_mapping
from shared.protocol import TOPICS, AcqBuffer

_DONE = "clock/done/"


def scenario_of_recording(rec: Recording, where: str) -> tuple[Scenario, str]:
    """The recorded scenario, or the defaults; and a note saying which."""
    data = load_json_meta(rec, "scenario")
    if data is None:
        return Scenario(), "no scenario in the recording: default configs"
    try:
        return from_mapping(
            Scenario, data, where=f"{where} (recorded scenario)"
        ), "recorded scenario"
    except ConfigError as exc:
        return Scenario(), f"recorded scenario unreadable ({exc}): default configs"


def observed_of(rec: Recording, scenario: Scenario) -> Observed:
    """Every data message of the recording, decoded (run order per key)."""
    return observe(((m.suffix, m.data) for m in rec.messages), scenario)


def check_recording(
    path: Path, name: str, tolerance: float = 0.1, meaning: bool = True
) -> tuple[list[Check], str]:
    """Form and meaning checks of service ``name`` on the recording at ``path``.

    Returns the checks and a one-line description of what was read.
    """
    rec = read_mcap(path)
    sc, note = scenario_of_recording(rec, str(path))
    cls = service_class(name)
    checks: list[Check] = []
    ch = sc.acquisition.channel
    expect = Expect(n_channels=len(ch.hydrophones_m), n_samples=ch.n_samples, fs_hz=ch.fs_hz)
    for tname in cls.OUTPUTS:
        topic = TOPICS[tname]
        # The header times are the basis, as in a lockstep run (log times are the recorder's).
        items = [(m.publish_time_ns * 1e-9, m.data) for m in rec.by_suffix(topic.suffix)]
        span = (items[-1][0] - items[0][0]) if items else 0.0
        got, good = check_topic(topic, items, "lockstep", span, tolerance)
        checks += got
        if topic.message is AcqBuffer:
            checks += check_buffers(good, expect)
    dones = [(0.0, m.data) for m in rec.by_suffix(_DONE + name)]
    if rec.run.get("clock", sc.clock) == "lockstep" and dones:
        checks.append(check_dones(dones, name))
    if meaning:
        checks += meaning_checks(name, observed_of(rec, sc))
    n = len(rec.messages)
    return checks, f"{n} messages, {note}"
