"""Recording runs to MCAP and replaying a service from the recording.

The multi-process test records a lockstep run (`hil run --record`), replays its acquisition
buffers into a new run in place of the live service (`hil replay --replace acquisition`), and
checks that the localizer's fixes - and every other topic - match the recording exactly.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from hil.observe.diff import compare_messages, compare_recordings
from hil.observe.mcap import ENCODING, read_mcap, write_messages
from hil.observe.replay import schedule_by_tick
from shared.protocol import AcqBuffer, Done, Fix, decode
from tests.bringup_util import run_hil


@pytest.mark.multiproc
def test_record_run_then_replay_acquisition_is_exact(tmp_path: Path, no_orphans: None) -> None:
    rec_file = tmp_path / "nominal.mcap"
    res = run_hil(
        "run",
        "nominal",
        "--duration",
        "4",
        "--out",
        str(tmp_path / "a"),
        "--quiet",
        "--record",
        str(rec_file),
    )
    assert res.returncode == 0, res.stderr
    # A standard MCAP file: one channel per key, one schema per message type.
    with open(rec_file, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        chans = {c.topic: c for c in summary.channels.values()}
        for key in ("acq/buffer", "loc/fix", "ctrl/thrust", "clock/tick", "clock/done/plant"):
            assert f"hil/auv1/{key}" in chans
        raw = {t: c for t, c in chans.items() if not t.startswith("/")}  # not the decoded view
        assert all(c.message_encoding == ENCODING for c in raw.values())
        raw_schemas = {c.schema_id for c in raw.values()}
        assert {summary.schemas[i].encoding for i in raw_schemas} == {ENCODING}
        names = {s.name for s in summary.schemas.values()}
        assert {"hil.AcqBuffer", "hil.Fix", "hil.Done", "hil.ClockTick"} <= names
        times: list[tuple[int, float]] = [
            (m.publish_time, decode(m.data).t_s)
            for _s, _c, m in reader.iter_messages(topics=["hil/auv1/loc/fix"])
        ]
    assert times and all(p == round(t * 1e9) for p, t in times)  # simulated time
    rec = read_mcap(rec_file)
    assert json.loads(rec.run["scenario"])["duration_s"] == 4.0
    assert len(rec.by_suffix("acq/buffer")) == 80 and len(rec.by_suffix("loc/fix")) == 80

    out = tmp_path / "replay"
    res = run_hil(
        "replay",
        str(rec_file),
        "--replace",
        "acquisition",
        "--out",
        str(out),
        "--strict",
        "--quiet",
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "every topic identical" in res.stdout
    report = json.loads((out / "replay_report.json").read_text())
    topics = {t["suffix"]: t for t in report["topics"]}
    fix = topics["loc/fix"]
    assert fix["identical"] and fix["n_ref"] == fix["n_new"] == 80 and fix["n_differ"] == 0
    assert all(t["identical"] for t in topics.values()), report
    new = read_mcap(out / "replay.mcap")
    assert [m.data for m in new.by_suffix("loc/fix")] == [m.data for m in rec.by_suffix("loc/fix")]
    metrics = json.loads((out / "metrics.json").read_text())
    acq = next(s for s in metrics["services"] if s["name"] == "acquisition")
    assert acq["external"] is True and acq["published"] == 80  # the replayer's status answer


def _fix(seq: int, e_x: float) -> bytes:
    return Fix(seq=seq, t_s=0.025 + 0.05 * (seq - 1), buffer_seq=seq, e_x_m=e_x).encode()


def test_compare_reports_count_first_difference_and_max_abs() -> None:
    ref = [_fix(i, 1.0) for i in range(1, 6)]
    new = [*ref[:2], _fix(3, 1.25), _fix(4, 0.5)]
    d = compare_messages("loc/fix", ref, new)
    assert not d.identical
    assert (d.n_ref, d.n_new, d.n_compared, d.n_differ) == (5, 4, 4, 2)
    assert d.first_diff is not None and d.first_diff["index"] == 2 and d.first_diff["seq"] == 3
    assert d.first_diff["fields"] == ["e_x_m"]
    assert d.max_abs == {"e_x_m": pytest.approx(0.5)}
    same = compare_messages("loc/fix", ref, list(ref))
    assert same.identical and same.max_abs == {}
    # Buffers: array differences and shape changes.
    s = np.zeros((4, 500), np.float32)
    a = AcqBuffer(seq=1, t_s=0.05, samples=s).encode()
    b = AcqBuffer(seq=1, t_s=0.05, samples=s + np.float32(0.125)).encode()
    c = AcqBuffer(seq=1, t_s=0.05, n_samples=400, samples=s[:, :400]).encode()
    d2 = compare_messages("acq/buffer", [a], [b])
    assert d2.max_abs == {"samples": pytest.approx(0.125)}
    d3 = compare_messages("acq/buffer", [a], [c])
    assert d3.max_abs == {"samples": float("inf"), "n_samples": 100.0}  # shape changed


def test_mcap_round_trip_and_replay_schedule(tmp_path: Path) -> None:
    def done(k: int, n: int) -> bytes:
        return Done(
            seq=k,
            t_s=0.05 * k,
            tick=k,
            n_topics=1,
            topic_ids=np.array([7], np.uint32),
            put_counts=np.array([n], np.uint32),
        ).encode()

    s = np.zeros((4, 500), np.float32)
    bufs = [
        AcqBuffer(seq=i, t_s=0.05 * i, t0_s=0.05 * (i - 1), samples=s).encode() for i in range(1, 4)
    ]
    items = [
        ("hil/auv1/clock/done/acquisition", done(0, 0), 1),
        ("hil/auv1/acq/buffer", bufs[0], 2),
        ("hil/auv1/acq/buffer", bufs[1], 3),  # tick 1 put two buffers
        ("hil/auv1/clock/done/acquisition", done(1, 2), 4),
        ("hil/auv1/acq/buffer", bufs[2], 5),
        ("hil/auv1/clock/done/acquisition", done(2, 3), 6),
        ("hil/auv1/loc/fix", _fix(1, 1.0), 7),
        ("hil/auv1/odd/key", b"not a message", 8),
    ]
    path = tmp_path / "t.mcap"
    assert write_messages(path, items, {"prefix": "hil"}) == len(items)
    rec = read_mcap(path)
    assert [m.data for m in rec.messages] == [p for _k, p, _t in items]  # received order kept
    assert rec.by_suffix("odd/key")[0].schema == "" and rec.run == {"prefix": "hil"}
    assert rec.by_suffix("acq/buffer")[2].publish_time_ns == round(0.15 * 1e9)
    sched = schedule_by_tick(rec, "acquisition", 0.05)
    assert [len(sched.get(k, [])) for k in range(3)] == [0, 2, 1]  # by the recorded dones
    assert sched[1][0] == ("acq/buffer", bufs[0])
    # Without dones (a realtime recording): by header time, t_s in (t_(k-1), t_k].
    no_dones = write_messages(tmp_path / "u.mcap", [i for i in items if "done" not in i[0]], {})
    assert no_dones == 5
    sched2 = schedule_by_tick(read_mcap(tmp_path / "u.mcap"), "acquisition", 0.05)
    assert sorted(sched2) == [1, 2, 3] and all(len(v) == 1 for v in sched2.values())
    diffs = compare_recordings(rec, read_mcap(tmp_path / "u.mcap"))
    assert {d.suffix: d.identical for d in diffs} == {"acq/buffer": True, "loc/fix": True}
