"""What was taken off a lockstep tick's path (docs/performance.md, "Where a lockstep tick goes"),
and the instruments that cut a tick into harness, services and transport.

* a process group holds its Zenoh puts until its lock is released and sends them dones first,
  each key in publishing order (shared/group.py);
* a Done's counts are made once and cannot be changed by a reader (shared/protocol.py);
* the harness judges a recorded message's track when it decodes the run's messages, not on
  arrival, and still keeps a forged one out of the metrics (hil/harness/collector.py);
* a tick that a service missed is sent again (hil/harness/lockstep.py);
* ``/proc`` samples and the per-tick breakdown of ``hil bench`` (hil/studies/).
"""

from __future__ import annotations

import os
import queue
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.harness.collector import Collector
from hil.harness.dones import DoneBoard
from hil.harness.lockstep import TICK_RESEND_S, LockstepClock
from hil.harness.options import Progress
from hil.harness.run_record import RunRecord
from hil.harness.scenario import load_scenario
from hil.harness.spawner import SINGLE_THREADED_MATH, child_env
from hil.studies.bench import _breakdown_lines, machine_loop_ns, tick_breakdown
from hil.studies.proc_stats import ProcSample, per_tick, sample, sample_family
from hil.trust.guard import HarnessGuard
from shared.group import GroupLock, LocalLinks
from shared.names import SERVICES
from shared.protocol import AuvState, Done
from shared.security import RunAuth, mac_tag, sender_key
from tests.test_harness_pieces import _Bus, _done, _NoFaults


# -- process groups: held puts ------------------------------------------------------------------
def test_a_group_holds_its_zenoh_puts_until_the_lock_is_released_dones_first() -> None:
    links = LocalLinks(["k/data", "k/done"])
    lock = GroupLock(links)
    wire: list[str] = []

    def data(p: bytes) -> None:
        wire.append(f"data:{p.decode()}")

    def done(p: bytes) -> None:
        wire.append(f"done:{p.decode()}")

    def reader(tag: str, payload: bytes) -> None:  # a member reading k/data publishes too
        with lock:
            links.put(data, b"reply-" + payload)

    links.add_reader("k/data", "d", reader)
    with lock:
        links.put(data, b"1")
        links.send("k/data", b"1")
        links.put(data, b"2")
        links.put(done, b"k", done=True)
        with lock:  # nested: still held
            links.put(data, b"3")
        assert wire == []  # nothing leaves while the lock is held
    # The member's reply (made while the lock drained) goes out in the same flush.
    assert wire == ["done:k", "data:1", "data:2", "data:3", "data:reply-1"]
    assert links.flushes == 1 and links.sent == 5
    links.put(data, b"4")  # outside the lock: at once
    assert wire[-1] == "data:4" and links.sent == 6


def test_a_put_from_a_thread_without_the_lock_is_sent_at_once() -> None:
    links = LocalLinks([])
    lock = GroupLock(links)
    wire: list[bytes] = []
    with lock:
        other = threading.Thread(target=links.put, args=(wire.append, b"other"))
        other.start()
        other.join()
        assert wire == [b"other"]  # not held behind a lock its thread does not hold
        links.put(wire.append, b"mine")
        assert wire == [b"other"]
    assert wire == [b"other", b"mine"]


def test_a_failed_put_in_a_flush_does_not_lose_the_others() -> None:
    import zenoh

    links = LocalLinks([])
    lock = GroupLock(links)
    wire: list[bytes] = []

    def broken(p: bytes) -> None:
        raise zenoh.ZError("session closed")

    with lock:
        links.put(broken, b"a")
        links.put(wire.append, b"b")
    assert wire == [b"b"]


# -- Done counts --------------------------------------------------------------------------------
def test_done_counts_are_made_once_and_read_only() -> None:
    d = Done(
        seq=3, t_s=0.15, tick=3, n_topics=2,
        topic_ids=np.array([7, 9], np.uint32), put_counts=np.array([4, 5], np.uint32),
    )  # fmt: skip
    counts = d.counts()
    assert counts == {7: 4, 9: 5} and all(type(k) is int for k in counts)
    assert d.counts() is counts
    with pytest.raises(TypeError):
        counts[7] = 99  # type: ignore[index]
    again = d.with_seq(4)
    assert again.counts() == counts and again.seq == 4
    bad = Done(seq=1, t_s=0.0, tick=1, n_topics=2, topic_ids=np.array([1, 2], np.uint32))
    with pytest.raises(ValueError, match="2 topic ids but 0 put counts"):
        bad.counts()


def test_cached_sender_keys_and_one_shot_macs_match_the_documented_construction() -> None:
    import hashlib
    import hmac

    secret = os.urandom(32)
    key = hmac.new(secret, b"hil-run-key\x00plant", hashlib.sha256).digest()
    assert sender_key(secret, "plant") == key
    payload = os.urandom(1000)
    want = hmac.new(key, b"hil/auv1/nav/auv\x00" + payload, hashlib.sha256).digest()[:16]
    assert mac_tag(key, "hil/auv1/nav/auv", payload) == want
    auth = RunAuth(secret=secret)
    att = auth.sign("plant", "hil/auv1/nav/auv", payload)
    assert att is not None and att.endswith(want)
    assert sender_key(os.urandom(32), "plant") != key  # another run's secret, another key


# -- the collector: tracks judged when decoded ---------------------------------------------------
def _auv(seq: int, t_s: float, track_end_s: float | None = None) -> bytes:
    if track_end_s is None:
        return AuvState(seq=seq, t_s=t_s, x_m=1.0 + seq).encode()
    track = np.zeros((2, 7))
    track[:, 0] = [t_s - 0.05, track_end_s]
    return AuvState(seq=seq, t_s=t_s, x_m=1.0 + seq, n_track=2, track=track).encode()


def test_a_forged_track_is_kept_out_of_the_metrics_and_counted() -> None:
    guard = HarnessGuard()
    collector = Collector(guard, lambda: 10.0)
    collector._on_recorded("auv_truth", _auv(0, 0.0))
    collector._on_recorded("auv_truth", _auv(1, 0.05, track_end_s=0.05))
    collector._on_recorded("auv_truth", _auv(2, 0.1, track_end_s=500.0))  # into the future
    assert guard.untrusted_by_topic() == {}  # not judged on arrival: off the tick's path
    last = collector.last_auv_state()
    assert last is not None and last.seq == 1  # a restart never resumes from the forgery
    messages, bad = collector.messages()
    assert bad == 0 and [m.seq for m in messages["auv_truth"]] == [0, 1]
    assert guard.untrusted_by_topic() == {"auv_truth": 1}
    assert collector.taken == 3


# -- the lockstep clock sends a missed tick again -----------------------------------------------
def test_a_tick_lost_on_the_way_is_sent_again_and_the_run_goes_on() -> None:
    sc = load_scenario("nominal")
    clock = LockstepClock(
        sc, DoneBoard(), HarnessGuard(), lambda names: [], lambda n: "", Progress(False)
    )
    bus, seen = _Bus(), []

    def services() -> None:  # the first tick 0 is lost; every later tick is answered
        while True:
            try:
                tick = bus.ticks.get(timeout=30.0)
            except queue.Empty:
                return
            seen.append(tick.tick)
            if len(seen) == 1:
                continue
            for name in SERVICES:
                clock._on_done(name, _done(name, tick.tick).encode())

    threading.Thread(target=services, daemon=True).start()
    assert clock.run(bus, 5, _NoFaults()) == 6  # type: ignore[arg-type]
    assert seen == [0, 0, 1, 2, 3, 4, 5]
    assert clock.resends == 1 and TICK_RESEND_S < 2.0  # before the first slow report


# -- instruments ----------------------------------------------------------------------------------
def test_proc_samples_of_this_process_and_its_children() -> None:
    if not os.path.exists("/proc/self/stat"):
        pytest.skip("no /proc")
    me = sample(os.getpid())
    assert me is not None and me.threads >= 1 and me.cpu_s >= 0 and me.switches > 0
    x = 0.0
    for i in range(200_000):  # burn a little CPU: the next sample has more
        x += i
    later = sample(os.getpid())
    assert later is not None and later.cpu_s >= me.cpu_s and later.switches >= me.switches
    assert sample(2**22 + 12345) is None  # beyond pid_max: gone
    assert os.getpid() in sample_family(os.getpid())
    rows = per_tick({"a": ProcSample(1.0, 10, 3, 7)}, {"a": ProcSample(1.5, 60, 4, 107)}, 100)
    assert rows == {"a": {"cpu_ms": 5.0, "wakeups": 0.5, "preempted": 1.0, "threads": 4}}
    assert per_tick({"a": ProcSample(1.0, 10, 3)}, {}, 100) == {}


def test_tick_breakdown_splits_cpu_into_steps_runtime_and_harness() -> None:
    me = os.getpid()
    statuses = {n: {"step_cpu_s": 0.01} for n in SERVICES}  # 0.1 ms per tick each
    pids = {n: 1000 + i for i, n in enumerate(SERVICES)}
    pids["localizer"] = pids["acquisition"]  # a group: one process, two names
    rec = RunRecord(
        messages={}, statuses=statuses, pids=pids, wall_s=0.5, sim_s=5.0, ticks=100,
        router_locator="", harness_messages={"recorded_in": 700, "dones_in": 600, "ticks_out": 100},
    )  # fmt: skip
    before = {p: ProcSample(1.0, 0, 5) for p in (*pids.values(), me)}
    after = {p: ProcSample(1.05, 400, 5) for p in (*pids.values(), me)}  # 0.5 ms, 4 each
    b = tick_breakdown(rec, {"ready": before, "end": after}, inproc_ms=1.25)
    assert b["wall_ms"] == 5.0 and b["inproc_ms"] == 1.25 and b["ticks"] == 100
    assert "acquisition+localizer" in b["processes"] and "localizer" not in b["processes"]
    group = b["processes"]["acquisition+localizer"]
    assert group["cpu_ms"] == pytest.approx(0.5) and group["step_cpu_ms"] == pytest.approx(0.2)
    n_proc = len(SERVICES) - 1
    assert b["cpu_ms"]["services_steps"] == pytest.approx(0.1 * len(SERVICES))
    assert b["cpu_ms"]["runtime_transport"] == pytest.approx(0.5 * n_proc - 0.1 * len(SERVICES))
    assert b["cpu_ms"]["harness"] == pytest.approx(0.5)
    assert b["processes"]["launcher"]["messages_in"] == 13.0
    assert b["processes"]["launcher"]["messages_out"] == 1.0
    assert b["wakeups"] == pytest.approx(4.0 * (n_proc + 1))
    lines = _breakdown_lines({"all": b})
    assert lines[-1].split()[:3] == ["all", "5.00", "1.25"]


def test_machine_loop_is_measured_in_ns_per_iteration() -> None:
    ns = machine_loop_ns(20_000)
    assert 0.1 < ns < 10_000


def test_services_run_single_threaded_math_unless_the_user_says_otherwise(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    env = child_env({})
    assert env["OPENBLAS_NUM_THREADS"] == "1" and env["OMP_NUM_THREADS"] == "3"
    assert set(SINGLE_THREADED_MATH) <= set(env)


# -- settings tried in hil bench --settings --------------------------------------------------------
def test_zenoh_settings_are_checked_and_name_the_variable() -> None:
    import zenoh

    from hil.studies import bench_settings
    from shared.bus import ZENOH_SETTINGS_ENV, zenoh_settings

    assert bench_settings.ZENOH_SETTINGS_ENV == ZENOH_SETTINGS_ENV  # its light-import copy

    assert zenoh_settings("") == ({}, {})
    config, pub = zenoh_settings(
        '{"config": {"transport/shared_memory/enabled": false},'
        ' "publisher": {"express": true, "priority": "REAL_TIME"}}'
    )
    assert config == {"transport/shared_memory/enabled": False}
    assert pub == {"express": True, "priority": zenoh.Priority.REAL_TIME}
    for bad, why in (
        ("{", "not JSON"),
        ('{"nope": 1}', '"config" and/or "publisher"'),
        ('{"publisher": {"reliable": true}}', '"express" and "priority"'),
        ('{"publisher": {"express": "yes"}}', "true or false"),
        ('{"publisher": {"priority": "URGENT"}}', "not a zenoh.Priority"),
        ('{"config": [1]}', "map Zenoh config paths"),
    ):
        with pytest.raises(ValueError, match=why) as info:
            zenoh_settings(bad)
        assert ZENOH_SETTINGS_ENV in str(info.value)


def test_an_unknown_zenoh_setting_stops_the_run_before_anything_starts(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from hil.harness.launcher import run_scenario
    from hil.harness.options import RunError, RunOptions
    from shared.bus import ZENOH_SETTINGS_ENV

    monkeypatch.setenv(ZENOH_SETTINGS_ENV, '{"config": {"transport/no_such_key": 1}}')
    with pytest.raises(RunError, match=r"no_such_key.*unknown key"):
        run_scenario(load_scenario("nominal"), RunOptions(out_dir=tmp_path, progress=False))
    assert not (tmp_path / "config").exists()  # no service was configured, none started


@pytest.mark.multiproc
def test_hil_bench_settings_measures_a_setting_beside_nothing_else(
    tmp_path: Path, no_orphans: None
) -> None:
    import json
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "hil", "bench", "--settings"]
    bad = subprocess.run([*cmd, "turbo"], capture_output=True, text=True, check=False)
    assert bad.returncode == 2 and "unknown turbo" in bad.stderr and "lowlatency" in bad.stderr
    proc = subprocess.run(
        [*cmd, "no_shared_memory", "--quick", "--json", "--out", str(tmp_path / "b")],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    s = doc["settings"]["no_shared_memory"]
    assert list(doc["settings"]) == ["no_shared_memory"] and s["errors"] == []
    assert s["env"] == {"config": {"transport/shared_memory/enabled": False}}
    assert s["e2e_ms_p50"] > 0.0 and s["lockstep_all_ms_per_tick"] > 0.0
    assert s["large_delivered"] == 20 and s["lockstep_all_wakeups"] > 0.0


# -- a live view that nobody watches takes nothing in -------------------------------------------
class _FakeSub:
    def __init__(self, log: list[str]) -> None:
        self.log = log

    def undeclare(self) -> None:
        self.log.append("undeclare")


class _FakeSession:
    def __init__(self) -> None:
        self.log: list[str] = []

    def declare_subscriber(self, key: str, handler: Any) -> _FakeSub:
        self.log.append(f"declare {key}")
        return _FakeSub(self.log)


def test_the_view_subscribes_to_the_run_only_while_a_client_watches() -> None:
    from hil.observe.foxglove.live import LiveView

    live = LiveView(prefix="p", vehicle="v")
    live.viewer(1, 10, True)  # before joining the run: remembered
    session = _FakeSession()
    with live._demand:
        live._session = session  # type: ignore[assignment]
        live._follow_demand()
    assert session.log == ["declare p/v/**"]
    live.viewer(1, 11, True)
    live.viewer(1, 10, False)
    assert session.log == ["declare p/v/**"]  # one channel still watched
    live.viewer(1, 11, False)
    assert session.log == ["declare p/v/**", "undeclare"]
    live.viewer(2, 10, True)
    assert session.log[-1] == "declare p/v/**" and live.attached == 2
    with live._demand:
        live._viewers.clear()
        live._follow_demand()
    assert session.log[-1] == "undeclare"


def test_a_client_that_goes_away_is_no_longer_a_viewer() -> None:
    import asyncio
    import json
    import time

    import websockets

    from hil.observe.foxglove.live import LiveView

    live = LiveView(port=0)
    live.serve()
    try:

        async def watch_then_leave() -> int:
            url = f"ws://127.0.0.1:{live.port}"
            async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
                while True:
                    doc = json.loads(await asyncio.wait_for(ws.recv(), 30.0))
                    if doc["op"] == "advertise":
                        break
                first = doc["channels"][0]["id"]
                await ws.send(json.dumps(
                    {"op": "subscribe", "subscriptions": [{"id": 1, "channelId": first}]}
                ))  # fmt: skip
                deadline = time.monotonic() + 30.0
                while not live._viewers and time.monotonic() < deadline:
                    await asyncio.sleep(0.02)
                return len(live._viewers)

        assert asyncio.run(watch_then_leave()) == 1
        deadline = time.monotonic() + 30.0
        while live._viewers and time.monotonic() < deadline:
            time.sleep(0.02)
        assert live._viewers == set()
    finally:
        live.close()
