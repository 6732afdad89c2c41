"""Scenario files and service configs are validated strictly, with file, key and reason."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from hil.harness.scenario import BUILTIN, Scenario, load_scenario
from shared.config import ConfigError, from_mapping, to_mapping
from shared.names import SERVICES


@pytest.mark.parametrize("name", BUILTIN)
def test_builtin_scenarios_load_and_round_trip(name: str) -> None:
    sc = load_scenario(name)
    assert sc.name == name
    assert from_mapping(Scenario, to_mapping(sc)) == sc


def test_disturbance_scenario_is_the_papers_robust_test() -> None:
    sc = load_scenario("disturbance")
    (imp,) = sc.plant.disturbances
    assert (imp.t_s, imp.duration_s, imp.tau_w) == (30.0, 1.0, (350.0, 350.0, 350.0))
    assert sc.disturbance_t_s == 30.0
    assert sc.plant.mass_factor != 1.0 and sc.plant.damping_factor != 1.0
    assert sc.plant.nav_noise.heading_std_deg > 0


def _write(tmp: Path, text: str) -> Path:
    p = tmp / "s.yaml"
    p.write_text(text, encoding="utf-8")
    return p


@pytest.mark.parametrize(
    ("text", "key", "reason"),
    [
        ("duration_s: 10\nbogus: 1\n", "bogus", "unknown key"),
        ("plant:\n  start_x: 1\n", "plant.start_x", "unknown key"),
        ("plant:\n  depth_m: deep\n", "plant.depth_m", "must be a number"),
        ("plant:\n  depth_m: -3\n", "plant", "depth_m: must be in"),
        ("controller:\n  law: lqr\n", "controller.law", "must be one of"),
        ("ship:\n  path:\n    control_points_m: [[0, 0], [1]]\n", "ship.path.control_points_m[1]",
         "must have 2 items"),
        ("acquisition:\n  channel:\n    n_samples: 400\n", "dt_s", "must equal one buffer"),
        ("seed: -1\n", "seed", "must be >= 0"),
        ("duration_s: true\n", "duration_s", "must be a number"),
    ],
)
def test_bad_scenarios_name_file_key_and_reason(tmp_path: Path, text: str, key: str,
                                                reason: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_scenario(str(path))
    msg = str(info.value)
    assert str(path) in msg and key in msg and reason in msg, msg


def test_missing_and_unknown_scenario() -> None:
    with pytest.raises(ConfigError, match="file not found"):
        load_scenario("/nonexistent/x.yaml")
    with pytest.raises(ConfigError, match="not a built-in scenario"):
        load_scenario("nominall")


def test_cli_reports_bad_scenario_and_exits_2(tmp_path: Path) -> None:
    path = _write(tmp_path, "plant:\n  depth_m: -3\n")
    proc = subprocess.run([sys.executable, "-m", "hil", "run", str(path)], capture_output=True,
                          text=True, timeout=60, check=False)
    assert proc.returncode == 2
    assert "bad scenario" in proc.stderr and "depth_m" in proc.stderr


def test_service_refuses_bad_config_at_startup(tmp_path: Path) -> None:
    cfg = tmp_path / "c.json"
    cfg.write_text('{"service": {"watchdog_s": -1}}', encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "services.controller", "--config", str(cfg)],
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 2
    assert "configuration error" in proc.stderr and "watchdog_s" in proc.stderr
    cfg.write_text('{"servic": {}}', encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "services.controller", "--config", str(cfg)],
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 2 and "servic" in proc.stderr and "unknown section" in proc.stderr


def test_service_help_explains() -> None:
    proc = subprocess.run([sys.executable, "-m", "services.plant", "--help"],
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0
    assert "HIL_CONNECT" in proc.stdout and "--config" in proc.stdout


def test_compose_file_names_existing_services() -> None:
    import shutil

    import yaml

    root = Path(__file__).parents[1]
    data = yaml.safe_load((root / "compose.yaml").read_text(encoding="utf-8"))
    services = {n: s for n, s in data["services"].items() if n != "zenoh"}
    assert "eclipse/zenoh" in data["services"]["zenoh"]["image"]
    for name, svc in services.items():
        module = svc["command"][0]
        assert module == f"services.{name}"
        assert (root / "services" / name / "__main__.py").exists()
    assert set(services) == {"clock", *SERVICES}  # every service and the realtime clock master
    env = data["x-service"]["environment"]
    assert env["HIL_CLOCK"] == "realtime" and "HIL_START" not in env  # t = 0 from the master
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose is not installed (CI installs Debian's docker-compose)")
    proc = subprocess.run([exe, "-f", str(root / "compose.yaml"), "config"], capture_output=True,
                          text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr


def test_cli_reports_bad_override_and_exits_2() -> None:
    proc = subprocess.run([sys.executable, "-m", "hil", "run", "nominal", "--duration", "-1"],
                          capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 2
    assert "bad option" in proc.stderr and "duration_s" in proc.stderr
    assert "Traceback" not in proc.stderr
