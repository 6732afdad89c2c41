"""docs/protocol.md and docs/contracts/ state the device contract; these tests keep what they
say equal to the code.

Numbers are parsed from the pages (protocol.md's table "The contract's numbers", the array
table, the signal model's example amplitude, the track columns, the run.json keys; each
contract page's "Numbers" table) and compared with the code's defaults, constants and the
tolerances of ``hil check``; each contract page has the sections a device needs and documents
every status field its service answers, with the type the harness checks; the realtime epoch
rule must read the same in every document that states it.
"""

from __future__ import annotations

import ast
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.bringup.acq_meaning import AcqTolerances
from hil.bringup.meaning import LocTolerances
from hil.bringup.twin import replay_service
from hil.harness.scenario import Scenario
from services.acquisition.core import (
    DEFAULT_HYDROPHONES_M,
    AcousticChannelConfig,
    received_amplitude,
)
from services.acquisition.service import AcquisitionConfig
from services.localizer.core import LocalizerConfig
from services.localizer.service import LocalizerServiceConfig
from services.plant.service import PlantConfig, PlantService
from services.ship.service import ShipConfig, ShipService
from shared.protocol import AuvState, ShipState, ThrustCommand
from shared.runtime import RuntimeConfig

REPO = Path(__file__).resolve().parent.parent
PAGE = (REPO / "docs" / "protocol.md").read_text(encoding="utf-8")

CLASSES: dict[str, Any] = {
    c.__name__: c
    for c in (
        AcousticChannelConfig,
        AcquisitionConfig,
        ShipConfig,
        PlantConfig,
        LocalizerConfig,
        LocalizerServiceConfig,
        Scenario,
        AcqTolerances,
        LocTolerances,
    )
}


def section(title: str) -> str:
    """The text of the section headed ``title`` (any level) up to the next heading."""
    m = re.search(rf"^#+ {re.escape(title)}\n(.*?)(?=^#+ |\Z)", PAGE, re.M | re.S)
    assert m, f"docs/protocol.md has no section {title!r}"
    return m.group(1)


def table_rows(text: str) -> list[list[str]]:
    rows = []
    for line in text.splitlines():
        if line.startswith("|") and not line.startswith("|---"):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return rows[1:]  # without the header row


def numbers_table() -> list[tuple[str, float, str]]:
    out = []
    for quantity, value, _unit, code in table_rows(section("The contract's numbers")):
        out.append((quantity, float(value), code.strip("`")))
    return out


def test_the_numbers_table_is_there_and_complete() -> None:
    rows = numbers_table()
    assert len(rows) >= 25
    codes = {c for _, _, c in rows}
    for must in (
        "AcousticChannelConfig.sound_speed_mps",
        "AcousticChannelConfig.snr_db",
        "AcousticChannelConfig.gain_counts_per_unit",
        "ShipConfig.beacon_freq_hz",
        "LocalizerConfig.min_snr_db",
    ):
        assert must in codes


@pytest.mark.parametrize("quantity,value,code", numbers_table())
def test_every_number_on_the_page_is_the_codes(quantity: str, value: float, code: str) -> None:
    cls_name, attr = code.split(".")
    obj = CLASSES[cls_name]()
    actual = float(getattr(obj, attr))
    assert math.isclose(actual, value, rel_tol=1e-9, abs_tol=1e-12), (
        f"docs/protocol.md says {quantity} = {value}, the code ({code}) has {actual}"
    )


def test_array_geometry_table_is_the_emulated_array() -> None:
    rows = table_rows(section("Array geometry and channel order"))
    assert [int(r[0]) for r in rows] == [1, 2, 3, 4]
    assert [r[1] for r in rows] == ["aft", "forward", "port", "starboard"]
    positions = np.array([[float(v) for v in r[2:5]] for r in rows])
    np.testing.assert_array_equal(positions, np.array(DEFAULT_HYDROPHONES_M))
    loc = LocalizerConfig()
    assert math.dist(positions[0], positions[1]) == loc.baseline_12_m
    assert math.dist(positions[2], positions[3]) == loc.baseline_34_m


def test_signal_model_example_amplitude() -> None:
    m = re.search(
        r"about ([0-9.]+) at ([0-9.]+) m",
        section("The signal model (what the emulated channel puts in each sample)"),
    )
    assert m
    amp, d = float(m.group(1)), float(m.group(2))
    ch, ship = AcousticChannelConfig(), ShipConfig()
    got = received_amplitude(ship.beacon_amplitude, d, ship.beacon_freq_hz, ch.spreading_kappa)
    assert abs(float(got) - amp) < 0.005
    assert abs(float(got) - d ** (-ch.spreading_kappa / 2)) < 1e-3  # "falls as d^(-kappa/2)"


def _columns(message: str) -> list[str]:
    m = re.search(rf"`{message}.track` columns: ((?:`[a-z_]+`(?:, )?)+)", section("Track columns"))
    assert m, f"no column list for {message}.track"
    return re.findall(r"`([a-z_]+)`", m.group(1))


def test_track_columns_name_what_the_services_put_there() -> None:
    rt = RuntimeConfig(clock="lockstep", dt_s=0.05, seed=3)
    times = [0.05 * k for k in range(6)]
    thrust = [
        ThrustCommand(seq=i + 1, t_s=t, tau_surge_n=200.0, tau_yaw_nm=30.0)
        for i, t in enumerate(times)
    ]
    plant = [
        m for _, m in replay_service(PlantService, PlantConfig(), {"thrust": thrust}, times, rt)
    ]
    ship = [m for _, m in replay_service(ShipService, ShipConfig(), {}, times, rt)]
    auvs = [m for m in plant if isinstance(m, AuvState)]
    ships = [m for m in ship if isinstance(m, ShipState)]
    assert len(auvs) >= 5 and len(ships) >= 5
    cols = _columns("AuvState")
    assert len(cols) == auvs[-1].track.shape[1]
    for msg in auvs[1:]:
        row = dict(zip(cols, msg.track[-1], strict=True))
        assert row.pop("t_s") == msg.t_s
        for name, v in row.items():
            assert v == getattr(msg, name), name
    cols = _columns("ShipState")
    assert len(cols) == ships[-1].track.shape[1]
    for ship_msg in ships[1:]:
        row = dict(zip(cols, ship_msg.track[-1], strict=True))
        assert math.isclose(row.pop("t_s"), ship_msg.t_s, abs_tol=1e-9)
        for name, v in row.items():
            assert math.isclose(v, getattr(ship_msg, name), abs_tol=1e-9), name


def _launcher_run_json_keys() -> set[str]:
    tree = ast.parse((REPO / "hil" / "harness" / "launcher.py").read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id == "dump_json"
            and "run.json" in ast.unparse(node.args[0])
            and isinstance(node.args[1], ast.Dict)
        ):
            return {str(k.value) for k in node.args[1].keys if isinstance(k, ast.Constant)}
    raise AssertionError("hil/harness/launcher.py writes no run.json dict")


def test_run_json_keys_are_documented() -> None:
    documented = {r[0].strip("`") for r in table_rows(section("`OUT/run.json`"))}
    assert documented == _launcher_run_json_keys()


EPOCH_DOCS = ("docs/protocol.md", "docs/architecture.md", "docs/bringup.md")


def _norm(text: str) -> str:
    return " ".join(text.split())


def test_one_realtime_epoch_rule_in_the_same_words_everywhere() -> None:
    m = re.search(r"^Realtime epoch rule: .*?$", PAGE, re.M)
    assert m, "docs/protocol.md states no realtime epoch rule"
    rule = _norm(m.group(0))
    assert "smallest estimate" in rule
    for doc in EPOCH_DOCS:
        text = _norm((REPO / doc).read_text(encoding="utf-8"))
        assert rule in text, f"{doc} does not state the realtime epoch rule in the same words"
    # ... and nothing else that contradicts it (the old "first tick only" wording).
    for doc in EPOCH_DOCS:
        text = (REPO / doc).read_text(encoding="utf-8")
        assert "except the first, which marks t = 0" not in text, doc
        assert "Take the first beacon as your epoch" not in text, doc


def test_done_rule_tick_zero_needs_one() -> None:
    text = _norm(section("Lockstep: ticks and Dones"))
    assert "tick 0 included" in text
    assert "`seq` = k and `t_s` = t_k" in text


# ---------------------------------------------------------------------------------------------
# docs/contracts/: one page per service a device may replace

CONTRACTS = REPO / "docs" / "contracts"
CONTRACT_SERVICES = ("acquisition", "plant", "localizer", "controller", "modem", "ship")
CONTRACT_SECTIONS = (
    "Inputs",
    "Outputs",
    "Header time and sequence",
    "Limits",
    "Status fields",
    "Numbers",
)
"""Every page has these sections, and a section on tick 0, the end and a missing input, on its
model, and on what ``hil check NAME`` verifies."""


def _page(name: str) -> str:
    return (CONTRACTS / f"{name}.md").read_text(encoding="utf-8")


def _sections(text: str) -> dict[str, str]:
    parts = re.split(r"^#{2,3} (.+)$", text, flags=re.M)
    return {parts[i].strip(): parts[i + 1] for i in range(1, len(parts) - 1, 2)}


def _table(text: str) -> tuple[list[str], list[list[str]]]:
    lines = [ln for ln in text.splitlines() if ln.startswith("|") and not ln.startswith("|---")]
    rows = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in lines]
    return rows[0], rows[1:]


def test_the_contracts_are_indexed_and_linked() -> None:
    index = (CONTRACTS / "README.md").read_text(encoding="utf-8")
    for name in CONTRACT_SERVICES:
        assert f"]({name}.md)" in index, f"docs/contracts/README.md does not link {name}.md"
    for doc in ("docs/protocol.md", "docs/bringup.md"):
        text = (REPO / doc).read_text(encoding="utf-8")
        assert "contracts/README.md" in text, f"{doc} does not link docs/contracts/README.md"


@pytest.mark.parametrize("name", CONTRACT_SERVICES)
def test_every_contract_page_has_its_sections(name: str) -> None:
    secs = _sections(_page(name))
    for must in CONTRACT_SECTIONS:
        assert must in secs, f"docs/contracts/{name}.md has no section {must!r}"
    assert any("tick 0" in t.lower() for t in secs), f"{name}: no section on tick 0"
    assert any(t.startswith("The model") for t in secs), name
    assert f"What `hil check {name}` verifies" in secs, name
    timing = secs.get("Timing", "") + secs["Outputs"]
    assert "Lockstep" in timing and "Realtime" in timing, f"{name}: timing in both clocks"


# The names a "Numbers" table may start a code reference with.
def _code_names() -> dict[str, Any]:
    from hil.bringup import acq_meaning, ctrl_meaning, meaning, twin
    from services.controller.service import ControllerConfig, ControllerService
    from services.localizer.kalman import KalmanConfig
    from services.modem.core import OpticalLinkConfig
    from services.modem.offload import OffloadConfig
    from services.modem.service import ModemConfig
    from services.plant.service import NavNoise
    from services.ship.core import BezierPathConfig
    from shared import bus, plausibility, protocol, runtime
    from shared.bus import BusConfig
    from shared.vehicle import VehicleParams

    instances = (
        AcousticChannelConfig, AcquisitionConfig, ShipConfig, PlantConfig, LocalizerConfig,
        LocalizerServiceConfig, Scenario, AcqTolerances, LocTolerances,
        ctrl_meaning.CtrlTolerances, ControllerConfig, KalmanConfig, VehicleParams, NavNoise,
        OpticalLinkConfig, ModemConfig, OffloadConfig, BezierPathConfig, BusConfig,
    )  # fmt: skip
    names: dict[str, Any] = {c.__name__: c() for c in instances}
    names.update({c.__name__: c for c in (PlantService, ControllerService, ShipService)})
    names.update(
        plausibility=plausibility, runtime=runtime, bus=bus, protocol=protocol,
        TOPICS=protocol.TOPICS, PLANT_FIELDS=meaning.PLANT_FIELDS,
        MODEM_FIELDS=meaning.MODEM_FIELDS, CONTROLLER_FIELDS=ctrl_meaning.CONTROLLER_FIELDS,
        REALTIME_RMS_FACTOR=twin.REALTIME_RMS_FACTOR, acq_meaning=acq_meaning,
    )  # fmt: skip
    return names


_REF = re.compile(r'^([A-Za-z_]\w*)((?:\.\w+|\[\d+\]|\["\w+"\])*)$')


def _resolve(ref: str, names: dict[str, Any]) -> Any:
    """``Class.attr[0].sub``, ``TOPICS["buffer"].rate_hz``, ``module.CONST``: the value."""
    m = _REF.match(ref)
    assert m, f"not a code reference: {ref!r}"
    obj = names[m.group(1)]
    for step in re.findall(r'\.\w+|\[\d+\]|\["\w+"\]', m.group(2)):
        if step.startswith("."):
            obj = getattr(obj, step[1:])
        elif step.startswith('["'):
            obj = obj[step[2:-2]]
        else:
            obj = obj[int(step[1:-1])]
    return obj


def contract_numbers() -> list[tuple[str, str, str, str]]:
    out = []
    for name in ("README", *CONTRACT_SERVICES):
        header, rows = _table(_sections(_page(name))["Numbers"])
        assert header == ["key", "value", "unit", "in the code"], (name, header)
        for key, value, _unit, code in rows:
            out.append((name, key, value, code.strip("`")))
    return out


def test_every_contract_page_has_numbers() -> None:
    rows = contract_numbers()
    per_page = {p for p, *_ in rows}
    assert per_page == {"README", *CONTRACT_SERVICES}
    codes = {c for *_, c in rows}
    for must in (
        "ControllerConfig.pd.kp[0]",
        "ControllerConfig.tau_max[2]",
        "ControllerConfig.watchdog_s",
        "AcqTolerances.bias_sigma",
        "LocTolerances.spread_sigma",
        "CtrlTolerances.min_answered",
        "AcquisitionConfig.realtime_lag_s",
        "BusConfig.lease_s",
    ):
        assert must in codes, must


@pytest.mark.parametrize("page,key,value,code", contract_numbers())
def test_every_number_in_the_contracts_is_the_codes(
    page: str, key: str, value: str, code: str
) -> None:
    actual = _resolve(code, _code_names())
    where = f"docs/contracts/{page}.md says {key} = {value}, the code ({code}) has {actual!r}"
    if isinstance(actual, (bool, str)):
        assert str(actual).lower() == value.lower(), where
        return
    assert math.isclose(float(actual), float(value), rel_tol=1e-9, abs_tol=1e-12), where


class _Silent:
    """Outputs that keep nothing (a service built to ask its status)."""

    def publish(self, topic: str, msg: Any) -> Any:
        return msg


def _status_rows(name: str) -> dict[str, str]:
    """field -> its type cell, from the page's status table (several fields may share a row)."""
    section = _sections(_page(name))["Status fields"]
    if "|" not in section:
        return {}  # no fields of its own
    header, rows = _table(section)
    fi, ti = header.index("field"), header.index("type")
    out = {}
    for row in rows:
        for field in re.findall(r"`(\w+)`", row[fi]):
            out[field] = row[ti]
    return out


@pytest.mark.parametrize("name", [*CONTRACT_SERVICES, "ship_modem"])
def test_every_status_field_is_documented_with_its_type(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from hil.harness.scenario import service_config
    from hil.harness.status import STATUS_FIELDS, amount, count, integer, number, text
    from services.registry import service_class

    monkeypatch.setenv("HIL_TRACE", "1")  # the trace fields too
    cls = service_class(name)
    svc = cls(service_config(Scenario(), name), RuntimeConfig(), _Silent())  # type: ignore[arg-type]
    page = "modem" if name == "ship_modem" else name
    documented = _status_rows(page)
    scalar = {id(count): "count", id(integer): "integer", id(number): "number",
              id(amount): "amount", id(text): "text"}  # fmt: skip
    for field in svc.status():
        assert field in documented, f"docs/contracts/{page}.md: status field {field!r} missing"
        cell = documented[field]
        if field in STATUS_FIELDS:
            assert "(its own)" not in cell, f"{page}: {field} is read by the harness"
            kind = scalar.get(id(STATUS_FIELDS[field]))
            if kind is not None:
                assert cell.startswith(kind), f"{page}: {field} is a {kind}, the page: {cell}"
        else:
            assert "(its own)" in cell, f"{page}: {field} is not read by the harness: (its own)"


def test_the_common_status_fields_are_documented() -> None:
    from hil.harness.status import STATUS_FIELDS
    from shared.bus import Counters

    common = _status_rows("README")
    answered = set(Counters().snapshot("x")) | {
        "zid", "peers", "tick", "clock", "cpu_s", "step_cpu_s", "steps", "epoch_monotonic",
        "t_now_s",
        "faults", "fault_events",
    }  # fmt: skip
    assert answered <= set(common), answered - set(common)
    everywhere = set(common)
    for name in CONTRACT_SERVICES:
        everywhere |= set(_status_rows(name))
    assert set(STATUS_FIELDS) <= everywhere, set(STATUS_FIELDS) - everywhere
