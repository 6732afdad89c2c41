"""`hil fault list|set|clear`: change the link impairments of a running emulation.

Every service's bus answers queries on ``control_key(prefix, vehicle, "faults")``
(:meth:`shared.faults.FaultEngine.control`); this command connects a Zenoh client session to
the run's router (found in ``OUT/run.json``, written by the launcher, or given with
``--connect``), sends one request to all of them and prints their answers. Only the service
that publishes a topic applies a change to it (impairments are publisher-side); it logs the
change with its simulated and wall time, and the change shows in metrics.json
(``fault_events``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from shared.config import to_mapping
from shared.faults import Impairment
from shared.protocol import control_key
from shared.security import SecurityConfig


class FaultCommandError(RuntimeError):
    """The command could not reach the run or the run refused the request."""


def parse_assignments(items: Sequence[str]) -> dict[str, Any]:
    """``["latency_ms=200", "burst.p=0.1"]`` -> ``{"latency_ms": 200, "burst": {"p": 0.1}}``.

    Values are YAML scalars or flow collections (``blackouts=[[10, 12]]``).
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{item!r} is not KEY=VALUE")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            raise ValueError(f"{item!r}: the value is not valid YAML: {exc}") from None
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ValueError(f"{item!r}: {part} is already set to a value")
            node = child
        node[parts[-1]] = value
    return out


def locate(run_dir: Path | None, connect: str | None) -> tuple[str, str | None, str | None]:
    """The router locator (and prefix, vehicle) of a run: from ``--connect`` or run.json."""
    if connect:
        return connect, None, None
    if run_dir is None:
        raise FaultCommandError("say where the run is: --run OUT (its output folder) or --connect")
    path = run_dir / "run.json"
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FaultCommandError(
            f"{path} does not exist: is {run_dir} the --out of a run?"
        ) from None
    except ValueError as exc:
        raise FaultCommandError(f"{path} is not valid JSON: {exc}") from None
    pid = info.get("pid")
    if isinstance(pid, int) and pid > 0:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            raise FaultCommandError(
                f"the run in {run_dir} is over (its launcher, pid {pid}, has exited)"
            ) from None
        except PermissionError:
            pass
    return str(info["locator"]), info.get("prefix"), info.get("vehicle")


def request(
    locator: str,
    prefix: str,
    vehicle: str,
    req: dict[str, Any],
    timeout_s: float = 2.0,
    security: SecurityConfig | None = None,
    own: tuple[str, bytes] | None = None,
) -> list[dict[str, Any]]:
    """Send ``req`` to every service's fault control endpoint; their JSON answers (a secure
    run: as the identity of ``security``, which must be the harness: only it may query
    ``control/*``, docs/security.md)."""
    import zenoh

    from shared.bus import BusConfig, query_json, zenoh_config
    from shared.security import RunAuth

    cfg = BusConfig(
        prefix=prefix, vehicle=vehicle, mode="client", connect=(locator,), security=security
    )
    try:
        session = zenoh.open(zenoh_config(cfg))
    except Exception as exc:  # zenoh raises its own error type when nobody listens
        raise FaultCommandError(f"cannot connect to {locator}: {exc}") from exc
    key = control_key(prefix, vehicle, "faults")
    payload = json.dumps(req).encode()
    # The run's control endpoints answer only its own tools (docs/protocol.md, "Message
    # authentication"): ``own`` is the tools' key from the run's private folder.
    att = None if own is None else RunAuth(own=own).sign(own[0], key, payload)
    try:
        out = query_json(session, key, timeout_s, payload=payload, attachment=att)
    finally:
        session.close()
    return sorted(out, key=lambda r: str(r.get("service", "")))


def _fmt_rule(rule: dict[str, Any]) -> str:
    default = to_mapping(Impairment())
    parts = [f"{k}={json.dumps(v)}" for k, v in rule.items() if default.get(k) != v]
    return " ".join(parts) or "(no effect)"


def render(op: str, replies: list[dict[str, Any]]) -> tuple[str, int]:
    """Text for the terminal and the exit code (0 when the request did something)."""
    if not replies:
        return "no service answered (is the run still going?)", 1
    lines = []
    errors = [r for r in replies if "error" in r]
    for r in errors:
        lines.append(f"{r.get('service', '?')}: error: {r['error']}")
    if op == "list":
        for r in replies:
            for name, info in (r.get("topics") or {}).items():
                c = info.get("counts") or {}
                counts = " ".join(
                    f"{k}={c[k]}"
                    for k in ("sent", "dropped", "delayed", "duplicated", "corrupted")
                    if k in c
                )
                rules = "; ".join(_fmt_rule(x) for x in info.get("rules") or []) or "none"
                lines.append(f"{r['service']:<12} {name:<11} {counts or '(nothing sent yet)'}")
                lines.append(f"{'':<12} {'':<11} impairments: {rules}")
        return "\n".join(lines), 1 if errors else 0
    applied = [r for r in replies if r.get("applied")]
    for r in applied:
        ev = r.get("event") or {}
        t = ev.get("t_sim_s")
        when = "before the first step" if t is None else f"t_sim = {t:.3f} s"
        lines.append(
            f"{r['service']}: {op} on {', '.join(ev.get('topics', []))} at {when} "
            f"(wall {ev.get('wall_iso', '?')})"
        )
    if not applied and not errors:
        lines.append("no running service publishes that topic")
    return "\n".join(lines), 0 if applied and not errors else 1




