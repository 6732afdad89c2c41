"""Any start order works: router, clock master and services started the way compose does.

Each piece is its own process with compose.yaml's environment (client mode, realtime clock,
no self-chosen t = 0); the router listens on a Unix socket in the test's folder (the part
zenohd plays in compose, and no port to guess). The pieces start in seeded shuffled orders
with delays, services before the router included: a client whose router is not up retries,
every service waits for the clock master's beacons, and the master sets t = 0 once all of them
are alive. (compose's links are TLS; TLS needs TCP, so here the key folder is left out:
tests/test_secure_multiproc.py starts a service against the secure router config.) Every
time the loop must close (a modem/link message says link_up, on the localizer's fixes), and
every service must hold the same epoch.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from shared.bus import query_json
from shared.names import SERVICES
from shared.protocol import status_key
from tests.bringup_util import REPO, hil_cmd
from tests.deploy_util import PIECES, LinkWatch, compose_environment, deployment

pytestmark = pytest.mark.multiproc

LONG_GAP_S = 15.0  # the "up to 15 s": the router comes up last, that long after


def _orders() -> list[tuple[str, list[str], list[float]]]:
    """(id, start order, gap before each start) for each case: one with the router last after
    LONG_GAP_S, then seeded shuffles with gaps of up to 1.5 s."""
    services_first = [p for p in PIECES if p != "router"] + ["router"]
    cases = [("router-last-15s", services_first, [0.0] * (len(PIECES) - 1) + [LONG_GAP_S])]
    rng = np.random.default_rng(13)
    for i in range(2):
        order = [str(x) for x in rng.permutation(PIECES)]
        gaps = [float(g) for g in np.round(rng.uniform(0.0, 1.5, len(order)), 2)]
        cases.append((f"shuffle{i}-" + "-".join(o[:3] for o in order), order, gaps))
    return cases


ORDERS = _orders()


@pytest.mark.parametrize(("order", "gaps"), [(o, g) for _i, o, g in ORDERS],
                         ids=[i for i, _o, _g in ORDERS])
def test_any_start_order_closes_the_loop(
    tmp_path: Path, no_orphans: None, order: list[str], gaps: list[float]
) -> None:
    sock = tmp_path / "router.sock"
    endpoint = f"unixsock-stream/{sock}"
    env = compose_environment()
    assert env["HIL_MODE"] == "client" and env["HIL_CLOCK"] == "realtime"
    env["HIL_CONNECT"] = endpoint  # compose's tcp/zenoh:7447, here a socket in tmp_path
    with deployment(tmp_path / "logs", endpoint, env) as dep:
        for name, gap in zip(order, gaps, strict=True):
            time.sleep(gap)
            dep.start(name)
        # The router is up once it says so; the watcher joins it as a client.
        dep.wait_log("router", "router up")
        watch = LinkWatch(endpoint)
        try:
            t_up = watch.wait_closed(150.0, dep)
            # `hil monitor` sees nothing wrong: one epoch, no stale or silent key.
            mon = subprocess.run(
                hil_cmd("monitor", "--connect", endpoint, "--once", "3", "--json"),
                cwd=REPO, capture_output=True, text=True, timeout=120, check=False,
            )
            assert mon.returncode == 0, mon.stderr
            snap = json.loads(mon.stdout)
            # Extrapolated buffers and deadline misses are what a busy machine does to
            # realtime (hil monitor names them); nothing else may be wrong.
            load = ("extrapolated past the truth", "deadline miss")
            wrong = [w for w in snap["warnings"] if not any(x in w for x in load)]
            assert wrong == [], snap["warnings"]
            assert set(snap["epoch_offsets_ms"]) >= set(SERVICES), snap["epoch_offsets_ms"]
            session = watch.session
            statuses = {
                s["name"]: s
                for s in query_json(session, status_key("hil", "auv1", "*"), 5.0)
                if "name" in s
            }
        finally:
            watch.close()
        assert not dep.dead(), dep.logs_tail()
    assert t_up < 60.0, t_up  # the run's time: the AUV got there from t = 0 (nominal: ~6 s)
    assert set(SERVICES) | {"clock"} <= set(statuses), sorted(statuses)
    epochs = [statuses[n]["epoch_monotonic"] for n in (*SERVICES, "clock")]
    assert all(e is not None for e in epochs), epochs
    # One host, one monotonic clock: every service holds the master's epoch (the bug this
    # guards against was one service 13 s off; beacon delays here are milliseconds).
    assert max(epochs) - min(epochs) < 0.25, epochs
    print(f"order {order}: link up at t = {t_up:.2f} s; epochs within "
          f"{1e3 * (max(epochs) - min(epochs)):.2f} ms")
    assert statuses["clock"]["epoch_from"] == "fresh"
    for name in SERVICES:
        assert statuses[name]["rejected"] == 0, statuses[name]


def _statuses(session: zenoh.Session, timeout_s: float = 3.0) -> dict[str, dict[str, Any]]:
    return {
        str(s["name"]): s
        for s in query_json(session, status_key("hil", "auv1", "*"), timeout_s)
        if "name" in s
    }


def test_clock_master_restart_keeps_the_epoch(tmp_path: Path, no_orphans: None) -> None:
    endpoint = f"unixsock-stream/{tmp_path / 'router.sock'}"
    env = {**compose_environment(), "HIL_CONNECT": endpoint}
    with deployment(tmp_path / "logs", endpoint, env) as dep:
        for name in PIECES:
            dep.start(name)
        dep.wait_log("router", "router up")
        watch = LinkWatch(endpoint)
        try:
            watch.wait_closed(150.0, dep)
            before = _statuses(watch.session)
            dep.procs["clock"].kill()  # SIGKILL: no goodbye
            dep.procs["clock"].wait(timeout=10.0)
            time.sleep(1.5)  # services run on without beacons meanwhile
            dep.start("clock", cmd=None)
            deadline = time.monotonic() + 60.0
            while True:
                after = _statuses(watch.session)
                if after.get("clock", {}).get("beacons", 0):
                    break
                assert time.monotonic() < deadline and not dep.dead(), dep.logs_tail()
                time.sleep(0.2)
            time.sleep(2.5)  # a few beacons of the new master reach every service
            after = _statuses(watch.session)
        finally:
            watch.close()
    assert after["clock"]["epoch_from"] == "recovered", after["clock"]
    assert f"continuing the run's epoch held by {len(SERVICES)} services" in dep.log("clock")
    ep = {n: float(before[n]["epoch_monotonic"]) for n in SERVICES}
    for n in SERVICES:
        # The new master's beacons did not move any service's t = 0 (only a beacon that
        # arrives faster than all before may move it, and only earlier, by its delay).
        assert abs(float(after[n]["epoch_monotonic"]) - ep[n]) < 0.01, (n, before[n], after[n])
    master = float(after["clock"]["epoch_monotonic"])
    assert 0.0 <= master - min(ep.values()) < 0.25, (master, ep)  # late by the answers' delay


def test_monitor_warns_when_services_chose_their_own_epochs(
    tmp_path: Path, no_orphans: None
) -> None:
    # compose.yaml as it was (HIL_START=immediately, no clock master): acquisition comes up
    # 3 s after the others and its t = 0 is 3 s later than theirs.
    endpoint = f"unixsock-stream/{tmp_path / 'router.sock'}"
    env = {**compose_environment(), "HIL_CONNECT": endpoint, "HIL_START": "immediately"}
    with deployment(tmp_path / "logs", endpoint, env) as dep:
        dep.start("router")
        for name in SERVICES:
            if name != "acquisition":
                dep.start(name)
        deadline = time.monotonic() + 90.0
        while not all("up (realtime clock)" in dep.log(n) for n in SERVICES if n != "acquisition"):
            assert time.monotonic() < deadline and not dep.dead(), dep.logs_tail()
            time.sleep(0.1)
        time.sleep(3.0)
        dep.start("acquisition")
        while "up (realtime clock)" not in dep.log("acquisition"):
            assert time.monotonic() < deadline and not dep.dead(), dep.logs_tail()
            time.sleep(0.1)
        time.sleep(1.0)
        mon = subprocess.run(
            hil_cmd("monitor", "--connect", endpoint, "--once", "3", "--json"),
            cwd=REPO, capture_output=True, text=True, timeout=120, check=False,
        )
    assert mon.returncode == 0, mon.stderr
    warnings = json.loads(mon.stdout)["warnings"]
    assert any("disagree on the run's epoch" in w and "acquisition +" in w for w in warnings), (
        warnings
    )
    assert "bench mode" in dep.log("ship")  # each service said its t = 0 was its own
