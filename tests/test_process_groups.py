"""Process groups (shared/group.py, `hil run --group`): several services in one process.

The grouped layouts give the same series.csv, byte for byte, as one process per service for
the same seed (with the fault layer at work), and the messages inside a group still reach
Zenoh for the recorder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from hil.harness.launcher import run_scenario
from hil.harness.options import RunError, RunOptions
from hil.harness.scenario import Scenario, apply_cli, load_scenario, normalize_groups
from hil.observe.mcap import read_mcap
from hil.studies.run import execute
from shared.config import ConfigError, from_mapping
from shared.group import GroupLock, LocalLinks
from shared.names import SERVICES


def test_normalize_groups() -> None:
    assert normalize_groups([["controller", "localizer", "acquisition"]]) == (
        ("acquisition", "localizer", "controller"),
    )
    assert normalize_groups([["all"]]) == (SERVICES,)
    assert normalize_groups([["ship"], ["plant", "modem"]]) == (("plant", "modem"),)
    with pytest.raises(ValueError, match="unknown service sonar"):
        normalize_groups([["ship", "sonar"]])
    with pytest.raises(ValueError, match="plant in more than one group"):
        normalize_groups([["ship", "plant"], ["plant", "modem"]])


def test_scenario_processes_section_is_validated() -> None:
    sc = from_mapping(Scenario, {"processes": {"groups": [["localizer", "controller"]]}}, "x.yaml")
    assert sc.processes.groups == (("localizer", "controller"),)
    with pytest.raises(ConfigError, match="processes"):
        from_mapping(Scenario, {"processes": {"groups": [["localizer", "radar"]]}}, "x.yaml")
    with pytest.raises(ConfigError, match=r"processes\.cores"):
        from_mapping(Scenario, {"processes": {"cores": 2}}, "x.yaml")


def test_group_lock_delivers_after_the_step_in_publishing_order() -> None:
    links = LocalLinks(["k/a", "k/b"])
    lock = GroupLock(links)
    seen: list[str] = []
    busy = {"x": False}

    def reader_x(tag: str, payload: bytes) -> None:  # as Runner._deliver: takes the lock
        with lock:
            assert not busy["x"], "x re-entered inside its own step"
            seen.append(f"x:{payload.decode()}")

    def reader_y(tag: str, payload: bytes) -> None:
        with lock:
            seen.append(f"y:{payload.decode()}")
            links.send("k/b", b"reply")  # y publishes back to x from its handler

    links.add_reader("k/a", "a", reader_y)
    links.add_reader("k/b", "b", reader_x)
    with lock:  # x steps and publishes twice
        busy["x"] = True
        links.send("k/a", b"1")
        links.send("k/a", b"2")
        assert seen == []  # nothing is handed over inside the step
        busy["x"] = False
    assert seen == ["y:1", "y:2", "x:reply", "x:reply"]
    assert links.delivered == 4


def test_groups_conflicting_with_service_faults_or_external_are_refused(tmp_path: Path) -> None:
    sc = load_scenario("faults_restart")
    faulted = sorted(sc.faults.services)
    assert faulted
    other = "modem" if faulted[0] != "modem" else "ship"
    opts = RunOptions(out_dir=tmp_path, groups=((faulted[0], other),))
    with pytest.raises(RunError, match="needs a process of its own"):
        run_scenario(sc, opts)
    opts = RunOptions(
        out_dir=tmp_path, external=("localizer",), groups=(("localizer", "controller"),)
    )
    with pytest.raises(RunError, match="both external and in a group"):
        run_scenario(load_scenario("nominal"), opts)


@pytest.mark.multiproc
def test_grouped_layouts_give_byte_identical_series(tmp_path: Path, no_orphans: None) -> None:
    # faults_drop: the fault layer drops 30 % of the buffers, seeded per service.
    sc = apply_cli(load_scenario("faults_drop"), "pd", "lockstep", 3, 4.0)
    layouts: dict[str, tuple[tuple[str, ...], ...]] = {
        "separate": (),
        "grouped": (("acquisition", "localizer", "controller"),),
        "all": (SERVICES,),
    }
    series: dict[str, bytes] = {}
    docs: dict[str, dict[str, Any]] = {}
    for name, groups in layouts.items():
        out = tmp_path / name
        rec = out / "run.mcap" if name == "grouped" else None
        doc = execute(sc, out, progress=False, groups=groups, record=rec)
        series[name] = (out / "series.csv").read_bytes()
        docs[name] = doc
        pids = {s["name"]: s["pid"] for s in doc["services"]}
        assert len(set(pids.values())) == len(SERVICES) - sum(len(g) - 1 for g in groups), pids
        dropped = doc["faults"]["buffer"]["dropped"]
        assert dropped > 0, doc["faults"]
    assert series["grouped"] == series["separate"]
    assert series["all"] == series["separate"]
    assert len(series["separate"].splitlines()) > 50
    # In-group messages still go over Zenoh to whoever subscribes: here the recorder.
    # In-group messages still go over Zenoh to whoever subscribes: here the recorder has every
    # buffer the (grouped) acquisition put and every fix the (grouped) localizer put.
    recording = read_mcap(tmp_path / "grouped" / "run.mcap")
    counts = docs["grouped"]["faults"]
    assert len(recording.by_suffix("acq/buffer")) == counts["buffer"]["put"] > 0
    assert len(recording.by_suffix("loc/fix")) == counts["fix"]["put"] > 0


def test_run_refuses_bad_groups_and_prefix_before_starting(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from hil.cli import main

    assert main(["run", "nominal", "--group", "localizer,sonar"]) == 2
    assert "--group: unknown service sonar" in capsys.readouterr().err
    assert main(["run", "nominal", "--group", "all", "--group", "ship,plant"]) == 2
    assert "in more than one group" in capsys.readouterr().err
    assert main(["run", "nominal", "--prefix", "a/b"]) == 2
    assert "--prefix" in capsys.readouterr().err
    assert main(["sweep", "nominal", "--set", "seed=1", "--group", "radar"]) == 2
    assert "unknown service radar" in capsys.readouterr().err


def test_group_entry_point_refuses_bad_arguments(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from hil.harness.dones import SERVICE_CLASSES
    from shared.group import group_main

    assert group_main(SERVICE_CLASSES, ["localizer"]) == 2
    assert "expected NAME=CONFIG" in capsys.readouterr().err
    assert group_main(SERVICE_CLASSES, ["sonar=x.json"]) == 2
    assert "unknown service sonar" in capsys.readouterr().err
    bad = tmp_path / "localizer.json"
    bad.write_text('{"service": {"no_such_key": 1}}', encoding="utf-8")
    assert group_main(SERVICE_CLASSES, [f"localizer={bad}"]) == 2
    err = capsys.readouterr().err
    assert "localizer.json" in err and "no_such_key" in err
    assert group_main(SERVICE_CLASSES, [f"localizer={tmp_path / 'missing.json'}"]) == 2
    assert "missing.json" in capsys.readouterr().err
