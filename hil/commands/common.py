"""Options and helpers shared by several verbs; imports nothing heavy."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from shared.security import SecurityConfig

SEED_MAX = 2**64 - 1
"""The largest seed a run can use: the seed travels in the offload's transfer manifest as an
unsigned 64-bit field (``TransferInfo.seed``, ``Q`` in shared/protocol.py); numpy would take
more, the wire would not."""


def add_target_args(p: argparse.ArgumentParser, default: object = None) -> None:
    """The ``--connect``/``--run``/``--prefix``/``--vehicle``/``--keys``/``--identity`` options
    every tool shares. ``default`` is every option's default: ``argparse.SUPPRESS`` on a
    sub-command that repeats them, so that a value given before the sub-command is kept."""
    d = (lambda v: v) if default is None else (lambda v: default)
    g = p.add_argument_group("which run")
    g.add_argument(
        "--connect",
        action="append",
        default=d([]),
        metavar="LOCATOR",
        help="Zenoh locator of the run's router or of a device, e.g. tcp/127.0.0.1:7447",
    )
    g.add_argument(
        "--run",
        type=Path,
        default=d(None),
        metavar="OUT",
        help="output folder of a running `hil run --out OUT`",
    )
    g.add_argument("--prefix", default=d(None), help="key prefix (default: the run's, else hil)")
    g.add_argument("--vehicle", default=d(None), help="vehicle id (default: the run's, else auv1)")
    g.add_argument(
        "--keys",
        type=Path,
        default=d(None),
        metavar="DIR",
        help="a secure run's key folder (default: the one in OUT/run.json); see docs/security.md",
    )
    g.add_argument(
        "--identity",
        default=d(None),
        metavar="NAME",
        help="secure run: join as NAME (DIR/NAME.pem); default: this tool's own identity, "
        "which acts as no service",
    )


def say_identity(
    verb: str, security: SecurityConfig | None, chosen: str | None, default: str
) -> str | None:
    """Tell (on stderr) which identity ``hil VERB`` joins a secure run as; returns its name
    (None: the run is not secure and no certificate is used)."""
    if security is None:
        return None
    name = chosen or default
    if chosen is None or chosen == default:
        how = "this tool's own identity; --identity NAME to act as another"
    else:  # a service's, the harness's or a device's: what it sends counts as theirs
        how = f"chosen with --identity: what it sends counts as {name}'s own"
    print(
        f"hil {verb}: joining the secure run as {name!r} ({how}); certificate {security.cert}",
        file=sys.stderr,
        flush=True,
    )
    return name


def nonempty_path(text: str) -> Path:
    """An argparse type: a path that is not empty (``Path("")`` is the current folder, which
    an empty ``--out ""`` from an unset shell variable would otherwise mean)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(
            "must not be empty (an empty path means the current folder: give '.' to mean it)"
        )
    return Path(text)


def port_number(text: str) -> int:
    """An argparse type: a TCP port, 1..65535, or 0 for a free one chosen when it opens."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(
            f"port {port} is out of range: give 1..65535, or 0 for a free port"
        )
    return port


def seed_number(text: str) -> int:
    """An argparse type: a run's seed, 0..:data:`SEED_MAX`."""
    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= seed <= SEED_MAX:
        raise argparse.ArgumentTypeError(
            f"seed {seed} is out of range: give 0..{SEED_MAX} (2**64 - 1: the seed is sent as "
            "an unsigned 64-bit field)"
        )
    return seed


def tool_auth_of(info: dict[str, object]) -> tuple[str, bytes] | None:
    """The tools' own MAC key of the run ``info`` describes (its ``OUT/run.json``): the key
    file ``run_keys.tool`` names, in the run's private folder. None when the run has none
    (an older run, or ``--connect`` without a run folder). Raises ValueError for a key file
    that cannot be read."""
    from shared.security import parse_key_file

    keys = info.get("run_keys")
    path = keys.get("tool") if isinstance(keys, dict) else None
    if not isinstance(path, str):
        return None
    try:
        text = Path(path).read_text(encoding="ascii")
    except OSError as exc:
        raise ValueError(f"cannot read the run's tool key {path}: {exc}") from None
    auth = parse_key_file(text)
    return auth.own


def signed_query(
    locator: str,
    key: str,
    payload: bytes,
    own: tuple[str, bytes] | None,
    timeout_s: float,
    security: SecurityConfig | None = None,
) -> list[dict[str, object]]:
    """Query a run's control endpoint ``key`` with ``payload``, signed with the tool's key
    ``own`` (docs/protocol.md, "Message authentication"); every JSON answer."""
    import zenoh

    from shared.bus import BusConfig, query_json, zenoh_config
    from shared.security import RunAuth

    att = None if own is None else RunAuth(own=own).sign(own[0], key, payload)
    cfg = BusConfig(mode="client", connect=(locator,), security=security)
    try:
        session = zenoh.open(zenoh_config(cfg))
    except Exception as exc:  # zenoh raises its own error type when nobody listens
        raise ValueError(f"cannot connect to {locator}: {exc}") from exc
    try:
        return list(query_json(session, key, timeout_s, payload=payload, attachment=att))
    finally:
        session.close()
