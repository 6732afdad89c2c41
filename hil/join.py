"""Joining a running emulation from a tool (`hil monitor`, `hil check`, `hil record`).

A tool reaches a run either through its output folder (``--run OUT``: the launcher writes
``OUT/run.json`` with the router's locator, the key prefix and the vehicle as soon as the router
is up) or through explicit Zenoh locators (``--connect tcp/HOST:PORT``, e.g. a lab router or a
device that listens itself). Sessions are clients with multicast scouting off.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from shared.bus import BusConfig, zenoh_config


class JoinError(RuntimeError):
    """The run cannot be reached; the message says why and what to do."""


@dataclass(frozen=True)
class Target:
    """Where a run is: locators, key prefix and vehicle, and its clock when known."""

    connect: tuple[str, ...]
    prefix: str = "hil"
    vehicle: str = "auv1"
    clock: str | None = None
    run_dir: Path | None = None

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.vehicle}"


def read_run_json(run_dir: Path) -> dict[str, object]:
    path = run_dir / "run.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise JoinError(
            f"{path} does not exist: is `hil run ... --out {run_dir}` running (it writes the "
            "file as soon as its router is up)?"
        ) from None
    except ValueError as exc:
        raise JoinError(f"{path} is not valid JSON: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("locator"), str):
        raise JoinError(f"{path} has no 'locator'")
    return data


def resolve_target(args: argparse.Namespace) -> Target:
    """The :class:`Target` named by the shared options (``--run`` and/or ``--connect``)."""
    connect = tuple(args.connect or ())
    prefix, vehicle, clock = "hil", "auv1", None
    run_dir = getattr(args, "run", None)
    if run_dir is not None:
        info = read_run_json(run_dir)
        connect = connect or (str(info["locator"]),)
        prefix = str(info.get("prefix") or prefix)
        vehicle = str(info.get("vehicle") or vehicle)
        clock = str(info["clock"]) if info.get("clock") else None
    if not connect:
        raise JoinError("say which run: --run OUT (a running `hil run --out OUT`) or --connect")
    return Target(
        connect=connect,
        prefix=args.prefix or prefix,
        vehicle=args.vehicle or vehicle,
        clock=clock,
        run_dir=run_dir,
    )


def open_session(target: Target, timeout_s: float = 3.0) -> zenoh.Session:
    """A client session to the target (raises :class:`JoinError` when nothing answers)."""
    # Peer mode reaches both a run's router and a device that listens itself (a client
    # session connected to a peer gets no data from it).
    cfg = BusConfig(
        prefix=target.prefix, vehicle=target.vehicle, mode="peer", connect=target.connect
    )
    try:
        session = zenoh.open(zenoh_config(cfg))
    except Exception as exc:  # zenoh raises its own ZError
        raise JoinError(f"cannot connect to {', '.join(target.connect)}: {exc}") from None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:  # a peer retries silently: see that someone answered
        if list(session.info.routers_zid()) or list(session.info.peers_zid()):
            return session
        time.sleep(0.01)
    session.close()
    raise JoinError(
        f"nothing answers at {', '.join(target.connect)} (is the run still going? "
        "is the device listening there?)"
    )
