"""The clock master's rules (services/clock/core.py) and its configuration, without I/O."""

from __future__ import annotations

import pytest

from services.clock.core import BeaconClock, ClockConfig, epoch_from_answers
from services.clock.service import load, parse_args
from shared.config import ConfigError
from shared.names import SERVICES


def test_epoch_from_answers_is_the_median_of_late_estimates() -> None:
    assert epoch_from_answers([]) is None
    # Three services at t = 0 = 100.0 s; their answers arrived 1, 2 and 30 ms late.
    got = epoch_from_answers([(112.001, 12.0), (112.502, 12.5), (113.03, 13.0)])
    assert got is not None
    epoch, spread = got
    assert epoch == pytest.approx(100.002) and spread == pytest.approx(0.029)
    assert epoch >= 100.0  # late, never early: the services' min-delay filter ignores it


def test_beacons_say_the_run_time_on_a_one_second_grid() -> None:
    clock = BeaconClock(50.0, ClockConfig(dt_s=0.05))
    assert clock.due_in(50.0) == 0.0
    b0 = clock.beacon(50.0)
    assert (b0.t_s, b0.tick, b0.dt_s) == (0.0, 0, 0.05)
    assert clock.due_in(50.3) == pytest.approx(0.7)
    b1 = clock.beacon(51.02)  # a little late: says so, and the grid does not drift
    assert b1.t_s == pytest.approx(1.02) and b1.tick == 1
    assert clock.due_in(51.02) == pytest.approx(0.98)
    restarted = BeaconClock(50.0, ClockConfig())  # a restarted master continuing t = 0 = 50 s
    b = restarted.beacon(57.4)
    assert b.tick == 7 and b.t_s == pytest.approx(7.4)
    assert restarted.due_in(57.4) == pytest.approx(0.6)


def test_config_defaults_and_refusals(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in ("HIL_CONFIG", "HIL_CONNECT", "HIL_CLOCK", "HIL_CLOCK_WAIT_FOR", "HIL_MODE"):
        monkeypatch.delenv(var, raising=False)
    cfg, bus = load(parse_args(["--connect", "tcp/127.0.0.1:7447"]))
    assert cfg.wait_for == SERVICES and bus.connect == ("tcp/127.0.0.1:7447",)
    cfg, _ = load(parse_args(["--wait-for", "none"]))
    assert cfg.wait_for == ()
    monkeypatch.setenv("HIL_CLOCK_WAIT_FOR", "ship,plant")
    cfg, _ = load(parse_args([]))
    assert cfg.wait_for == ("ship", "plant")
    with pytest.raises(ConfigError, match="realtime only"):
        load(parse_args(["--clock", "lockstep"]))
    with pytest.raises(ValueError, match="beacon_period_s"):
        ClockConfig(beacon_period_s=0.0)
