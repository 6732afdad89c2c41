"""The fault layer without processes: impairment engine on a fake clock, spec validation,
live control, supervision plan, accounting, watchdogs, and the sweep's helpers."""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.harness.scenario import Scenario, load_scenario
from hil.observe.fault import parse_assignments, render
from hil.studies.sweep import Point, build_grid, set_path, split_values, summarize, summary_markdown
from services.controller.service import ControllerConfig, ControllerService
from services.localizer.service import LocalizerService, LocalizerServiceConfig
from shared.config import ConfigError, from_mapping
from shared.faults import (
    FaultEngine,
    FaultSpec,
    Impairment,
    Supervisor,
    aggregate_fault_counts,
    corrupt_payload,
    link_outage_s,
    parse_spec,
    topic_name,
)
from shared.protocol import (
    MESSAGE_TYPES,
    TOPICS,
    AcqBuffer,
    ControlMode,
    DecodeError,
    Fix,
    NavSensors,
    Topic,
    decode,
)
from shared.runtime import RuntimeConfig

DT = 0.05


class FakePub:
    """Records what the engine puts on the wire, with the fake clock's time."""

    def __init__(self, clock: FakeClock, name: str = "fix") -> None:
        self._topic = TOPICS[name]
        self.clock = clock
        self.wire: list[tuple[float, bytes]] = []

    @property
    def topic(self) -> Topic:
        return self._topic

    def put_raw(self, payload: bytes) -> None:
        self.wire.append((self.clock.t, payload))


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def engine(
    faults: dict[str, Any], seed: int = 7, incarnation: int = 0
) -> tuple[FaultEngine, FakeClock]:
    clock = FakeClock()
    return FaultEngine(parse_spec(faults), seed, incarnation, now=clock, service="localizer"), clock


def msg(i: int) -> bytes:
    """A valid fix whose seq is ``i`` (the engine reads the seq from the header)."""
    return Fix(seq=i, t_s=i * DT, alpha_rad=1.0, beta_rad=1.0).encode()


def seqs(pub: FakePub) -> list[int]:
    return [int.from_bytes(p[4:8], "little") for _, p in pub.wire]


def drive(eng: FaultEngine, clock: FakeClock, pub: FakePub, n: int) -> None:
    """Lockstep: at tick k the service sends message k, then the runtime flushes at t_k."""
    for k in range(n):
        clock.t = k * DT
        eng.impair(pub, msg(k), clock.t)
        eng.flush(clock.t)


# -- delays ------------------------------------------------------------------------------------


def test_latency_arrives_at_the_first_tick_at_or_after_due() -> None:
    eng, clock = engine({"topics": {"fix": {"latency_ms": 120}}})
    pub = FakePub(clock)
    drive(eng, clock, pub, 20)
    arrivals = {int.from_bytes(p[4:8], "little"): round(t / DT) for t, p in pub.wire}
    # 120 ms after tick k is between ticks k+2 and k+3: it arrives at k+3, every time.
    assert all(arrivals[k] == k + 3 for k in range(17))
    assert eng.status()["fix"]["delayed"] == 20 and eng.status()["fix"]["pending"] == 3
    assert eng.next_due() == pytest.approx(17 * DT + 0.12)


def test_latency_of_whole_periods_is_exact_despite_rounding() -> None:
    eng, clock = engine({"topics": {"fix": {"latency_ms": 100}}})
    pub = FakePub(clock)
    drive(eng, clock, pub, 200)
    assert all(
        round(t / DT) == s + 2 for t, s in zip([t for t, _ in pub.wire], seqs(pub), strict=True)
    )


def test_without_impairment_messages_go_out_at_once_and_unchanged() -> None:
    eng, clock = engine({"topics": {"nav": {"drop_p": 1.0}}})  # another topic
    pub = FakePub(clock)
    clock.t = 1.0
    eng.impair(pub, msg(1), 1.0)
    assert pub.wire == [(1.0, msg(1))]  # before any flush
    assert eng.status()["fix"]["sent"] == 1 and eng.status()["fix"]["put"] == 1


@pytest.mark.parametrize(
    ("dist", "lo", "hi", "mean"),
    [
        ("uniform", 40.0, 60.0, 50.0),
        ("normal", 0.0, math.inf, 50.0),
        ("exponential", 50.0, math.inf, 60.0),
    ],
)
def test_jitter_distributions(dist: str, lo: float, hi: float, mean: float) -> None:
    eng, clock = engine({"topics": {"fix": {"latency_ms": 50, "jitter_ms": 10, "jitter": dist}}})
    pub = FakePub(clock)
    delays = []
    for k in range(4000):
        clock.t = float(k)  # far apart: each message's delay is seen on its own
        eng.impair(pub, msg(k), clock.t)
        due = eng.next_due()
        assert due is not None
        delays.append((due - clock.t) * 1000.0)
        eng.flush(clock.t + 1.0)
    d = np.array(delays)
    assert len(pub.wire) == 4000
    assert d.min() >= lo - 1e-6 and d.max() <= hi + 1e-6
    assert abs(d.mean() - mean) < 1.0
    assert d.std() > 2.0  # it does jitter


def test_jitter_reorders_unless_fifo() -> None:
    spec = {"latency_ms": 100, "jitter_ms": 80, "jitter": "uniform"}
    eng, clock = engine({"topics": {"fix": spec}})
    pub = FakePub(clock)
    drive(eng, clock, pub, 300)
    assert seqs(pub) != sorted(seqs(pub))
    eng, clock = engine({"topics": {"fix": {**spec, "fifo": True}}})
    pub = FakePub(clock)
    drive(eng, clock, pub, 300)
    assert seqs(pub) == sorted(seqs(pub)) and len(pub.wire) > 250


# -- losses ------------------------------------------------------------------------------------


def test_bernoulli_drop_rate_and_determinism() -> None:
    def dropped(seed: int, p: float, topic: str = "fix") -> set[int]:
        eng, clock = engine({"topics": {topic: {"drop_p": p}}}, seed=seed)
        pub = FakePub(clock, topic)
        drive(eng, clock, pub, 5000)
        assert eng.status()[topic]["dropped"] + len(pub.wire) == 5000
        return set(range(5000)) - set(seqs(pub))

    a = dropped(1, 0.3)
    assert abs(len(a) / 5000 - 0.3) < 0.025
    assert dropped(1, 0.3) == a  # same seed, same pattern
    assert dropped(2, 0.3) != a  # another seed, another pattern
    assert dropped(1, 0.3, "nav") != a  # each topic has its own stream
    # common random numbers: a higher drop rate loses a superset of the same messages
    assert dropped(1, 0.1) <= dropped(1, 0.3) <= dropped(1, 0.5)


def test_restarted_incarnation_gets_a_fresh_pattern() -> None:
    def pattern(incarnation: int) -> list[int]:
        eng, clock = engine({"topics": {"fix": {"drop_p": 0.5}}}, incarnation=incarnation)
        pub = FakePub(clock)
        drive(eng, clock, pub, 200)
        return seqs(pub)

    assert pattern(0) == pattern(0) and pattern(0) != pattern(820)


def test_gilbert_elliott_bursts() -> None:
    p, r = 0.05, 0.25
    eng, clock = engine({"topics": {"fix": {"burst": {"p": p, "r": r, "loss_bad": 1.0}}}})
    pub = FakePub(clock)
    n = 40000
    drive(eng, clock, pub, n)
    kept = np.zeros(n, bool)
    kept[seqs(pub)] = True
    lost = ~kept
    assert abs(lost.mean() - p / (p + r)) < 0.02  # stationary share of the bad state
    edges = np.flatnonzero(np.diff(np.r_[0, lost.astype(int), 0]))
    bursts = edges[1::2] - edges[::2]
    assert abs(bursts.mean() - 1 / r) < 0.3  # mean burst of 1/r messages
    assert eng.status()["fix"]["burst_dropped"] == lost.sum()
    # independent drops at the same rate would give mean bursts of 1/(1-0.167) = 1.2
    assert bursts.mean() > 2.5


def test_blackout_and_time_window() -> None:
    faults = {
        "topics": {"fix": {"blackouts": [[2.0, 4.0]]}},
        "rules": [{"topic": "loc/fix", "t_from_s": 6.0, "t_to_s": 7.0, "drop_p": 1.0}],
    }
    eng, clock = engine(faults)
    pub = FakePub(clock)
    drive(eng, clock, pub, 200)  # 0 .. 9.95 s
    got = set(seqs(pub))
    lost = {k for k in range(200) if 2.0 <= k * DT < 4.0 or 6.0 <= k * DT < 7.0}
    assert got == set(range(200)) - lost
    st = eng.status()["fix"]
    assert st["blackout_dropped"] == 40 and st["dropped"] == 60


def test_delays_of_overlapping_rules_add_up() -> None:
    faults = {
        "topics": {"fix": {"latency_ms": 50}},
        "rules": [{"topic": "fix", "latency_ms": 100}],
    }
    eng, clock = engine(faults)
    pub = FakePub(clock)
    drive(eng, clock, pub, 10)
    assert [
        round(t / DT) - s for t, s in zip([t for t, _ in pub.wire], seqs(pub), strict=True)
    ] == [3] * 7


# -- duplication, reordering, corruption -------------------------------------------------------


def test_duplicates_are_put_twice() -> None:
    eng, clock = engine({"topics": {"fix": {"duplicate_p": 0.2}}})
    pub = FakePub(clock)
    drive(eng, clock, pub, 1000)
    st = eng.status()["fix"]
    assert len(pub.wire) == 1000 + st["duplicated"] == st["put"]
    assert 150 < st["duplicated"] < 250
    s = seqs(pub)
    assert len(set(s)) == 1000 and sum(a == b for a, b in itertools.pairwise(s)) == st["duplicated"]


def test_reordered_message_follows_the_next_one() -> None:
    faults = {"rules": [{"topic": "fix", "t_from_s": 0.1, "t_to_s": 0.14, "reorder_p": 1.0}]}
    eng, clock = engine(faults)
    pub = FakePub(clock)
    drive(eng, clock, pub, 5)  # only message 2 (t = 0.1) is held
    assert seqs(pub) == [0, 1, 3, 2, 4]
    assert [round(t / DT) for t, _ in pub.wire] == [0, 1, 3, 3, 4]
    assert eng.status()["fix"]["reordered"] == 1


def test_held_message_is_released_after_max_hold() -> None:
    faults = {"topics": {"fix": {"t_to_s": 0.01, "reorder_p": 1.0, "reorder_max_hold_s": 0.3}}}
    eng, clock = engine(faults)
    pub = FakePub(clock)
    eng.impair(pub, msg(0), 0.0)
    for k in range(10):  # nothing else is sent on the topic
        clock.t = k * DT
        eng.flush(clock.t)
    assert [(round(t / DT), s) for (t, _), s in zip(pub.wire, seqs(pub), strict=True)] == [(6, 0)]


def _valid_messages() -> list[bytes]:
    out = []
    for cls in MESSAGE_TYPES.values():
        kwargs: dict[str, Any] = {"seq": 3, "t_s": 1.0}
        if cls is Fix:
            kwargs.update(alpha_rad=1.0, beta_rad=1.0)
        out.append(cls(**kwargs).encode())
    return out


def test_truncation_is_always_rejected_by_the_decoder() -> None:
    rng = np.random.default_rng(0)
    for payload in _valid_messages():
        cls = MESSAGE_TYPES[payload[3]]
        decode(payload, cls)  # the original is valid
        for _ in range(50):
            bad = corrupt_payload(payload, "truncate", 1, rng)
            assert len(bad) < len(payload)
            with pytest.raises(DecodeError):
                decode(bad, cls)


def test_bitflip_flips_the_requested_bits() -> None:
    rng = np.random.default_rng(0)
    payload = msg(5)
    for bits in (1, 3, 8):
        bad = corrupt_payload(payload, "bitflip", bits, rng)
        diff = np.unpackbits(np.frombuffer(payload, np.uint8) ^ np.frombuffer(bad, np.uint8))
        assert len(bad) == len(payload) and 1 <= diff.sum() <= bits  # the same bit may repeat


def test_corruption_is_counted_and_put() -> None:
    eng, clock = engine({"topics": {"fix": {"corrupt_p": 0.1, "corrupt": "truncate"}}})
    pub = FakePub(clock)
    drive(eng, clock, pub, 1000)
    rejected = 0
    for _, p in pub.wire:
        try:
            decode(p, Fix)
        except DecodeError:
            rejected += 1
    assert len(pub.wire) == 1000 and rejected == eng.status()["fix"]["corrupted"] > 50


def test_fault_rng_is_independent_of_the_service_rng() -> None:
    """The service's own stream (default_rng([seed, n])) is not consumed by the fault layer."""
    eng, clock = engine({"topics": {"fix": {"drop_p": 0.5, "jitter_ms": 5}}}, seed=1)
    before = np.random.default_rng([1, 3]).random(5)
    drive(eng, clock, FakePub(clock), 100)
    assert np.array_equal(np.random.default_rng([1, 3]).random(5), before)


# -- spec --------------------------------------------------------------------------------------


def test_spec_names_an_unknown_topic() -> None:
    with pytest.raises(ConfigError, match=r"faults.*unknown topic 'fixes'.*fix \(loc/fix\)"):
        from_mapping(Scenario, {"faults": {"topics": {"fixes": {"drop_p": 0.1}}}}, "s.yaml")
    with pytest.raises(ConfigError, match="unknown topic 'loc/fixx'"):
        parse_spec({"rules": [{"topic": "loc/fixx"}]})
    with pytest.raises(ConfigError, match="'clock/tick' cannot be impaired"):
        parse_spec({"topics": {"clock/tick": {}}})


@pytest.mark.parametrize(
    ("faults", "match"),
    [
        ({"topics": {"fix": {"drop_p": 1.5}}}, r"faults.topics.fix: drop_p: must be a probability"),
        ({"topics": {"fix": {"dropp": 0.1}}}, r"faults.topics.fix.dropp: unknown key"),
        ({"topics": {"fix": {"jitter": "pareto"}}}, r"faults.topics.fix.jitter: must be one of"),
        ({"topics": {"fix": {"burst": {"p": 2}}}}, r"faults.topics.fix.burst: p: must be"),
        ({"topics": {"fix": {"blackouts": [[3, 2]]}}}, r"blackouts\[0\]"),
        ({"topics": {"fix": {"t_from_s": 5, "t_to_s": 4}}}, r"t_to_s: must be > t_from_s"),
        ({"services": {"localiser": {}}}, r"unknown service 'localiser'"),
        ({"services": {"localizer": {"restart": "always"}}}, r"restart: must be one of"),
        ({"bogus": 1}, r"faults.bogus: unknown key"),
    ],
)
def test_spec_is_validated_strictly(faults: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        from_mapping(Scenario, {"faults": faults}, "s.yaml")


def test_topics_by_name_or_key() -> None:
    assert topic_name("fix") == topic_name("loc/fix") == topic_name("hil/auv1/loc/fix") == "fix"
    spec = parse_spec({"topics": {"acq/buffer": {"drop_p": 0.2}}})
    assert list(spec.rules_by_topic()) == ["buffer"]


@pytest.mark.parametrize("name", ["drop", "latency", "bursts", "restart", "mixed"])
def test_example_fault_scenarios_load(name: str) -> None:
    path = Path(__file__).parents[1] / "hil" / "scenarios" / f"faults_{name}.yaml"
    sc = load_scenario(str(path))
    assert not sc.faults.empty and sc.name == f"faults_{name}"


# -- live control ------------------------------------------------------------------------------


def test_live_control_set_list_clear() -> None:
    eng, clock = engine({})
    pub = FakePub(clock)
    clock.t = 3.0
    r = eng.control({"op": "set", "topic": "loc/fix", "impairment": {"drop_p": 1.0}})
    assert r["applied"] and r["event"]["t_sim_s"] == 3.0 and r["event"]["topics"] == ["fix"]
    eng.impair(pub, msg(1), 3.0)
    assert pub.wire == []
    r = eng.control({"op": "set", "topic": "fix", "impairment": {"latency_ms": 50}, "add": True})
    assert len(r["rules"]["fix"]) == 2
    listing = eng.control({"op": "list"})
    assert listing["topics"]["fix"]["counts"]["dropped"] == 1 and len(listing["events"]) == 2
    assert eng.control({"op": "set", "topic": "nav", "impairment": {}})["applied"] is False
    assert "error" in eng.control({"op": "set", "topic": "fix", "impairment": {"x": 1}})
    assert "error" in eng.control({"op": "set", "topic": "nope"})
    assert "error" in eng.control({"op": "frobnicate"})
    assert eng.control({"op": "clear"})["applied"]
    eng.impair(pub, msg(2), 3.0)
    assert seqs(pub) == [2]
    text, code = render("clear", [eng.control({"op": "clear", "topic": "fix"})])
    assert code == 0 and "localizer: clear on fix at t_sim = 3.000 s" in text


def test_parse_assignments() -> None:
    assert parse_assignments(
        ["latency_ms=200", "burst.p=0.1", "burst.r=0.5", "blackouts=[[1, 2]]"]
    ) == {
        "latency_ms": 200,
        "burst": {"p": 0.1, "r": 0.5},
        "blackouts": [[1, 2]],
    }
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_assignments(["latency_ms"])


# -- supervision and accounting ----------------------------------------------------------------


def test_supervisor_plan() -> None:
    spec = parse_spec(
        {
            "services": {
                "localizer": {"kill_at_s": [40.0, 60.0], "restart_delay_s": 1.0, "max_restarts": 1},
                "modem": {"restart": "never"},
            }
        }
    )
    sup = Supervisor(spec)
    assert sup.kills_due(39.95) == [] and sup.kills_due(40.0) == ["localizer"]
    assert sup.kills_due(40.05) == []  # handed out once
    sup.on_death("localizer", 40.0, "killed")
    assert sup.restarts_due(40.95) == [] and sup.restarts_due(41.0) == ["localizer"]
    sup.on_restart("localizer", 41.0, 820)
    assert not sup.down and sup.restarts["localizer"] == 1
    assert sup.kills_due(60.0) == ["localizer"]
    sup.on_death("localizer", 60.0, "killed")
    assert sup.down == {"localizer": None}  # max_restarts reached: stays down
    sup.on_death("modem", 10.0, "exit code 1")
    assert sup.down["modem"] is None and not sup.supervised("plant")
    assert [e["event"] for e in sup.events] == ["down", "restarted", "down", "down"]


def test_link_outage_after_first_arrival() -> None:
    t = np.arange(10) * 1.0
    in_cone = np.array([0, 0, 1, 1, 0, 1, 1, 1, 1, 1], bool)
    link_up = np.array([0, 0, 1, 0, 0, 1, 1, 0, 1, 1], bool)
    assert link_outage_s(t, in_cone, link_up) == 3.0  # samples 3, 4 and 7 (before arrival: no)
    assert link_outage_s(t, np.zeros(10, bool), link_up) is None


def test_aggregate_counts_over_services_and_incarnations() -> None:
    a = {"faults": {"fix": {"sent": 10, "dropped": 2, "put": 8}}}
    b = {"faults": {"fix": {"sent": 5, "dropped": 1, "put": 4}, "nav": {"sent": 3, "put": 3}}}
    agg = aggregate_fault_counts([a, b, {}])
    assert agg["fix"]["sent"] == 15 and agg["fix"]["dropped"] == 3 and agg["nav"]["put"] == 3


# -- watchdogs ---------------------------------------------------------------------------------


class FakeOut:
    def __init__(self) -> None:
        self.sent: list[tuple[str, Any]] = []

    def publish(self, topic: str, m: Any) -> Any:
        self.sent.append((topic, m))
        return m


def test_controller_watchdog_brakes_then_resumes() -> None:
    out = FakeOut()
    cfg = ControllerConfig(watchdog_s=0.5)
    ctrl = ControllerService(cfg, RuntimeConfig(), out)  # type: ignore[arg-type]
    nav = NavSensors(seq=1, t_s=0.0, u_mps=0.4, v_mps=-0.1, yaw_rate_rps=0.05, depth_m=3.8)
    good = Fix(seq=1, t_s=0.0, valid=1, alpha_rad=1.0, beta_rad=1.0, e_x_m=1.0, e_y_m=0.5)
    ctrl.on_message("nav", nav)
    modes = []
    for k in range(60):
        t = k * DT
        if k < 20 or k >= 40:  # fixes stop for 1 s
            ctrl.on_message("fix", good.replace(seq=k))
        n0 = len(out.sent)
        ctrl.step(t, k)
        modes.append(out.sent[-1][1].mode if len(out.sent) > n0 else None)
    # a stale command is held for less than watchdog_s, then the vehicle brakes
    assert modes[20:29] == [None] * 9
    assert modes[29:40] == [ControlMode.SAFE] * 11
    tau = out.sent[-21][1]
    assert tau.mode == ControlMode.SAFE and tau.tau_surge_n < 0 and tau.tau_sway_n > 0  # -Kv nu
    assert modes[40:] == [ControlMode.PD] * 20
    assert ctrl.counts["watchdog_trips"] == 1 and ctrl.safe is False


def test_controller_ignores_invalid_fixes_for_the_watchdog() -> None:
    out = FakeOut()
    ctrl = ControllerService(ControllerConfig(watchdog_s=0.2), RuntimeConfig(), out)  # type: ignore[arg-type]
    ctrl.on_message("nav", NavSensors(seq=1, t_s=0.0, depth_m=3.8))
    ctrl.on_message("fix", Fix(seq=1, t_s=0.0, valid=1, alpha_rad=1.0, beta_rad=1.0))
    ctrl.step(0.0, 0)
    for k in range(1, 6):
        ctrl.on_message(
            "fix", Fix(seq=k + 1, t_s=k * DT, valid=0, reason=1, alpha_rad=1.0, beta_rad=1.0)
        )
        ctrl.step(k * DT, k)
    assert ctrl.counts["watchdog_trips"] == 1 and out.sent[-1][1].mode == ControlMode.SAFE


def _buffer(seq: int, t_s: float) -> AcqBuffer:
    rng = np.random.default_rng(seq)
    return AcqBuffer(
        seq=seq, t_s=t_s, t0_s=t_s - DT, samples=rng.standard_normal((4, 500)).astype(np.float32)
    )


def test_localizer_drops_stale_and_out_of_order_buffers() -> None:
    out = FakeOut()
    loc = LocalizerService(LocalizerServiceConfig(max_buffer_age_s=0.5), RuntimeConfig(), out)  # type: ignore[arg-type]
    loc.on_message("nav", NavSensors(seq=1, t_s=0.0, depth_m=3.8))
    loc.on_message("buffer", _buffer(1, 0.05))
    loc.step(0.05, 1)
    # tick 3: buffers 3 then 2 arrive in the same period (reordered): 2 must go
    loc.on_message("buffer", _buffer(3, 0.15))
    loc.on_message("buffer", _buffer(2, 0.10))
    loc.step(0.15, 3)
    # a late duplicate of 3 and an old buffer, in a later period
    loc.on_message("buffer", _buffer(3, 0.15))
    loc.on_message("buffer", _buffer(4, 0.20))
    loc.step(0.80, 16)  # buffer 4 is 0.6 s old by now: stale
    assert [m.buffer_seq for _, m in out.sent] == [1, 3]
    assert loc.counts["out_of_order"] == 2 and loc.counts["stale"] == 1


# -- sweep helpers -----------------------------------------------------------------------------


def test_sweep_values_and_paths() -> None:
    assert split_values("0,0.2, 0.4") == [0, 0.2, 0.4]
    assert split_values("[[1, 2]],[[3, 4]]") == [[[1, 2]], [[3, 4]]]
    data: dict[str, Any] = {"faults": {"topics": {}}, "plant": {"disturbances": [{"t_s": 1}]}}
    set_path(data, "faults.topics.buffer.drop_p", 0.2)
    set_path(data, "plant.disturbances.0.t_s", 5)
    assert data["faults"]["topics"] == {"buffer": {"drop_p": 0.2}}
    assert data["plant"]["disturbances"][0]["t_s"] == 5
    with pytest.raises(ValueError, match="indexes a list"):
        set_path(data, "plant.disturbances.x", 1)


def test_sweep_grid_validates_every_point() -> None:
    base = load_scenario("nominal")
    pts = build_grid(
        base, [("faults.topics.fix.latency_ms", [0, 200])], ["pd", "mpc"], [1, 2], duration_s=30
    )
    assert len(pts) == 8 and len({p.label for p in pts}) == 8
    p = pts[-1]
    assert p.scenario.faults.topics["fix"].latency_ms == 200 and p.scenario.controller.law == "mpc"
    assert p.scenario.seed == 2 and p.scenario.duration_s == 30
    with pytest.raises(ConfigError, match="drop_p: must be a probability"):
        build_grid(base, [("faults.topics.buffer.drop_p", [0.5, 2])], ["pd"], [1])
    with pytest.raises(ConfigError, match="unknown topic 'bufer'"):
        build_grid(base, [("faults.topics.bufer.drop_p", [0.5])], ["pd"], [1])


def test_sweep_summary_statistics() -> None:
    base = load_scenario("nominal")
    pts = build_grid(base, [("faults.topics.buffer.drop_p", [0.0, 0.4])], ["pd"], [1, 2, 3])
    results = []
    for i, p in enumerate(pts):
        tic = 0.9 - 0.2 * p.values[0][1] + 0.01 * i
        t_a = None if (p.values[0][1] == 0.4 and p.seed == 3) else 5.0 + p.seed
        results.append(
            {
                "point": p,
                "status": "ok",
                "metrics": {"time_in_cone_frac": tic, "t_a_s": t_a},
                "dir": "",
            }
        )
    rows = summarize(results, ["time_in_cone_frac", "t_a_s"])
    assert [r["values"][0][1] for r in rows] == [0.0, 0.4]
    r0, r1 = rows
    assert (
        r0["time_in_cone_frac"]["mean"] == pytest.approx(0.91) and r0["time_in_cone_frac"]["n"] == 3
    )
    assert r0["time_in_cone_frac"]["sd"] == pytest.approx(0.01)
    assert r1["t_a_s"]["n"] == 2 and r1["t_a_s"]["mean"] == pytest.approx(6.5)
    md = summary_markdown(rows, ["faults.topics.buffer.drop_p"], ["time_in_cone_frac", "t_a_s"], 3)
    assert "| drop_p | controller | time in cone | t_a [s] |" in md and "(n=2)" in md
    assert isinstance(pts[0], Point) and dataclasses.is_dataclass(pts[0])


def test_fault_spec_round_trips_through_the_scenario() -> None:
    sc = load_scenario(str(Path(__file__).parents[1] / "hil" / "scenarios" / "faults_mixed.yaml"))
    from shared.config import to_mapping

    again = from_mapping(Scenario, to_mapping(sc))
    assert again == sc and isinstance(again.faults, FaultSpec)
    assert isinstance(again.faults.topics["nav"], Impairment)
