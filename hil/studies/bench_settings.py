"""`hil bench --settings`: Zenoh and process settings tried one against another, alternated.

Each setting is applied to every session of a run through :data:`shared.bus.ZENOH_SETTINGS_ENV`
(and, for the BLAS pools, the math libraries' thread variables), then measured in three ways:

* ``e2e_ms_p50`` / ``_p99``: realtime PD, one process per service, sense-to-actuate latency
  (the acquisition's buffer to the plant's command from it, as ``hil bench``'s ``e2e_ms``);
* ``lockstep_all_ms_per_tick`` and ``lockstep_all_wakeups``: lockstep PD with every service in
  one process (``--group all``), wall ms and context switches of all processes per tick;
* ``large_delivered``: of 20 messages of 100 KB put back to back between two sessions with the
  setting, how many arrived within 5 s (offload frames and a user's long buffers are that
  size; a setting that loses them is not one to keep).

Settings are alternated round by round so that a change of the machine's load falls on all of
them alike; the figures are each setting's median over the rounds. A run that fails (a
setting that loses a lockstep message stalls the run) is reported with its error.
"""

from __future__ import annotations

import contextlib
import json
import os
import statistics
import threading
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.harness.options import RunError

if TYPE_CHECKING:
    import zenoh

# Zenoh and the bus are imported where they are used: `hil bench --help` lists SETTINGS, and
# help imports nothing heavy (tests/test_cli.py).
ZENOH_SETTINGS_ENV = "HIL_ZENOH_SETTINGS"  # shared.bus.ZENOH_SETTINGS_ENV (checked by a test)

SETTINGS: dict[str, tuple[dict[str, Any], dict[str, str]]] = {
    "default": ({}, {}),
    "lowlatency": (
        {"config": {"transport/unicast/lowlatency": True, "transport/unicast/qos/enabled": False}},
        {},
    ),
    "no_shared_memory": ({"config": {"transport/shared_memory/enabled": False}}, {}),
    "express": ({"publisher": {"express": True}}, {}),
    "real_time_priority": ({"publisher": {"priority": "REAL_TIME"}}, {}),
    "blas_threads_per_core": (
        {},
        {n: str(os.cpu_count() or 1) for n in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")},
    ),
}
"""Name -> (the $HIL_ZENOH_SETTINGS document, other environment entries). ``default`` is the
project's own configuration (BLAS pools of one thread in the services,
:data:`hil.harness.spawner.SINGLE_THREADED_MATH`); ``blas_threads_per_core`` is what a service
got before that."""

LARGE_BYTES = 100_000
LARGE_COUNT = 20


@contextlib.contextmanager
def applied(name: str) -> Iterator[None]:
    """Set setting ``name``'s environment for this process and its children, and restore it."""
    doc, env = SETTINGS[name]
    entries = {ZENOH_SETTINGS_ENV: json.dumps(doc) if doc else "", **env}
    saved = {k: os.environ.get(k) for k in entries}
    try:
        for k, v in entries.items():
            if v:
                os.environ[k] = v
            else:
                os.environ.pop(k, None)
        yield
    finally:
        for k, old in saved.items():
            if old is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = old


def large_delivered(count: int = LARGE_COUNT, size: int = LARGE_BYTES) -> int:
    """Put ``count`` messages of ``size`` bytes back to back from one peer session to another
    on loopback (the current settings); how many arrived within 5 s."""
    import zenoh

    from shared.bus import BusConfig, session_locators, use_zenoh_runtime, zenoh_config

    use_zenoh_runtime()
    got = [0]
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        got[0] += 1
        if got[0] >= count:
            done.set()

    a = zenoh.open(zenoh_config(BusConfig(mode="peer", listen=("tcp/127.0.0.1:0",))))
    try:
        locator = next(loc for loc in session_locators(a) if "127.0.0.1" in loc)
        b = zenoh.open(zenoh_config(BusConfig(mode="peer", connect=(locator,))))
        try:
            sub = a.declare_subscriber("bench/large", on_sample)
            block = zenoh.CongestionControl.BLOCK
            pub = b.declare_publisher("bench/large", congestion_control=block)
            deadline = time.monotonic() + 5.0
            # matching_status is an object, always truthy: its .matching says it
            while not _matching(pub) and time.monotonic() < deadline:
                time.sleep(0.01)
            payload = bytes(size)
            for _ in range(count):
                pub.put(payload)
            done.wait(5.0)
            sub.undeclare()
        finally:
            b.close()
    finally:
        a.close()
    return got[0]


def _one_round(name: str, duration_s: float, out_dir: Path) -> dict[str, Any]:
    """Setting ``name`` measured once (see the module docstring)."""
    from hil.studies.bench import (
        LAYOUTS,
        WARMUP_S,
        _pct,
        _run,
        _scenario,
        e2e_from_traces,
        tick_breakdown,
    )

    row: dict[str, Any] = {}
    with applied(name):
        row["large_delivered"] = large_delivered()
        try:
            rt, _ = _run(_scenario("pd", "realtime", duration_s), out_dir / "realtime", trace=True)
            acq, plant = rt.statuses.get("acquisition", {}), rt.statuses.get("plant", {})
            e2e = e2e_from_traces(acq.get("trace_pub", []), plant.get("trace_rx", []), WARMUP_S)
            row["e2e_ms_p50"] = _pct(e2e["e2e_s"], 50, 1e3)
            row["e2e_ms_p99"] = _pct(e2e["e2e_s"], 99, 1e3)
            procs: dict[str, Any] = {}
            ls, _ = _run(
                _scenario("pd", "lockstep", duration_s),
                out_dir / "lockstep-all",
                groups=LAYOUTS["all"],
                procs=procs,
            )
            b = tick_breakdown(ls, procs, None)
            row["lockstep_all_ms_per_tick"] = b["wall_ms"]
            row["lockstep_all_wakeups"] = b["wakeups"]
        except RunError as exc:
            row["error"] = str(exc).splitlines()[0]
    return row


_FIGURES = (
    "e2e_ms_p50",
    "e2e_ms_p99",
    "lockstep_all_ms_per_tick",
    "lockstep_all_wakeups",
    "large_delivered",
)


def _matching(pub: zenoh.Publisher) -> bool:
    return bool(getattr(pub.matching_status, "matching", False))


def _median(rows: list[dict[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(statistics.median(vals)) if vals else None


def measure_settings(
    quick: bool, out_dir: Path, progress: bool = True, names: tuple[str, ...] | None = None
) -> dict[str, Any]:
    """Every setting (or those in ``names``), alternated over the rounds; returns the JSON
    document: per setting its rounds and their medians."""
    names = tuple(SETTINGS) if names is None else names
    rounds, duration_s = (1, 5.0) if quick else (2, 15.0)
    per: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    for r in range(rounds):
        for name in names:
            if progress:
                print(f"round {r + 1}/{rounds}: {name} ...", flush=True)
            per[name].append(_one_round(name, duration_s, out_dir / f"{name}-{r}"))
    doc: dict[str, Any] = {
        "quick": quick,
        "rounds": rounds,
        "duration_s": duration_s,
        "machine": {"cpus": os.cpu_count(), "loadavg": list(os.getloadavg())},
        "settings": {},
    }
    for name, rows in per.items():
        doc["settings"][name] = {
            "env": SETTINGS[name][0] or None,
            "extra_env": SETTINGS[name][1] or None,
            "rounds": rows,
            **{k: _median(rows, k) for k in _FIGURES},
            "errors": [r["error"] for r in rows if "error" in r],
        }
    return doc


def settings_table(doc: Mapping[str, Any]) -> str:
    """One line per setting: medians over the rounds, and its errors."""

    def f(v: Any, unit: str = "") -> str:
        return "-" if v is None else f"{v:.3g}{unit}"

    lines = [
        f"  settings, median of {doc['rounds']} alternated rounds of {doc['duration_s']:g} s "
        f"(load {doc['machine']['loadavg'][0]:.1f} at the end)",
        f"  {'setting':<24} {'e2e p50':>9} {'e2e p99':>9} {'lockstep all':>13} "
        f"{'wake-ups':>9} {'100 KB x 20':>12}",
    ]
    for name, s in doc["settings"].items():
        lines.append(
            f"  {name:<24} {f(s['e2e_ms_p50'], ' ms'):>9} {f(s['e2e_ms_p99'], ' ms'):>9} "
            f"{f(s['lockstep_all_ms_per_tick'], ' ms'):>13} {f(s['lockstep_all_wakeups']):>9} "
            f"{f(s['large_delivered']):>12}"
            + (f"   failed: {s['errors'][0]}" if s["errors"] else "")
        )
    return "\n".join(lines)


__all__ = ["SETTINGS", "applied", "large_delivered", "measure_settings", "settings_table"]
