"""Shadow twin: the emulated service runs beside an external device, on the same inputs.

``hil run ... --external NAME --shadow`` starts, for each external NAME, the emulated service
as a *twin* (``python -m hil.bringup.shadow NAME --config OUT/config/NAME.json``): it subscribes to
the same inputs as the device (the real upstreams' messages and dones) but publishes its
outputs, and its lockstep dones, under ``PREFIX/VEHICLE/shadow/...``, which no service reads;
its liveliness token and status are ``alive/shadow_NAME``, ``status/shadow_NAME``. The run
itself is driven by the device alone. Faults of the scenario are not applied to the twin.

A collector session records the device's outputs and the twin's; when the run ends,
``OUT/shadow.json`` gives, per output field, the largest and the RMS difference (device minus
twin, paired by header time) and the first time they part by more than the field's tolerance
(:data:`TOLERANCES`), and ``OUT/shadow.png`` plots |difference| against time.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.bringup.ctrl_meaning import CONTROLLER_FIELDS
from hil.bringup.meaning import MODEM_FIELDS, PLANT_FIELDS
from hil.harness.options import RunOptions
from services.registry import service_class
from shared.bus import Bus, BusConfig, TopicPublisher, query_json, zenoh_config
from shared.config import from_mapping, load_yaml
from shared.geometry import wrap_angle
from shared.names import SERVICES
from shared.protocol import TOPICS, AcqBuffer, ClockTick, DecodeError, Message, Topic, decode
from shared.runtime import Runner, RuntimeConfig, Service, _die_with_parent

SHADOW = "shadow"
TOLERANCES: dict[str, dict[str, float]] = {
    "buffer": {"samples": 0.03, "t0_s": 1e-6},
    "fix": {"e_x_m": 0.5, "e_y_m": 0.5, "range_m": 0.5, "valid": 0.5},
    "thrust": dict(CONTROLLER_FIELDS),
    "auv_truth": dict(PLANT_FIELDS),
    "nav": {"heading_rad": math.radians(1.0), "u_mps": 0.02, "v_mps": 0.02, "depth_m": 0.05},
    "link": dict(MODEM_FIELDS),
    "ship_truth": {"x_m": 0.01, "y_m": 0.01, "heading_rad": math.radians(0.5)},
    "telemetry": {"heading_rad": math.radians(0.5), "speed_mps": 0.01},
    "beacon": {"freq_hz": 1e-6, "amplitude": 1e-6, "phase0_rad": 1e-6},
}
"""Per output topic, the fields compared and how far device and twin may differ (their
units). An array field (acquisition ``samples``, in physical units: samples / gain) counts
as the RMS of its difference within each message; the device's and the twin's noise draws
differ, so that tolerance sits well above the RMS of two noise draws of the emulated channel
(about 0.01 at 30 dB SNR) and below what a swapped channel gives (about 0.05)."""


def shadow_key(prefix: str, vehicle: str, suffix: str) -> str:
    """Where a twin publishes what its service would put on ``suffix``."""
    return f"{prefix}/{vehicle}/{SHADOW}/{suffix}"


# ---------------------------------------------------------------------------------------------
# The twin process


class _ShadowPublisher(TopicPublisher):
    """A TopicPublisher on the shadow key of its topic."""

    def __init__(self, bus: Bus, topic: Topic) -> None:  # no super(): another key
        self._bus = bus
        self.topic = topic
        self.key = shadow_key(bus.cfg.prefix, bus.cfg.vehicle, topic.suffix)
        self._pub = bus.session.declare_publisher(self.key)
        self._seq = 0
        self.put_count = 0


class ShadowRunner(Runner):
    """A Runner that, in lockstep, holds each input until the step it belongs to.

    Nobody waits for a twin, so it may be a tick or more behind the run: the inputs of later
    ticks (the next command, the next fix) can arrive before it steps an earlier one. It keeps
    them and, before the step at t_k, hands the service only those with a header time of at
    most t_k (from a ``PREV_TICK`` producer: at most t_(k-1)), the rule
    :func:`hil.bringup.meaning.replay_service` uses offline; readiness still counts every
    arrival. And it steps every tick in turn, where a Runner would jump to the latest.
    """

    def __init__(
        self,
        service_cls: type[Service[Any]],
        cfg: Any,
        bus_cfg: BusConfig,
        runtime: RuntimeConfig,
        bus_setup: Callable[[Bus], None] | None = None,
    ) -> None:
        # Set before the Runner subscribes: a message may arrive during super().__init__.
        self._held: dict[str, deque[Message]] = {n: deque() for n in service_cls.INPUTS}
        self._prev = set(service_cls.PREV_TICK)
        super().__init__(service_cls, cfg, bus_cfg, runtime, bus_setup)

    def _handle(self, tag: str, payload: bytes) -> None:
        if self.runtime.clock != "lockstep" or tag not in self._held:
            super()._handle(tag, payload)  # ticks, dones; everything in realtime
            return
        self.barrier.take(tag)
        try:
            msg = decode(payload, self._expect[tag])
        except DecodeError as exc:
            self.bus.reject(tag, str(exc))
            return
        self.bus.counters.received[tag] += 1
        self._held[tag].append(msg)

    def _next_tick(self) -> int:
        """The tick the run issues next: a twin lags the run, so ticks are taken as k+1 of
        the latest tick it accepted from the harness, not of the one it steps next."""
        tick = self.barrier.tick
        if tick is None:
            return super()._next_tick()
        return max(super()._next_tick(), tick.tick + 1)

    def _done_bound(self) -> int:
        """No bound ahead: nobody waits for a twin, so the run's dones may arrive any number
        of ticks before the twin gets there (over other links than its ticks). Refusing them
        as from the future stalled the twin; its outputs go to shadow keys nobody reads."""
        return 2**31 - 1

    def _lockstep_advance(self) -> None:
        """Step every tick in turn: the Runner keeps only the latest tick (a service the
        barrier waits for cannot fall behind), a twin that has must not skip any."""
        barrier = self.barrier
        latest = barrier.tick
        if latest is None:
            return
        dt = self.runtime.dt_s
        while barrier.stepped < latest.tick:
            k = barrier.stepped + 1
            barrier.tick = (
                latest if k == latest.tick else ClockTick(seq=0, t_s=k * dt, tick=k, dt_s=dt)
            )
            before = barrier.stepped
            super()._lockstep_advance()
            if barrier.stepped == before:  # not ready for k yet
                break
        barrier.tick = latest

    def _step(self, t_s: float, k: int) -> None:
        for name, q in self._held.items():
            back = self.runtime.dt_s if TOPICS[name].publisher in self._prev else 0.0
            while q and q[0].t_s <= t_s - back + 1e-9:
                msg = q.popleft()
                try:
                    self.service.on_message(name, msg)
                except Exception as exc:  # as the Runner: a bad message must not stop it
                    self.bus.reject(name, f"handler error: {type(exc).__name__}: {exc}")
        super()._step(t_s, k)


def twin_runner(name: str, config_path: Path) -> Runner:
    """A Runner of the emulated ``name`` whose outputs, done and presence are shadow keys."""
    cls = service_class(name)
    where = str(config_path)
    data = dict(load_yaml(config_path))
    bus_cfg = from_mapping(BusConfig, data.get("bus") or {}, where, "bus")
    runtime = from_mapping(RuntimeConfig, data.get("runtime") or {}, where, "runtime")
    cfg: Any = from_mapping(cls.CONFIG, data.get("service") or {}, where, "service")

    def setup(bus: Bus) -> None:
        bus.name = f"{SHADOW}_{name}"  # alive/shadow_NAME, status/shadow_NAME
        for t in cls.OUTPUTS:
            bus._publishers[t] = _ShadowPublisher(bus, TOPICS[t])

    runner = ShadowRunner(cls, cfg, bus_cfg, runtime, setup)
    runner._done_key = shadow_key(bus_cfg.prefix, bus_cfg.vehicle, f"clock/done/{name}")
    return runner


def twin_main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.bringup.shadow NAME --config FILE``: serve the twin until SIGTERM/SIGINT."""
    p = argparse.ArgumentParser(prog="python -m hil.bringup.shadow", description=__doc__)
    p.add_argument("name", help="the service to shadow")
    p.add_argument("--config", type=Path, required=True, help="the service's config JSON")
    args = p.parse_args(argv)
    _die_with_parent()
    sys.setswitchinterval(0.0005)  # as a service (shared/runtime.py): prompt deliveries
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
    try:
        runner = twin_runner(args.name, args.config)
    except Exception as exc:  # config or session: say which and stop
        print(f"shadow {args.name}: cannot start: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1

    def wait_signal() -> None:
        signal.sigwait({signal.SIGTERM, signal.SIGINT})
        runner.stop.set()

    threading.Thread(target=wait_signal, daemon=True).start()
    try:
        runner.run()
    finally:
        runner.close()
    return 0


# ---------------------------------------------------------------------------------------------
# Comparing


def _values(msg: Message, field: str) -> NDArray[np.float64]:
    v = getattr(msg, field)
    if isinstance(msg, AcqBuffer) and field == "samples":
        return np.asarray(v, dtype=np.float64).ravel() / msg.gain
    return np.asarray(v, dtype=np.float64).ravel()


def compare_outputs(
    topic: str,
    device: Sequence[Message],
    twin: Sequence[Message],
    tolerances: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """Per field: paired count, max and RMS |device - twin|, first time over the tolerance,
    and the (t_s, max |diff|) series for the figure."""
    tol = dict(tolerances or TOLERANCES.get(topic, {}))
    by_t = {round(m.t_s, 6): m for m in twin}
    pairs = [(a, by_t[round(a.t_s, 6)]) for a in device if round(a.t_s, 6) in by_t]
    out: dict[str, Any] = {"n_device": len(device), "n_twin": len(twin), "n_paired": len(pairs)}
    fields: dict[str, Any] = {}
    for name, t in tol.items():
        series, sq, n, first = [], 0.0, 0, None
        for a, b in pairs:
            va, vb = _values(a, name), _values(b, name)
            if va.shape != vb.shape:
                d = np.array([math.inf])
            else:
                d = va - vb
                if name.endswith("_rad"):
                    d = np.asarray(wrap_angle(d))
            # An array (buffer samples) counts as the RMS of its difference in that message.
            if d.size > 1:
                worst = float(np.sqrt(np.mean(d * d)))
            else:
                worst = float(np.max(np.abs(d))) if d.size else 0.0
            series.append((a.t_s, worst))
            if math.isfinite(worst):
                sq += float(np.sum(d * d))
                n += d.size
            if first is None and worst > t:
                first = a.t_s
        fields[name] = {
            "tolerance": t,
            "max_abs": max((w for _, w in series), default=None),
            "rms": math.sqrt(sq / n) if n else None,
            "first_part_s": first,
            "series": series,
        }
    out["fields"] = fields
    return out


def shadow_report(
    collected: Mapping[str, Mapping[str, Sequence[Message]]],
    names: Sequence[str],
) -> dict[str, Any]:
    """``{name: {topic: compare_outputs(...)}}`` from ``collected[who][topic]``, who in
    ``device``/``twin``; series left out (see :func:`plot_shadow`)."""
    report: dict[str, Any] = {"tolerances": TOLERANCES, "services": {}}
    for name in names:
        per: dict[str, Any] = {}
        for topic in service_class(name).OUTPUTS:
            dev = collected.get("device", {}).get(topic, [])
            twin = collected.get("twin", {}).get(topic, [])
            if not dev and not twin:
                continue
            per[topic] = compare_outputs(topic, dev, twin)
        report["services"][name] = per
    return report


def _without_series(report: dict[str, Any]) -> dict[str, Any]:
    out = json.loads(json.dumps(report, default=float))
    for per in out["services"].values():
        for topic in per.values():
            for f in topic["fields"].values():
                f.pop("series", None)
    return out


def plot_shadow(report: dict[str, Any], path: Path) -> None:
    """|device - twin| against time, one panel per output field, with its tolerance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        (name, topic, field, f)
        for name, per in report["services"].items()
        for topic, cmp in per.items()
        for field, f in cmp["fields"].items()
        if f["series"]
    ]
    n = max(len(panels), 1)
    fig, axes = plt.subplots(n, 1, figsize=(8, 1.8 * n + 0.6), squeeze=False)
    for ax, (_name, topic, field, f) in zip(axes[:, 0], panels, strict=False):
        t = [s[0] for s in f["series"]]
        d = [s[1] for s in f["series"]]
        ax.plot(t, d, lw=0.8, label="|device - twin|")
        ax.axhline(f["tolerance"], color="r", ls="--", lw=0.8, label="tolerance")
        ax.set_ylabel(f"{topic}\n{field}", fontsize=7)
        ax.tick_params(labelsize=7)
    if not panels:
        axes[0, 0].text(0.5, 0.5, "no paired outputs", ha="center")
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle("shadow twin: device against the emulated service on the same inputs")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def summary_lines(report: dict[str, Any]) -> list[str]:
    """One line per compared field for the terminal."""
    lines = []
    for name, per in report["services"].items():
        for topic, cmp in per.items():
            for field, f in cmp["fields"].items():
                mx, rms, first = f["max_abs"], f["rms"], f["first_part_s"]
                part = "never" if first is None else f"t = {first:.2f} s"
                lines.append(
                    f"  shadow {name:<11} {topic + '.' + field:<22} "
                    f"max {_g(mx)} rms {_g(rms)} (tol {f['tolerance']:g}), parts: {part}"
                )
    return lines


def _g(v: float | None) -> str:
    return "-" if v is None else f"{v:.3g}"


# ---------------------------------------------------------------------------------------------
# In a run


class ShadowSet:
    """The twins of one run and the session that collects their outputs and the devices'."""

    def __init__(self, opts: RunOptions, names: Sequence[str], python: str) -> None:
        self.opts = opts
        self.names = tuple(names)
        self.python = python
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.raw: list[tuple[str, str, bytes]] = []  # (who, topic, payload)
        self._lock = threading.Lock()
        self._session: Any = None
        self._subs: list[Any] = []

    def start(self, locator: str) -> None:
        """Spawn each twin, collect, and wait until every twin answers its status."""
        import zenoh

        cfg_dir, log_dir = self.opts.out_dir / "config", self.opts.out_dir / "logs"
        env = dict(os.environ, HIL_PARENT_PID=str(os.getpid()), PYTHONUNBUFFERED="1")
        bus = BusConfig(self.opts.prefix, self.opts.vehicle, mode="peer", connect=(locator,))
        self._session = zenoh.open(zenoh_config(bus))
        for name in self.names:
            for t in service_class(name).OUTPUTS:
                topic = TOPICS[t]
                real = topic.key(self.opts.prefix, self.opts.vehicle)
                shadow = shadow_key(self.opts.prefix, self.opts.vehicle, topic.suffix)
                self._subs.append(self._session.declare_subscriber(real, self._sink("device", t)))
                self._subs.append(self._session.declare_subscriber(shadow, self._sink("twin", t)))
            with open(log_dir / f"{SHADOW}_{name}.log", "wb") as logf:
                self.procs[name] = subprocess.Popen(
                    [
                        self.python,
                        "-m",
                        "hil.bringup.shadow",
                        name,
                        "--config",
                        str(cfg_dir / f"{name}.json"),
                    ],
                    stdout=logf,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    env=env,
                    start_new_session=True,
                )
        deadline = time.monotonic() + 30.0
        for name in self.names:
            while not self._status(f"{SHADOW}_{name}"):
                if self.procs[name].poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(
                        f"shadow twin of {name} did not start: see "
                        f"{log_dir / f'{SHADOW}_{name}.log'}"
                    )
                time.sleep(0.05)
        self._wait_linked()

    def _status(self, who: str) -> dict[str, Any]:
        key = f"{self.opts.prefix}/{self.opts.vehicle}/status/{who}"
        replies = query_json(self._session, key, 1.0)
        return replies[0] if replies else {}

    def _wait_linked(self, timeout_s: float = 5.0) -> None:
        """Until each twin and every emulated service have a direct link to each other (as
        the launcher waits for its services): before that, a message of tick 0 may reach a
        service but not the twin that has just subscribed, and the twin would step on less."""
        others = [n for n in SERVICES if n not in self.names]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = {n: self._status(n) for n in others}
            zids = {n: s.get("zid") for n, s in st.items() if s.get("zid")}
            ok = True
            for name in self.names:
                tw = self._status(f"{SHADOW}_{name}")
                peers = set(tw.get("peers", ()))
                ok = ok and set(zids.values()) <= peers
                ok = ok and all(tw.get("zid") in st[n].get("peers", ()) for n in zids)
            if ok:
                return
            time.sleep(0.05)
        print("shadow: twins not linked to every service after 5 s", file=sys.stderr)

    def _sink(self, who: str, topic: str) -> Any:
        def cb(sample: Any) -> None:
            with self._lock:
                self.raw.append((who, topic, sample.payload.to_bytes()))

        return cb

    def settle(self, stuck_s: float = 5.0, limit_s: float = 60.0) -> None:
        """Wait until every twin has put as many messages on each topic as its device (the
        twins catch up: on a loaded machine they lag), or until nothing new has come for
        ``stuck_s`` (a twin that will not catch up), or ``limit_s`` at most."""
        end = time.monotonic() + limit_s
        last, since = -1, time.monotonic()
        while time.monotonic() < end:
            with self._lock:
                n = len(self.raw)
                counts: dict[tuple[str, str], int] = {}
                for who, topic, _ in self.raw:
                    counts[who, topic] = counts.get((who, topic), 0) + 1
            behind = [
                t
                for (who, t), c in counts.items()
                if who == "device" and counts.get(("twin", t), 0) < c
            ]
            if not behind:
                return
            if n != last:
                last, since = n, time.monotonic()
            elif time.monotonic() - since >= stuck_s:
                return
            time.sleep(0.05)

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5.0)
        for s in self._subs:
            s.undeclare()
        if self._session is not None:
            self._session.close()
            self._session = None

    def collected(self) -> dict[str, dict[str, list[Message]]]:
        out: dict[str, dict[str, list[Message]]] = {"device": {}, "twin": {}}
        with self._lock:
            raw = list(self.raw)
        for who, topic, payload in raw:
            try:
                msg = decode(payload, TOPICS[topic].message)
            except DecodeError:
                continue
            out[who].setdefault(topic, []).append(msg)
        return out

    def write(self) -> dict[str, Any]:
        """OUT/shadow.json and OUT/shadow.png; returns the report (with series)."""
        report = shadow_report(self.collected(), self.names)
        path = self.opts.out_dir / "shadow.json"
        path.write_text(json.dumps(_without_series(report), indent=1) + "\n", encoding="utf-8")
        plot_shadow(report, self.opts.out_dir / "shadow.png")
        return report


@contextlib.contextmanager
def shadow_run(opts: RunOptions, names: Sequence[str]) -> Iterator[tuple[RunOptions, list[Any]]]:
    """``opts`` extended with shadow twins of ``names`` (unchanged when empty); the list it
    yields receives the report once the run has ended and the files are written."""
    result: list[Any] = []
    if not names:
        yield opts, result
        return
    holder: list[ShadowSet] = []

    def on_ready(locator: str) -> None:
        ss = ShadowSet(opts, names, opts.python)
        holder.append(ss)
        ss.start(locator)
        if opts.on_ready is not None:
            opts.on_ready(locator)

    def before_stop() -> None:
        for ss in holder:
            ss.settle()
        if opts.before_stop is not None:
            opts.before_stop()

    try:
        yield dataclasses.replace(opts, on_ready=on_ready, before_stop=before_stop), result
    finally:
        for ss in holder:
            ss.stop()
            try:
                result.append(ss.write())
            except Exception as exc:  # the report must not mask the run's own outcome
                print(f"shadow: cannot write the report: {exc}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(twin_main())
