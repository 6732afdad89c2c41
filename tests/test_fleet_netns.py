"""A fleet across two "hosts" (docs/fleet.md): the router and the harness in a hub network
namespace; vehicles 1-2 in one host namespace, vehicles 3-4 and the shared ship in another,
joined by veth pairs the test makes itself (hil/harness/netns.py), through the Zenoh router.

The harness spawns nothing (``--external auv1,...,ship``: every member is started elsewhere,
as a lab starts them on its own machines), in lockstep. Each host runs its members in one
process (``python -m services.group``) from the config files the harness wrote, with the bus
pointed at the router's address and a listener on the host's own. Every vehicle's loop must
close (each reaches the cone on its own fixes), and the series must be the one a single machine
gives. The namespaces' 10.213.0.0/24 addresses exist only on those veths and are gone when the
test ends, even on failure.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from hil.harness.netns import NetnsLab, unavailable
from hil.harness.scenario import load_scenario
from hil.studies.run import execute
from shared.names import SERVICES
from tests.bringup_util import hil_cmd, wait_run_json
from tests.deploy_util import deployment

pytestmark = pytest.mark.multiproc

DURATION_S = 10.0  # every vehicle of fleet4 is in the cone by 9.1 s
HOSTS = {0: ("auv1", "auv2"), 1: ("fleet", "auv3", "auv4")}


def _members(vehicles: tuple[str, ...]) -> list[str]:
    out = ["ship"] if "fleet" in vehicles else []
    for v in vehicles:
        if v != "fleet":
            out += [f"{s}@{v}" for s in SERVICES if s != "ship"]
    return out


def _wait_configs(config: Path, names: list[str], timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not all((config / f"{n}.json").is_file() for n in names):
        assert time.monotonic() < deadline, f"no config files in {config}"
        time.sleep(0.1)
    time.sleep(0.5)  # the last one is written whole before the harness waits for tokens


def test_fleet_loops_close_across_two_namespaces(tmp_path: Path, no_orphans: None) -> None:
    why = unavailable()
    if why is not None:
        pytest.skip(f"cannot make network namespaces here: {why}")
    out = tmp_path / "run"
    with NetnsLab("f4", 2) as lab:
        router = f"tcp/{lab.hub_addr}:7447"  # a port of the test's own namespace
        with deployment(tmp_path / "logs", router, {}) as dep:
            launcher = dep.start(
                "hil",
                prefix_cmd=lab.prefix(lab.hub),
                cmd=hil_cmd("run", "fleet4", "--external", "auv1,auv2,auv3,auv4,ship",
                            "--clock", "lockstep", "--duration", str(DURATION_S),
                            "--wait", "120", "--listen", router, "--no-secure",
                            "--out", str(out)),
            )  # fmt: skip
            wait_run_json(out, launcher, timeout=120.0)
            every = [n for h in HOSTS.values() for n in _members(h)]
            _wait_configs(out / "config", every)
            for i, vehicles in HOSTS.items():
                members = []
                for name in _members(vehicles):
                    data = json.loads((out / "config" / f"{name}.json").read_text())
                    data["bus"]["connect"] = [router]
                    data["bus"]["listen"] = [f"tcp/{lab.addr(i)}:0"]
                    path = tmp_path / f"host{i}-{name}.json"
                    path.write_text(json.dumps(data))
                    members.append(f"{name}={path}")
                dep.start(
                    f"host{i}",
                    prefix_cmd=lab.prefix(lab.hosts[i]),
                    cmd=[sys.executable, "-m", "services.group", *members],
                )
            deadline = time.monotonic() + 300.0
            while launcher.poll() is None:
                assert time.monotonic() < deadline, dep.logs_tail()
                time.sleep(0.2)
            assert launcher.returncode == 0, dep.logs_tail()
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["complete"], doc["reason"]
    arrivals = {v: b["t_a_s"] for v, b in doc["vehicles"].items()}
    print(f"fleet across namespaces: t_a_s {arrivals}, fleet {doc['fleet']}")
    assert all(t is not None for t in arrivals.values()), arrivals  # every loop closed
    assert doc["fleet"]["min_separation_m"] >= doc["fleet"]["separation_limit_m"]
    # Lockstep: the hosts and the network change nothing in the series.
    local = tmp_path / "local"
    execute(
        replace(load_scenario("fleet4"), duration_s=DURATION_S),
        local,
        progress=False,
        groups=(SERVICES,),
    )
    assert (out / "series.csv").read_bytes() == (local / "series.csv").read_bytes()
