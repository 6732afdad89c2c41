"""The adaptive MPC in the distributed loop: six processes over Zenoh on loopback, lockstep.

Each run is a real `hil run` (launcher, router, services as processes) of a built-in scenario,
shortened where the claim allows it: 12 s for cone arrival (both laws arrive within about
5 s from the paper's start), 25 s for the disturbance with the impulse moved to 12 s (the AUV
has settled over the ship by then). Seeded; lockstep runs are bit-for-bit reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.harness.launcher import run_scenario
from hil.harness.options import RunOptions
from hil.harness.run_record import RunRecord
from hil.harness.scenario import Scenario, builtin_path, load_scenario
from hil.results.document import metrics_document
from hil.results.series import Series
from services.controller.service import ControllerConfig
from shared.protocol import ControlMode
from tests.conftest import scenario

ARRIVAL_S = 12.0
DISTURBANCE_RUN_S = 25.0
IMPULSE_AT_S = 12.0
SEED = 1


@dataclass
class Run:
    sc: Scenario
    rec: RunRecord
    doc: dict[str, Any]
    series: Series


def run(sc: Scenario, out: Path) -> Run:
    rec = run_scenario(sc, RunOptions(out_dir=out, progress=False))
    doc, series = metrics_document(sc, rec)
    return Run(sc, rec, doc, series)


def with_law(sc: Scenario, law: str, **ctrl: Any) -> Scenario:
    cfg: ControllerConfig = replace(sc.controller, law=law, **ctrl)  # type: ignore[arg-type]
    return replace(sc, controller=cfg)


@pytest.fixture(scope="module")
def nominal(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Run]:
    """`nominal` from the paper's start, 12 s, with each law, same seed."""
    base = scenario("nominal", duration_s=ARRIVAL_S, seed=SEED)
    root = tmp_path_factory.mktemp("nominal")
    return {law: run(with_law(base, law), root / law) for law in ("pd", "mpc")}


@pytest.fixture(scope="module")
def disturbed_mpc(tmp_path_factory: pytest.TempPathFactory) -> Run:
    """`disturbance` with the MPC, 25 s, the 1 s impulse moved from 30 s to 12 s."""
    base = scenario("disturbance", duration_s=DISTURBANCE_RUN_S, seed=SEED)
    impulses = tuple(replace(d, t_s=IMPULSE_AT_S) for d in base.plant.disturbances)
    sc = with_law(replace(base, plant=replace(base.plant, disturbances=impulses)), "mpc")
    assert sc.disturbance_t_s == IMPULSE_AT_S
    return run(sc, tmp_path_factory.mktemp("disturbance") / "mpc")


def thrust_commands(r: Run) -> tuple[np.ndarray, np.ndarray]:
    """Every command the controller put on the wire, in order: (tau (n, 3), mode (n,))."""
    msgs = sorted(r.rec.messages["thrust"], key=lambda m: m.seq)
    assert len(msgs) == r.rec.statuses["controller"]["commands"]  # none lost by the recorder
    tau = np.array([[m.tau_surge_n, m.tau_sway_n, m.tau_yaw_nm] for m in msgs])
    return tau, np.array([m.mode for m in msgs])


def horizontal_offset(s: Series) -> np.ndarray:
    return np.asarray(np.hypot(s["ship_x_m"] - s["auv_x_m"], s["ship_y_m"] - s["auv_y_m"]))


def assert_within_bounds(r: Run) -> None:
    cfg = r.sc.controller.mpc
    u_max, du_max = np.array(cfg.u_max), np.array(cfg.du_max)
    tau, mode = thrust_commands(r)
    assert len(tau) > 100
    # Only MPC steps (never SAFE braking), so consecutive commands are consecutive solves.
    assert set(mode.tolist()) <= {int(ControlMode.MPC), int(ControlMode.MPC_FALLBACK)}
    assert np.all(np.abs(tau) <= u_max * (1 + 1e-12))
    # The controller starts from zero thrust: the first command is a step from zero, too.
    du = np.diff(np.vstack([np.zeros(3), tau]), axis=0)
    assert np.all(np.abs(du) <= du_max * (1 + 1e-9))
    # The bounds are active in these runs (so the test would see a missing clip).
    assert np.any(np.isclose(np.abs(tau[:, :2]), u_max[:2]))
    assert np.any(np.isclose(np.abs(du[:, :2]), du_max[:2]))
    # The logged series (series.csv columns tau_*) hold the same bounded commands.
    logged = np.column_stack([r.series[c] for c in ("tau_surge_n", "tau_sway_n", "tau_yaw_nm")])
    assert np.all(np.abs(logged) <= u_max * (1 + 1e-12))


def test_mpc_commands_respect_thrust_and_rate_bounds(
    nominal: dict[str, Run], disturbed_mpc: Run, no_orphans: None
) -> None:
    assert_within_bounds(nominal["mpc"])
    assert_within_bounds(disturbed_mpc)


def test_mpc_reaches_the_cone_no_later_than_pd(nominal: dict[str, Run], no_orphans: None) -> None:
    pd_run, mpc_run = nominal["pd"], nominal["mpc"]
    for r in (pd_run, mpc_run):
        assert r.doc["seed"] == SEED
        # the paper's start (Section IV-B): AUV at [5, -5, 0], ship at the origin
        s = r.series
        assert s["auv_x_m"][0] == pytest.approx(5.0, abs=1e-6)
        assert s["auv_y_m"][0] == pytest.approx(-5.0, abs=1e-6)
        assert s["ship_x_m"][0] == pytest.approx(0.0, abs=1e-6)
        assert r.doc["t_a_s"] is not None
    assert mpc_run.doc["controller"] == "mpc" and pd_run.doc["controller"] == "pd"
    assert mpc_run.doc["t_a_s"] <= pd_run.doc["t_a_s"]
    assert mpc_run.doc["mpc_failures"] == 0


def test_mpc_restores_the_link_after_the_impulse_and_stays(
    disturbed_mpc: Run, no_orphans: None
) -> None:
    r = disturbed_mpc
    s, t_d = r.series, IMPULSE_AT_S
    t = s.t
    inside = s["in_cone"] > 0.5
    off = horizontal_offset(s)
    # the impulse did push the vehicle: its offset after it is well above the settled one
    assert off[(t >= t_d) & (t < t_d + 4.0)].max() > 3.0 * off[(t >= t_d - 3.0) & (t < t_d)].max()
    restore = r.doc["restore_s"]
    assert restore is not None
    out_after = np.flatnonzero((t >= t_d) & ~inside)
    back_for_good = t_d if out_after.size == 0 else t[out_after[0]] + restore
    assert np.all(inside[t >= back_for_good - 1e-9])
    assert r.doc["t_b_s"] is not None and r.doc["t_b_s"] <= back_for_good + 1e-9
    assert r.doc["mpc_failures"] == 0


def test_forced_solver_failure_takes_the_clipped_pd_fallback(
    tmp_path: Path, no_orphans: None
) -> None:
    # The iteration cap set through the scenario file, as a user would.
    nominal_yaml = builtin_path("nominal").read_text(encoding="utf-8")
    yaml_text = nominal_yaml.replace(
        "controller:\n  law: pd\n", "controller:\n  law: mpc\n  mpc:\n    max_iter: 1\n"
    )
    assert "max_iter: 1" in yaml_text, "nominal.yaml's controller section changed shape"
    path = tmp_path / "mpc_max_iter_1.yaml"
    path.write_text(yaml_text, encoding="utf-8")
    sc = replace(load_scenario(str(path)), duration_s=ARRIVAL_S, seed=SEED)
    assert sc.controller.law == "mpc" and sc.controller.mpc.max_iter == 1
    r = run(sc, tmp_path / "run")
    # counted, in metrics.json and on the wire
    _, mode = thrust_commands(r)
    n_fallback = int(np.count_nonzero(mode == int(ControlMode.MPC_FALLBACK)))
    assert r.doc["mpc_failures"] > 0
    assert r.doc["mpc_failures"] == n_fallback
    # the run went on to the end, every tick
    assert r.rec.ticks == round(ARRIVAL_S / sc.dt_s) + 1
    assert r.series.t[-1] == pytest.approx(ARRIVAL_S)
    # and the vehicle stayed under control: the fallback commands keep the bounds and still
    # bring it into the cone
    assert_within_bounds(r)
    assert r.doc["t_a_s"] is not None
    assert horizontal_offset(r.series)[-1] < horizontal_offset(r.series)[0]
    # failures do not rebuild the QP
    assert r.rec.statuses["controller"]["mpc_setups"] == 1


def test_qp_sparsity_pattern_is_built_once_per_run(
    nominal: dict[str, Run], disturbed_mpc: Run, no_orphans: None
) -> None:
    for r in (nominal["mpc"], disturbed_mpc):
        st = r.rec.statuses["controller"]
        assert st["commands"] > 100  # hundreds of re-linearised solves ...
        assert st["mpc_setups"] == 1  # ... on one OSQP setup
    assert "mpc_setups" not in nominal["pd"].rec.statuses["controller"]
