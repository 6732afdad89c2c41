"""The launcher's pieces, each alone (hil/harness/): the process groups' checks, the done board,
the lockstep clock against stand-in services, the collector, and how a restarted service is
told to rejoin. No process and no Zenoh session: what the multi-process tests cannot isolate."""

from __future__ import annotations

import queue
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.harness.collector import Collector
from hil.harness.dones import SERVICE_CLASSES, DoneBoard
from hil.harness.lockstep import LockstepClock
from hil.harness.options import Progress, RunError, RunOptions
from hil.harness.spawner import check_groups
from hil.harness.supervision import Supervision
from hil.trust.guard import HarnessGuard
from shared.names import SERVICES
from shared.protocol import TOPICS, AuvState, ClockTick, Done, decode
from tests.conftest import scenario

DT = 0.05


def _done(name: str, k: int, counts: dict[str, int] | None = None) -> Done:
    outs = SERVICE_CLASSES[name].OUTPUTS
    n = [int((counts or {}).get(t, 0)) for t in outs]
    return Done(
        seq=k,
        t_s=k * DT,
        tick=k,
        n_topics=len(outs),
        topic_ids=np.array([TOPICS[t].id for t in outs], np.uint32),
        put_counts=np.array(n, np.uint32),
    )


# -- process groups -----------------------------------------------------------------------------
def test_groups_are_checked_against_the_rest_of_the_launch(tmp_path: Path) -> None:
    sc = scenario("nominal")
    group = (("localizer", "controller"),)
    ok = check_groups(sc, RunOptions(out_dir=tmp_path, groups=group), lambda n: False)
    assert ok == (("localizer", "controller"),)
    with pytest.raises(RunError, match="--secure"):
        check_groups(sc, RunOptions(out_dir=tmp_path, groups=group, secure=True), lambda n: False)
    with pytest.raises(RunError, match="both external and in a group"):
        opts = RunOptions(out_dir=tmp_path, groups=group, external=("controller",))
        check_groups(sc, opts, lambda n: False)
    with pytest.raises(RunError, match="needs a process of its own"):
        check_groups(sc, RunOptions(out_dir=tmp_path, groups=group), lambda n: n == "localizer")
    with pytest.raises(RunError, match="unknown service"):
        check_groups(sc, RunOptions(out_dir=tmp_path, groups=(("localiser",),)), lambda n: False)


# -- the done board -----------------------------------------------------------------------------
def test_done_board_counts_zero_before_a_service_is_done() -> None:
    board = DoneBoard()
    plant = {TOPICS["auv_truth"].id: 0, TOPICS["nav"].id: 0}
    assert board.counts_of("plant") == plant
    assert board.tick_of("plant") == -1
    assert board.pending(0) == list(SERVICES) and board.pending(-1) == []
    board.dones["plant"] = _done("plant", 3, {"auv_truth": 4, "nav": 4})
    assert board.counts_of("plant") == {TOPICS["auv_truth"].id: 4, TOPICS["nav"].id: 4}
    assert "plant" not in board.pending(3) and "plant" in board.pending(4)


# -- the lockstep clock -------------------------------------------------------------------------
class _TickPub:
    def __init__(self, ticks: queue.SimpleQueue[ClockTick]) -> None:
        self.ticks = ticks

    def publish(self, msg: ClockTick) -> ClockTick:
        self.ticks.put(msg)
        return msg


class _Bus:
    def __init__(self) -> None:
        self.ticks: queue.SimpleQueue[ClockTick] = queue.SimpleQueue()

    def publisher(self, topic: Any) -> _TickPub:
        assert topic is TOPICS["tick"]
        return _TickPub(self.ticks)


class _NoFaults:
    faults_planned = False

    def __init__(self) -> None:
        self.prepared: list[int] = []

    def supervise_lockstep(self, k: int, t_s: float) -> None:
        self.prepared.append(k)

    def unsupervised_deaths(self, t_s: float, k: int) -> list[str]:
        return []


def _services(
    clock: LockstepClock, bus: _Bus, seen: list[int], silent: str = "", forge_at: int = -1
) -> threading.Thread:
    """Stand-in services: each tick they answer with every service's Done (but ``silent``'s);
    at tick ``forge_at`` a forged ship Done for a tick not yet issued comes first."""

    def serve() -> None:
        while True:
            try:
                tick = bus.ticks.get(timeout=30.0)
            except queue.Empty:
                return
            seen.append(tick.tick)
            if tick.tick == forge_at:
                clock._on_done("ship", _done("ship", tick.tick + 5).encode())
            for name in SERVICES:
                if name != silent:
                    clock._on_done(name, _done(name, tick.tick).encode())

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    return t


def _clock(guard: HarnessGuard, not_alive: Any = lambda names: []) -> LockstepClock:
    sc = scenario("nominal", duration_s=1.0)
    return LockstepClock(sc, DoneBoard(), guard, not_alive, lambda name: "", Progress(False))


def test_lockstep_issues_every_tick_once_all_are_done_and_refuses_a_forged_done() -> None:
    guard = HarnessGuard()
    clock, bus, seen, sup = _clock(guard), _Bus(), [], _NoFaults()
    _services(clock, bus, seen, forge_at=3)
    assert clock.run(bus, 20, sup) == 21  # type: ignore[arg-type]
    assert seen == list(range(21))
    assert sup.prepared == [0]  # without service faults the done callback issues 1..20
    assert clock.board.tick_of("ship") == 20
    assert guard.untrusted_by_topic() == {"done/ship": 1}
    assert clock.present_s() == pytest.approx(21 * DT)


def test_lockstep_stops_at_once_naming_a_silent_service_that_is_gone() -> None:
    guard = HarnessGuard()
    gone = lambda names: [n for n in names if n == "localizer"]  # noqa: E731
    clock, bus, seen = _clock(guard, gone), _Bus(), []
    _services(clock, bus, seen, silent="localizer")
    with pytest.raises(RunError, match=r"stalled at tick 0 .*no done from localizer.*not alive"):
        clock.run(bus, 20, _NoFaults())  # type: ignore[arg-type]
    assert seen == [0, 0]  # tick 0, and once more after TICK_RESEND_S (lockstep.py)
    assert clock.resends == 1


# -- the collector ------------------------------------------------------------------------------
def _auv(seq: int, t_s: float) -> bytes:
    return AuvState(seq=seq, t_s=t_s, x_m=1.0 + seq, y_m=2.0, psi_rad=0.1).encode()


def test_collector_keeps_plausible_states_and_knows_when_it_has_them_all() -> None:
    guard = HarnessGuard()
    collector = Collector(guard, lambda: 1.0)
    assert collector.last_auv_state() is None
    collector._on_recorded("auv_truth", _auv(0, 0.0))
    collector._on_recorded("auv_truth", _auv(1, 0.05))
    collector._on_recorded("auv_truth", _auv(2, 900.0))  # dated far beyond the present
    assert guard.untrusted_by_topic() == {"auv_truth": 1}
    last = collector.last_auv_state()
    assert last is not None and last.x_m == 2.0
    plant = _done("plant", 1, {"auv_truth": 2, "nav": 0})
    assert collector.complete([plant, None])
    assert not collector.complete([_done("plant", 2, {"auv_truth": 3, "nav": 0})])
    messages, bad = collector.messages()
    assert bad == 0 and [m.seq for m in messages["auv_truth"]] == [0, 1]


# -- rejoining after a restart -------------------------------------------------------------------
def test_a_restarted_service_rejoins_where_its_producers_and_predecessor_were(
    tmp_path: Path,
) -> None:
    sc = scenario("nominal")
    board = DoneBoard()
    board.dones["acquisition"] = _done("acquisition", 40, {"buffer": 41})
    board.dones["plant"] = _done("plant", 40, {"auv_truth": 41, "nav": 41})
    board.dones["localizer"] = _done("localizer", 39, {"fix": 40})
    opts = RunOptions(out_dir=tmp_path)
    # Only the done board and the retired statuses count here: no processes, no router.
    sup = Supervision(sc, opts, None, None, board, None, Progress(False))  # type: ignore[arg-type]
    sup.retired["localizer"] = [{"faults": {"fix": {"last_seq": 44}}}]
    rt = sup._rejoin_runtime("localizer", 41, 0.0)
    assert rt.start_tick == 41 and rt.clock == "lockstep" and rt.seed == sc.seed
    assert dict(rt.taken_base) == {"buffer": 41, "nav": 41}
    assert rt.put_base == (("fix", 40, 44),)  # its count, and its predecessor's last seq


def test_a_proxy_done_counts_what_the_dead_service_had_put(tmp_path: Path) -> None:
    put: list[tuple[str, bytes]] = []

    class _Router:
        class bus:  # noqa: N801 - stands in for the router's Bus
            @staticmethod
            def put_key(key: str, payload: bytes) -> None:
                put.append((key, payload))

    board = DoneBoard()
    board.dones["controller"] = _done("controller", 7, {"thrust": 8})
    opts = RunOptions(out_dir=tmp_path)
    sc = scenario("nominal")
    sup = Supervision(sc, opts, None, _Router(), board, None, Progress(False))  # type: ignore[arg-type]
    sup._proxy_done("controller", 9, 9 * DT)
    (key, payload), = put
    d = decode(payload, Done)
    assert key == "hil/auv1/clock/done/controller" and d.tick == 9
    assert d.counts() == {TOPICS["thrust"].id: 8} and board.tick_of("controller") == 9
