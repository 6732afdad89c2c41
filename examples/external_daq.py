#!/usr/bin/env python3
"""A reference acquisition device: 4-channel hydrophone buffers over Zenoh, from scratch.

This program stands for a real DAQ board. It imports nothing from the emulator (only zenoh,
numpy and the standard library) and is written from docs/protocol.md alone, so it is also a
worked example of the wire format:

* header ``<2sBBId``: magic b"AH", version 1, type id, seq (u32), t_s (f64);
* AcqBuffer (type 8) body ``<dddHHBB``: t0_s, fs_hz, gain, n_channels, n_samples,
  sample_type (1 int16, 2 float32), flags (bit 0 clipped); then the samples, channel-major;
* Done (type 2) body ``<QH``: tick, n_topics; then u32 topic ids, then u32 cumulative counts.

It announces itself as the ``acquisition`` service (liveliness token on
``PREFIX/VEHICLE/alive/acquisition``), answers its status query with JSON counters, and
publishes ``PREFIX/VEHICLE/acq/buffer`` at 20 Hz: 500 samples of each of 4 hydrophones at
10 kHz, a 100 Hz tone with the phase differences of the ship's position relative to the AUV.

Where the ship is (``--geometry``):

* ``fixed``: at ``--rel-x``, ``--rel-y`` (m, AUV body frame: x forward, y starboard);
* ``circle``: circling the AUV at ``--radius`` m, one turn per ``--period`` s;
* ``truth``: a hardware-in-the-loop acoustic simulator: it subscribes to the run's
  ``ship/truth`` and ``auv/truth`` (as a tank's transducer rig would be driven by the
  simulation) and synthesises the phases of the true geometry, so the loop closes.

Clock: in realtime (default) the clock master's time beacons on ``clock/tick`` give t = 0 (the
epoch rule of docs/protocol.md: each beacon that arrives with less delay than all before it
moves t = 0) and the device keeps its own time in between (``--free-run``: start at once on
its own clock, for ``hil check`` without a run). With ``--lockstep`` it answers each tick k
with the buffer of [t_(k-1), t_k) and then a Done carrying its put count (truth geometry waits
for the truth states of tick k first).

Faults on purpose (for ``hil check``): ``--bad-shape`` (4 x 400 buffers), ``--rate HZ``
(publish at another rate than 20 Hz), ``--skip-seq N`` (lose the buffer after every N: its
sequence number and window are used up but it is never sent); and the faults of a first
wiring-up that ``hil check acquisition`` diagnoses by meaning: ``--swap I,J`` (channels I and
J exchanged), ``--invert N`` (channel N's polarity reversed), ``--time-offset S`` (buffers
stamped S seconds ahead of the sound they hold), ``--gain-error F`` (samples F times what the
``gain`` field declares).

    python examples/external_daq.py --connect tcp/127.0.0.1:7447 --geometry truth
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import signal
import struct
import sys
import threading
import time

import numpy as np
import zenoh

HEADER = struct.Struct("<2sBBId")  # magic, version, type id, seq, t_s
ACQ_BODY = struct.Struct("<dddHHBB")  # t0_s, fs_hz, gain, n_channels, n_samples, type, flags
DONE_BODY = struct.Struct("<QH")  # tick, n_topics
CLOCK_TICK = struct.Struct("<Qd")  # tick, dt_s
SHIP_STATE = struct.Struct("<ddddddH")  # x, y, heading, vx, vy, yaw rate, n_track
AUV_STATE = struct.Struct("<ddddddd")  # x, y, psi, u, v, r, depth (then n_track, track)
TYPE_DONE, TYPE_TICK, TYPE_SHIP, TYPE_AUV, TYPE_BUFFER = 2, 1, 3, 6, 8
TOPIC_ID_BUFFER = 7
SAMPLE_INT16, SAMPLE_FLOAT32 = 1, 2
HYDROPHONES_M = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
SOUND_SPEED_MPS = 1500.0
SPREADING_KAPPA = 1.5  # geometric spreading factor of the signal model


def thorp_db_per_km(f_khz: float) -> float:
    """Thorp's absorption, dB/km, at ``f_khz`` kHz (the contract's signal model)."""
    f2 = f_khz * f_khz
    return 0.1 * f2 / (1 + f2) + 40 * f2 / (4100 + f2) + 2.75e-4 * f2 + 0.003


def header(type_id: int, seq: int, t_s: float) -> bytes:
    return HEADER.pack(b"AH", 1, type_id, seq & 0xFFFFFFFF, t_s)


def parse_header(payload: bytes) -> tuple[int, int, float] | None:
    """(type id, seq, t_s) of a valid-looking message, else None."""
    if len(payload) < HEADER.size:
        return None
    magic, version, type_id, seq, t_s = HEADER.unpack_from(payload, 0)
    if magic != b"AH" or version != 1 or not math.isfinite(t_s):
        return None
    return type_id, seq, t_s


class Geometry:
    """Where the beacon is relative to the AUV: body-frame (x, y) in m, and the depth."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.ship: tuple[float, float, float, float, float] | None = None  # t, x, y, vx, vy
        self.auv: tuple[float, ...] | None = None  # t, x, y, psi, u, v, r, depth
        self.lock = threading.Lock()

    def on_ship(self, payload: bytes) -> None:
        h = parse_header(payload)
        if h is None or h[0] != TYPE_SHIP or len(payload) < HEADER.size + SHIP_STATE.size:
            return
        x, y, _hdg, vx, vy, _r, _n = SHIP_STATE.unpack_from(payload, HEADER.size)
        with self.lock:
            self.ship = (h[2], x, y, vx, vy)

    def on_auv(self, payload: bytes) -> None:
        h = parse_header(payload)
        if h is None or h[0] != TYPE_AUV or len(payload) < HEADER.size + AUV_STATE.size:
            return
        values = AUV_STATE.unpack_from(payload, HEADER.size)
        with self.lock:
            self.auv = (h[2], *values)

    def truth_at(self, t_s: float) -> bool:
        """True when truth states at (or after) ``t_s`` have arrived (lockstep)."""
        with self.lock:
            return (
                self.ship is not None
                and self.auv is not None
                and self.ship[0] >= t_s - 1e-9
                and self.auv[0] >= t_s - 1e-9
            )

    def relative(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Ship position in the AUV body frame at times ``t`` (each (n,)), and the depth."""
        a = self.args
        if a.geometry == "fixed":
            return np.full_like(t, a.rel_x), np.full_like(t, a.rel_y), a.depth
        if a.geometry == "circle":
            w = 2 * math.pi / a.period
            return a.radius * np.cos(w * t), a.radius * np.sin(w * t), a.depth
        with self.lock:
            ship, auv = self.ship, self.auv
        if ship is None or auv is None:
            return None
        ts, xs, ys, vxs, vys = ship
        ta, xa, ya, psi, u, v, r, depth = auv
        # Extrapolate both from their last state with their velocities (world frame).
        sx, sy = xs + vxs * (t - ts), ys + vys * (t - ts)
        c0, s0 = math.cos(psi), math.sin(psi)
        ax = xa + (c0 * u - s0 * v) * (t - ta)
        ay = ya + (s0 * u + c0 * v) * (t - ta)
        yaw = psi + r * (t - ta)
        dx, dy = sx - ax, sy - ay
        c, s = np.cos(yaw), np.sin(yaw)
        return c * dx + s * dy, -s * dx + c * dy, depth  # world -> body: R(psi)^T


class Device:
    """The DAQ: synthesis, publishing, liveliness, status, clock."""

    def __init__(self, args: argparse.Namespace, session: zenoh.Session) -> None:
        self.args = args
        self.s = session
        base = f"{args.prefix}/{args.vehicle}"
        self.base = base
        self.geom = Geometry(args)
        self.rng = np.random.default_rng(args.seed)
        self.n = 400 if args.bad_shape else args.samples
        self.window_s = self.n / args.fs  # windows tile time, one buffer after the other
        self.seq = 0
        self.put_count = 0
        self.counts = {"published": 0, "received": 0, "rejected": 0, "skipped": 0, "lost": 0}
        self.epoch: float | None = time.monotonic() if args.free_run else None
        self.ticks: queue.SimpleQueue[tuple[int, float]] = queue.SimpleQueue()
        self.stop = threading.Event()
        self.pub = session.declare_publisher(
            f"{base}/acq/buffer", congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.done_pub = session.declare_publisher(
            f"{base}/clock/done/acquisition", congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.subs = [session.declare_subscriber(f"{base}/clock/tick", self._on_tick)]
        if args.geometry == "truth":
            self.subs.append(session.declare_subscriber(f"{base}/ship/truth", self._on_ship))
            self.subs.append(session.declare_subscriber(f"{base}/auv/truth", self._on_auv))
        self.status_q = session.declare_queryable(f"{base}/status/acquisition", self._on_status)
        self.token = session.liveliness().declare_token(f"{base}/alive/acquisition")

    # -- inputs -------------------------------------------------------------------------------
    def _on_tick(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        h = parse_header(payload)
        if h is None or h[0] != TYPE_TICK or len(payload) != HEADER.size + CLOCK_TICK.size:
            self.counts["rejected"] += 1
            return
        self.counts["received"] += 1
        tick, _dt = CLOCK_TICK.unpack_from(payload, HEADER.size)
        if self.args.lockstep:
            self.ticks.put((tick, h[2]))
        else:  # realtime epoch rule (docs/protocol.md): the least-delayed time beacon wins
            est = time.monotonic() - h[2]
            if self.epoch is None:
                print(f"external_daq: run clock started (t = {h[2]:.3f} s)", file=sys.stderr)
            if self.epoch is None or (not self.args.free_run and est < self.epoch):
                self.epoch = est

    def _on_ship(self, sample: zenoh.Sample) -> None:
        self.geom.on_ship(sample.payload.to_bytes())
        self.counts["received"] += 1
        if self.args.lockstep:
            self.ticks.put((-1, 0.0))

    def _on_auv(self, sample: zenoh.Sample) -> None:
        self.geom.on_auv(sample.payload.to_bytes())
        self.counts["received"] += 1
        if self.args.lockstep:
            self.ticks.put((-1, 0.0))

    def _on_status(self, query: zenoh.Query) -> None:
        body = {"name": "acquisition", "pid": os.getpid(), "device": "examples/external_daq.py"}
        body.update(self.counts)
        query.reply(query.key_expr, json.dumps(body).encode())

    # -- output -------------------------------------------------------------------------------
    def synthesize(self, t0_s: float) -> np.ndarray | None:
        """(4, n) float samples of the beacon tone for the window starting at ``t0_s``."""
        a = self.args
        t = t0_s + np.arange(self.n) / a.fs
        rel = self.geom.relative(t)
        if rel is None:
            return None
        ex, ey, depth = rel
        # Hydrophone -> beacon vectors in the body frame; the beacon is at the surface.
        dx = ex[None, :] - HYDROPHONES_M[:, 0:1]
        dy = ey[None, :] - HYDROPHONES_M[:, 1:2]
        dz = -(depth + HYDROPHONES_M[:, 2:3])
        d = np.sqrt(dx * dx + dy * dy + dz * dz)  # (4, n)
        # The contract's signal model (docs/protocol.md): amplitude A0 (d / 1 m)^(-kappa / 2)
        # 10^(-alpha d / 20), kappa = 1.5, Thorp's alpha (about 0.004 dB/km at 100 Hz).
        alpha_db_per_m = thorp_db_per_km(a.freq / 1000) / 1000
        amp = a.amplitude * d ** (-SPREADING_KAPPA / 2) * 10 ** (-alpha_db_per_m * d / 20)
        x = amp * np.sin(2 * math.pi * a.freq * (t[None, :] - d / SOUND_SPEED_MPS) + a.phase0)
        sigma = amp.mean(axis=1, keepdims=True) / math.sqrt(2 * 10 ** (a.snr_db / 10))
        return x + sigma * self.rng.standard_normal(x.shape)

    def faulty(self, x: np.ndarray) -> np.ndarray:
        """The wiring and gain faults asked for on the command line (a new array)."""
        a = self.args
        out = x.copy()
        if a.swap:
            i, j = a.swap
            out[[i - 1, j - 1]] = out[[j - 1, i - 1]]
        for c in a.invert:
            out[c - 1] = -out[c - 1]
        return out * a.gain_error

    def publish(self, t0_s: float) -> bool:
        # FAULT --time-offset: the window labelled t0 holds the sound of t0 - offset.
        x = self.synthesize(t0_s - self.args.time_offset)
        if x is None:
            self.counts["skipped"] += 1
            return False
        self.seq += 1
        if self.args.skip_seq and self.seq % (self.args.skip_seq + 1) == 0:
            self.counts["lost"] += 1  # FAULT: this block is lost; its number and window are gone
            return False
        x = self.faulty(x)
        t_end = t0_s + self.n / self.args.fs
        if self.args.int16:
            gain = 32767.0
            counts = np.rint(x * gain)
            flags = 1 if (np.abs(counts) > 32767).any() else 0
            data = np.clip(counts, -32768, 32767).astype("<i2").tobytes()
            stype = SAMPLE_INT16
        else:
            gain, flags, stype = 1.0, 0, SAMPLE_FLOAT32
            data = x.astype("<f4").tobytes()
        body = ACQ_BODY.pack(t0_s, self.args.fs, gain, x.shape[0], self.n, stype, flags)
        self.pub.put(header(TYPE_BUFFER, self.seq, t_end) + body + data)
        self.put_count += 1
        self.counts["published"] += 1
        return True

    def done(self, tick: int, t_s: float) -> None:
        payload = (
            header(TYPE_DONE, tick, t_s)
            + DONE_BODY.pack(tick, 1)
            + struct.pack("<I", TOPIC_ID_BUFFER)
            + struct.pack("<I", self.put_count)
        )
        self.done_pub.put(payload)

    # -- loops --------------------------------------------------------------------------------
    def run_realtime(self) -> None:
        period = 1.0 / self.args.rate
        t0 = None
        next_due = 0.0
        while not self.stop.is_set():
            if self.epoch is None:
                self.stop.wait(0.01)
                continue
            now = time.monotonic() - self.epoch
            if t0 is None:  # first window: the one that has just ended (or the first)
                t0 = max(math.floor(now / self.window_s) - 1, 0) * self.window_s
                next_due = t0 + self.window_s  # a block is sent when it is complete
            if now >= next_due:
                self.publish(t0)
                t0 += self.window_s
                next_due += period
                if next_due < now - 1.0:  # far behind (suspended?): resynchronise
                    next_due = now + period
            self.stop.wait(max(min(next_due - (time.monotonic() - self.epoch), 0.05), 0.0))
            if self.args.duration and now > self.args.duration:
                return

    def run_lockstep(self) -> None:
        pending: list[tuple[int, float]] = []
        t_prev: float | None = None
        while not self.stop.is_set():
            try:
                item = self.ticks.get(timeout=0.2)
            except queue.Empty:
                continue
            if item[0] >= 0:  # (-1, 0) only wakes us: a truth state arrived
                pending.append(item)
            while pending:
                tick, t_s = pending[0]
                if tick > 0 and self.args.geometry == "truth" and not self.geom.truth_at(t_s):
                    break  # the truth states of this tick are still on the way
                pending.pop(0)
                if tick > 0:
                    t0 = t_prev if t_prev is not None else t_s - self.window_s
                    self.publish(t0)
                t_prev = t_s
                self.done(tick, t_s)

    def close(self) -> None:
        self.token.undeclare()
        self.status_q.undeclare()
        for s in self.subs:
            s.undeclare()
        self.pub.undeclare()
        self.done_pub.undeclare()


def _pair(text: str) -> tuple[int, int]:
    try:
        i, j = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected two channels, e.g. 1,2") from None
    if not (1 <= i <= 4 and 1 <= j <= 4 and i != j):
        raise argparse.ArgumentTypeError(f"{text!r}: two different channels in 1..4")
    return i, j


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description="Reference acquisition device: publishes 4-channel hydrophone buffers "
        "of the wire protocol over Zenoh (see docs/protocol.md, docs/bringup.md).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--connect", action="append", default=[], help="Zenoh locator (repeatable)")
    p.add_argument("--listen", action="append", default=[], help="Zenoh locator to listen on")
    p.add_argument("--mode", choices=["client", "peer"], default="client", help="Zenoh mode")
    p.add_argument("--prefix", default="hil", help="key prefix")
    p.add_argument("--vehicle", default="auv1", help="vehicle id")
    p.add_argument("--geometry", choices=["fixed", "circle", "truth"], default="fixed")
    p.add_argument("--rel-x", type=float, default=3.0, help="fixed: ship ahead of the AUV, m")
    p.add_argument("--rel-y", type=float, default=1.5, help="fixed: ship to starboard, m")
    p.add_argument("--radius", type=float, default=3.0, help="circle: radius, m")
    p.add_argument("--period", type=float, default=20.0, help="circle: seconds per turn")
    p.add_argument("--depth", type=float, default=3.8, help="AUV depth, m (fixed/circle)")
    p.add_argument("--freq", type=float, default=100.0, help="beacon tone, Hz")
    p.add_argument("--amplitude", type=float, default=1.0, help="source amplitude at 1 m")
    p.add_argument("--snr-db", type=float, default=30.0, help="SNR per hydrophone, dB")
    p.add_argument("--fs", type=float, default=10_000.0, help="sample rate, Hz")
    p.add_argument("--samples", type=int, default=500, help="samples per buffer and channel")
    p.add_argument("--int16", action="store_true", help="send int16 counts, not float32")
    p.add_argument("--seed", type=int, default=7, help="noise seed")
    p.add_argument("--lockstep", action="store_true", help="answer lockstep clock ticks")
    p.add_argument("--free-run", action="store_true", help="realtime: start at once")
    p.add_argument("--duration", type=float, default=0.0, help="stop after S s (0: never)")
    p.add_argument(
        "--keep-running",
        action="store_true",
        help="do not stop when the harness announces the end of the run (its run token "
        "PREFIX/VEHICLE/run goes away): serve run after run",
    )
    p.add_argument("--rate", type=float, default=20.0, help="FAULT: buffers per second")
    p.add_argument("--bad-shape", action="store_true", help="FAULT: 4 x 400 buffers")
    p.add_argument("--skip-seq", type=int, default=0, help="FAULT: lose one buffer after every N")
    p.add_argument(
        "--keys",
        metavar="DIR",
        help="a secure run (docs/security.md): mutual TLS with DIR/ca.pem and the device's "
        "DIR/NAME.pem + DIR/NAME.key; endpoints must be tls/",
    )
    p.add_argument("--name", default="acquisition", help="with --keys: the certificate to use")
    p.add_argument(
        "--swap", type=_pair, metavar="I,J", help="FAULT: channels I and J swapped (e.g. 1,2)"
    )
    p.add_argument(
        "--invert",
        type=int,
        action="append",
        default=[],
        metavar="N",
        help="FAULT: channel N inverted (polarity; repeatable)",
    )
    p.add_argument(
        "--time-offset",
        type=float,
        default=0.0,
        metavar="S",
        help="FAULT: time stamps S seconds ahead of the sound they carry",
    )
    p.add_argument(
        "--gain-error",
        type=float,
        default=1.0,
        metavar="F",
        help="FAULT: samples F times what the gain field declares",
    )
    p.add_argument("--phase0", type=float, default=0.0, help="beacon initial phase, rad")
    args = p.parse_args(argv)
    if any(not 1 <= c <= 4 for c in args.invert):
        p.error("--invert takes a channel number 1..4")
    if not args.connect and not args.listen:
        args.connect = ["tcp/127.0.0.1:7447"]
    if args.rate <= 0 or args.fs <= 0 or args.samples < 1:
        p.error("--rate, --fs and --samples must be positive")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(args.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")  # only the endpoints given
    conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    if args.keys:
        # Mutual TLS: the run's CA, and this device's own certificate for both directions.
        tls = {
            "root_ca_certificate": os.path.join(args.keys, "ca.pem"),
            "listen_certificate": os.path.join(args.keys, f"{args.name}.pem"),
            "listen_private_key": os.path.join(args.keys, f"{args.name}.key"),
            "connect_certificate": os.path.join(args.keys, f"{args.name}.pem"),
            "connect_private_key": os.path.join(args.keys, f"{args.name}.key"),
            "enable_mtls": True,
        }
        for key, value in tls.items():
            conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
    try:
        session = zenoh.open(conf)
    except Exception as exc:  # zenoh raises its own error type
        print(f"external_daq: cannot connect to {args.connect}: {exc}", file=sys.stderr)
        return 1
    dev = Device(args, session)

    def wait_signal() -> None:
        signal.sigwait({signal.SIGTERM, signal.SIGINT})
        dev.stop.set()

    threading.Thread(target=wait_signal, daemon=True).start()
    seen, ended = threading.Event(), threading.Event()

    def on_run_token(sample: zenoh.Sample) -> None:
        # The harness holds PREFIX/VEHICLE/run while the run is on (docs/protocol.md, "End of
        # the run"): its DELETE, after a PUT, is the end. A token never seen ends nothing.
        if sample.kind == zenoh.SampleKind.PUT:
            seen.set()
        elif seen.is_set() and not args.keep_running:
            ended.set()
            dev.stop.set()

    run_sub = session.liveliness().declare_subscriber(
        f"{args.prefix}/{args.vehicle}/run", on_run_token, history=True
    )
    mode = "lockstep" if args.lockstep else ("free-running" if args.free_run else "realtime")
    print(
        f"external_daq: acquisition on {args.prefix}/{args.vehicle}/acq/buffer "
        f"({mode}, geometry {args.geometry}) via {args.connect or args.listen}",
        file=sys.stderr,
        flush=True,
    )
    try:
        if args.lockstep:
            dev.run_lockstep()
        else:
            dev.run_realtime()
    finally:
        run_sub.undeclare()
        dev.close()
        session.close()
    why = " (the run is over)" if ended.is_set() else ""
    print(
        f"external_daq: stopped after {dev.counts['published']} buffers{why}", file=sys.stderr
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
