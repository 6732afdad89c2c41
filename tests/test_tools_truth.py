"""Tools that tell the truth (issue 22, item 5): `hil pub` continues a topic's numbering and
says what its receivers refused; `hil echo` names an unknown topic's nearest; `hil monitor`
warns from the services' status counters.

The receivers here are real :class:`shared.bus.Bus` sessions in this process (a plant that
judges seq by :class:`shared.plausibility.SeqWindow`, as the runtime does, and answers its
status as every service does), the tools real processes, all over a router on loopback."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
import zenoh

from hil.observe.echo import Refused, refusals, suggest_topic, unknown_ref
from hil.observe.monitor import counter_warnings, status_counters
from shared.bus import Bus, BusConfig, session_locators, zenoh_config
from shared.plausibility import SeqWindow
from shared.protocol import TOPICS, DecodeError, ThrustCommand, decode
from tests.bringup_util import run_hil

THRUST = TOPICS["thrust"]


@dataclass
class FakeRun:
    locator: str
    plant: Bus
    stop: threading.Event


@pytest.fixture
def fake_run() -> Iterator[FakeRun]:
    """A router, a controller publishing thrust from seq 501 at 20 Hz, and a plant that takes
    thrust in by the receivers' seq rule and answers its status."""
    router = zenoh.open(zenoh_config(BusConfig(mode="router", listen=("tcp/127.0.0.1:0",))))
    loc = next(s for s in session_locators(router) if "127.0.0.1" in s)
    # Peers that listen, as the services do: the tools then link to them directly.
    cfg = BusConfig(mode="peer", connect=(loc,), listen=("tcp/127.0.0.1:0",))
    plant, controller = Bus(cfg, "plant"), Bus(cfg, "controller")
    window = SeqWindow()
    lock = threading.Lock()

    def on_thrust(tag: str, payload: bytes) -> None:
        try:
            msg = decode(payload, ThrustCommand)
        except DecodeError:
            plant.reject(tag, "malformed")
            return
        with lock:
            ok = window.accept(msg.seq, msg.t_s, None)
        if ok:
            plant.counters.received[tag] += 1
        else:
            plant.reject(tag, "seq_window")

    plant.subscribe_direct(THRUST.key("hil", "auv1"), THRUST.name, on_thrust)
    plant.announce()
    controller.announce()
    pub = controller.publisher(THRUST)
    pub.resume(0, 500)
    stop = threading.Event()

    def drive() -> None:
        t = 25.0
        while not stop.wait(0.05):
            t += 0.05
            pub.publish(ThrustCommand(seq=0, t_s=t, tau_surge_n=5.0))

    thread = threading.Thread(target=drive, daemon=True)
    thread.start()
    try:
        yield FakeRun(loc, plant, stop)
    finally:
        stop.set()
        thread.join(timeout=5)
        controller.close()
        plant.close()
        router.close()


@pytest.mark.multiproc
def test_pub_continues_the_topics_numbering_and_reports_refusals(fake_run: FakeRun) -> None:
    ok = run_hil("pub", "thrust", "tau_surge_n=20", "--connect", fake_run.locator,
                 "--rate", "50", "--count", "20")  # fmt: skip
    assert ok.returncode == 0, ok.stderr
    assert "continuing after seq" in ok.stderr and "heard on hil/auv1/ctrl/thrust" in ok.stderr
    assert "none refused by plant" in ok.stderr, ok.stderr
    # --seq 0 far behind the controller's numbering: the plant refuses them, and pub says so.
    bad = run_hil("pub", "thrust", "--connect", fake_run.locator, "--seq", "0",
                  "--rate", "50", "--count", "10")  # fmt: skip
    assert bad.returncode == 1, bad.stderr
    assert "10 of 10 refused by plant (seq_window)" in bad.stderr, bad.stderr
    assert "(seq 0 .. 9)" in bad.stderr
    assert "seq_window: seq far from the topic's newest" in bad.stderr  # and what to do


def test_refusals_compare_receivers_counters() -> None:
    before = {"plant": {"received_by_topic": {"thrust": 100}, "reject_reasons": {"flood": 1}},
              "localizer": {"received_by_topic": {"buffer": 9}}}  # fmt: skip
    after = {
        "plant": {
            "received_by_topic": {"thrust": 101},
            "rejected_by_topic": {"thrust": 19},
            "reject_reasons": {"flood": 1, "seq_window": 19},
        },
        "localizer": {"received_by_topic": {"buffer": 29}},
        "controller": {"published_by_topic": {"thrust": 120}},
    }
    receivers, refused = refusals(before, after, THRUST)
    assert receivers == ["plant"]
    assert refused == [Refused("plant", 19, {"seq_window": 19})]
    assert refused[0].describe(20) == "19 of 20 refused by plant (seq_window)"
    assert Refused("plant", 3, {"seq_window": 2, "flood": 1}).describe(5) == (
        "3 of 5 refused by plant (seq_window 2, flood 1)"
    )


def test_unknown_topic_is_named_with_the_nearest() -> None:
    assert suggest_topic("fx") == "fix"
    assert suggest_topic("loc/fx") == "loc/fix"
    assert suggest_topic("hil/auv1/ctrl/thrst") == "ctrl/thrust"
    assert unknown_ref("thrst", "hil", "auv1")
    for known in ("fix", "loc/fix", "hil/auv1/loc/fix", "clock/done/*", "clock/done/plant",
                  "status/plant", "hil/auv1/shadow/acq/buffer"):  # fmt: skip
        assert not unknown_ref(known, "hil", "auv1"), known
    res = run_hil("echo", "thrst", "--connect", "tcp/127.0.0.1:9")
    assert res.returncode == 2
    assert "'thrst' is not a topic (did you mean 'thrust'?)" in res.stderr, res.stderr
    res = run_hil("pub", "thrst", "--connect", "tcp/127.0.0.1:9")
    assert res.returncode == 2 and "did you mean 'thrust'?" in res.stderr, res.stderr


def test_monitor_warns_on_extrapolated_buffers_and_deadline_misses() -> None:
    acq = status_counters({"deadline_misses": 0, "extrapolated": {"buffers": 3, "max_ms": 4.5}})
    plant0 = status_counters({"deadline_misses": 2})
    plant1 = status_counters({"deadline_misses": 7})
    w = counter_warnings(
        {"acquisition": acq, "plant": plant0}, {"acquisition": acq, "plant": plant1}
    )
    assert len(w) == 2, w
    assert w[0].startswith("acquisition: 3 buffer(s) extrapolated") and "4.5 ms" in w[0]
    assert "while watched" not in w[0]  # none came while this monitor watched
    assert w[1].startswith("plant: 7 deadline miss(es), 5 while watched"), w[1]
    assert counter_warnings({}, {"ship": status_counters({"deadline_misses": 0})}) == []


@pytest.mark.multiproc
def test_monitor_shows_status_counter_warnings_live(fake_run: FakeRun) -> None:
    fake_run.plant.counters.deadline_misses = 4
    res = run_hil("monitor", "--connect", fake_run.locator, "--once", "1")
    assert res.returncode == 0, res.stderr
    assert "WARNING: plant: 4 deadline miss(es)" in res.stdout, res.stdout


def test_scenarios_listing_agrees_with_the_loaded_scenarios() -> None:
    """`hil scenarios` reads the files without loading the services: its defaults and order
    are the loader's."""
    from hil.commands import scenarios
    from hil.harness.scenario import BUILTIN, Scenario, load_scenario
    from services.controller.service import ControllerConfig

    assert scenarios.BUILTIN == BUILTIN
    assert Scenario().duration_s == scenarios.DEFAULT_DURATION_S
    assert ControllerConfig().law == scenarios.DEFAULT_LAW
    res = run_hil("scenarios")
    assert res.returncode == 0, res.stderr
    for name in BUILTIN:
        sc = load_scenario(name)
        row = next(r for r in res.stdout.splitlines() if r.split()[:1] == [name])
        assert row.split()[1:4] == [f"{sc.duration_s:g}", "s", sc.controller.law], row
        assert row.rstrip().endswith(sc.description), row
