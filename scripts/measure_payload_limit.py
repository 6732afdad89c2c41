"""Measure what one oversized put does to a link, with and without the receive limit.

A router (as the launcher's), a subscriber peer and a "victim" publisher peer exchange a small
message every 10 ms while an outside client puts one big payload (default 50 MB, BLOCK) on a
key the subscriber also listens to. Printed as JSON: the small messages' worst gap and count
during the big put, and whether the big one arrived, with the limit of ``shared.bus`` (``--limit
default``) or with Zenoh's default of 1 GiB (``--limit none``). Loopback only.

    python scripts/measure_payload_limit.py --limit default
    python scripts/measure_payload_limit.py --limit none
"""

from __future__ import annotations

import argparse
import itertools
import json
import threading
import time

import zenoh

from shared.bus import BusConfig, session_locators, zenoh_config


def _cfg(mode: str, limit: bool, **kw: tuple[str, ...]) -> zenoh.Config:
    c = zenoh_config(BusConfig(mode=mode, **kw))  # type: ignore[arg-type]
    if not limit:
        c.insert_json5("transport/link/rx/max_message_size", str(1 << 30))
    return c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", choices=["default", "none"], default="default")
    ap.add_argument("--mb", type=float, default=50.0, help="size of the big put, MB")
    ap.add_argument("--seconds", type=float, default=6.0)
    args = ap.parse_args()
    limit = args.limit == "default"
    router = zenoh.open(_cfg("router", limit, listen=("tcp/127.0.0.1:0",)))
    loc = next(x for x in session_locators(router) if "127.0.0.1" in x)
    sub_s = zenoh.open(_cfg("peer", limit, connect=(loc,), listen=("tcp/127.0.0.1:0",)))
    pub_s = zenoh.open(_cfg("peer", limit, connect=(loc,), listen=("tcp/127.0.0.1:0",)))
    small_t: list[float] = []
    big: list[int] = []
    sub_s.declare_subscriber("m/small", lambda s: small_t.append(time.monotonic()))
    sub_s.declare_subscriber("m/big", lambda s: big.append(len(s.payload.to_bytes())))
    # The launcher's router also takes in what it records (and every done).
    router_t: list[float] = []
    router.declare_subscriber("m/small", lambda s: router_t.append(time.monotonic()))
    router.declare_subscriber("m/big", lambda s: big.append(len(s.payload.to_bytes())))
    stop = threading.Event()

    def beat() -> None:
        pub = pub_s.declare_publisher("m/small", congestion_control=zenoh.CongestionControl.BLOCK)
        while not stop.is_set():
            pub.put(b"x" * 64)
            time.sleep(0.01)

    th = threading.Thread(target=beat, daemon=True)
    th.start()
    time.sleep(1.0)
    attacker = zenoh.open(_cfg("client", False, connect=(loc,)))
    payload = bytes(int(args.mb * 1e6))
    t0 = time.monotonic()
    n0 = len(small_t)
    put_s: float | None = None
    try:
        attacker.put("m/big", payload, congestion_control=zenoh.CongestionControl.BLOCK)
        put_s = time.monotonic() - t0
    except zenoh.ZError as exc:
        print(json.dumps({"attacker_error": str(exc)}))
    time.sleep(args.seconds)
    stop.set()
    th.join(2.0)
    def worst_gap(ts: list[float]) -> float | None:
        during = [t for t in ts if t >= t0]
        gaps = [b - a for a, b in itertools.pairwise(during)]
        return round(max(gaps), 3) if gaps else None

    print(
        json.dumps(
            {
                "limit": args.limit,
                "big_mb": args.mb,
                "big_put_returned_after_s": put_s,
                "big_arrived": len(big),
                "small_during": len(small_t) - n0,
                "small_expected": int(args.seconds / 0.01),
                "worst_small_gap_s": worst_gap(small_t),
                "router_small_during": len([t for t in router_t if t >= t0]),
                "router_worst_small_gap_s": worst_gap(router_t),
            }
        )
    )
    for s in (attacker, pub_s, sub_s, router):
        s.close()


if __name__ == "__main__":
    main()
