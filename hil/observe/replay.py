"""`hil replay FILE.mcap --replace NAME`: a new run in which the recording plays service NAME.

The recorded messages of NAME's output topics are fed into a new run in place of the live
service (e.g. recorded acquisition buffers into the localizer and the controller), and the new
run's outputs are compared with the recording, topic by topic.

The replayer joins the run as an outside device would: it reads the router's locator from
``OUT/run.json``, announces NAME's liveliness token, answers NAME's status query, and

* **lockstep**: answers each tick k with the recorded messages of tick k and a ``Done`` with
  its put counts. The messages of tick k are those the recorded ``Done(k)`` of NAME accounts
  for (its cumulative put counts); without recorded dones (a realtime recording), those whose
  header ``t_s`` falls in (t_(k-1), t_k];
* **realtime**: takes t = 0 from the first time beacon and publishes each recorded message when
  the run's clock reaches its header ``t_s``.

Payloads are published byte for byte (same seq, same t_s). The new run is recorded to
``OUT/replay.mcap``; the comparison goes to ``OUT/replay_report.json`` and the terminal.
"""

from __future__ import annotations

import json
import math
import os
import queue
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from hil.harness.scenario import Scenario, load_scenario
from hil.observe.mcap import Recording, load_json_meta
from hil.observe.wire import header_time_s
from services.registry import service_class
from shared.bus import BusConfig, zenoh_config
from shared.config import ConfigError, from_mapping
from shared.protocol import (
    TOPICS,
    ClockTick,
    DecodeError,
    Done,
    Topic,
    alive_key,
    decode,
    done_key,
    status_key,
)


def schedule_by_tick(rec: Recording, name: str, dt_s: float) -> dict[int, list[tuple[str, bytes]]]:
    """The recorded outputs of ``name`` grouped by the lockstep tick they belong to."""
    outputs: list[Topic] = [TOPICS[t] for t in service_class(name).OUTPUTS]
    msgs = {t.id: [m.data for m in rec.by_suffix(t.suffix)] for t in outputs}
    suffix = {t.id: t.suffix for t in outputs}
    dones = []
    for m in rec.by_suffix(f"clock/done/{name}"):
        try:
            dones.append(decode(m.data, Done))
        except DecodeError:
            continue
    dones.sort(key=lambda d: d.tick)
    out: dict[int, list[tuple[str, bytes]]] = defaultdict(list)
    if dones:
        taken = {tid: 0 for tid in msgs}
        for d in dones:
            counts = d.counts()
            for tid, payloads in msgs.items():
                upto = min(counts.get(tid, taken[tid]), len(payloads))
                out[d.tick] += [(suffix[tid], p) for p in payloads[taken[tid] : upto]]
                taken[tid] = max(taken[tid], upto)
        return dict(out)
    for tid, payloads in msgs.items():  # no dones recorded: bucket by header time
        for p in payloads:
            t_s = header_time_s(p)
            if t_s is None:
                continue
            out[max(math.ceil(t_s / dt_s - 1e-6), 0)].append((suffix[tid], p))
    return dict(out)


class Replayer:
    """Plays service ``name`` from a recording in a run (see the module docstring)."""

    def __init__(self, rec: Recording, name: str, sc: Scenario, source: str = "") -> None:
        self.name = name
        self.sc = sc
        self.source = source
        self.outputs = [TOPICS[t] for t in service_class(name).OUTPUTS]
        self.by_tick = schedule_by_tick(rec, name, sc.dt_s)
        self.timeline = sorted(
            (header_time_s(p) or 0.0, i, s, p)
            for i, (s, p) in enumerate(
                item for k in sorted(self.by_tick) for item in self.by_tick[k]
            )
        )
        self.put_counts = {t.id: 0 for t in self.outputs}
        self.published = 0
        self.stop = threading.Event()
        self.error: str | None = None
        self._q: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None

    @property
    def n_messages(self) -> int:
        return sum(len(v) for v in self.by_tick.values())

    def start(self, run_dir: Path, timeout_s: float = 60.0) -> None:
        """Join the run whose ``run.json`` appears in ``run_dir`` (in a background thread)."""
        self._thread = threading.Thread(
            target=self._main, args=(run_dir, timeout_s), name="replayer", daemon=True
        )
        self._thread.start()

    def _main(self, run_dir: Path, timeout_s: float) -> None:
        try:
            self._serve(run_dir, timeout_s)
        except Exception as exc:  # reported by the command; the run then stalls and says so
            self.error = f"{type(exc).__name__}: {exc}"

    def _serve(self, run_dir: Path, timeout_s: float) -> None:
        path = run_dir / "run.json"
        deadline = time.monotonic() + timeout_s
        info: dict[str, Any] | None = None
        while info is None:  # the launcher may be writing it: read until it parses
            if self.stop.wait(0.02) or time.monotonic() > deadline:
                return
            try:
                info = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                info = None
        prefix, vehicle = str(info["prefix"]), str(info["vehicle"])
        cfg = BusConfig(
            prefix=prefix, vehicle=vehicle, mode="client", connect=(str(info["locator"]),)
        )
        session = zenoh.open(zenoh_config(cfg))
        try:
            pubs = {
                t.suffix: session.declare_publisher(
                    t.key(prefix, vehicle), congestion_control=zenoh.CongestionControl.BLOCK
                )
                for t in self.outputs
            }
            done_pub = session.declare_publisher(
                done_key(prefix, vehicle, self.name),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            tick_sub = session.declare_subscriber(
                TOPICS["tick"].key(prefix, vehicle), lambda s: self._q.put(s.payload.to_bytes())
            )
            status = session.declare_queryable(
                status_key(prefix, vehicle, self.name), self._answer_status
            )
            token = session.liveliness().declare_token(alive_key(prefix, vehicle, self.name))
            try:
                if self.sc.clock == "lockstep":
                    self._lockstep(pubs, done_pub)
                else:
                    self._realtime(pubs)
            finally:
                token.undeclare()
                status.undeclare()
                tick_sub.undeclare()
        finally:
            session.close()

    def _answer_status(self, query: zenoh.Query) -> None:
        body = {
            "name": self.name,
            "pid": os.getpid(),
            "published": self.published,
            "received": 0,
            "rejected": 0,
            "replay": self.source,
        }
        query.reply(query.key_expr, json.dumps(body).encode())

    def _put(self, pubs: dict[str, Any], suffix: str, payload: bytes) -> None:
        pubs[suffix].put(payload)
        tid = next(t.id for t in self.outputs if t.suffix == suffix)
        self.put_counts[tid] += 1
        self.published += 1

    def _next_tick(self) -> ClockTick | None:
        while not self.stop.is_set():
            try:
                payload = self._q.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                return decode(payload, ClockTick)
            except DecodeError:
                continue
        return None

    def _lockstep(self, pubs: dict[str, Any], done_pub: Any) -> None:
        last = -1
        while True:
            tick = self._next_tick()
            if tick is None:
                return
            if tick.tick <= last:
                continue
            last = tick.tick
            for suffix, payload in self.by_tick.get(tick.tick, []):
                self._put(pubs, suffix, payload)
            ids = list(self.put_counts)
            done = Done(
                seq=tick.tick,
                t_s=tick.t_s,
                tick=tick.tick,
                n_topics=len(ids),
                topic_ids=np.array(ids, np.uint32),
                put_counts=np.array([self.put_counts[i] for i in ids], np.uint32),
            )
            done_pub.put(done.encode())

    def _realtime(self, pubs: dict[str, Any]) -> None:
        first = self._next_tick()
        if first is None:
            return
        epoch = time.monotonic() - first.t_s
        for t_s, _i, suffix, payload in self.timeline:
            while not self.stop.is_set() and time.monotonic() - epoch < t_s:
                self.stop.wait(min(t_s - (time.monotonic() - epoch), 0.05))
            if self.stop.is_set():
                return
            self._put(pubs, suffix, payload)
        self.stop.wait()

    def close(self) -> None:
        self.stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)


def scenario_of(rec: Recording, ref: str | None, where: str) -> Scenario:
    """The scenario to re-run: ``--scenario`` or the one stored in the recording."""
    if ref is not None:
        return load_scenario(ref)
    data = load_json_meta(rec, "scenario")
    if data is None:
        raise ConfigError(
            where,
            "scenario",
            "the recording holds no scenario (made by `hil record`?): give --scenario",
        )
    return from_mapping(Scenario, data, where=f"{where} (recorded scenario)")




