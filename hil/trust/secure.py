"""The launcher's side of ``--secure``: the run's key folder and its access-control file.

``hil run --secure`` either makes an ephemeral set of keys in ``OUT/keys/`` (a CA and one
certificate per identity, :func:`hil.trust.keys.init_keys`) or uses an enrolled set (``--keys DIR``,
made with ``hil keys init`` and ``hil keys add``). Either way it writes the access-control
policy for the run's prefix and vehicle to ``OUT/acl.json`` (every secure session of the run
enforces it: the router and each service) and records both in ``run.json`` so that the tools
can join (docs/security.md).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from hil.trust.keys import KeysError, identity_files, init_keys, require_identity
from shared.security import (
    SecurityConfig,
    ServiceSpec,
    access_control,
    all_identities,
    as_tls,
    beyond_loopback,
    run_roles,
    tls_settings,
)

if TYPE_CHECKING:
    from shared.bus import BusConfig


@dataclass(frozen=True)
class SecureSet:
    """Where a secure run's keys and policy are."""

    keys_dir: Path
    acl: Path
    ephemeral: bool

    def config(self, name: str, enforce: bool = True) -> SecurityConfig:
        """The :class:`SecurityConfig` of identity ``name`` (``enforce``: with the policy)."""
        files = identity_files(self.keys_dir, name)
        return SecurityConfig(
            ca=str(self.keys_dir / "ca.pem"),
            cert=str(files.cert),
            key=str(files.key),
            acl=str(self.acl) if enforce else "",
        )


def identity_bus(secure: SecureSet | None, bus: BusConfig, name: str) -> BusConfig:
    """``bus`` as identity ``name`` of a secure run (tls/ endpoints, its certificate and the
    policy); unchanged when ``secure`` is None (a run without --secure)."""
    if secure is None:
        return bus
    return replace(
        bus,
        connect=tuple(as_tls(e) for e in bus.connect),
        listen=tuple(as_tls(e) for e in bus.listen),
        security=secure.config(name),
    )


def service_specs() -> list[ServiceSpec]:
    """Every service as the policy sees it, read from the service classes (a new service in
    the registry, ``services/registry.py``, gets its certificate and its rights without
    another change)."""
    from services.registry import service_classes  # loads every service: only when needed

    return [
        ServiceSpec(n, c.INPUTS, c.OUTPUTS, (*c.SAME_TICK, *c.PREV_TICK))
        for n, c in service_classes().items()
    ]


def policy_for(
    keys_dir: Path | None, prefix: str, vehicle: str, specs: Sequence[ServiceSpec] | None = None
) -> dict[str, object]:
    """The access-control section of a run with ``specs`` (default: every service); the
    identities enrolled in ``keys_dir`` beyond the known ones get read-only rights."""
    specs = service_specs() if specs is None else specs
    known = set(all_identities(tuple(s.name for s in specs)))
    devices = [n for n in enrolled_names(keys_dir) if n not in known] if keys_dir else []
    return access_control(run_roles(specs, devices), prefix, vehicle)


def write_policy(path: Path, acl: dict[str, object]) -> None:
    try:
        path.write_text(json.dumps(acl, indent=1) + "\n", encoding="utf-8")
    except OSError as exc:
        raise KeysError(f"cannot write {path}: {exc}") from None


def router_config(
    acl: dict[str, object],
    mount: str = "/keys",
    identity: str = "harness",
    listen: Sequence[str] = ("tls/0.0.0.0:7447",),
) -> dict[str, object]:
    """A zenohd configuration for a router of its own (compose.yaml's ``zenoh`` container):
    mutual TLS with ``mount``/``identity``.pem and the access-control policy ``acl``. The
    router forwards what others send, so it holds the harness identity by default."""
    sec = SecurityConfig(f"{mount}/ca.pem", f"{mount}/{identity}.pem", f"{mount}/{identity}.key")
    tls = {k.rsplit("/", 1)[-1]: v for k, v in tls_settings(sec).items()}
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls}},
        "access_control": acl,
    }


def listen_hosts(endpoints: Iterable[str]) -> list[str]:
    """The hosts of the listen endpoints reachable from outside (the router's certificate must
    name them, or a device that dials them refuses it)."""
    return [ep.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]") for ep in beyond_loopback(endpoints)]


def enrolled_names(keys_dir: Path) -> list[str]:
    """Identities with a certificate in ``keys_dir`` (``NAME.pem`` next to ``NAME.key``)."""
    return sorted(
        p.stem for p in keys_dir.glob("*.pem") if p.stem != "ca" and p.with_suffix(".key").exists()
    )


def prepare(
    out_dir: Path,
    specs: Sequence[ServiceSpec],
    prefix: str,
    vehicle: str,
    keys_dir: Path | None = None,
    listen: Sequence[str] = (),
) -> SecureSet:
    """The key folder and policy of one secure run (see the module docstring).

    With ``keys_dir`` every identity the run needs (its services and the harness) must be
    enrolled there; without it a fresh set is made in ``out_dir/keys``. Raises
    :class:`~hil.trust.keys.KeysError` naming a missing file.
    """
    ephemeral = keys_dir is None
    if keys_dir is None:
        keys_dir = out_dir / "keys"
        init_keys(keys_dir, (s.name for s in specs), hosts=listen_hosts(listen), force=True)
    else:
        for name in ("harness", *(s.name for s in specs)):
            require_identity(keys_dir, name)
    path = out_dir / "acl.json"
    write_policy(path, policy_for(keys_dir, prefix, vehicle, specs))
    return SecureSet(keys_dir=keys_dir, acl=path, ephemeral=ephemeral)
