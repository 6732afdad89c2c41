"""Status answers are untrusted input (issue 20, item 7): a status field of the wrong type or
shape, from a service or an outside device, is refused, counted under ``untrusted`` and named
in the summary, and never crashes the results (hil/harness/status.py ``check_status``,
hil/results/status_check.py).

The unit tests feed the checker many wrong shapes; the multi-process one runs
``hil run nominal --controller pd --external ship_modem`` with a fake ship modem that answers
its status with fields of the wrong types, and the run completes with its RMSE and t_a.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from hil.harness.run_record import RunRecord
from hil.harness.status import (
    MAX_ITEMS,
    MAX_TEXT,
    STATUS_FIELDS,
    CheckedStatus,
    check_status,
)
from hil.results.document import metrics_document
from hil.results.status_check import check_statuses, offload_incarnations
from hil.results.summary import summary_table
from shared.faults import COUNT_KEYS, aggregate_fault_counts
from shared.names import SERVICES
from shared.protocol import AuvState, LinkStatus, ShipState
from tests.bringup_util import REPO, start_hil, stop, wait_run_json
from tests.conftest import scenario


def good_status(name: str = "plant") -> dict[str, Any]:
    """A status answer of the shape the services give (shared/bus.py, shared/runtime.py,
    shared/faults.py and the service's own counters)."""
    row = {k: 3 for k in COUNT_KEYS} | {"pending": 0, "last_seq": 41}
    return {
        "name": name,
        "pid": 4242,
        "published": 80,
        "received": 79,
        "rejected": 1,
        "published_by_topic": {"auv_truth": 40, "nav": 40},
        "received_by_topic": {"thrust": 79},
        "rejected_by_topic": {"thrust": 1},
        "reject_reasons": {"seq_window": 1},
        "last_reject": "thrust: seq_window",
        "untrusted": 1,
        "untrusted_by_topic": {"thrust": 1},
        "deadline_misses": 0,
        "zid": "a1b2c3",
        "peers": ["d4e5f6", "0718"],
        "tick": 40,
        "clock": "lockstep",
        "cpu_s": 0.25,
        "epoch_monotonic": None,
        "t_now_s": None,
        "faults": {"auv_truth": row, "nav": dict(row)},
        "fault_events": [{"op": "set", "topics": ["nav"], "t_sim_s": 1.5, "impairment": {}}],
        "commands": 40,  # a service's own counter that the harness does not read
        "sim_t_s": 2.0,
        "skipped": 3,  # examples/external_daq.py says an int where acquisition has a mapping
        "trace_rx": [[0.1, 1], [0.15, 2]],
        "extrapolated": {"buffers": 0, "max_ms": 0.0},
        "offload": {
            "frames_sent": 12,
            "line_rate_bps": 1e8,
            "frame_error_prob": 0.01,
            "journal_notes": ["journal: 3 records replayed"],
        },
        "device_temperature_c": 21.5,  # not read by the harness: kept as it came
    }


def test_a_status_of_the_expected_shape_passes_unchanged() -> None:
    st = good_status()
    clean, refused = check_status("plant", st)
    assert refused == []
    assert dict(clean) == st
    assert isinstance(clean, CheckedStatus) and clean.service == "plant"


# (field, value, the refused field's dotted name, a word of the reason)
WRONG = [
    ("faults", "boom", "faults", "not a mapping"),
    ("faults", ["auv_truth"], "faults", "not a mapping"),
    ("faults", {"auv_truth": "x"}, "faults.auv_truth", "not a mapping"),
    ("faults", {"auv_truth": [1, 2]}, "faults.auv_truth", "not a mapping"),
    ("faults", {"auv_truth": {"dropped": "3"}}, "faults.auv_truth.dropped", "str, not an int"),
    ("faults", {"auv_truth": {"dropped": True}}, "faults.auv_truth.dropped", "bool"),
    ("faults", {"auv_truth": {"dropped": -1}}, "faults.auv_truth.dropped", "negative"),
    ("faults", {"auv_truth": {"dropped": 2**70}}, "faults.auv_truth.dropped", "2**63"),
    ("faults", {"auv_truth": {"dropped": math.nan}}, "faults.auv_truth.dropped", "float"),
    ("faults", {"auv_truth": {"dropped": 3.0}}, "faults.auv_truth.dropped", "float"),
    ("faults", {"auv_truth": {"dropped": None}}, "faults.auv_truth.dropped", "NoneType"),
    ("faults", {"auv_truth": {"dropped": {"n": 1}}}, "faults.auv_truth.dropped", "dict"),
    ("published", "12", "published", "str, not an int"),
    ("published", -1, "published", "negative"),
    ("published", True, "published", "bool"),
    ("published", 1e3, "published", "float"),
    ("published", math.inf, "published", "float"),
    ("published", 2**64, "published", "2**63"),
    ("pid", None, "pid", "NoneType"),
    ("pid", [4242], "pid", "list"),
    ("untrusted_by_topic", ["tick"], "untrusted_by_topic", "not a mapping"),
    ("untrusted_by_topic", {"tick": -2}, "untrusted_by_topic.tick", "negative"),
    ("untrusted_by_topic", {"tick": "many"}, "untrusted_by_topic.tick", "str"),
    ("fault_events", "nope", "fault_events", "not a list"),
    ("fault_events", [1], "fault_events[0]", "not a mapping"),
    ("fault_events", [{"t_sim_s": math.nan}], "fault_events[0].t_sim_s", "not finite"),
    ("fault_events", [{"a": {"b": {"c": {"d": {"e": 1}}}}}], "fault_events[0].a.b.c.d", "deep"),
    ("peers", "abcdef", "peers", "not a list"),
    ("peers", ["ok", 7], "peers[1]", "int, not a string"),
    ("zid", 12, "zid", "not a string"),
    ("last_reject", "x" * (MAX_TEXT + 1), "last_reject", "characters"),
    ("t_now_s", math.nan, "t_now_s", "not finite"),
    ("t_now_s", -math.inf, "t_now_s", "not finite"),
    ("t_now_s", "1.0", "t_now_s", "not a number"),
    ("t_now_s", False, "t_now_s", "bool"),
    ("cpu_s", -0.5, "cpu_s", "negative"),
    ("tick", 1.5, "tick", "float"),
    ("watchdog_trips", "0", "watchdog_trips", "str"),
    ("mpc_failures", [], "mpc_failures", "list"),
    ("trace_rx", [[0.1]], "trace_rx[0]", "pair"),
    ("trace_rx", [[0.1, "seq"]], "trace_rx[0]", "str"),
    ("offload", "x", "offload", "not a mapping"),
    ("offload", {"frames_sent": "9"}, "offload.frames_sent", "str"),
    ("offload", {"frames_sent": 1.5}, "offload.frames_sent", "float"),
    ("offload", {"frames_sent": -4}, "offload.frames_sent", "negative"),
    ("offload", {"line_rate_bps": math.nan}, "offload.line_rate_bps", "not finite"),
    ("offload", {"line_rate_bps": 2**80}, "offload.line_rate_bps", "2**63"),
    ("name", "controller", "name", "answered as 'plant'"),
    ("name", 3, "name", "not a string"),
]


@pytest.mark.parametrize(("field", "value", "where", "word"), WRONG)
def test_a_field_of_the_wrong_shape_is_refused_and_named(
    field: str, value: Any, where: str, word: str
) -> None:
    st = good_status() | {field: value}
    clean, refused = check_status("plant", st)
    assert [(r.service, r.field) for r in refused] == [("plant", where)], refused
    assert word in refused[0].why, refused[0]
    assert clean.refusals == tuple(refused)
    # The rest of the answer is kept, and the cleaned answer is safe to read.
    assert clean["received"] == 79 and clean["name"] == "plant"
    assert aggregate_fault_counts([clean]) is not None
    for key in ("published", "received", "rejected", "pid", "watchdog_trips"):
        assert isinstance(clean.get(key, 0), int) and not isinstance(clean.get(key, 0), bool)
    again, refused_again = check_status("plant", clean)
    assert again is clean and refused_again == refused  # checked once, counted once


def test_a_bad_entry_of_a_mapping_is_dropped_alone() -> None:
    st = good_status()
    st["faults"]["nav"]["dropped"] = "lots"
    st["untrusted_by_topic"] = {"thrust": 1, "tick": -1}
    clean, refused = check_status("plant", st)
    assert sorted(r.field for r in refused) == ["faults.nav.dropped", "untrusted_by_topic.tick"]
    assert clean["faults"]["auv_truth"] == good_status()["faults"]["auv_truth"]
    assert "dropped" not in clean["faults"]["nav"] and clean["faults"]["nav"]["sent"] == 3
    assert clean["untrusted_by_topic"] == {"thrust": 1}


@pytest.mark.parametrize("reply", [[1, 2], "status", 7, None])
def test_an_answer_that_is_not_a_mapping_is_refused_whole(reply: Any) -> None:
    clean, refused = check_status("modem", reply)
    assert dict(clean) == {"name": "modem"}
    assert [r.field for r in refused] == ["(answer)"]


def test_non_string_keys_and_too_many_entries_are_refused() -> None:
    clean, refused = check_status("plant", {"reject_reasons": {1: 2, "ok": 1}})
    assert clean["reject_reasons"] == {"ok": 1}
    assert [r.field for r in refused] == ["reject_reasons[1]"]
    many = {f"t{i}": i for i in range(MAX_ITEMS + 5)}
    clean, refused = check_status("plant", {"published_by_topic": many})
    assert len(clean["published_by_topic"]) == MAX_ITEMS
    assert len(refused) == 1 and "entries" in refused[0].why


def test_every_field_the_harness_reads_has_a_check() -> None:
    """The fields metrics.json, the summary, the supervision and hil monitor read."""
    read = {"pid", "published", "received", "rejected", "untrusted_by_topic", "faults",
            "fault_events", "watchdog_trips", "mpc_failures", "offload", "zid", "peers",
            "clock", "t_now_s", "name"}  # fmt: skip
    assert read <= set(STATUS_FIELDS)


def test_offload_counters_of_every_incarnation_are_checked() -> None:
    statuses = {"modem": {"offload": {"frames_sent": 4, "retransmitted_bytes": "x"}}}
    retired = {"modem": [{"offload": "gone"}, {"offload": {"frames_sent": 2}}]}
    got = offload_incarnations("modem", statuses, retired)
    assert got == [{}, {"frames_sent": 2}, {"frames_sent": 4}]
    assert offload_incarnations("ship_modem", statuses, retired) == []


# -- the results of a run whose statuses are wrong ---------------------------------------------
def synthetic_record(statuses: dict[str, Any], retired: dict[str, Any]) -> RunRecord:
    """A 2 s lockstep run's messages: the AUV closes on a still ship, in the cone from 1 s."""
    n, dt = 41, 0.05
    auv = [AuvState(seq=k, t_s=k * dt, x_m=2.0 - k * 0.04, y_m=1.0) for k in range(n)]
    ship = [ShipState(seq=k, t_s=k * dt) for k in range(n)]
    link = [
        LinkStatus(seq=k, t_s=k * dt, in_cone=int(k >= 20), link_up=int(k >= 20)) for k in range(n)
    ]
    return RunRecord(
        messages={"auv_truth": auv, "ship_truth": ship, "link": link},
        statuses=statuses,
        pids={},
        wall_s=1.0,
        sim_s=2.0,
        ticks=n,
        router_locator="tcp/127.0.0.1:1",
        retired_statuses=retired,
    )


def test_wrong_statuses_of_any_incarnation_never_crash_the_results() -> None:
    bad = {
        "name": "controller",  # an answer on status/plant that claims another name
        "pid": "abc",
        "published": -5,
        "received": math.nan,
        "faults": "a string",
        "untrusted_by_topic": ["x"],
        "fault_events": "none",
        "watchdog_trips": 99,
        "mpc_failures": "many",
    }
    statuses = {name: good_status(name) for name in SERVICES} | {"plant": bad}
    retired = {"localizer": [{"faults": {"fix": {"sent": "7"}}}, "not even a mapping"]}
    rec = synthetic_record(statuses, retired)
    sc = scenario("nominal", duration_s=2.0)
    doc, _ = metrics_document(sc, rec)
    assert doc["complete"] is True and doc["reason"] == ""
    assert doc["t_a_s"] == pytest.approx(1.0) and math.isfinite(doc["rmse_x_m"])
    u = doc["untrusted"]
    assert u["status/plant"] == 8, doc["status_fields_refused"]  # all but watchdog_trips
    assert u["status/localizer"] == 2
    assert doc["untrusted_total"] == sum(u.values())
    named = {(r["service"], r["field"]) for r in doc["status_fields_refused"]}
    assert {("plant", "faults"), ("plant", "name"), ("localizer", "faults.fix.sent")} <= named
    # The plant's answer claimed to be the controller's: its watchdog trips are not counted.
    assert doc["watchdog_trips"] == 0
    plant = next(s for s in doc["services"] if s["name"] == "plant")
    assert plant["published"] == 0 and plant["pid"] is None
    text = summary_table(doc)
    assert "status fields refused" in text and "plant 8" in text and "plant.pid" in text
    assert check_statuses(rec.statuses, rec.retired_statuses).refusals  # the record unchanged


def test_a_clean_run_document_has_no_new_keys() -> None:
    """Nothing refused: metrics.json is what it was (the behaviour digests pin it)."""
    statuses = {name: good_status(name) for name in SERVICES}
    doc, _ = metrics_document(scenario("nominal", duration_s=2.0), synthetic_record(statuses, {}))
    assert "status_fields_refused" not in doc and "gaps" not in doc
    assert not any(k.startswith("status/") for k in doc["untrusted"])


# -- a device that answers its status with wrong field types -----------------------------------
FAKE_SHIP_MODEM = """
import json, sys, time
import zenoh
from shared.bus import BusConfig, zenoh_config
from shared.protocol import alive_key, status_key
locator, ready = sys.argv[1], sys.argv[2]
s = zenoh.open(zenoh_config(BusConfig(mode="client", connect=(locator,))))
answer = {
    "name": "controller",
    "pid": "not a pid",
    "published": -3,
    "received": True,
    "rejected": 1.5,
    "faults": "a string",
    "untrusted_by_topic": ["tick"],
    "fault_events": {"op": "set"},
    "watchdog_trips": 1000,
    "offload": {"frames_sent": "many", "retransmitted_bytes": float("inf")},
    "peers": "everyone",
}
def on_query(q):
    q.reply(q.key_expr, json.dumps(answer).encode())  # NaN and Infinity as Python writes them
qa = s.declare_queryable(status_key("hil", "auv1", "ship_modem"), on_query)
token = s.liveliness().declare_token(alive_key("hil", "auv1", "ship_modem"))
open(ready, "w").write("ready")
while True:
    time.sleep(0.2)
"""


@pytest.mark.multiproc
def test_an_external_device_with_a_wrong_status_leaves_a_complete_run(
    tmp_path: Path, no_orphans: None
) -> None:
    out = tmp_path / "run"
    log = tmp_path / "hil.log"
    launcher = start_hil(
        "run", "nominal", "--controller", "pd", "--external", "ship_modem",
        "--duration", "10", "--out", str(out), log=log,
    )  # fmt: skip
    dev = None
    try:
        locator = wait_run_json(out, launcher)
        ready = tmp_path / "device.ready"
        with open(tmp_path / "device.log", "wb") as dlog:
            dev = subprocess.Popen(
                [sys.executable, "-c", FAKE_SHIP_MODEM, locator, str(ready)],
                cwd=REPO, stdout=dlog, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            )  # fmt: skip
        deadline = time.monotonic() + 60
        while not ready.exists() and dev.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert ready.exists(), (tmp_path / "device.log").read_text()
        assert launcher.wait(timeout=180) == 0, log.read_text()
    finally:
        stop(launcher)
        if dev is not None:
            stop(dev)
    text = log.read_text()
    assert "Traceback" not in text
    assert "status fields refused" in text and "ship_modem" in text, text
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["complete"] is True, doc["reason"]
    assert doc["t_a_s"] is not None and doc["t_a_s"] < 10.0, doc
    for k in ("rmse_x_m", "rmse_y_m", "rmse_theta_rad"):
        assert math.isfinite(doc[k]), doc
    u = doc["untrusted"]
    refused = {r["field"] for r in doc["status_fields_refused"]}
    assert {r["service"] for r in doc["status_fields_refused"]} == {"ship_modem"}
    assert refused == {
        "name", "pid", "published", "received", "rejected", "faults", "untrusted_by_topic",
        "fault_events", "offload.frames_sent", "offload.retransmitted_bytes", "peers",
    }, refused  # fmt: skip
    assert u["status/ship_modem"] == len(refused)
    assert doc["untrusted_total"] == sum(u.values())
    assert doc["watchdog_trips"] == 0  # the device's claim to be the controller is refused
    sm = next(s for s in doc["services"] if s["name"] == "ship_modem")
    assert sm["external"] is True and sm["published"] == 0
