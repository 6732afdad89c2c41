"""The launcher's side of ``--secure``: the run's key folder and its access-control file.

``hil run --secure`` either makes an ephemeral set of keys (one certificate per identity the
run has, :func:`hil.trust.keys.init_keys`) or uses an enrolled set (``--keys DIR``, made with
``hil keys init`` and ``hil keys add``). An ephemeral set is kept apart from the results: in a
0700 folder of its own outside ``OUT`` (:func:`hil.trust.keys.private_folder`), every key
0600, no CA key at all (it signs the set in memory and is dropped), and no clock master's key
(the harness is the run's clock); the folder is removed when the run ends, cut short or not
(:meth:`SecureSet.close`, and at interpreter exit). Either way the access-control policy for
the run's prefix and vehicle goes to ``OUT/acl.json`` (every secure session of the run
enforces it: the router and each service), and ``run.json`` says where both are so that the
tools can join (docs/security.md).
"""

from __future__ import annotations

import json
import os
import shutil
import weakref
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

from hil.trust.keys import (
    ACTING_TOOLS,
    KeysError,
    identity_files,
    init_keys,
    pair_problem,
    private_folder,
    require_identity,
)
from shared.names import SERVICES
from shared.security import (
    Role,
    SecurityConfig,
    ServiceSpec,
    access_control,
    all_identities,
    as_tls,
    beyond_loopback,
    run_roles,
    tls_settings,
    tool_role,
)

if TYPE_CHECKING:
    from shared.bus import BusConfig


def _remove_folder(path: Path, owner_pid: int) -> None:
    # A forked child that exits runs the finalizers it inherited: only the process that made
    # the folder removes it.
    if os.getpid() == owner_pid:
        shutil.rmtree(path, ignore_errors=True)


class _Removal:
    """Removes an ephemeral key folder once: when called, when dropped, or at interpreter exit
    (``weakref.finalize`` runs at exit; Ctrl-C and SIGTERM reach the launcher's ``finally``)."""

    def __init__(self, path: Path) -> None:
        self._finalizer = weakref.finalize(self, _remove_folder, path, os.getpid())

    def __call__(self) -> None:
        self._finalizer()


@dataclass(frozen=True)
class SecureSet:
    """Where a secure run's keys and policy are; :meth:`close` removes an ephemeral set."""

    keys_dir: Path
    acl: Path
    ephemeral: bool
    remove: Callable[[], None] | None = field(default=None, repr=False, compare=False)

    def close(self) -> None:
        """Remove an ephemeral key folder (the run's private keys); an enrolled one is kept."""
        if self.remove is not None:
            self.remove()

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
    from services.registry import service_wiring  # read from the sources: no numerics

    specs = []
    for n in SERVICES:
        w = service_wiring(n)
        specs.append(ServiceSpec(n, w["INPUTS"], w["OUTPUTS"], (*w["SAME_TICK"], *w["PREV_TICK"])))
    return specs


def acting_tool_roles() -> list[Role]:
    """The roles of :data:`~hil.trust.keys.ACTING_TOOLS`, each only what its verb needs.

    ``fault`` (``hil fault``) may query the fault control key ``control/faults`` (every
    service answers it) and nothing else: it cannot put data, ticks or dones. ``pub`` (``hil
    pub``) may do nothing in a run that enforces the policy: each topic has one publisher and
    only that identity's puts are taken (``hil pub --identity OWNER`` acts as it, on purpose);
    the identity exists so that ``hil pub`` can reach a device that only checks certificates.
    """
    return [Role(name="pub"), Role(name="fault", query=("control/faults",))]


def run_policy_roles(specs: Sequence[ServiceSpec], devices: Iterable[str] = ()) -> list[Role]:
    """Every role of a run: :func:`shared.security.run_roles` for ``specs``, the acting
    tools, and ``devices`` enrolled beyond those (read-only, like a tool)."""
    roles = run_roles(specs)
    taken = {r.name for r in roles}
    for r in acting_tool_roles():
        if r.name not in taken:
            roles.append(r)
            taken.add(r.name)
    for n in devices:
        if n not in taken:
            roles.append(tool_role(n))
            taken.add(n)
    return roles


def policy_for(
    keys_dir: Path | None, prefix: str, vehicle: str, specs: Sequence[ServiceSpec] | None = None
) -> dict[str, object]:
    """The access-control section of a run with ``specs`` (default: every service); the
    identities enrolled in ``keys_dir`` beyond the known ones get read-only rights."""
    specs = service_specs() if specs is None else specs
    known = {*all_identities(tuple(s.name for s in specs)), *ACTING_TOOLS}
    devices = [n for n in enrolled_names(keys_dir) if n not in known] if keys_dir else []
    return access_control(run_policy_roles(specs, devices), prefix, vehicle)


def write_policy(path: Path, acl: dict[str, object]) -> None:
    try:
        path.write_text(json.dumps(acl, indent=1) + "\n", encoding="utf-8")
        os.chmod(path, 0o644)  # whoever may rewrite the policy grants any right: not others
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
    enrolled there, each certificate with its own private key and signed by the folder's CA;
    without it a fresh set is made in a private folder outside ``out_dir``, which the caller
    removes with :meth:`SecureSet.close` when the run ends. Raises
    :class:`~hil.trust.keys.KeysError` naming a missing or mismatched file.
    """
    if keys_dir is not None:
        for name in ("harness", *(s.name for s in specs)):
            files = require_identity(keys_dir, name)
            problem = pair_problem(files.cert, files.key, keys_dir / "ca.pem")
            if problem:
                raise KeysError(f"identity {name!r}: {problem}")
        acl = out_dir / "acl.json"
        write_policy(acl, policy_for(keys_dir, prefix, vehicle, specs))
        return SecureSet(keys_dir=keys_dir, acl=acl, ephemeral=False)
    folder = private_folder()
    remove = _Removal(folder)
    try:
        names = [s.name for s in specs]
        # No ca.key (nobody enrols into a one-run set) and no clock master (hil run's harness
        # is the clock): only the keys this run's identities use are written.
        init_keys(folder, names, hosts=listen_hosts(listen), force=True, clock_master=False,
                  keep_ca_key=False)  # fmt: skip
        acl = out_dir / "acl.json"
        write_policy(acl, policy_for(folder, prefix, vehicle, specs))
    except BaseException:
        remove()
        raise
    return SecureSet(keys_dir=folder, acl=acl, ephemeral=True, remove=remove)
