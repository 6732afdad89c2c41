"""``hil models``: derived constants against the paper and DESIGN.md."""

from __future__ import annotations

import argparse
import json

import pytest

from hil.commands import models as models_cmd
from hil.results import models as models_lib

KEYS = {
    "lambert_m",
    "concentrator_gain",
    "d_c_m",
    "h_c_m",
    "cone_radius_m",
    "depth_m",
    "far_field_m",
    "thorp_db_per_km",
    "background_radiance",
    "log10_bitrate_on_axis",
}
LOG10_B = {"3": 9.34, "3.8": 8.83, "5": 8.20, "8": 6.99, "10": 6.34}


def _thorp_hand(f_khz: float) -> float:
    f2 = f_khz**2
    return 0.1 * f2 / (1 + f2) + 40 * f2 / (4100 + f2) + 2.75e-4 * f2 + 0.003  # eq (4)


def _check(c: dict) -> None:
    assert set(c) == KEYS
    assert c["lambert_m"] == pytest.approx(11.14, abs=0.01)
    assert c["concentrator_gain"] == pytest.approx(9.2416, abs=1e-3)
    assert c["d_c_m"] == pytest.approx(7.968, abs=0.01)
    assert c["h_c_m"] == pytest.approx(6.9005, abs=0.005)
    assert c["cone_radius_m"] == pytest.approx(2.194, abs=1e-3)
    assert c["depth_m"] == 3.8
    assert c["far_field_m"] == pytest.approx(0.2667, abs=1e-4)
    assert c["thorp_db_per_km"] == pytest.approx(_thorp_hand(0.1), rel=1e-6)
    assert c["background_radiance"] == pytest.approx(1.50, abs=0.01)
    assert set(c["log10_bitrate_on_axis"]) == set(LOG10_B)
    for d, v in LOG10_B.items():
        assert c["log10_bitrate_on_axis"][d] == pytest.approx(v, abs=0.02)


def test_derived_constants() -> None:
    _check(models_lib.derived_constants())


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="hil")
    sub = parser.add_subparsers(dest="command", required=True)
    models_cmd.add_parser(sub)
    return parser.parse_args(argv)


def test_models_json(capsys: pytest.CaptureFixture[str]) -> None:
    args = _parse(["models", "--json"])
    assert args.func is models_cmd.run
    assert args.func(args) == 0
    out = capsys.readouterr().out
    lines = out.strip().splitlines()
    assert len(lines) == 1
    _check(json.loads(lines[0]))


def test_models_table(capsys: pytest.CaptureFixture[str]) -> None:
    args = _parse(["models"])
    assert models_cmd.run(args) == 0
    out = capsys.readouterr().out
    lines = out.strip().splitlines()
    assert len(lines) == 9 + len(LOG10_B)
    assert any(line.startswith("d_c_m") and " m " in line for line in lines)
    assert "dB/km" in out and "log10(bit/s)" in out
    # Aligned: the value column ends at the same offset on every line.
    first = lines[0].split()
    end = lines[0].index(first[1]) + len(first[1])
    for line in lines:
        value = line.split()[1]
        assert line.index(value, len(line.split()[0])) + len(value) == end
