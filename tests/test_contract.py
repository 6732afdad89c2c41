"""docs/protocol.md states the device contract; these tests keep what it says equal to the code.

Numbers are parsed from the page (the table "The contract's numbers", the array table, the
signal model's example amplitude, the track columns, the run.json keys) and compared with the
code's defaults and behaviour; the realtime epoch rule must read the same in every document
that states it.
"""

from __future__ import annotations

import ast
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.bringup.meaning import AcqTolerances, LocTolerances, replay_service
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
