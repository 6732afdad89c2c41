"""Joining a running emulation from a tool (`hil monitor`, `hil check`, `hil record`).

A tool reaches a run either through its output folder (``--run OUT``: the launcher writes
``OUT/run.json`` with the router's locator, the key prefix and the vehicle as soon as the router
is up) or through explicit Zenoh locators (``--connect tcp/HOST:PORT``, e.g. a lab router or a
device that listens itself). Sessions are peers with multicast scouting off.

A secure run (``run.json`` says ``"secure": true``, docs/security.md) is joined over mutual TLS
with a certificate from the run's key folder (or ``--keys DIR``): by default the tool's own
read-only identity (``monitor``, ``record``, ``check``), or ``--identity NAME``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from shared.bus import BusConfig, zenoh_config
from shared.names import SERVICES, SHARED_SERVICES
from shared.security import SecurityConfig, as_tls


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
    security: SecurityConfig | None = None
    # A fleet run (docs/fleet.md, run.json's "vehicles"): its vehicles and its shared id.
    fleet: tuple[str, ...] = ()
    shared_id: str = ""

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.vehicle}"

    @property
    def services_here(self) -> tuple[str, ...]:
        """The services whose keys are under :attr:`vehicle`: all seven for one vehicle; in
        a fleet the shared ship under the shared id, a vehicle's own six under its id."""
        if not self.fleet:
            return SERVICES
        if self.vehicle == self.shared_id:
            return SHARED_SERVICES
        return tuple(s for s in SERVICES if s not in SHARED_SERVICES)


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


def target_security(
    info: dict[str, object], keys: Path | None, identity: str
) -> SecurityConfig | None:
    """The TLS identity to join with: ``keys`` (``--keys``) or the run's key folder from
    ``run.json``; None for a run that is not secure and no ``--keys``."""
    from hil.trust.keys import KeysError, require_identity

    run_keys = info.get("keys") if info.get("secure") else None
    keys_dir = keys or (Path(str(run_keys)) if run_keys else None)
    if keys_dir is None:
        return None
    try:
        files = require_identity(keys_dir, identity)
    except KeysError as exc:
        raise JoinError(f"cannot join as {identity!r}: {exc}") from None
    acl = info.get("acl") or (keys_dir / "acl.json")
    acl_path = Path(str(acl))
    return SecurityConfig(
        ca=str(keys_dir / "ca.pem"),
        cert=str(files.cert),
        key=str(files.key),
        acl=str(acl_path) if acl_path.is_file() else "",
    )


def resolve_target(args: argparse.Namespace, identity: str = "monitor") -> Target:
    """The :class:`Target` named by the shared options (``--run`` and/or ``--connect``, and
    for a secure run ``--keys``/``--identity``; ``identity`` is the tool's default)."""
    connect = tuple(args.connect or ())
    prefix, vehicle, clock = "hil", "auv1", None
    fleet: tuple[str, ...] = ()
    run_dir = getattr(args, "run", None)
    info: dict[str, object] = {}
    if run_dir is not None:
        info = read_run_json(run_dir)
        connect = connect or (str(info["locator"]),)
        prefix = str(info.get("prefix") or prefix)
        vehicle = str(info.get("vehicle") or vehicle)
        clock = str(info["clock"]) if info.get("clock") else None
        vehicles = info.get("vehicles")
        fleet = tuple(str(v) for v in vehicles) if isinstance(vehicles, list) else ()
    if not connect:
        raise JoinError("say which run: --run OUT (a running `hil run --out OUT`) or --connect")
    security = target_security(
        info, getattr(args, "keys", None), getattr(args, "identity", None) or identity
    )
    if security is not None:
        connect = tuple(as_tls(c) for c in connect)
    return Target(
        connect=connect,
        prefix=args.prefix or prefix,
        vehicle=args.vehicle or vehicle,
        clock=clock,
        run_dir=run_dir,
        security=security,
        fleet=fleet,
        shared_id=vehicle if fleet else "",
    )


def open_session(target: Target, timeout_s: float = 3.0) -> zenoh.Session:
    """A client session to the target (raises :class:`JoinError` when nothing answers)."""
    # Peer mode reaches both a run's router and a device that listens itself (a client
    # session connected to a peer gets no data from it).
    cfg = BusConfig(
        prefix=target.prefix,
        vehicle=target.vehicle,
        mode="peer",
        connect=target.connect,
        security=target.security,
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
    hint = (
        " (a secure run: is this identity's certificate signed by the run's CA?)"
        if target.security is not None
        else " (a secure run refuses sessions without a certificate: --run OUT or --keys DIR)"
    )
    raise JoinError(
        f"nothing answers at {', '.join(target.connect)} (is the run still going? "
        f"is the device listening there?){hint}"
    )
