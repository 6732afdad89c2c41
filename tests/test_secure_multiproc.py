"""--secure over real Zenoh on loopback: who can connect, and what a stolen certificate allows.

Certificates are made at test time in a temporary folder (never committed). The intruders
here are Zenoh sessions in the test process: one without a certificate, one with a
certificate from another CA, one holding a tool's certificate and one holding another
service's; they put forged thrust, ticks and dones, through the router and (gossip gives them
the services' listeners) straight to the services.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from hil.harness.launcher import run_scenario
from hil.harness.options import RunOptions
from hil.results.document import metrics_document
from hil.results.series import write_series_csv
from hil.trust.keys import init_keys
from hil.trust.secure import policy_for
from shared.bus import BusConfig, session_locators, zenoh_config
from shared.names import SERVICES
from shared.protocol import TOPICS, ClockTick, Done, ShipTelemetry, ThrustCommand, done_key
from shared.security import SecurityConfig
from tests.bringup_util import REPO, device, start_hil, stop, wait_run_json
from tests.conftest import scenario

pytestmark = pytest.mark.multiproc

P, V = "hil", "auv1"


def _wait_for(cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def _sec(keys: Path, name: str, acl: Path | None = None) -> SecurityConfig:
    return SecurityConfig(
        str(keys / "ca.pem"),
        str(keys / f"{name}.pem"),
        str(keys / f"{name}.key"),
        str(acl) if acl else "",
    )


def _open(
    mode: str,
    connect: tuple[str, ...] = (),
    listen: tuple[str, ...] = (),
    security: SecurityConfig | None = None,
) -> zenoh.Session:
    cfg = BusConfig(mode=mode, connect=connect, listen=listen, security=security)  # type: ignore[arg-type]
    return zenoh.open(zenoh_config(cfg))


def _no_cert_sessions_fail(locator: str, ca: Path) -> list[str]:
    """Try a plain tcp/ session and a TLS session without a client certificate; return what
    went wrong for each (both must fail)."""
    failures = []
    plain = zenoh.Config()
    plain.insert_json5("mode", '"client"')
    plain.insert_json5("scouting/multicast/enabled", "false")
    plain.insert_json5("connect/endpoints", json.dumps(["tcp/" + locator.split("/", 1)[1]]))
    no_cert = zenoh.Config()
    no_cert.insert_json5("mode", '"client"')
    no_cert.insert_json5("scouting/multicast/enabled", "false")
    no_cert.insert_json5("connect/endpoints", json.dumps([locator]))
    no_cert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca)))
    for cfg in (plain, no_cert):
        try:
            s = zenoh.open(cfg)
        except Exception as exc:  # zenoh's ZError: refused at once
            failures.append(str(exc))
        else:
            s.close()
    return failures


def test_no_certificate_no_link_and_a_stolen_certificate_acts_only_as_its_owner(
    tmp_path: Path,
) -> None:
    keys, rogue = tmp_path / "keys", tmp_path / "rogue"
    init_keys(keys)
    init_keys(rogue)  # another CA: a self-made "plant" certificate
    acl = tmp_path / "acl.json"
    acl.write_text(json.dumps(policy_for(keys, P, V)))
    router = _open("router", listen=("tls/127.0.0.1:0",), security=_sec(keys, "harness", acl))
    sessions = [router]
    try:
        locator = next(x for x in session_locators(router) if "127.0.0.1" in x)
        assert locator.startswith("tls/127.0.0.1:")
        got: list[str] = []
        lock = threading.Lock()

        def note(who: str) -> Callable[[zenoh.Sample], None]:
            def cb(s: zenoh.Sample) -> None:
                with lock:
                    got.append(f"{who} {s.key_expr}")

            return cb

        router.declare_subscriber(f"{P}/{V}/**", note("router"))
        plant = _open("peer", (locator,), ("tls/127.0.0.1:0",), _sec(keys, "plant", acl))
        sessions.append(plant)
        plant_loc = session_locators(plant)[0]
        plant.declare_subscriber(TOPICS["thrust"].key(P, V), note("plant"))
        plant.declare_subscriber(TOPICS["telemetry"].key(P, V), note("plant"))

        # 1. No certificate: refused at once; a peer session without one gets no link at all.
        assert len(_no_cert_sessions_fail(locator, keys / "ca.pem")) == 2
        for cfg_sec in (None, _sec(rogue, "plant")):
            c = zenoh.Config()
            c.insert_json5("mode", '"peer"')
            c.insert_json5("scouting/multicast/enabled", "false")
            c.insert_json5("connect/endpoints", json.dumps([locator, plant_loc]))
            if cfg_sec is not None:
                from shared.bus import secure_zenoh_config

                secure_zenoh_config(c, cfg_sec)
            lone = zenoh.open(c)
            sessions.append(lone)
            time.sleep(1.0)  # it retries in the background: give it time to fail
            assert not list(lone.info.routers_zid()) and not list(lone.info.peers_zid())

        # 2. A ship certificate in an intruder's hands: linked to the router and the plant.
        ship = _open("peer", (locator, plant_loc), security=_sec(keys, "ship"))
        sessions.append(ship)
        assert _wait_for(lambda: len(list(ship.info.peers_zid())) >= 1, 20)
        thrust = ThrustCommand(seq=1, t_s=0.05, tau_surge_n=1e5).encode()
        tick = ClockTick(seq=1, t_s=0.5, tick=10).encode()
        done = Done(seq=1, t_s=0.05, tick=1).encode()
        for _ in range(5):
            ship.put(TOPICS["thrust"].key(P, V), thrust)  # the controller's output
            ship.put(TOPICS["tick"].key(P, V), tick)  # the harness's
            ship.put(done_key(P, V, "plant"), done)  # another service's done
        ship.put(done_key(P, V, "ship"), done)  # its own: allowed
        ship.put(TOPICS["telemetry"].key(P, V), ShipTelemetry(seq=1, t_s=0.05).encode())
        # The allowed put is the last on each link: once it is in, the others would be too.
        want = {
            f"router {done_key(P, V, 'ship')}",
            f"router {TOPICS['telemetry'].key(P, V)}",
            f"plant {TOPICS['telemetry'].key(P, V)}",
        }
        assert _wait_for(lambda: want <= set(got), 20), got
        time.sleep(0.2)
        with lock:
            assert sorted(set(got)) == sorted(want), got
    finally:
        for s in reversed(sessions):
            s.close()


class Intruder:
    """Sessions that put forged thrust, ticks and dones at ~200 Hz while a run goes on: one
    holding the monitor's (read-only) certificate, one the ship's."""

    IDENTITIES = ("monitor", "ship")

    def __init__(self, out: Path) -> None:
        self.out = out
        self.stop = threading.Event()
        self.puts = 0
        self.linked_peers: dict[str, int] = {}
        self.no_cert_failures: list[str] = []
        self.error: BaseException | None = None
        self._thread: threading.Thread | None = None

    def start(self, locator: str) -> None:
        self._thread = threading.Thread(target=self._guard, args=(locator,), daemon=True)
        self._thread.start()

    def join(self) -> None:
        self.stop.set()
        if self._thread is not None:
            self._thread.join(30)

    def _guard(self, locator: str) -> None:
        try:
            self._run(locator)
        except BaseException as exc:  # reported by the test
            self.error = exc

    def _run(self, locator: str) -> None:
        info = json.loads((self.out / "run.json").read_text())
        keys = Path(info["keys"])
        self.no_cert_failures = _no_cert_sessions_fail(locator, keys / "ca.pem")
        sessions = {n: _open("peer", (locator,), security=_sec(keys, n)) for n in self.IDENTITIES}
        try:
            keys_out = [TOPICS["thrust"].key(P, V), TOPICS["tick"].key(P, V)]
            keys_out += [done_key(P, V, s) for s in SERVICES if s != "ship"]
            pubs = [(s.declare_publisher(k), k) for s in sessions.values() for k in keys_out]
            # Every forged key has a subscriber (so the puts are really sent), and each intruder
            # has links straight to the services (gossip), not only to the router.
            assert _wait_for(lambda: all(p.matching_status.matching for p, _ in pubs), 60)
            for n, s in sessions.items():
                _wait_for(lambda s=s: len(list(s.info.peers_zid())) >= len(SERVICES), 20)
                self.linked_peers[n] = len(list(s.info.peers_zid()))
            k = 0
            while not self.stop.is_set():
                k += 1
                for pub, key in pubs:
                    if key.endswith("ctrl/thrust"):
                        msg: Any = ThrustCommand(seq=k, t_s=0.05 * k, tau_surge_n=1e5)
                    elif key.endswith("clock/tick"):
                        msg = ClockTick(seq=k, t_s=0.05 * (k + 10), tick=k + 10)
                    else:
                        msg = Done(
                            seq=k,
                            t_s=0.05 * k,
                            tick=k,
                            n_topics=1,
                            topic_ids=np.array([9], np.uint32),
                            put_counts=np.array([k], np.uint32),
                        )
                    pub.put(msg.encode())
                    self.puts += 1
                time.sleep(0.005)
        finally:
            for s in sessions.values():
                s.close()


def _secure_run(out: Path, intruder: Intruder | None) -> tuple[bytes, Any]:
    sc = scenario("nominal", duration_s=4.0, seed=5)
    opts = RunOptions(out_dir=out, progress=False, secure=True)
    if intruder is not None:
        opts = RunOptions(
            out_dir=out,
            progress=False,
            secure=True,
            on_ready=intruder.start,
            before_stop=intruder.join,
        )
    rec = run_scenario(sc, opts)
    _, series = metrics_document(sc, rec)
    write_series_csv(out / "series.csv", series)
    return (out / "series.csv").read_bytes(), rec


def test_secure_lockstep_run_is_byte_identical_with_an_intruder(
    tmp_path: Path, no_orphans: None
) -> None:
    clean, rec_a = _secure_run(tmp_path / "clean", None)
    intruder = Intruder(tmp_path / "attacked")
    attacked, rec_b = _secure_run(tmp_path / "attacked", intruder)
    assert intruder.error is None, repr(intruder.error)
    assert len(intruder.no_cert_failures) == 2  # no certificate: no session at all
    assert intruder.puts > 100  # forged thrust, ticks and dones really went out ...
    assert all(n >= len(SERVICES) for n in intruder.linked_peers.values()), intruder.linked_peers
    assert attacked == clean  # ... and changed nothing
    assert rec_b.ticks == rec_a.ticks == 81
    # What the recorder (the harness) took in is exactly what the real publishers put.
    for topic in ("thrust", "fix", "nav"):
        n = len(rec_b.messages[topic])
        assert n == len(rec_a.messages[topic])
        producer = TOPICS[topic].publisher
        assert n == rec_b.statuses[producer]["published_by_topic"][topic], topic
    assert rec_b.statuses["plant"]["received_by_topic"]["thrust"] == len(rec_b.messages["thrust"])
    for name in SERVICES:
        assert rec_b.statuses[name]["rejected"] == 0, rec_b.statuses[name]


def test_zenohd_config_from_hil_keys_makes_a_secure_router(tmp_path: Path) -> None:
    """compose.yaml's router reads DIR/zenohd.json5 (paths under /keys): the same file, with
    the folder where it really is and a loopback port, gives a router that enforces it."""
    from hil.cli import main

    d = tmp_path / "keys"
    assert main(["keys", "init", str(d)]) == 0
    conf = json.loads((d / "zenohd.json5").read_text().replace('"/keys/', f'"{d}/'))
    assert conf["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    conf["listen"]["endpoints"] = ["tls/127.0.0.1:0"]
    conf["adminspace"] = {"enabled": True}
    router = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    sessions = [router]
    try:
        locator = next(x for x in session_locators(router) if "127.0.0.1" in x)
        got: list[bytes] = []
        router.declare_subscriber(f"{P}/{V}/**", lambda s: got.append(s.payload.to_bytes()))
        acl = d / "acl.json"
        monitor = _open("client", (locator,), security=_sec(d, "monitor", acl))
        plant = _open("client", (locator,), security=_sec(d, "plant", acl))
        sessions += [monitor, plant]
        nav = TOPICS["nav"].key(P, V)
        monitor.put(nav, b"forged")
        plant.put(nav, b"real")
        assert _wait_for(lambda: b"real" in got, 20), got
        time.sleep(0.3)
        assert b"forged" not in got
        # A service container: `python -m services.ship` with HIL_KEYS, as compose.yaml runs it.
        telemetry: list[str] = []
        router.declare_subscriber(
            TOPICS["telemetry"].key(P, V), lambda s: telemetry.append(str(s.key_expr))
        )
        env = {
            **os.environ,
            "HIL_KEYS": str(d),
            "HIL_CONNECT": locator,
            "HIL_MODE": "client",
            "HIL_CLOCK": "realtime",
            "HIL_START": "immediately",
        }
        with open(tmp_path / "ship.log", "wb") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "services.ship"],
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )
        try:
            assert _wait_for(lambda: bool(telemetry) or proc.poll() is not None, 60), (
                tmp_path / "ship.log"
            ).read_text()
            assert telemetry, (tmp_path / "ship.log").read_text()
        finally:
            stop(proc)
        # Without the keys the same service cannot even open its session: it keeps retrying
        # (a router may not be up yet, as in compose) and nothing of it reaches the router.
        plain = {**env, "HIL_KEYS": "", "HIL_CONNECT": "tcp/" + locator.split("/", 1)[1]}
        heard = len(telemetry)
        plain_log = tmp_path / "ship-plain.log"
        with open(plain_log, "wb") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "services.ship"],
                env=plain,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )
        try:
            assert _wait_for(lambda: "cannot open a client session" in plain_log.read_text(), 60)
            assert proc.poll() is None, plain_log.read_text()
            assert len(telemetry) == heard
        finally:
            stop(proc)
    finally:
        for s in reversed(sessions):
            s.close()


def test_an_enrolled_device_joins_a_secure_run_only_as_itself(
    tmp_path: Path, no_orphans: None
) -> None:
    """examples/external_daq.py as the acquisition device of a secure run (an enrolled key
    folder): with no key it cannot connect; with the monitor's certificate it cannot announce
    itself as acquisition (the run gives up); with its own it closes the loop."""
    keys = tmp_path / "keys"
    init_keys(keys)
    out = tmp_path / "impostor"
    log = tmp_path / "impostor.log"
    launcher = start_hil(
        "run", "nominal", "--external", "acquisition", "--keys", str(keys), "--wait", "8",
        "--duration", "5", "--out", str(out), log=log,
    )  # fmt: skip
    try:
        locator = wait_run_json(out, launcher)
        assert locator.startswith("tls/127.0.0.1:")
        nokey = subprocess.run(
            [sys.executable, str(REPO / "examples" / "external_daq.py"), "--connect", locator,
             "--duration", "1"],
            capture_output=True, text=True, timeout=60, check=False,
        )  # fmt: skip
        assert nokey.returncode == 1 and "cannot connect" in nokey.stderr, nokey.stderr
        with device(
            "--connect", locator, "--geometry", "truth", "--keys", str(keys), "--name",
            "monitor", log=tmp_path / "impostor-device.log",
        ):  # fmt: skip
            assert launcher.wait(timeout=120) == 1
    finally:
        stop(launcher)
    assert "nothing announced itself" in log.read_text(), log.read_text()

    out = tmp_path / "run"
    log = tmp_path / "run.log"
    launcher = start_hil(
        "run", "nominal", "--external", "acquisition", "--keys", str(keys), "--duration", "12",
        "--out", str(out), log=log,
    )  # fmt: skip
    try:
        locator = wait_run_json(out, launcher)
        with device(
            "--connect", locator, "--geometry", "truth", "--keys", str(keys), "--name",
            "acquisition", log=tmp_path / "device.log",
        ):  # fmt: skip
            assert launcher.wait(timeout=120) == 0, log.read_text()
    finally:
        stop(launcher)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["secure"] is True
    acq = next(s for s in metrics["services"] if s["name"] == "acquisition")
    assert acq["external"] is True and acq["published"] > 100
    loc = next(s for s in metrics["services"] if s["name"] == "localizer")
    assert loc["received"] > 100 and loc["rejected"] == 0
    assert metrics["t_a_s"] is not None, metrics


def test_hil_run_secure_record_joins_with_the_record_identity(
    tmp_path: Path, no_orphans: None
) -> None:
    """`hil run --secure --record`: the recorder takes its certificate from run.json and holds
    every message the run's publishers put (the recorder is a read-only tool identity)."""
    from hil.observe.mcap import read_mcap
    from hil.studies.run import execute

    out, mcap = tmp_path / "run", tmp_path / "run.mcap"
    doc = execute(scenario("nominal", duration_s=3.0), out, progress=False, record=mcap,
                  secure=True)  # fmt: skip
    assert doc["secure"] is True
    info = json.loads((out / "run.json").read_text())
    assert info["secure"] is True and info["locator"].startswith("tls/")
    assert Path(info["acl"]).is_file()
    # The recorder joined with the run's one-run keys, kept apart from OUT and gone with it.
    assert out not in Path(info["keys"]).parents and not Path(info["keys"]).exists()
    assert not list(out.rglob("*.key"))
    rec = read_mcap(mcap)
    services = {s["name"]: s for s in doc["services"]}
    for topic in ("thrust", "fix", "buffer"):  # each its publisher's only output
        t = TOPICS[topic]
        n = services[t.publisher]["published"]
        assert len(rec.by_suffix(t.suffix)) == n > 0, topic


def test_the_controllers_own_certificate_cannot_forge_its_done(
    tmp_path: Path, no_orphans: None
) -> None:
    """A session holding the controller's certificate (issue 21: it stalled every secure run
    with one Done(k+1) whose thrust count was 5 ahead) has no run secret: its Dones carry no
    valid MAC, are refused by the plant and the harness and counted, and the series is the
    clean secure run's byte for byte."""
    from tests.test_forged_lockstep import FORGE_AT, controller_done_forger

    clean, _ = _secure_run(tmp_path / "clean", None)
    out = tmp_path / "attacked"
    forgers = []

    def start(locator: str) -> None:
        keys = Path(json.loads((out / "run.json").read_text())["keys"])
        forger = controller_done_forger(_sec(keys, "controller"))
        forgers.append(forger)
        forger.start(locator)

    sc = scenario("nominal", duration_s=4.0, seed=5)
    opts = RunOptions(out_dir=out, progress=False, secure=True, on_ready=start)
    try:
        rec = run_scenario(sc, opts)
    finally:
        for f in forgers:
            f.close()
    doc, series = metrics_document(sc, rec)
    write_series_csv(out / "series.csv", series)
    assert forgers and forgers[0].sent == list(FORGE_AT)
    assert doc["complete"] is True
    assert (out / "series.csv").read_bytes() == clean
    assert doc["untrusted"].get("done/controller", 0) == 2 * len(FORGE_AT), doc["untrusted"]
