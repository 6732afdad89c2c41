"""The clock master as a process: Zenoh adapter of :mod:`services.clock.core`.

``python -m services.clock`` joins the network like any service (same ``HIL_*`` environment),
declares the liveliness token ``PREFIX/VEHICLE/alive/clock`` and a status queryable, picks the
run's epoch by the rules of :mod:`services.clock.core`, and publishes a time beacon on
``clock/tick`` every ``beacon_period_s`` until SIGTERM/SIGINT. ``hil run`` plays this part
itself (it embeds :class:`~services.clock.core.BeaconClock`); run this one where there is no
``hil run``: a compose deployment, a lab.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time
from collections.abc import Sequence
from typing import Any

import zenoh

from services.clock.core import BeaconClock, ClockConfig, epoch_from_answers
from shared.bus import Bus, BusConfig
from shared.config import ConfigError, from_mapping, load_yaml
from shared.protocol import TOPICS, alive_key, status_key
from shared.runtime import keys_security, open_retrying
from shared.security import CLOCK_MASTER

log = logging.getLogger("services.clock")
NAME = "clock"
_STOP = {signal.SIGTERM, signal.SIGINT}


class ClockMaster:
    """One master: the bus, who is alive, the epoch and the beacon schedule."""

    def __init__(self, cfg: ClockConfig, bus_cfg: BusConfig) -> None:
        self.cfg = cfg
        self.bus = Bus(bus_cfg, NAME)
        self.alive: set[str] = set()
        self.epoch: float | None = None
        self.epoch_from = ""
        self.beacons = 0
        self._alive_sub = self.bus.session.liveliness().declare_subscriber(
            alive_key(bus_cfg.prefix, bus_cfg.vehicle, "*"), self._on_alive, history=True
        )
        self.bus.status_extra = self._status
        self.pub = self.bus.publisher(TOPICS["tick"])

    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive.add(name)
        else:
            self.alive.discard(name)

    def _status(self) -> dict[str, Any]:
        now = time.monotonic()
        return {
            "clock": "realtime",
            "epoch_monotonic": self.epoch,
            "t_now_s": None if self.epoch is None else now - self.epoch,
            "epoch_from": self.epoch_from,
            "beacons": self.beacons,
            "wait_for": list(self.cfg.wait_for),
        }

    def held_epoch(self, timeout_s: float) -> tuple[float, float, int] | None:
        """Ask every service for its time: the epoch they hold (median estimate), the spread
        of the estimates and how many answered; None when none holds one."""
        cfg = self.bus.cfg
        answers = []
        replies = self.bus.session.get(
            status_key(cfg.prefix, cfg.vehicle, "*"),
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout_s,
        )
        for reply in replies:
            t_recv = time.monotonic()
            if reply.ok is None:
                continue
            try:
                st = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                continue
            if not isinstance(st, dict) or st.get("name") == NAME:
                continue
            t_now = st.get("t_now_s")
            if isinstance(t_now, int | float) and st.get("clock") == "realtime":
                answers.append((t_recv, float(t_now)))
        got = epoch_from_answers(answers)
        return None if got is None else (got[0], got[1], len(answers))

    def choose_epoch(self) -> bool:
        """Continue an epoch the services hold, or start one once every expected service is
        alive. Returns False when a stop signal came first."""
        t0 = time.monotonic()
        next_log = t0 + 5.0
        while True:
            held = self.held_epoch(0.5)
            now = time.monotonic()
            if held is not None:
                self.epoch, spread, n = held
                self.epoch_from = "recovered"
                log.info(
                    "continuing the run's epoch held by %d services (t = %.3f s now; estimates "
                    "within %.1f ms)", n, now - self.epoch, 1e3 * spread,
                )
                return True
            missing = sorted(set(self.cfg.wait_for) - self.alive)
            if not missing and now - t0 >= self.cfg.recover_s:
                self.epoch, self.epoch_from = now, "fresh"
                log.info("every expected service is alive: t = 0 now")
                return True
            if now >= next_log:
                log.info("waiting for %s to announce itself (%.0f s)", ", ".join(missing),
                         now - t0)
                next_log = now + 5.0
            if signal.sigtimedwait(_STOP, 0.25) is not None:
                return False

    def serve(self) -> None:
        """Publish beacons until SIGTERM/SIGINT."""
        assert self.epoch is not None
        clock = BeaconClock(self.epoch, self.cfg)
        while True:
            wait = clock.due_in(time.monotonic())
            if wait > 0 and signal.sigtimedwait(_STOP, wait) is not None:
                return
            if wait <= 0:
                self.pub.publish(clock.beacon(time.monotonic()))
                self.beacons += 1

    def close(self) -> None:
        self._alive_sub.undeclare()
        self.bus.close()


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    env = os.environ.get
    p = argparse.ArgumentParser(
        prog="python -m services.clock",
        description=(
            "The realtime clock master: chooses the run's t = 0 once every expected service is "
            "alive (or continues the epoch the services already hold, after a restart) and "
            "publishes a time beacon on PREFIX/VEHICLE/clock/tick every second. Services in "
            "realtime wait for its beacons. `hil run` plays this part itself. Options can also "
            "be given as environment variables (in brackets)."
        ),
    )
    p.add_argument("--config", default=env("HIL_CONFIG"),
                   help="YAML/JSON with sections 'service' (ClockConfig) and 'bus' [HIL_CONFIG]")
    p.add_argument("--connect", action="append",
                   default=[e for e in (env("HIL_CONNECT") or "").split(",") if e],
                   help="Zenoh locator to connect to [HIL_CONNECT, comma-separated]")
    p.add_argument("--listen", action="append",
                   default=[e for e in (env("HIL_LISTEN") or "").split(",") if e],
                   help="Zenoh locator to listen on [HIL_LISTEN]")
    p.add_argument("--mode", choices=["peer", "client"], default=env("HIL_MODE"),
                   help="Zenoh mode [HIL_MODE]")
    p.add_argument("--prefix", default=env("HIL_PREFIX"), help="key prefix [HIL_PREFIX]")
    p.add_argument("--vehicle", default=env("HIL_VEHICLE"), help="vehicle id [HIL_VEHICLE]")
    p.add_argument("--keys", default=env("HIL_KEYS"), metavar="DIR",
                   help="--secure: mutual TLS as identity 'clock' (DIR/clock.pem + clock.key, "
                   "DIR/ca.pem), enforcing DIR/acl.json (`hil keys init`) [HIL_KEYS]")
    p.add_argument("--clock", choices=["realtime", "lockstep"], default=env("HIL_CLOCK"),
                   help="must be realtime: the lockstep clock is `hil run`'s [HIL_CLOCK]")
    p.add_argument("--wait-for", default=env("HIL_CLOCK_WAIT_FOR"), metavar="NAME[,NAME...]",
                   help="services that must be alive before t = 0 (default: all of them; 'none': "
                   "start at once) [HIL_CLOCK_WAIT_FOR]")
    return p.parse_args(argv)


def load(args: argparse.Namespace) -> tuple[ClockConfig, BusConfig]:
    """The master's configs from the file, the environment and the options (options win)."""
    where = args.config or "<defaults>"
    data: dict[str, Any] = dict(load_yaml(args.config)) if args.config else {}
    unknown = set(data) - {"service", "bus", "runtime"}
    if unknown:
        raise ConfigError(where, ", ".join(sorted(unknown)), "unknown section")
    if args.clock == "lockstep" or (data.get("runtime") or {}).get("clock") == "lockstep":
        raise ConfigError(where, "clock", "the clock master runs realtime only (lockstep: hil run)")
    svc = dict(data.get("service") or {})
    if args.wait_for is not None:
        names = [n.strip() for n in args.wait_for.split(",") if n.strip()]
        svc["wait_for"] = [] if names == ["none"] else names
    bus = dict(data.get("bus") or {})
    for key in ("connect", "listen"):
        if getattr(args, key):
            bus[key] = getattr(args, key)
    for key in ("mode", "prefix", "vehicle"):
        if getattr(args, key):
            bus[key] = getattr(args, key)
    if args.keys:
        bus["security"] = keys_security(args.keys, CLOCK_MASTER)
    return from_mapping(ClockConfig, svc, where, "service"), from_mapping(
        BusConfig, bus, where, "bus"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m services.clock`` (stop signals blocked by the caller)."""
    args = parse_args(argv)
    try:
        cfg, bus_cfg = load(args)
    except ConfigError as exc:
        print(f"{NAME}: configuration error: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {NAME} %(levelname)s %(message)s")
    try:
        master = open_retrying(lambda: ClockMaster(cfg, bus_cfg), NAME, bus_cfg)
    except Exception as exc:
        print(f"{NAME}: cannot start: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    if master is None:
        return 0
    try:
        master.bus.announce()
        log.info("clock master up on %s", ", ".join(bus_cfg.connect or bus_cfg.listen))
        if master.choose_epoch():
            master.serve()
    finally:
        master.close()
    log.info("clock master stopped after %d beacons", master.beacons)
    return 0
