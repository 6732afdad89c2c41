"""Realtime clocking: the timer's phase (the acquisition publishes its window after the truth
has come) and the epoch taken from the launcher's time beacons.

No Zenoh here: the Runner is given a stand-in bus, and a service records when its timer fired.
The check is one-sided (a timer may be late on a loaded machine, never early), so it does not
depend on the machine's speed.
"""

from __future__ import annotations

import threading
import time
from typing import Any, ClassVar

import pytest

from services.acquisition.service import AcquisitionConfig, AcquisitionService
from services.controller.service import ControllerService
from services.localizer.service import LocalizerService
from services.modem.service import ModemService
from services.plant.service import PlantService
from services.ship.service import ShipService
from shared import runtime
from shared.bus import BusConfig
from shared.config import ConfigError, from_mapping
from shared.protocol import ClockTick
from shared.runtime import Outputs, RuntimeConfig, Service
from tests.conftest import FakeBus


class _Timed(Service[Any]):
    NAME = "timed"
    PHASE_S: ClassVar[float] = 0.03
    REALTIME_PERIOD_S = 0.02

    def __init__(self, cfg: Any, rt: RuntimeConfig, out: Outputs) -> None:
        super().__init__(cfg, rt, out)
        self.fired: list[tuple[int, float]] = []

    def realtime_phase_s(self) -> float:
        return self.PHASE_S

    def step(self, t_s: float, k: int) -> None:
        self.fired.append((k, t_s))


def test_timer_fires_at_its_phase_never_before(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(runtime, "Bus", FakeBus)
    rt = RuntimeConfig(clock="realtime", start="immediately")
    runner = runtime.Runner(_Timed, None, BusConfig(), rt)
    th = threading.Thread(target=runner.run, daemon=True)
    th.start()
    deadline = time.monotonic() + 10.0
    svc = runner.service
    assert isinstance(svc, _Timed)
    while len(svc.fired) < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    runner.stop.set()
    th.join(timeout=5.0)
    assert not th.is_alive()
    assert len(svc.fired) >= 5
    for k, t_s in svc.fired:
        # Step k is due at phase + k periods (epoch = start); late is allowed, early is not.
        assert t_s >= _Timed.PHASE_S + k * _Timed.REALTIME_PERIOD_S - 1e-6, (k, t_s)


def test_acquisition_phase_is_its_configured_lag() -> None:
    cfg = from_mapping(AcquisitionConfig, {"realtime_lag_s": 0.01}, "test", "service")
    svc = AcquisitionService(cfg, RuntimeConfig(clock="realtime"), Outputs.__new__(Outputs))
    assert svc.realtime_phase_s() == 0.01
    assert AcquisitionConfig().realtime_lag_s == 0.005
    for cls in (ShipService, PlantService, LocalizerService, ControllerService, ModemService):
        assert cls.realtime_phase_s is Service.realtime_phase_s, cls  # no phase of their own


@pytest.mark.parametrize("bad", [-0.001, 0.05, 0.2, float("nan")])
def test_acquisition_lag_out_of_range_is_refused(bad: float) -> None:
    with pytest.raises(ConfigError, match="realtime_lag_s"):
        from_mapping(AcquisitionConfig, {"realtime_lag_s": bad}, "scenario.yaml", "service")


def _beacon(t_s: float) -> bytes:
    return ClockTick(seq=1, t_s=t_s, tick=0, dt_s=0.05).encode()


def test_epoch_follows_the_fastest_time_beacon(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(runtime, "Bus", FakeBus)
    runner = runtime.Runner(_Timed, None, BusConfig(), RuntimeConfig(clock="realtime"))
    assert runner.epoch is None
    runner._deliver("\x00tick", _beacon(10.0))
    first = runner.epoch
    assert first is not None and abs(first - (time.monotonic() - 10.0)) < 1.0
    # A beacon that says "later" than the first implied: the first had been delayed by ~1 s.
    runner._deliver("\x00tick", _beacon(11.0))
    assert runner.epoch is not None and runner.epoch < first - 0.9
    moved = runner.epoch
    # A beacon delayed by a stall (it says "earlier") does not move t = 0 back.
    runner._deliver("\x00tick", _beacon(5.0))
    assert runner.epoch == moved


@pytest.mark.parametrize(
    "rt",
    [
        RuntimeConfig(clock="realtime", start="immediately"),
        RuntimeConfig(clock="realtime", epoch_monotonic=123.0),
    ],
    ids=["start-immediately", "epoch-given"],
)
def test_a_given_epoch_is_never_moved_by_beacons(
    monkeypatch: pytest.MonkeyPatch, rt: RuntimeConfig
) -> None:
    monkeypatch.setattr(runtime, "Bus", _RejectingBus)
    runner = runtime.Runner(_Timed, None, BusConfig(), rt)
    before = runner.epoch
    assert before is not None
    runner._deliver("\x00tick", _beacon(1e6))
    assert runner.epoch == before
    # ... and one that far ahead is refused and counted (shared/plausibility.py).
    assert runner.bus.rejects == [("tick", "beacon_ahead")]  # type: ignore[attr-defined]


class _RejectingBus(FakeBus):
    """A FakeBus that records rejects instead of failing on them."""

    def __init__(self, cfg: object, name: str) -> None:
        super().__init__(cfg, name)
        self.rejects: list[tuple[str, str]] = []

    def reject(self, topic: str, code: str, detail: str = "") -> None:
        self.rejects.append((topic, code))
