"""Forged and flooded messages from an outside Zenoh session (no --secure): refused, counted as
untrusted, and unable to stall or change a lockstep run (issue 12, docs/security.md).

The intruder is a client of the run's own router on loopback, as a laptop on the lab network
would be; it starts when the run is ready and acts once it has seen a given tick.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from hil.harness.launcher import run_scenario
from hil.harness.options import RunOptions
from hil.harness.run_record import RunRecord
from hil.results.document import metrics_document
from hil.results.series import build_series, write_series_csv
from shared.bus import BusConfig, zenoh_config
from shared.names import SERVICES
from shared.protocol import (
    TOPICS,
    AcqBuffer,
    AuvState,
    ClockTick,
    Done,
    ThrustCommand,
    decode,
    done_key,
)
from tests.conftest import CleanRun, scenario

pytestmark = pytest.mark.multiproc

PREFIX, VEHICLE = "hil", "auv1"


def key(topic: str) -> str:
    return TOPICS[topic].key(PREFIX, VEHICLE)


def done(tick: int, ids: list[int], counts: list[int], dt_s: float = 0.05) -> bytes:
    return Done(
        seq=tick,
        t_s=tick * dt_s,
        tick=tick,
        n_topics=len(ids),
        topic_ids=np.array(ids, np.uint32),
        put_counts=np.array(counts, np.uint32),
    ).encode()


@dataclass
class Intruder:
    """An outside session on the run's router that runs ``attack(session, k)`` once, on the
    first tick k >= ``at_tick`` it sees (on Zenoh's thread, so the clock is at k meanwhile)."""

    attack: Callable[[zenoh.Session, int], None]
    at_tick: int = 10
    session: zenoh.Session | None = None
    fired: threading.Event = field(default_factory=threading.Event)
    error: list[BaseException] = field(default_factory=list)

    def start(self, locator: str) -> None:
        cfg = BusConfig(prefix=PREFIX, vehicle=VEHICLE, mode="client", connect=(locator,))
        self.session = zenoh.open(zenoh_config(cfg))
        self._sub = self.session.declare_subscriber(key("tick"), self._on_tick)

    def _on_tick(self, sample: zenoh.Sample) -> None:
        if self.fired.is_set():
            return
        k = decode(sample.payload.to_bytes(), ClockTick).tick
        if k < self.at_tick:
            return
        self.fired.set()
        try:
            assert self.session is not None
            self.attack(self.session, k)
        except BaseException as exc:  # reported by the test
            self.error.append(exc)

    def close(self) -> None:
        if self.session is not None:
            self.session.close()


def run(out: Path, sc: Any, intruder: Intruder | None = None) -> RunRecord:
    opts = RunOptions(out_dir=out, progress=False)
    if intruder is not None:
        opts = replace(opts, on_ready=intruder.start)
    try:
        return run_scenario(sc, opts)
    finally:
        if intruder is not None:
            intruder.close()


def same_series(a: RunRecord, b: RunRecord, tmp: Path) -> None:
    """series.csv of the two runs, byte for byte."""
    write_series_csv(tmp / "a.csv", build_series(a.messages))
    write_series_csv(tmp / "b.csv", build_series(b.messages))
    assert (tmp / "a.csv").read_bytes() == (tmp / "b.csv").read_bytes()


@pytest.fixture
def clean(clean_nominal_2s: CleanRun) -> RunRecord:
    """The reference: the same short lockstep run with nobody else on the bus (run once for
    the session: conftest.py, ``clean_nominal_2s``)."""
    return clean_nominal_2s.rec


def test_forged_ticks_and_dones_neither_stall_nor_change_lockstep(
    clean: RunRecord, tmp_path: Path, no_orphans: None
) -> None:
    dt = 0.05
    plant_ids = [TOPICS["auv_truth"].id, TOPICS["nav"].id]

    def attack(s: zenoh.Session, k: int) -> None:
        s.put(key("tick"), ClockTick(seq=1, t_s=(k + 10) * dt, tick=k + 10, dt_s=dt).encode())
        # A done ten ticks ahead, one for tick 0 (the past), and one of the plant's counting
        # the localizer's fix topic.
        s.put(done_key(PREFIX, VEHICLE, "localizer"), done(k + 10, [TOPICS["fix"].id], [k + 10]))
        s.put(done_key(PREFIX, VEHICLE, "acquisition"), done(0, [TOPICS["buffer"].id], [0]))
        s.put(done_key(PREFIX, VEHICLE, "plant"), done(k, [*plant_ids, TOPICS["fix"].id], [1] * 3))

    intruder = Intruder(attack)
    rec = run(tmp_path / "attacked", scenario("nominal", duration_s=2.0), intruder)
    assert intruder.fired.is_set() and not intruder.error
    assert rec.ticks == clean.ticks
    same_series(rec, clean, tmp_path)
    doc, _ = metrics_document(scenario("nominal", duration_s=2.0), rec)
    assert doc["complete"] is True
    u = doc["untrusted"]
    # ship and plant take ticks; every reader of the three services' dones, and the harness
    assert u.get("tick", 0) == 2, u
    assert u.get("done/localizer", 0) >= 2 and u.get("done/acquisition", 0) >= 2, u
    assert u.get("done/plant", 0) == 5, u  # its four readers and the harness
    assert doc["untrusted_total"] == sum(u.values())


def test_forged_track_and_out_of_window_messages_are_refused(
    clean: RunRecord, tmp_path: Path, no_orphans: None
) -> None:
    dt = 0.05

    def attack(s: zenoh.Session, k: int) -> None:
        t = k * dt
        future = np.array([[t, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [t + 5.0, 40, 40, 0, 0, 0, 0]])
        s.put(key("auv_truth"), AuvState(seq=10**6, t_s=t, n_track=2, track=future).encode())
        s.put(key("auv_truth"), AuvState(seq=3, t_s=t + 100.0).encode())  # dated far ahead
        s.put(key("thrust"), ThrustCommand(seq=4_000_000_000, t_s=t, tau_surge_n=900.0).encode())
        # A buffer the localizer cannot use (16 channels): refused, never reaches Algorithm 1.
        s.put(
            key("buffer"),
            AcqBuffer(
                seq=9_000_000,
                t_s=t,
                n_channels=16,
                n_samples=500,
                samples=np.zeros((16, 500), np.float32),
            ).encode(),
        )

    intruder = Intruder(attack)
    rec = run(tmp_path / "attacked", scenario("nominal", duration_s=2.0), intruder)
    assert intruder.fired.is_set() and not intruder.error
    doc, _ = metrics_document(scenario("nominal", duration_s=2.0), rec)
    u = doc["untrusted"]
    assert u.get("auv_truth", 0) >= 4, u  # acquisition, modem and the harness, both forgeries
    assert u.get("thrust", 0) >= 1 and u.get("buffer", 0) >= 1, u
    # Refused for want of the run's MAC before any plausibility check (issue 21).
    assert rec.statuses["localizer"]["reject_reasons"].get("unattributed", 0) >= 1
    # The run is not derailed: the AUV ends where the clean run's AUV ends.
    sa, sb = build_series(rec.messages), build_series(clean.messages)
    assert abs(sa["auv_x_m"][-1] - sb["auv_x_m"][-1]) < 0.05
    assert abs(sa["auv_y_m"][-1] - sb["auv_y_m"][-1]) < 0.05
    assert doc["complete"] is True


def test_reject_reasons_stay_bounded_under_many_distinct_bad_values(
    tmp_path: Path, no_orphans: None
) -> None:
    """Thousands of out-of-range thrusts, each with another value: the plant's status keeps
    one counter per reason code, not one per value."""

    def attack(s: zenoh.Session, k: int) -> None:
        pub = s.declare_publisher(key("thrust"))
        for i in range(3000):
            pub.put(ThrustCommand(seq=i, t_s=k * 0.05, tau_surge_n=2e5 + i).encode())
        time.sleep(0.5)

    intruder = Intruder(attack, at_tick=5)
    rec = run(tmp_path / "attacked", scenario("nominal", duration_s=2.0), intruder)
    assert intruder.fired.is_set() and not intruder.error
    st = rec.statuses["plant"]
    assert st["rejected_by_topic"].get("thrust", 0) >= 1000, st["rejected_by_topic"]
    allowed = {"malformed", "seq_window", "future_dated", "flood", "unattributed"}
    assert set(st["reject_reasons"]) <= allowed
    assert len(st["last_reject"]) < 40


def test_one_oversized_put_does_not_jam_the_run(
    clean: RunRecord, tmp_path: Path, no_orphans: None
) -> None:
    """50 MB with BLOCK on a topic the harness and two services read: every receiving link
    drops it (shared.bus.MAX_MESSAGE_BYTES) and the run completes unchanged."""

    def attack(s: zenoh.Session, k: int) -> None:
        big = AuvState(seq=1, t_s=k * 0.05).encode() + bytes(50_000_000)
        threading.Thread(
            target=s.put,
            args=(key("auv_truth"), big),
            kwargs={"congestion_control": zenoh.CongestionControl.BLOCK},
            daemon=True,
        ).start()

    intruder = Intruder(attack)
    rec = run(tmp_path / "attacked", scenario("nominal", duration_s=2.0), intruder)
    assert intruder.fired.is_set() and not intruder.error
    assert rec.ticks == clean.ticks
    same_series(rec, clean, tmp_path)
    assert all(st.get("rejected", 0) == 0 for st in rec.statuses.values())  # never delivered


def test_receive_limit_is_in_every_session_config() -> None:
    from shared.bus import LINK_MAX_MESSAGE_BYTES, MAX_MESSAGE_BYTES

    # the link's limit counts Zenoh's own header too: a little room above the payload limit
    assert MAX_MESSAGE_BYTES < LINK_MAX_MESSAGE_BYTES <= MAX_MESSAGE_BYTES + (64 << 10)
    for mode in ("router", "peer", "client"):
        c = zenoh_config(BusConfig(mode=mode))  # type: ignore[arg-type]
        assert int(c.get_json("transport/link/rx/max_message_size")) == LINK_MAX_MESSAGE_BYTES


def _rss_kb(pid: int) -> int:
    """Resident memory of ``pid``, kB (-1 once it has exited)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return -1
    for line in text.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


FLOOD = """
import sys, time
import numpy as np
import zenoh
from shared.bus import BusConfig, zenoh_config
from shared.protocol import TOPICS, AcqBuffer, ThrustCommand
locator, t, seconds, n = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
s = zenoh.open(zenoh_config(BusConfig(mode="client", connect=(locator,))))
pubs = [s.declare_publisher(TOPICS[n].key("hil", "auv1")) for n in ("buffer", "thrust")]
payloads = [
    AcqBuffer(
        seq=7, t_s=t, n_channels=4, n_samples=n, samples=np.ones((4, n), np.float32)
    ).encode(),
    ThrustCommand(seq=7, t_s=t, tau_surge_n=500.0).encode(),
]
n = 0
t_end = time.monotonic() + seconds
while time.monotonic() < t_end:
    t0 = time.monotonic()
    for _ in range(100):  # 100 per 10 ms on each key: 10 kHz each
        for pub, p in zip(pubs, payloads):
            pub.put(p)
    n += 200
    time.sleep(max(0.0, 0.01 - (time.monotonic() - t0)))
print(n)
s.close()
"""


def test_a_10khz_flood_neither_stalls_lockstep_nor_grows_memory(
    tmp_path: Path, no_orphans: None
) -> None:
    """10 kHz on acq/buffer and on ctrl/thrust for 1.5 s of wall time, from another process
    on the run's router: the forged messages are refused (most of them undecoded, by the
    intake gate) and counted, the run completes, and the services' memory does not grow.

    The buffers are small (4 x 8 samples): a flood of full 16 kB buffers at 10 kHz (160 MB/s)
    saturates the localizer's receive thread on this 2-core machine whatever the service does
    with them, its links' 1 s lease expires, and lockstep stalls; only --secure (the router's
    access control) stops that one (docs/security.md)."""
    import subprocess
    import sys

    from shared.bus import query_json
    from shared.names import SERVICES
    from shared.protocol import status_key

    rss: dict[str, list[int]] = {}
    sent: list[int] = []
    locator: list[str] = []

    def flood(s: zenoh.Session, k: int) -> None:
        def go() -> None:
            procs = {}
            for name in SERVICES:
                for st in query_json(s, status_key(PREFIX, VEHICLE, name), 5.0):
                    procs[name] = int(st["pid"])
            before = {n: _rss_kb(p) for n, p in procs.items()}
            out = subprocess.run(
                [sys.executable, "-c", FLOOD, locator[0], str(k * 0.05), "1.5", "8"],
                capture_output=True, text=True, timeout=60, check=True,
            )
            sent.append(int(out.stdout.split()[-1]))
            for n, p in procs.items():
                rss[n] = [before[n], _rss_kb(p)]

        threading.Thread(target=go, daemon=True).start()

    # Long enough (in simulated time) that the flood (a process start, then 1.5 s of wall
    # time) ends before the run does, even on a fast quiet machine.
    sc = scenario("nominal", duration_s=60.0)
    intruder = Intruder(flood, at_tick=10)
    start = intruder.start
    intruder_start = lambda loc: (locator.append(loc), start(loc))  # noqa: E731
    intruder.start = intruder_start  # type: ignore[method-assign]
    rec = run(tmp_path / "flooded", sc, intruder)
    assert intruder.fired.is_set() and not intruder.error
    assert sent and sent[0] >= 10_000, sent
    doc, _ = metrics_document(sc, rec)
    assert doc["complete"] is True and rec.ticks == round(60.0 / 0.05) + 1
    u = doc["untrusted"]
    assert u.get("buffer", 0) > 1000 and u.get("thrust", 0) > 1000, u
    assert rss, "the flood did not finish during the run"
    for name, (before, after) in rss.items():
        assert after > 0, f"{name} had exited before the flood ended: the run was too short"
        assert after - before < 30_000, (name, before, after)  # kB


def test_a_forged_beacon_cannot_move_realtime_by_1000_s(tmp_path: Path, no_orphans: None) -> None:
    """Realtime: one time beacon claiming t + 1000 s (it made the plant jump 1000 s, cone 0 %,
    exit 0): every service refuses it and the run's clock stays where it was."""

    def attack(s: zenoh.Session, k: int) -> None:
        s.put(key("tick"), ClockTick(seq=k + 1, t_s=1000.0 + k, tick=k + 1000).encode())

    sc = scenario("nominal", duration_s=3.0, clock="realtime")
    intruder = Intruder(attack, at_tick=1)
    rec = run(tmp_path / "attacked", sc, intruder)
    assert intruder.fired.is_set() and not intruder.error
    doc, _ = metrics_document(sc, rec)
    assert doc["untrusted"].get("tick", 0) == len(SERVICES), doc["untrusted"]  # all take beacons
    assert max(m.t_s for m in rec.messages["auv_truth"]) < sc.duration_s + 1.0
    assert doc["complete"] is True
