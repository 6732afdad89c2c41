"""Bare zenoh-python baselines for `hil bench` (imports nothing from the project).

Two measurements, each in separate processes on loopback, peer to peer:

``hop``   one-way latency of a ``--size`` byte message from a publisher process to a
          subscriber process's main thread, paced every ``--period-s``. The sender writes
          ``time.monotonic()`` (system-wide on Linux) into the first 8 bytes; the receiver
          subtracts it from its own clock on arrival.
``chain`` the floor of the sense-to-actuate path: four processes A -> B -> C -> D. A publishes a
          4 x 500 float64 buffer (16 KB) every ``--period-s``; B does an rfft of it and
          publishes a few floats; C does a 3x3 matrix-vector product and publishes a few floats;
          D records when it received them. Latency = D's receive time - A's publish time;
          ``late_frac`` is the share of latencies over one period (a missed deadline).
``ring``  the floor of a lockstep tick: ``--hops`` processes in a ring, each forwarding a 64 B
          message to the next as soon as it arrives, back to back (no pacing); one round is as
          many sequential hops as one tick of the emulation needs. Reports the round time.
``stall`` the platform's own scheduling noise, no Zenoh: one process sleeping 1 ms in a loop;
          reports how often and how long the gaps exceed 5 ms.

Every process prints one JSON line; the parent (``main``) gathers them and prints one JSON
object with the percentiles in microseconds (hop) or milliseconds (chain). Usage::

    python scripts/bench_bare.py hop --n 2000 --size 16384
    python scripts/bench_bare.py chain --duration-s 10
    python scripts/bench_bare.py ring --hops 5 --n 2000
    python scripts/bench_bare.py stall --duration-s 10
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import time
from typing import Any

import numpy as np
import zenoh

_STAMP = struct.Struct("<dI")  # monotonic send time, sequence number


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def zconfig(listen: list[str], connect: list[str], lowlatency: bool) -> zenoh.Config:
    """Peer mode, loopback only, no multicast scouting (see ZENOH_NOTES.md)."""
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("open/return_conditions/connect_scouted", "false")
    if lowlatency:
        c.insert_json5("transport/unicast/lowlatency", "true")
        c.insert_json5("transport/unicast/qos/enabled", "false")
    return c


def _percentiles(x: np.ndarray, scale: float) -> dict[str, float]:
    if x.size == 0:
        return {"n": 0, "p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {
        "n": int(x.size),
        "p50": float(np.percentile(x, 50) * scale),
        "p90": float(np.percentile(x, 90) * scale),
        "p99": float(np.percentile(x, 99) * scale),
        "max": float(x.max() * scale),
    }


# -- roles ------------------------------------------------------------------------------------


def _wait_matching(pub: zenoh.Publisher, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    # matching_status is an object (always truthy) whose .matching says it (the stubs say bool)
    while not getattr(pub.matching_status, "matching", False):
        if time.monotonic() > deadline:
            raise SystemExit("no subscriber matched within 10 s")
        time.sleep(0.005)


def role_hop_recv(a: argparse.Namespace) -> None:
    s = zenoh.open(zconfig([a.listen], [], a.lowlatency))
    sub = s.declare_subscriber("bench/hop")
    print("ready", flush=True)
    lat: list[float] = []
    for _ in range(a.n):
        sample = sub.recv()
        now = time.monotonic()
        t_send, _seq = _STAMP.unpack_from(sample.payload.to_bytes(), 0)
        lat.append(now - t_send)
    print(json.dumps({"lat_s": lat}), flush=True)
    sub.undeclare()
    s.close()


def role_hop_send(a: argparse.Namespace) -> None:
    s = zenoh.open(zconfig([], [a.connect], a.lowlatency))
    pub = s.declare_publisher("bench/hop", congestion_control=zenoh.CongestionControl.BLOCK)
    _wait_matching(pub)
    time.sleep(0.2)
    body = bytearray(a.size)
    for i in range(a.n):
        _STAMP.pack_into(body, 0, time.monotonic(), i)
        pub.put(bytes(body))
        time.sleep(a.period_s)
    time.sleep(0.2)
    pub.undeclare()
    s.close()


def role_chain(a: argparse.Namespace) -> None:
    """One stage of the chain: 'A' source, 'B' rfft, 'C' 3x3 product, 'D' sink."""
    s = zenoh.open(zconfig([a.listen] if a.listen else [], a.connects, a.lowlatency))
    stage = a.stage
    if stage == "A":
        pub = s.declare_publisher(
            "bench/chain/ab", congestion_control=zenoh.CongestionControl.BLOCK
        )
        _wait_matching(pub)
        print("ready", flush=True)
        time.sleep(0.5)  # let B, C, D finish connecting
        rng = np.random.default_rng(1)
        x = rng.standard_normal((4, 500))  # float64: a 16 KB buffer
        start = time.monotonic()
        for i in range(a.n):
            due = start + i * a.period_s
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            pub.put(_STAMP.pack(time.monotonic(), i) + x.tobytes())
        time.sleep(0.3)
        print(json.dumps({"sent": a.n}), flush=True)
        s.close()
        return
    if stage == "D":
        sub = s.declare_subscriber("bench/chain/cd")
        print("ready", flush=True)
        lat: list[float] = []
        deadline = time.monotonic() + a.n * a.period_s + 10.0
        while len(lat) < a.n and time.monotonic() < deadline:
            sample = sub.try_recv()
            if sample is None:
                sample = sub.recv()
            now = time.monotonic()
            t_send, _seq = _STAMP.unpack_from(sample.payload.to_bytes(), 0)
            lat.append(now - t_send)
        print(json.dumps({"lat_s": lat}), flush=True)
        s.close()
        return
    key_in, key_out = (
        ("bench/chain/ab", "bench/chain/bc")
        if stage == "B"
        else (
            "bench/chain/bc",
            "bench/chain/cd",
        )
    )
    sub = s.declare_subscriber(key_in)
    pub = s.declare_publisher(key_out, congestion_control=zenoh.CongestionControl.BLOCK)
    _wait_matching(pub)  # nothing it forwards may be lost
    m = np.array([[0.5, 0.1, 0.0], [0.1, 0.7, 0.2], [0.0, 0.2, 0.9]])
    print("ready", flush=True)
    for _ in range(a.n):
        raw = sub.recv().payload.to_bytes()
        t_send, seq = _STAMP.unpack_from(raw, 0)
        if stage == "B":
            buf = np.frombuffer(raw, np.float64, offset=_STAMP.size).reshape(4, 500)
            spec = np.fft.rfft(buf, axis=1)
            k = int(np.argmax(np.abs(spec).sum(axis=0)[1:])) + 1
            ph = np.angle(spec[:, k])
            out = np.array([ph[1] - ph[0], ph[3] - ph[2], float(k)])
        else:
            v = np.frombuffer(raw, np.float64, count=3, offset=_STAMP.size)
            out = m @ v
        pub.put(_STAMP.pack(t_send, seq) + out.tobytes())
    time.sleep(0.3)
    s.close()


def role_ring(a: argparse.Namespace) -> None:
    """Member ``--index`` of the ring: forward ring/i to ring/i+1; member 0 times the rounds."""
    s = zenoh.open(zconfig([a.listen], a.connects, a.lowlatency))
    i, n_members = a.index, a.hops
    sub = s.declare_subscriber(f"bench/ring/{i}")
    pub = s.declare_publisher(
        f"bench/ring/{(i + 1) % n_members}", congestion_control=zenoh.CongestionControl.BLOCK
    )
    _wait_matching(pub)
    print("ready", flush=True)
    body = bytes(64)
    if i != 0:
        for _ in range(a.n + 1):
            pub.put(sub.recv().payload.to_bytes())
        time.sleep(0.3)
        s.close()
        return
    time.sleep(0.5)  # every member has matched its successor before it said ready
    rounds: list[float] = []
    for _ in range(a.n + 1):
        t = time.perf_counter()
        pub.put(body)
        sub.recv()
        rounds.append(time.perf_counter() - t)
    print(json.dumps({"round_s": rounds[1:]}), flush=True)
    s.close()


def role_stall(a: argparse.Namespace) -> None:
    """Sleep 1 ms in a loop for ``--duration-s``; print the gaps."""
    gaps: list[float] = []
    t_end = time.monotonic() + a.duration_s
    last = time.monotonic()
    while last < t_end:
        time.sleep(0.001)
        now = time.monotonic()
        gaps.append(now - last)
        last = now
    print(json.dumps({"gap_s": gaps}), flush=True)


# -- orchestration ----------------------------------------------------------------------------


def _spawn(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, os.path.abspath(__file__), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        stdin=subprocess.DEVNULL,
        text=True,
    )


def _wait_ready(p: subprocess.Popen[str]) -> None:
    assert p.stdout is not None
    line = p.stdout.readline()
    if line.strip() != "ready":
        raise SystemExit(f"a bench process did not start (said {line!r})")


def _last_json(p: subprocess.Popen[str], timeout_s: float) -> dict[str, Any]:
    out, _ = p.communicate(timeout=timeout_s)
    for line in reversed(out.splitlines()):
        if line.startswith("{"):
            value: dict[str, Any] = json.loads(line)
            return value
    raise SystemExit("a bench process printed no result")


def run_hop(n: int, size: int, period_s: float, lowlatency: bool) -> dict[str, Any]:
    ep = f"tcp/127.0.0.1:{_free_port()}"
    ll = ["--lowlatency"] if lowlatency else []
    common = ["--n", str(n), "--size", str(size), "--period-s", str(period_s), *ll]
    recv = _spawn(["_hop_recv", "--listen", ep, *common])
    try:
        _wait_ready(recv)
        send = _spawn(["_hop_send", "--connect", ep, *common])
        send.wait(timeout=60 + n * period_s * 3)
        res = _last_json(recv, 30)
    finally:
        for p in (recv,):
            if p.poll() is None:
                p.kill()
                p.wait()
    lat = np.asarray(res["lat_s"])[min(50, n // 10) :]
    return {"hop_us": _percentiles(lat, 1e6), "size": size, "period_s": period_s}


def run_chain(n: int, period_s: float, lowlatency: bool) -> dict[str, Any]:
    eps = {st: f"tcp/127.0.0.1:{_free_port()}" for st in "ABCD"}
    ll = ["--lowlatency"] if lowlatency else []
    procs: dict[str, subprocess.Popen[str]] = {}
    try:
        # Downstream first, each listening; every stage connects to its upstream.
        for st, up in (("D", "C"), ("C", "B"), ("B", "A")):
            procs[st] = _spawn(
                [
                    "_chain",
                    "--stage",
                    st,
                    "--listen",
                    eps[st],
                    "--n",
                    str(n),
                    "--period-s",
                    str(period_s),
                    "--connects",
                    eps[up],
                    *ll,
                ]
            )
        procs["A"] = _spawn(
            [
                "_chain",
                "--stage",
                "A",
                "--listen",
                eps["A"],
                "--n",
                str(n),
                "--period-s",
                str(period_s),
                *ll,
            ]
        )
        for st in "DCBA":
            _wait_ready(procs[st])
        res = _last_json(procs["D"], 60 + n * period_s * 2)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    lat = np.asarray(res["lat_s"])[min(10, n // 10) :]
    late = float(np.mean(lat > period_s)) if lat.size else float("nan")
    return {"chain_ms": _percentiles(lat, 1e3), "period_s": period_s, "late_frac": late}


def run_ring(hops: int, n: int, lowlatency: bool) -> dict[str, Any]:
    eps = [f"tcp/127.0.0.1:{_free_port()}" for _ in range(hops)]
    ll = ["--lowlatency"] if lowlatency else []
    procs: list[subprocess.Popen[str]] = []
    try:
        for i in range(hops):
            args = ["_ring", "--index", str(i), "--hops", str(hops), "--n", str(n)]
            args += ["--listen", eps[i], "--connects", eps[(i + 1) % hops], *ll]
            procs.append(_spawn(args))
        for p in procs:
            _wait_ready(p)
        res = _last_json(procs[0], 60 + n * 0.05)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    rounds = np.asarray(res["round_s"])[min(50, n // 10) :]
    return {
        "round_ms": _percentiles(rounds, 1e3),
        "round_ms_mean": float(rounds.mean() * 1e3) if rounds.size else float("nan"),
        "hops": hops,
    }


def run_stall(duration_s: float) -> dict[str, Any]:
    p = _spawn(["_stall", "--duration-s", str(duration_s)])
    res = _last_json(p, 30 + duration_s * 2)
    gaps = np.asarray(res["gap_s"])
    over = gaps[gaps > 0.005]
    return {
        "duration_s": duration_s,
        "gap_ms": _percentiles(gaps, 1e3),
        "stalls_over_5ms_per_s": float(over.size / duration_s),
        "stall_ms_max": float(gaps.max() * 1e3) if gaps.size else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    h = sub.add_parser("hop")
    h.add_argument("--n", type=int, default=2000)
    h.add_argument("--size", type=int, default=16384)
    h.add_argument("--period-s", type=float, default=0.001)
    h.add_argument("--lowlatency", action="store_true")
    c = sub.add_parser("chain")
    c.add_argument("--duration-s", type=float, default=10.0)
    c.add_argument("--period-s", type=float, default=0.05)
    c.add_argument("--lowlatency", action="store_true")
    g = sub.add_parser("ring")
    g.add_argument("--hops", type=int, default=5)
    g.add_argument("--n", type=int, default=2000)
    g.add_argument("--lowlatency", action="store_true")
    t = sub.add_parser("stall")
    t.add_argument("--duration-s", type=float, default=10.0)
    r = sub.add_parser("_ring")
    r.add_argument("--index", type=int, required=True)
    r.add_argument("--hops", type=int, required=True)
    r.add_argument("--n", type=int, required=True)
    r.add_argument("--listen", default="")
    r.add_argument("--connects", action="append", default=[])
    r.add_argument("--lowlatency", action="store_true")
    r = sub.add_parser("_stall")
    r.add_argument("--duration-s", type=float, required=True)
    for role in ("_hop_recv", "_hop_send"):
        r = sub.add_parser(role)
        r.add_argument("--listen", default="")
        r.add_argument("--connect", default="")
        r.add_argument("--n", type=int, required=True)
        r.add_argument("--size", type=int, required=True)
        r.add_argument("--period-s", type=float, required=True)
        r.add_argument("--lowlatency", action="store_true")
    r = sub.add_parser("_chain")
    r.add_argument("--stage", choices=list("ABCD"), required=True)
    r.add_argument("--listen", default="")
    r.add_argument("--connects", action="append", default=[])
    r.add_argument("--n", type=int, required=True)
    r.add_argument("--period-s", type=float, required=True)
    r.add_argument("--lowlatency", action="store_true")
    a = p.parse_args(argv)
    if a.cmd == "hop":
        print(json.dumps(run_hop(a.n, a.size, a.period_s, a.lowlatency)))
    elif a.cmd == "chain":
        n = max(int(a.duration_s / a.period_s), 20)
        print(json.dumps(run_chain(n, a.period_s, a.lowlatency)))
    elif a.cmd == "ring":
        print(json.dumps(run_ring(a.hops, a.n, a.lowlatency)))
    elif a.cmd == "stall":
        print(json.dumps(run_stall(a.duration_s)))
    elif a.cmd == "_ring":
        role_ring(a)
    elif a.cmd == "_stall":
        role_stall(a)
    elif a.cmd == "_hop_recv":
        role_hop_recv(a)
    elif a.cmd == "_hop_send":
        role_hop_send(a)
    else:
        role_chain(a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
