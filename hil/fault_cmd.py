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

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from shared.config import ConfigError, from_mapping, to_mapping
from shared.faults import Impairment, topic_name
from shared.protocol import control_key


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
    locator: str, prefix: str, vehicle: str, req: dict[str, Any], timeout_s: float = 2.0
) -> list[dict[str, Any]]:
    """Send ``req`` to every service's fault control endpoint; their JSON answers."""
    import zenoh

    from shared.bus import BusConfig, query_json, zenoh_config

    cfg = BusConfig(prefix=prefix, vehicle=vehicle, mode="client", connect=(locator,))
    try:
        session = zenoh.open(zenoh_config(cfg))
    except Exception as exc:  # zenoh raises its own error type when nobody listens
        raise FaultCommandError(f"cannot connect to {locator}: {exc}") from exc
    try:
        out = query_json(
            session,
            control_key(prefix, vehicle, "faults"),
            timeout_s,
            payload=json.dumps(req).encode(),
        )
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


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "fault",
        help="list, set or clear link impairments of a running emulation",
        description=(
            "Change the impairments of a running emulation (see docs/faults.md). Find the run "
            "with --run OUT (the --out folder of `hil run`, which holds run.json) or "
            "--connect LOCATOR. Examples: `hil fault --run runs/x list`; "
            "`hil fault --run runs/x set fix latency_ms=200 jitter_ms=20`; "
            "`hil fault --run runs/x set buffer drop_p=0.3`; `hil fault --run runs/x clear`."
        ),
    )
    p.add_argument("--run", type=Path, help="output folder of the running `hil run` (run.json)")
    p.add_argument("--connect", help="Zenoh locator of the run's router, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--prefix", help="key prefix (default: run.json's, else hil)")
    p.add_argument("--vehicle", help="vehicle name (default: run.json's, else auv1)")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for answers")
    p.add_argument("--json", action="store_true", help="print the raw JSON answers")
    ops = p.add_subparsers(dest="fault_op", metavar="OP")
    ops.add_parser("list", help="impairments and counters of every topic")
    s = ops.add_parser("set", help="set the impairment of one topic (replaces what it had)")
    s.add_argument("topic", help="topic name (fix) or key suffix (loc/fix)")
    s.add_argument(
        "fields",
        nargs="*",
        metavar="KEY=VALUE",
        help="impairment fields, e.g. latency_ms=200 drop_p=0.1 burst.p=0.05 "
        "blackouts=[[30,32]] (see docs/faults.md)",
    )
    s.add_argument("--add", action="store_true", help="add to the topic's impairments instead")
    c = ops.add_parser("clear", help="remove the impairments of one topic, or of all")
    c.add_argument("topic", nargs="?", help="topic (default: every topic)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    op = args.fault_op
    if op is None:
        print("hil fault: say list, set or clear (hil fault --help)", file=sys.stderr)
        return 2
    req: dict[str, Any] = {"op": op}
    try:
        if op in ("set", "clear") and args.topic:
            req["topic"] = topic_name(args.topic)
        if op == "set":
            fields = parse_assignments(args.fields)
            from_mapping(Impairment, fields, "hil fault set", "")  # refuse it here, clearly
            req["impairment"] = fields
            req["add"] = bool(args.add)
        locator, prefix, vehicle = locate(args.run, args.connect)
        replies = request(
            locator,
            args.prefix or prefix or "hil",
            args.vehicle or vehicle or "auv1",
            req,
            args.timeout,
        )
    except (ValueError, ConfigError, FaultCommandError) as exc:
        print(f"hil fault: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(replies, indent=2))
        return 0 if replies else 1
    text, code = render(op, replies)
    print(text)
    return code
