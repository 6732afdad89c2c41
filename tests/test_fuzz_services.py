"""Property-based robustness of every service process against bad input, over real Zenoh.

Each of the six services runs as its own process (lockstep clock, its own vehicle name so the
six do not hear each other) connected to a router in this test process. Hypothesis
(derandomized, a bounded number of examples) draws batches of payloads for every key the
service reads (its data topics, the clock tick and its upstreams' dones): random bytes and
mutations of valid messages that the decoder must refuse, plus valid but arbitrary messages for
the data topics. A raw Zenoh publisher sends them; then the service's status must show exactly
as many rejects as bad payloads were sent (and as many receipts as good ones), and the process
must be alive. Finally each service is clocked through one tick on what it took in, and must
step and report done.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.harness.dones import SERVICE_CLASSES
from shared.bus import Bus, BusConfig, query_json, session_locators
from shared.config import to_mapping
from shared.faults import FaultSpec
from shared.names import SERVICES
from shared.plausibility import UNTRUSTED_CODES
from shared.protocol import (
    HEADER_SIZE,
    TOPICS,
    AcqBuffer,
    ClockTick,
    DataChunk,
    DecodeError,
    Done,
    Message,
    SampleType,
    decode,
    done_key,
    status_key,
)
from shared.runtime import RuntimeConfig, write_service_config
from tests.conftest import service_pids

pytestmark = pytest.mark.multiproc

PREFIX = "fuzz"
TICK = "\x00tick"


@dataclass
class Target:
    name: str
    vehicle: str
    proc: subprocess.Popen[bytes]
    keys: dict[str, type[Message]]  # key -> message class it carries
    tags: dict[str, str]  # key -> counter name in the status (topic, "tick", "done/<who>")
    sent_bad: Counter[str] = field(default_factory=Counter)  # by status counter name
    sent_good: Counter[str] = field(default_factory=Counter)
    sent_by_topic: Counter[str] = field(default_factory=Counter)  # all payloads, data topics


@dataclass
class Fleet:
    session: zenoh.Session
    targets: dict[str, Target]
    pubs: dict[str, zenoh.Publisher] = field(default_factory=dict)

    def put(self, key: str, payload: bytes) -> None:
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
        pub.put(payload)

    def status(self, t: Target) -> dict[str, Any]:
        replies = query_json(self.session, status_key(PREFIX, t.vehicle, t.name), 2.0)
        return replies[0] if replies else {}


def _keys(name: str, vehicle: str) -> tuple[dict[str, type[Message]], dict[str, str]]:
    cls = SERVICE_CLASSES[name]
    keys: dict[str, type[Message]] = {}
    tags: dict[str, str] = {}
    for topic in cls.INPUTS:
        k = TOPICS[topic].key(PREFIX, vehicle)
        keys[k], tags[k] = TOPICS[topic].message, topic
    if not cls.takes_tick_from_dones("lockstep"):  # the others do not subscribe to the tick
        k = TOPICS["tick"].key(PREFIX, vehicle)
        keys[k], tags[k] = ClockTick, "tick"
    for up in (*cls.SAME_TICK, *cls.PREV_TICK):
        k = done_key(PREFIX, vehicle, up)
        keys[k], tags[k] = Done, f"done/{up}"
    return keys, tags


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    tmp = tmp_path_factory.mktemp("fuzz")
    router = Bus(BusConfig(prefix=PREFIX, mode="router", listen=("tcp/127.0.0.1:0",)), "fuzz")
    procs: list[subprocess.Popen[bytes]] = []
    try:
        locator = next(loc for loc in session_locators(router.session) if "127.0.0.1" in loc)
        env = {**os.environ, "HIL_PARENT_PID": str(os.getpid()), "PYTHONUNBUFFERED": "1"}
        targets = {}
        for name in SERVICES:
            vehicle = f"v{name}"
            cfg = tmp / f"{name}.json"
            write_service_config(
                cfg,
                SERVICE_CLASSES[name].CONFIG(),
                BusConfig(prefix=PREFIX, vehicle=vehicle, mode="client", connect=(locator,)),
                RuntimeConfig(clock="lockstep", seed=3),
                to_mapping(FaultSpec()),
            )
            with open(tmp / f"{name}.log", "wb") as log:
                proc = subprocess.Popen(
                    [sys.executable, "-m", f"services.{name}", "--config", str(cfg)],
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    env=env,
                    start_new_session=True,
                )
            procs.append(proc)
            keys, tags = _keys(name, vehicle)
            targets[name] = Target(name, vehicle, proc, keys, tags)
        fl = Fleet(router.session, targets)
        deadline = time.monotonic() + 60.0
        for t in targets.values():
            while not fl.status(t):
                assert t.proc.poll() is None, (tmp / f"{t.name}.log").read_text()
                assert time.monotonic() < deadline, f"{t.name} did not start"
                time.sleep(0.1)
        yield fl
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        router.close()
        left = service_pids()
        for pid in left:
            os.kill(pid, signal.SIGKILL)
        assert not left, f"service processes left alive: {sorted(left)}"


# -- payload strategies ------------------------------------------------------------------------


def rejects(payload: bytes, cls: type[Message]) -> bool:
    try:
        decode(payload, cls)
    except DecodeError:
        return True
    return False


def random_message(cls: type[Message], seed: int) -> Message:
    """A message of ``cls`` with arbitrary field values (it may or may not be valid)."""
    rng = np.random.default_rng(seed)
    kw: dict[str, Any] = {"seq": int(rng.integers(0, 2**32)), "t_s": float(rng.uniform(-5, 200))}
    for name, code in cls.FIELDS:
        if name.startswith("n_"):
            continue
        if code == "d":  # half in [0, 3) (inside most ranges), half anywhere on a log scale
            scale = 1.0 if rng.random() < 0.5 else rng.choice([-1, 1]) * 10.0 ** rng.integers(-3, 3)
            kw[name] = float(rng.uniform(0, 3) * scale)
        elif code == "B":
            kw[name] = int(rng.integers(0, 2))
        elif code.endswith("s"):  # fixed-size bytes (a digest)
            kw[name] = rng.bytes(int(code[:-1]))
        else:
            kw[name] = int(rng.integers(0, 10**6))
    if cls is AcqBuffer:
        nc, ns = int(rng.integers(1, 6)), int(rng.integers(1, 700))
        kw.update(n_channels=nc, n_samples=ns, sample_type=int(SampleType.FLOAT32))
        kw["samples"] = (rng.standard_normal((nc, ns)) * 10.0 ** rng.integers(-3, 3)).astype(
            np.float32
        )
        kw["gain"] = float(rng.uniform(0.01, 100))
        kw["fs_hz"] = float(rng.choice([10_000.0, rng.uniform(100, 50_000)]))
    elif cls is DataChunk:
        data = rng.bytes(int(rng.integers(0, 64)))
        kw.update(n_bytes=len(data), data=data)
    for name, dtype, shape in cls.ARRAYS:
        n = int(rng.integers(0, 6))
        kw[str(shape[0])] = n  # the count field (n_track) the shape names
        kw[name] = rng.uniform(-50, 50, (n, *(int(d) for d in shape[1:]))).astype(dtype)
    return cls(**kw)


def valid_encodings(cls: type[Message]) -> list[bytes]:
    out = [cls(seq=1, t_s=1.0).encode()]
    for seed in range(200):
        p = random_message(cls, seed).encode()
        if not rejects(p, cls):
            out.append(p)
        if len(out) >= 6:
            break
    return out


def mutate(payload: bytes, how: str, pos: int, byte: int) -> bytes:
    b = bytearray(payload)
    if how == "truncate":
        return bytes(b[: pos % max(len(b), 1)])
    if how == "trailing":
        return bytes(b) + bytes([byte]) * (1 + pos % 9)
    if how == "header":
        i = pos % 4  # magic, version, type id
        b[i] = byte if byte != b[i] else (byte + 1) % 256
        return bytes(b)
    if how == "nan" and len(b) >= HEADER_SIZE + 8:
        off = HEADER_SIZE + 8 * (pos % ((len(b) - HEADER_SIZE) // 8)) if len(b) > 24 else 8
        b[off : off + 8] = np.float64(np.nan if byte % 2 else np.inf).tobytes()
        return bytes(b)
    b[pos % len(b)] ^= 1 + byte % 255  # one byte anywhere
    return bytes(b)


def bad_payloads(cls: type[Message]) -> st.SearchStrategy[bytes]:
    mutated = st.builds(
        mutate,
        st.sampled_from(valid_encodings(cls)),
        st.sampled_from(["truncate", "trailing", "header", "nan", "byte"]),
        st.integers(0, 10**6),
        st.integers(0, 255),
    )
    return st.one_of(st.binary(max_size=300), mutated).filter(lambda p: rejects(p, cls))


def good_payloads(cls: type[Message]) -> st.SearchStrategy[bytes]:
    return (
        st.integers(0, 2**31)
        .map(lambda s: random_message(cls, s).encode())
        .filter(lambda p: not rejects(p, cls))
    )


def batch(t: Target) -> st.SearchStrategy[list[tuple[str, bytes, bool]]]:
    items = []
    for key, cls in t.keys.items():
        items.append(st.tuples(st.just(key), bad_payloads(cls), st.just(False)))
        if cls not in (ClockTick, Done):  # a valid tick or done would clock the service
            items.append(st.tuples(st.just(key), good_payloads(cls), st.just(True)))
    return st.lists(st.one_of(*items), min_size=1, max_size=12)


# -- the properties ----------------------------------------------------------------------------


def _wait_counts(fl: Fleet, t: Target) -> dict[str, Any]:
    """The status once it accounts for everything sent (or after 15 s)."""
    deadline = time.monotonic() + 15.0
    while True:
        stt = fl.status(t)
        rejected = stt.get("rejected_by_topic", {})
        received = stt.get("received_by_topic", {})
        sent = t.sent_bad + t.sent_good
        done = all(rejected.get(k, 0) + received.get(k, 0) >= n for k, n in sent.items())
        if done or time.monotonic() > deadline:
            return stt
        time.sleep(0.05)


@pytest.mark.parametrize("name", SERVICES)
def test_bad_input_is_rejected_and_counted_and_never_kills(fleet: Fleet, name: str) -> None:
    t = fleet.targets[name]

    @settings(
        max_examples=20,
        derandomize=True,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    )
    @given(items=batch(t))
    def prop(items: list[tuple[str, bytes, bool]]) -> None:
        for key, payload, good in items:
            fleet.put(key, payload)
            tag = t.tags[key]
            (t.sent_good if good else t.sent_bad)[tag] += 1
            if tag in TOPICS:
                t.sent_by_topic[tag] += 1
        stt = _wait_counts(fleet, t)
        assert t.proc.poll() is None, f"{name} died"
        # Every malformed payload is rejected as such; a decodable one is either taken in or
        # refused as implausible or unusable (a random seq, a time in the future, a track
        # out of order: shared/plausibility.py), and counted either way.
        reasons = stt["reject_reasons"]
        assert reasons.get("malformed", 0) == sum(t.sent_bad.values()), (reasons, t.sent_bad)
        assert set(reasons) <= {"malformed", "unusable"} | UNTRUSTED_CODES, reasons
        rejected, received = stt["rejected_by_topic"], stt["received_by_topic"]
        for tag, n in (t.sent_bad + t.sent_good).items():
            assert rejected.get(tag, 0) + received.get(tag, 0) == n, (tag, stt)
        for tag, n in t.sent_bad.items():
            assert rejected.get(tag, 0) >= n, (tag, stt)
        assert stt["tick"] == -1  # nothing it was sent made it step

    prop()


@pytest.mark.parametrize("name", SERVICES)
def test_after_the_fuzz_each_service_still_steps(fleet: Fleet, name: str) -> None:
    """Clock one tick on what the service took in: it steps and reports done."""
    t = fleet.targets[name]
    cls = SERVICE_CLASSES[name]
    got: list[bytes] = []
    sub = fleet.session.declare_subscriber(
        done_key(PREFIX, t.vehicle, name), lambda s: got.append(s.payload.to_bytes())
    )
    try:
        k = 0  # the next tick: any other is refused (shared/plausibility.py)
        for up in (*cls.SAME_TICK, *cls.PREV_TICK):
            outs = SERVICE_CLASSES[up].OUTPUTS
            ids = [TOPICS[o].id for o in outs]
            counts = [t.sent_by_topic.get(o, 0) for o in outs]
            done = Done(
                seq=k,
                t_s=k * 0.05,
                tick=k,
                n_topics=len(ids),
                topic_ids=np.array(ids, np.uint32),
                put_counts=np.array(counts, np.uint32),
            )
            fleet.put(done_key(PREFIX, t.vehicle, up), done.encode())
        fleet.put(
            TOPICS["tick"].key(PREFIX, t.vehicle), ClockTick(seq=1, t_s=k * 0.05, tick=k).encode()
        )
        deadline = time.monotonic() + 15.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        sub.undeclare()
    assert got, f"{name} did not step on tick {k}"
    assert decode(got[0], Done).tick == k
    stt = fleet.status(t)
    assert stt["tick"] == k and t.proc.poll() is None
    # the step itself may refuse arbitrary input (counted), but the process goes on
    assert json.dumps(stt)


def test_fuzz_fleet_logs_name_every_reject(fleet: Fleet) -> None:
    for t in fleet.targets.values():
        stt = fleet.status(t)
        if sum(t.sent_bad.values()):
            assert stt["last_reject"] and stt["reject_reasons"]
        assert t.proc.poll() is None
