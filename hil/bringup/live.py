"""`hil check NAME` on a live run: listen to whatever claims to be service NAME, then judge
its form (:mod:`hil.bringup.form`) and its meaning (:mod:`hil.bringup.meaning`)."""

from __future__ import annotations

import threading
import time
from typing import Any

import zenoh

from hil.bringup.form import (
    Check,
    Expect,
    check_acks,
    check_age,
    check_buffers,
    check_dones,
    check_topic,
    clock_mode,
)
from hil.harness.join import Target
from services.registry import service_class
from shared.bus import query_json
from shared.protocol import TOPICS, AcqBuffer, FrameAck, Topic, alive_key, done_key, status_key


class Listener:
    """Collects a service's outputs, its dones, the clock and its liveliness."""

    def __init__(self, session: zenoh.Session, target: Target, name: str, topics: list[Topic]):
        self.name = name
        self.msgs: dict[str, list[tuple[float, bytes]]] = {t.name: [] for t in topics}
        self.ticks: list[tuple[float, bytes]] = []
        self.dones: list[tuple[float, bytes]] = []
        self.alive_seen = False
        # One subscription takes in everything of the run (truth included, for the checks of
        # meaning, hil/bringup/meaning.py, in arrival order) and routes NAME's outputs, the
        # clock and NAME's dones to their lists: one callback per message.
        self.everything: list[tuple[str, bytes]] = []
        routes: dict[str, list[tuple[float, bytes]]] = {t.suffix: self.msgs[t.name] for t in topics}
        routes[TOPICS["tick"].suffix] = self.ticks
        cut = len(f"{target.prefix}/{target.vehicle}/")
        routes[done_key(target.prefix, target.vehicle, name)[cut:]] = self.dones
        self._subs: list[Any] = [
            session.declare_subscriber(
                f"{target.prefix}/{target.vehicle}/**", self._route(cut, routes)
            )
        ]
        self._lock = threading.Lock()
        self._alive_sub = session.liveliness().declare_subscriber(
            alive_key(target.prefix, target.vehicle, name), self._on_alive, history=True
        )

    def _route(self, cut: int, routes: dict[str, list[tuple[float, bytes]]]) -> Any:
        def cb(sample: zenoh.Sample) -> None:
            t = time.monotonic()
            suffix, payload = str(sample.key_expr)[cut:], sample.payload.to_bytes()
            self.everything.append((suffix, payload))
            into = routes.get(suffix)
            if into is not None:
                into.append((t, payload))

        return cb

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive_seen = True

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._alive_sub.undeclare()


def run_check(
    session: zenoh.Session,
    target: Target,
    name: str,
    listen_s: float,
    tolerance: float = 0.1,
    expect: Expect | None = None,
    meaning: bool = True,
) -> list[Check]:
    """Listen ``listen_s`` seconds and return every check (see the module docstring); with
    ``meaning``, also the checks of meaning against the run's truth
    (:mod:`hil.bringup.meaning`)."""
    cls = service_class(name)
    topics = [TOPICS[t] for t in cls.OUTPUTS]
    expect = expect or Expect()
    lis = Listener(session, target, name, topics)
    t0 = time.monotonic()
    try:
        time.sleep(listen_s)
    finally:
        lis.close()
    listened = time.monotonic() - t0
    clock, epoch = clock_mode(lis.ticks)
    checks = [
        Check(
            lis.alive_seen,
            "alive",
            f"liveliness token on {alive_key(target.prefix, target.vehicle, name)}"
            + ("" if lis.alive_seen else ": none seen"),
        )
    ]
    replies = query_json(session, status_key(target.prefix, target.vehicle, name), 2.0)
    if replies:
        checks.append(Check(True, "status", f"answers JSON ({len(replies[0])} fields)"))
    else:
        checks.append(Check(None, "status", "no answer to the status query (optional)"))
    for topic in topics:
        got, good = check_topic(topic, lis.msgs[topic.name], clock, listened, tolerance)
        checks += got
        if topic.message is AcqBuffer:
            checks += check_buffers(good, expect)
        if topic.message is FrameAck:
            checks += check_acks(good)
        if clock == "realtime" and topic.rate_hz > 0 and good:
            checks.append(check_age(good, epoch, expect.max_age_s, topic.suffix))
    if clock == "lockstep":
        checks.append(check_dones(lis.dones, name))
    if meaning:
        from hil.bringup.meaning import meaning_checks, observe  # the twins: only then
        from hil.harness.run_dir import scenario_of_run_dir

        scenario = scenario_of_run_dir(target.run_dir)
        checks += meaning_checks(name, observe(lis.everything, scenario))
    return checks
