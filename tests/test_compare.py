"""`hil compare`: both laws as real multi-process runs, compare.json, compare.md, figures."""

from __future__ import annotations

import contextlib
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from hil.cli import main
from hil.results.document import METRIC_KEYS
from hil.studies import compare as compare_lib
from tests.conftest import scenario

DURATION_S = 12.0
FIGURES = ("states.png", "xy.png", "link_length.png", "bitrate.png", "pointing.png", "figure.png")
PAPER_NOMINAL = ("1.628", "1.201", "0.860", "5.216", "2.932", "0.658", "0.107", "4.139")
PAPER_DISTURBED = ("2.436", "1.344", "0.889", "5.215", "2.890", "0.682", "0.356")


@dataclass
class Compared:
    rc: int
    out: Path
    stdout: str
    stderr: str


@pytest.fixture(scope="module")
def compared(tmp_path_factory: pytest.TempPathFactory) -> Compared:
    out = tmp_path_factory.mktemp("compare") / "tmp"
    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        rc = main(["compare", "nominal", "--duration", str(DURATION_S), "--out", str(out)])
    return Compared(rc, out, so.getvalue(), se.getvalue())


def test_compare_json_has_both_laws_with_the_metric_keys(
    compared: Compared, no_orphans: None
) -> None:
    assert compared.rc == 0, compared.stderr
    doc = json.loads((compared.out / "compare.json").read_text(encoding="utf-8"))
    assert set(doc) == {"pd", "mpc"}
    for law in ("pd", "mpc"):
        m = doc[law]
        assert set(METRIC_KEYS) | {"mpc_failures"} <= set(m)
        assert m["controller"] == law
        assert m["sim_s"] == DURATION_S
        assert m["t_a_s"] is not None
        # the run's own folder holds the same document and the usual files
        own = json.loads((compared.out / law / "metrics.json").read_text(encoding="utf-8"))
        assert own == m
        for name in ("series.csv", "figure.png", "scenario.json"):
            assert (compared.out / law / name).is_file()
        assert (compared.out / law / "logs" / "controller.log").is_file()
    assert doc["pd"]["seed"] == doc["mpc"]["seed"]
    assert doc["mpc"]["mpc_failures"] == 0


def test_compare_md_has_table_iv_with_the_papers_numbers(
    compared: Compared, no_orphans: None
) -> None:
    assert compared.rc == 0, compared.stderr
    md = (compared.out / "compare.md").read_text(encoding="utf-8")
    doc = json.loads((compared.out / "compare.json").read_text(encoding="utf-8"))
    for head in ("RMSE_x", "RMSE_y", "RMSE_θ", "t_a", "t_b", "restore", "time in cone"):
        assert head in md
    rows = {line.split("|")[1].strip(): line for line in md.splitlines() if line.startswith("| ")}
    paper = [
        c.strip()
        for label in ("PD, paper", "Adaptive MPC, paper")
        for c in rows[label].split("|")[2:6]
    ]
    assert tuple(paper) == PAPER_NOMINAL  # a nominal scenario beside the paper's nominal rows
    for law, label in (("pd", "PD, ours"), ("mpc", "Adaptive MPC, ours")):
        cells = [c.strip() for c in rows[label].split("|")[2:-1]]
        assert cells[0] == f"{doc[law]['rmse_x_m']:.3f}"
        assert cells[3] == f"{doc[law]['t_a_s']:.3f}"
    for name in FIGURES[:-1]:
        assert f"`{name}`" in md


def test_compare_writes_every_figure(compared: Compared, no_orphans: None) -> None:
    assert compared.rc == 0, compared.stderr
    for name in FIGURES:
        data = (compared.out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        assert len(data) > 10_000


def test_compare_reports_progress_and_a_summary(compared: Compared, no_orphans: None) -> None:
    assert "[1/2] PD" in compared.stderr and "[2/2] Adaptive MPC" in compared.stderr
    assert "done in" in compared.stderr
    assert "PD paper" in compared.stdout and "MPC paper" in compared.stdout
    assert "5.216" in compared.stdout and "4.139" in compared.stdout


def test_bad_scenario_is_a_clear_error_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], no_orphans: None
) -> None:
    assert main(["compare", "no-such-scenario", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "hil compare: bad scenario" in err and "no-such-scenario" in err
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nplant:\n  depth_mm: 3.8\n", encoding="utf-8")
    assert main(["compare", str(bad), "--out", str(tmp_path / "y")]) == 2
    assert "plant.depth_mm" in capsys.readouterr().err
    assert main(["compare", "nominal", "--duration", "-1", "--out", str(tmp_path / "z")]) == 2
    assert "duration_s" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "z").exists()


def test_help_explains_the_outputs(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["compare", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for word in ("compare.json", "compare.md", "Table IV", "--duration", "--seed", "--out"):
        assert word in text


def test_disturbance_scenarios_use_the_papers_disturbance_rows() -> None:
    sc = scenario("disturbance")
    assert compare_lib.paper_case(sc) == "disturbance"
    assert compare_lib.paper_case(scenario("nominal")) == "nominal"
    fake: dict[str, dict[str, Any]] = {
        law: {
            "rmse_x_m": 1.0,
            "rmse_y_m": 1.0,
            "rmse_theta_rad": 0.1,
            "t_a_s": 4.0,
            "t_b_s": 4.0,
            "restore_s": 0.0,
            "time_in_cone_frac": 0.95,
        }
        for law in ("pd", "mpc")
    }
    table = compare_lib.table_iv_markdown(sc, fake)
    for number in PAPER_DISTURBED:
        assert number in table
    assert "(disturbances)" in table and "1.628" not in table
