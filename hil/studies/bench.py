"""`hil bench`: how fast the distributed emulation runs on this machine, beside its floors.

One invocation measures, in this order (see docs/performance.md for what each one means and
the numbers reached):

* ``inproc_wall_s``: the 100 s nominal scenario (PD) with every service's code in this process
  and no messaging (:mod:`hil.harness.inproc`): the compute floor;
* ``run_fixed_s_separate``, ``run_fixed_s_all``: what a run costs whatever its length, the
  wall time of ``hil run nominal --duration 0.1`` from the command to its exit, separate
  processes and ``--group all`` (median of three; one with ``--quick``);
* ``rtf_lockstep_pd``, ``rtf_lockstep_mpc``: simulated seconds per wall second of the same
  scenario as separate processes over Zenoh in lockstep, and ``overhead_ratio`` (PD wall time over
  the in-process wall time); ``cpu_s_per_sim_s`` (and ``_mpc``): each process's CPU seconds
  per simulated second (services' own ``cpu_s`` status counters; the launcher's from here);
* ``hop_us_p50``, ``hop_us_p99``: one-way latency of a 16 KB message between two processes
  through :class:`shared.bus.Bus` (a TopicPublisher, ``Bus.subscribe_direct`` as the services
  take messages in), paced every millisecond, beside ``hop_bare_us_p50``/``_p99`` from two
  bare zenoh-python processes (``scripts/bench_bare.py hop``) with the same size and pacing;
  ``hop_netns_us_p50``/``_p99``: the same hop between two network namespaces joined by veths
  (:mod:`hil.harness.netns`, a separate network stack as a DAQ board on another host has; None, with
  the reason in ``hop_netns_skipped``, where namespaces cannot be made);
* ``ring_bare_ms_per_tick`` and ``rtf_ring_bare``: the messaging floor of a lockstep tick, five
  bare zenoh-python processes passing a 64 B message round a ring (a tick's five sequential
  hops: harness -> ship/plant -> acquisition -> localizer -> controller -> harness), and the
  rtf that floor alone would allow;
* ``e2e_ms_p50``, ``e2e_ms_p99`` (PD; ``_mpc`` for MPC): in realtime, from the acquisition
  publishing a buffer to the plant taking in the thrust command computed from it
  (``ThrustCommand.fix_seq`` = ``Fix.buffer_seq`` = the buffer's seq, timestamps recorded by
  both services with ``HIL_TRACE`` set), beside ``e2e_bare_ms_p50``/``_p99`` from four bare
  zenoh-python processes doing only an rfft and a 3x3 product (``scripts/bench_bare.py
  chain``); ``deadline_miss_frac`` (and ``_mpc``): share of control periods whose command
  reached the plant after the next buffer was published (periods without a command, because
  the fix was invalid, are counted apart in ``e2e_detail``); ``deadline_miss_frac_bare``: the
  same for the bare chain; ``e2e_detail.stages_ms``: the chain cut at the localizer's and the
  controller's own trace points (three hops, two computations);
* per process layout (:data:`LAYOUTS`: ``separate``, ``grouped`` = acquisition + localizer +
  controller in one process, ``all`` = one process; ``hil run --group``), PD: the lockstep rtf
  (``rtf_lockstep_grouped``, ``rtf_lockstep_all``; ``rtf_lockstep_pd`` is ``separate``) and
  the realtime sense-to-actuate p50/p99 (``e2e_ms_p50_grouped``, ``e2e_ms_p99_all``, ...), in
  ``layouts`` with the number of processes; the ratios ``group_all_over_inproc`` (lockstep wall
  of ``all`` over the in-process run), ``e2e_over_bare``, ``e2e_grouped_over_bare`` and
  ``e2e_all_over_bare`` (realtime e2e median of ``separate`` / ``grouped`` / ``all`` over the
  bare chain's);
* ``tick_breakdown``: per lockstep layout (``separate``, ``grouped``, ``all``), where one tick
  goes (:func:`tick_breakdown`): wall ms beside the in-process floor; per process (the
  launcher's too) CPU ms from ``/proc`` (all threads), the part inside the services' own steps
  (their ``step_cpu_s``), wake-ups (voluntary context switches), preemptions and threads;
  the launcher's messages in and out; the totals cut into services' steps, runtime +
  transport and harness;
* ``sweep_sim_s_per_wall_s_jobs1`` / ``_jobs2``: `hil sweep` throughput, simulated seconds per
  wall second of the whole sweep (start-up, shut-down and plots included), 4 runs of 30 s in
  the sweep's default layout (each run's services in one process), and
  ``sweep_jobs2_speedup``, their ratio; the same sweep on a Dask LocalCluster of 2 workers
  (`hil sweep --cluster local:2`, its start-up included): ``sweep_cluster2_speedup`` over
  --jobs 1, and ``sweep_cluster2_over_jobs2``, that over ``sweep_jobs2_speedup``;
* ``bench_machine_loop_ns`` (and ``_end``): ns per iteration of an empty Python loop at the
  start and the end, so that a slow machine can be told from a regression;
* ``platform``: the machine's own scheduling noise with no Zenoh and no project code (a process
  sleeping 1 ms in a loop: gaps over 5 ms per second, longest gap), which bounds every p99 and
  deadline figure above.

``--json`` prints one JSON object with those keys; ``--quick`` shortens everything (4 s
lockstep and realtime runs, 200 hops, a sweep of 2 runs of 3 s) for a smoke test.
Benchmarks print numbers: nothing here asserts a time.
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hil.harness.inproc import run_inproc
from hil.harness.launcher import run_scenario
from hil.harness.options import RunOptions
from hil.harness.run_record import RunRecord
from hil.harness.scenario import Scenario, apply_cli, load_scenario
from hil.studies.proc_stats import ProcSample, per_tick, sample_family
from shared.names import SERVICES
from shared.protocol import HEADER, AcqBuffer, Topic

KEYS = (
    "rtf_lockstep_pd",
    "rtf_lockstep_mpc",
    "inproc_wall_s",
    "overhead_ratio",
    "hop_us_p50",
    "hop_us_p99",
    "hop_netns_us_p50",
    "hop_netns_us_p99",
    "hop_bare_us_p50",
    "hop_bare_us_p99",
    "e2e_ms_p50",
    "e2e_ms_p99",
    "e2e_ms_p50_mpc",
    "e2e_ms_p99_mpc",
    "e2e_bare_ms_p50",
    "e2e_bare_ms_p99",
    "deadline_miss_frac",
    "deadline_miss_frac_mpc",
    "cpu_s_per_sim_s",
    "cpu_s_per_sim_s_mpc",
    "rtf_lockstep_grouped",
    "rtf_lockstep_all",
    "group_all_over_inproc",
    "e2e_over_bare",
    "e2e_ms_p50_grouped",
    "e2e_ms_p99_grouped",
    "e2e_grouped_over_bare",
    "e2e_ms_p50_all",
    "e2e_ms_p99_all",
    "e2e_all_over_bare",
    "sweep_sim_s_per_wall_s_jobs1",
    "sweep_sim_s_per_wall_s_jobs2",
    "sweep_jobs2_speedup",
    "sweep_cluster2_speedup",
    "sweep_cluster2_over_jobs2",
)
"""Every key of ``hil bench --json`` that the issues ask for (others give context)."""

LAYOUTS: dict[str, tuple[tuple[str, ...], ...]] = {
    "separate": (),
    "grouped": (("acquisition", "localizer", "controller"),),
    "all": (SERVICES,),
}
"""Process layouts measured (``hil run --group``): one process per service; the onboard
chain acquisition + localizer + controller in one; all six in one."""

CONTEXT_KEYS = (
    "deadline_miss_frac_bare",
    "e2e_bare_ms_max",
    "ring_bare_ms_per_tick",
    "rtf_ring_bare",
    "run_fixed_s_separate",
    "run_fixed_s_all",
)
"""Floors measured in the same run, printed under the targets in the table."""

BARE_SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "bench_bare.py"
HOP_TOPIC = Topic(0, "bench_hop", "bench/hop", AcqBuffer, "bench", 1000.0)
HOP_SAMPLES = 1000  # 4 x 1000 float32: a 16 KB AcqBuffer (16044 bytes on the wire)
HOP_PERIOD_S = 0.001
WARMUP_S = 1.0  # realtime: the first second (services starting their timers) is not counted


# -- helpers ----------------------------------------------------------------------------------


def _pct(x: np.ndarray, q: float, scale: float = 1.0) -> float | None:
    return float(np.percentile(x, q) * scale) if x.size else None


def _progress(enabled: bool, text: str) -> None:
    if enabled:
        print(text, file=sys.stderr, flush=True)


def _scenario(
    law: Literal["pd", "mpc"], clock: Literal["lockstep", "realtime"], duration_s: float
) -> Scenario:
    return apply_cli(load_scenario("nominal"), law, clock, None, duration_s)


def _run(
    sc: Scenario,
    out: Path,
    trace: bool = False,
    groups: tuple[tuple[str, ...], ...] = (),
    procs: dict[str, dict[int, ProcSample]] | None = None,
) -> tuple[RunRecord, float]:
    """One multi-process run; returns its record and the launcher's CPU seconds during it.
    With ``procs``, also every process's ``/proc`` sample when the services are ready
    (``"ready"``) and before they stop (``"end"``), by pid (this process is the launcher)."""
    cpu: dict[str, float] = {}

    def ready(_locator: str) -> None:
        cpu["t0"] = time.process_time()
        if procs is not None:
            procs["ready"] = sample_family(os.getpid())

    def end() -> None:
        if procs is not None:
            procs["end"] = sample_family(os.getpid())

    env = {"HIL_TRACE": "1"} if trace else {}
    opts = RunOptions(
        out_dir=out, progress=False, service_env=env, on_ready=ready, groups=groups,
        before_stop=end,
    )  # fmt: skip
    rec = run_scenario(sc, opts)
    return rec, time.process_time() - cpu.get("t0", time.process_time())


def tick_breakdown(
    rec: RunRecord, procs: dict[str, dict[int, ProcSample]], inproc_ms: float | None
) -> dict[str, Any]:
    """Where one lockstep tick goes: wall time beside the in-process floor; per process its
    CPU (all threads, ``/proc``), the part in the services' own steps (their ``step_cpu_s``)
    and its wake-ups (voluntary context switches) and preemptions (involuntary ones, the
    load's); the launcher's CPU, wake-ups and messages in and out; and the totals split into
    services' steps, runtime + transport (a service process's CPU outside its steps) and
    harness (the launcher, router included). Per tick throughout, ms of CPU."""
    ticks = max(rec.ticks, 1)
    by_pid: dict[int, list[str]] = {}
    for name in SERVICES:
        pid = rec.pids.get(name)
        if pid:
            by_pid.setdefault(pid, []).append(name)
    before, after = procs.get("ready", {}), procs.get("end", {})
    launcher = os.getpid()
    labelled = {"+".join(names): pid for pid, names in by_pid.items()}
    labelled["launcher"] = launcher
    rows = per_tick(
        {n: before[p] for n, p in labelled.items() if p in before},
        {n: after[p] for n, p in labelled.items() if p in after},
        ticks,
    )
    steps_ms = {
        n: sum(float(rec.statuses.get(m, {}).get("step_cpu_s", 0.0)) for m in n.split("+"))
        / ticks * 1e3
        for n in labelled
        if n != "launcher"
    }
    for n, v in steps_ms.items():
        if n in rows:
            rows[n]["step_cpu_ms"] = round(v, 3)
    services = [n for n in rows if n != "launcher"]
    svc_cpu = sum(rows[n]["cpu_ms"] for n in services)
    steps = sum(rows[n].get("step_cpu_ms", 0.0) for n in services)
    msgs = rec.harness_messages
    harness = rows.get("launcher", {})
    if harness:
        harness["messages_in"] = round(
            (msgs.get("recorded_in", 0) + msgs.get("dones_in", 0)) / ticks, 2
        )
        harness["messages_out"] = round(msgs.get("ticks_out", 0) / ticks, 2)
    total = svc_cpu + harness.get("cpu_ms", 0.0)
    return {
        "ticks": ticks,
        "wall_ms": round(rec.wall_s / ticks * 1e3, 3),
        "inproc_ms": None if inproc_ms is None else round(inproc_ms, 3),
        "processes": rows,
        "cpu_ms": {
            "services_steps": round(steps, 3),
            "runtime_transport": round(svc_cpu - steps, 3),
            "harness": round(harness.get("cpu_ms", 0.0), 3),
            "total": round(total, 3),
            "per_core": round(total / max(os.cpu_count() or 1, 1), 3),
        },
        "wakeups": round(sum(r["wakeups"] for r in rows.values()), 1),
        "preempted": round(sum(r.get("preempted", 0.0) for r in rows.values()), 1),
    }


def _cpu_per_sim_s(rec: RunRecord, launcher_cpu_s: float) -> dict[str, float]:
    out = {
        name: round(float(rec.statuses.get(name, {}).get("cpu_s", float("nan"))) / rec.sim_s, 5)
        for name in SERVICES
    }
    out["launcher"] = round(launcher_cpu_s / rec.sim_s, 5)
    return out


def trace_points(statuses: dict[str, dict[str, Any]]) -> dict[str, list[Any]]:
    """The HIL_TRACE points of the sense-to-actuate chain, by stage, from the services' status."""
    where = {
        "acq_pub": ("acquisition", "trace_pub"),
        "loc_rx": ("localizer", "trace_rx"),
        "loc_pub": ("localizer", "trace_pub"),
        "ctrl_rx": ("controller", "trace_rx"),
        "ctrl_pub": ("controller", "trace_pub"),
        "plant_rx": ("plant", "trace_rx"),
    }
    return {k: statuses.get(name, {}).get(field, []) for k, (name, field) in where.items()}


def e2e_from_traces(
    trace_pub: list[tuple[float, int]], trace_rx: list[tuple[float, int]], warmup_s: float
) -> dict[str, Any]:
    """Sense-to-actuate latencies and deadline misses from the two services' traces.

    Parameters
    ----------
    trace_pub : list of (monotonic s, seq)
        When the acquisition published each buffer.
    trace_rx : list of (monotonic s, fix_seq)
        When the plant took in each command; the first command carrying a buffer's seq is the
        one computed from it (a watchdog command repeats the last seq).
    warmup_s : float
        Buffers published in the first ``warmup_s`` of the trace are left out.

    Returns
    -------
    dict
        ``e2e_s`` (array of latencies), ``periods`` (buffers that had a next buffer),
        ``late`` (command after the next buffer), ``missing`` (no command).
    """
    pub = sorted(trace_pub, key=lambda r: r[1])
    rx: dict[int, float] = {}
    for t, seq in trace_rx:
        rx.setdefault(int(seq), float(t))
    if not pub:
        return {"e2e_s": np.zeros(0), "periods": 0, "late": 0, "missing": 0}
    t_start = pub[0][0] + warmup_s
    lat, late, missing, periods = [], 0, 0, 0
    for (t, seq), (t_next, _) in itertools.pairwise(pub):
        if t < t_start:
            continue
        periods += 1
        t_rx = rx.get(int(seq))
        if t_rx is None:
            missing += 1
            continue
        lat.append(t_rx - t)
        if t_rx > t_next:
            late += 1
    return {"e2e_s": np.array(lat), "periods": periods, "late": late, "missing": missing}


E2E_STAGES = (
    ("acquisition_to_localizer", "acq_pub", "loc_rx"),
    ("localizer", "loc_rx", "loc_pub"),
    ("localizer_to_controller", "loc_pub", "ctrl_rx"),
    ("controller", "ctrl_rx", "ctrl_pub"),
    ("controller_to_plant", "ctrl_pub", "plant_rx"),
)
"""The sense-to-actuate chain cut at each service's ``HIL_TRACE`` points: three hops (publish
to the receiving service's handler, decode included) and two computations."""


def e2e_stages(points: dict[str, list[tuple[float, int]]], warmup_s: float) -> dict[str, Any]:
    """Median and p99 of each stage of :data:`E2E_STAGES`, in ms.

    Parameters
    ----------
    points : dict
        For each point name of :data:`E2E_STAGES` (``acq_pub``, ``loc_rx``, ...), the
        (monotonic s, buffer seq) pairs a service traced; the first pair per seq counts.
    warmup_s : float
        Buffers published in the first ``warmup_s`` are left out.

    Returns
    -------
    dict
        ``{stage: {"p50_ms", "p99_ms"}}`` over the buffers that reached every point, and ``n``.
    """
    first: dict[str, dict[int, float]] = {}
    for name, rows in points.items():
        seen: dict[int, float] = {}
        for t, seq in rows:
            seen.setdefault(int(seq), float(t))
        first[name] = seen
    pub = first.get("acq_pub", {})
    if not pub:
        return {"n": 0}
    t_start = min(pub.values()) + warmup_s
    seqs = [q for q, t in pub.items() if t >= t_start and all(q in f for f in first.values())]
    out: dict[str, Any] = {"n": len(seqs)}
    for stage, a, b in E2E_STAGES:
        d = np.array([first[b][q] - first[a][q] for q in seqs])
        out[stage] = {"p50_ms": _pct(d, 50, 1e3), "p99_ms": _pct(d, 99, 1e3)}
    return out


# -- the hop through shared.bus ---------------------------------------------------------------


def _role_hop_recv(listen: str, n: int) -> None:
    from shared.bus import Bus, BusConfig

    bus = Bus(BusConfig(mode="peer", listen=(listen,)), "bench-recv")
    lat: list[float] = []
    got_all = threading.Event()
    unpack = HEADER.unpack_from

    def on_message(_tag: str, payload: bytes) -> None:  # as a service's Runner takes it in
        now = time.monotonic()
        if len(lat) < n:
            lat.append(now - unpack(payload, 0)[4])  # header t_s = the send time
            if len(lat) == n:
                got_all.set()

    bus.subscribe_direct(HOP_TOPIC.key(bus.cfg.prefix, bus.cfg.vehicle), "hop", on_message)
    print("ready", flush=True)
    try:
        got_all.wait(30.0 + n * HOP_PERIOD_S * 5)
    finally:
        print(json.dumps({"lat_s": lat[:n]}), flush=True)
        bus.close()


def _role_hop_send(connect: str, n: int) -> None:
    from shared.bus import Bus, BusConfig, TopicPublisher

    bus = Bus(BusConfig(mode="peer", connect=(connect,)), "bench-send")
    pub = TopicPublisher(bus, HOP_TOPIC)
    deadline = time.monotonic() + 10.0
    while not list(bus.session.info.peers_zid()) and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.5)  # the subscriber's declaration reaches this session
    samples = np.random.default_rng(1).standard_normal((4, HOP_SAMPLES)).astype(np.float32)
    msg = AcqBuffer(seq=0, t_s=0.0, n_channels=4, n_samples=HOP_SAMPLES, samples=samples)
    for _ in range(n):
        pub.publish(msg.replace(t_s=time.monotonic()))
        time.sleep(HOP_PERIOD_S)
    time.sleep(0.3)
    bus.close()


def _spawn(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, text=True
    )


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def measure_hop(
    n: int,
    ep: str | None = None,
    recv_prefix: Sequence[str] = (),
    send_prefix: Sequence[str] = (),
) -> dict[str, Any]:
    """One-way latency through shared.bus between two processes (see the module docstring);
    each end's command may be prefixed (``ip netns exec NS``)."""
    ep = ep or f"tcp/127.0.0.1:{_free_port()}"
    me = [sys.executable, "-m", "hil.studies.bench"]
    recv = _spawn([*recv_prefix, *me, "_hop_recv", ep, str(n)])
    send: subprocess.Popen[str] | None = None
    try:
        assert recv.stdout is not None
        if recv.stdout.readline().strip() != "ready":
            raise RuntimeError("the bench receiver did not start")
        send = _spawn([*send_prefix, *me, "_hop_send", ep, str(n)])
        out, _ = recv.communicate(timeout=60 + n * HOP_PERIOD_S * 5)
        send.wait(timeout=30)
    finally:
        for p in (recv, send):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    lat = np.array(json.loads(out.strip().splitlines()[-1])["lat_s"])[min(50, n // 10) :]
    return {"hop_us_p50": _pct(lat, 50, 1e6), "hop_us_p99": _pct(lat, 99, 1e6), "n": int(lat.size)}


def measure_hop_netns(n: int) -> dict[str, Any]:
    """The hop of :func:`measure_hop` from one network namespace to another (hil/harness/netns.py):
    ``hop_netns_us_p50``/``_p99``, or None and ``hop_netns_skipped`` with the reason."""
    from hil.harness.netns import NetnsLab, unavailable

    why = unavailable()
    if why is None:
        try:
            with NetnsLab("bench", 2) as lab:
                ep = f"tcp/{lab.addr(0)}:7447"  # a port of the lab's own namespace
                hop = measure_hop(n, ep, lab.prefix(lab.hosts[0]), lab.prefix(lab.hosts[1]))
            return {
                "hop_netns_us_p50": hop["hop_us_p50"],
                "hop_netns_us_p99": hop["hop_us_p99"],
                "hop_netns_skipped": None,
            }
        except (RuntimeError, OSError, subprocess.SubprocessError, ValueError) as exc:
            why = f"{type(exc).__name__}: {exc}"
    return {"hop_netns_us_p50": None, "hop_netns_us_p99": None, "hop_netns_skipped": why}


def _bare(args: list[str], timeout_s: float) -> dict[str, Any]:
    """Run scripts/bench_bare.py (which imports nothing from this project) and parse its JSON."""
    res = subprocess.run(
        [sys.executable, str(BARE_SCRIPT), *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=True,
    )
    value: dict[str, Any] = json.loads(res.stdout.strip().splitlines()[-1])
    return value


# -- the whole bench --------------------------------------------------------------------------


def measure(quick: bool, out_dir: Path, progress: bool = True) -> dict[str, Any]:
    """Run every measurement; returns the JSON document (keys :data:`KEYS` and context)."""
    lockstep_s = 4.0 if quick else 100.0
    realtime_s = 4.0 if quick else 60.0
    n_hops = 200 if quick else 2000
    bare_chain_s = 3.0 if quick else 30.0
    stall_s = 2.0 if quick else 10.0
    doc: dict[str, Any] = {
        "quick": quick,
        "machine": {"cpus": os.cpu_count(), "loadavg_start": list(os.getloadavg())},
        "bench_machine_loop_ns": machine_loop_ns(),
        "durations_s": {"lockstep": lockstep_s, "realtime": realtime_s, "bare_chain": bare_chain_s},
    }
    out_dir.mkdir(parents=True, exist_ok=True)

    _measure_inproc(doc, lockstep_s, progress)
    _measure_fixed_cost(doc, 1 if quick else 3, out_dir, progress)
    laws: tuple[Literal["pd", "mpc"], ...] = ("pd", "mpc")
    for law in laws:
        _measure_lockstep(doc, law, lockstep_s, out_dir, progress)
    _measure_hops(doc, n_hops, progress)
    _measure_floors(doc, n_hops, bare_chain_s, stall_s, progress)
    for law in laws:
        _measure_realtime(doc, law, realtime_s, out_dir, progress)
    _measure_layouts(doc, lockstep_s, realtime_s, out_dir, progress)
    _measure_sweep(doc, 3.0 if quick else 30.0, (1,) if quick else (1, 2), out_dir, progress)
    _measure_fleet(doc, 5.0 if quick else 30.0, out_dir, progress)
    doc["machine"]["loadavg_end"] = list(os.getloadavg())
    doc["bench_machine_loop_ns_end"] = machine_loop_ns()
    return doc


def machine_loop_ns(n: int = 2_000_000) -> float:
    """ns per iteration of an empty Python loop, best of three: how fast this machine runs
    Python at this moment, printed beside the figures so that a slow day can be told from a
    regression (``bench_machine_loop_ns``)."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            pass
        best = min(best, (time.perf_counter_ns() - t0) / n)
    return best


def _inproc_ms_per_tick(doc: dict[str, Any]) -> float | None:
    ticks = doc.get("inproc_ticks")
    return doc["inproc_wall_s"] / ticks * 1e3 if ticks else None


def _measure_inproc(doc: dict[str, Any], lockstep_s: float, progress: bool) -> None:
    """The compute floor: the PD scenario with every service in this process, no messaging."""
    _progress(progress, f"in-process reference, {lockstep_s:g} s PD ...")
    ref = run_inproc(_scenario("pd", "lockstep", lockstep_s))
    doc["inproc_wall_s"] = ref.wall_s
    doc["inproc_ticks"] = ref.ticks
    doc["sim_s_inproc"] = ref.sim_s
    doc["inproc_cpu_us_per_tick"] = {k: round(v / ref.ticks * 1e6, 1) for k, v in ref.cpu_s.items()}


def _measure_fixed_cost(doc: dict[str, Any], reps: int, out_dir: Path, progress: bool) -> None:
    """What every run costs whatever its length: the wall time of ``hil run nominal --duration
    0.1`` from the command to its exit (imports, the router, the services' start-up, the
    mesh, shut-down, results and figure), median of ``reps``, separate processes and
    ``--group all`` (``run_fixed_s_*``). Short runs, sweeps and the test suite pay it per run."""
    walls: dict[str, list[float]] = {"separate": [], "all": []}
    for i in range(reps):
        for layout, extra in (("separate", ()), ("all", ("--group", "all"))):
            _progress(progress, f"a run's fixed cost, {layout} ({i + 1}/{reps}) ...")
            out = out_dir / f"fixed-{layout}-{i}"
            cmd = [sys.executable, "-m", "hil", "run", "nominal", "--duration", "0.1"]
            t0 = time.monotonic()
            proc = subprocess.run(
                [*cmd, "--quiet", "--out", str(out), *extra],
                capture_output=True,
                text=True,
                timeout=300,
                check=False,
            )
            if proc.returncode != 0:
                raise RuntimeError(f"hil run for the fixed cost failed: {proc.stderr[-1000:]}")
            walls[layout].append(time.monotonic() - t0)
    for layout, w in walls.items():
        doc[f"run_fixed_s_{layout}"] = float(np.median(w))


def _measure_lockstep(
    doc: dict[str, Any], law: Literal["pd", "mpc"], lockstep_s: float, out_dir: Path, progress: bool
) -> None:
    """Lockstep rtf, wall time and CPU per simulated second of ``law`` in separate processes;
    for PD also the overhead over the in-process run (already in ``doc``)."""
    _progress(progress, f"lockstep {law}, {lockstep_s:g} s, separate processes ...")
    procs: dict[str, dict[int, ProcSample]] = {}
    rec, launcher_cpu = _run(
        _scenario(law, "lockstep", lockstep_s), out_dir / f"lockstep-{law}", procs=procs
    )
    if law == "pd":
        doc.setdefault("tick_breakdown", {})["separate"] = tick_breakdown(
            rec, procs, _inproc_ms_per_tick(doc)
        )
    sfx = "" if law == "pd" else "_mpc"
    doc[f"rtf_lockstep_{law}"] = rec.sim_s / rec.wall_s
    doc[f"wall_lockstep_{law}_s"] = rec.wall_s
    doc[f"cpu_s_per_sim_s{sfx}"] = _cpu_per_sim_s(rec, launcher_cpu)
    if law == "pd":
        doc["overhead_ratio"] = rec.wall_s / doc["inproc_wall_s"]


def _measure_hops(doc: dict[str, Any], n_hops: int, progress: bool) -> None:
    """One-way 16 KB latency through shared.bus, between network namespaces, and bare."""
    _progress(progress, f"hop through shared.bus, {n_hops} x 16 KB ...")
    doc.update(measure_hop(n_hops))
    _progress(progress, f"hop between two network namespaces, {n_hops} x 16 KB ...")
    doc.update(measure_hop_netns(n_hops))
    _progress(progress, f"hop, bare zenoh-python, {n_hops} x 16 KB ...")
    bare = _bare(["hop", "--n", str(n_hops), "--size", "16044"], 120 + n_hops * 0.01)
    doc["hop_bare_us_p50"] = bare["hop_us"]["p50"]
    doc["hop_bare_us_p99"] = bare["hop_us"]["p99"]


def _measure_floors(
    doc: dict[str, Any], n_hops: int, bare_chain_s: float, stall_s: float, progress: bool
) -> None:
    """The floors from scripts/bench_bare.py: the bare sense-to-actuate chain, the bare
    lockstep ring, and the platform's own scheduling noise."""
    _progress(
        progress,
        f"sense-to-actuate floor, four bare zenoh-python processes, {bare_chain_s:g} s ...",
    )
    chain = _bare(["chain", "--duration-s", str(bare_chain_s)], 120 + bare_chain_s * 3)
    doc["e2e_bare_ms_p50"] = chain["chain_ms"]["p50"]
    doc["e2e_bare_ms_p99"] = chain["chain_ms"]["p99"]
    doc["deadline_miss_frac_bare"] = chain["late_frac"]
    doc["e2e_bare_ms_max"] = chain["chain_ms"]["max"]

    _progress(progress, f"lockstep messaging floor, five bare processes in a ring, {n_hops} rounds")
    ring = _bare(["ring", "--hops", "5", "--n", str(n_hops)], 120 + n_hops * 0.02)
    doc["ring_bare_ms_per_tick"] = ring["round_ms_mean"]
    doc["rtf_ring_bare"] = 0.05 / (ring["round_ms_mean"] / 1e3)

    _progress(progress, f"platform noise, a process sleeping 1 ms, {stall_s:g} s ...")
    stall = _bare(["stall", "--duration-s", str(stall_s)], 60 + stall_s * 2)
    doc["platform"] = {
        "stalls_over_5ms_per_s": stall["stalls_over_5ms_per_s"],
        "stall_ms_max": stall["stall_ms_max"],
        "sleep_1ms_gap_ms_p99": stall["gap_ms"]["p99"],
    }


def _measure_realtime(
    doc: dict[str, Any], law: Literal["pd", "mpc"], realtime_s: float, out_dir: Path, progress: bool
) -> None:
    """Realtime sense-to-actuate latency and deadline misses of ``law`` (separate processes),
    with the detail: periods, the localizer's counts, the chain by stage, timer misses."""
    _progress(progress, f"realtime {law}, {realtime_s:g} s, sense-to-actuate latency ...")
    sc_rt = _scenario(law, "realtime", realtime_s)
    rec, _ = _run(sc_rt, out_dir / f"realtime-{law}", trace=True)
    acq, plant = rec.statuses.get("acquisition", {}), rec.statuses.get("plant", {})
    e2e = e2e_from_traces(acq.get("trace_pub", []), plant.get("trace_rx", []), WARMUP_S)
    points = trace_points(rec.statuses)
    sfx = "" if law == "pd" else "_mpc"
    lat = e2e["e2e_s"]
    doc[f"e2e_ms_p50{sfx}"] = _pct(lat, 50, 1e3)
    doc[f"e2e_ms_p99{sfx}"] = _pct(lat, 99, 1e3)
    periods = e2e["periods"]
    # A period whose fix was invalid (e.g. gated by the Kalman filter) has no command at
    # all: counted apart, as it says nothing about timing.
    doc[f"deadline_miss_frac{sfx}"] = e2e["late"] / periods if periods else None
    doc[f"e2e_detail{sfx}"] = {
        "periods": periods,
        "late": e2e["late"],
        "no_command": e2e["missing"],
        "localizer": {
            k: rec.statuses.get("localizer", {}).get(k) for k in ("fixes", "valid", "gated")
        },
        "e2e_ms_max": _pct(lat, 100, 1e3),
        # Buffers made past the newest truth (the ship's or plant's state came late),
        # and the emulated DAQ's lag after each window's end (before e2e starts).
        "acquisition_extrapolated": acq.get("extrapolated"),
        "acquisition_lag_ms": sc_rt.acquisition.realtime_lag_s * 1e3,
        "stages_ms": e2e_stages(points, WARMUP_S),
        "timer_deadline_misses": {
            n: int(rec.statuses.get(n, {}).get("deadline_misses", 0)) for n in SERVICES
        },
    }


def _ratio(a: Any, b: Any) -> float | None:
    return float(a) / float(b) if a is not None and b else None


def _measure_layouts(
    doc: dict[str, Any], lockstep_s: float, realtime_s: float, out_dir: Path, progress: bool
) -> None:
    """Lockstep rtf and realtime sense-to-actuate latency (PD) per process layout, beside
    the in-process run and the bare chain of the same session (already in ``doc``)."""
    layouts: dict[str, dict[str, Any]] = {
        "separate": {
            "rtf_lockstep": doc.get("rtf_lockstep_pd"),
            "wall_lockstep_s": doc.get("wall_lockstep_pd_s"),
            "e2e_ms_p50": doc.get("e2e_ms_p50"),
            "e2e_ms_p99": doc.get("e2e_ms_p99"),
            "deadline_miss_frac": doc.get("deadline_miss_frac"),
            "processes": len(SERVICES),
        }
    }
    for name, groups in LAYOUTS.items():
        if name == "separate":
            continue
        _progress(progress, f"lockstep pd, {lockstep_s:g} s, layout {name} ...")
        procs: dict[str, dict[int, ProcSample]] = {}
        rec, launcher_cpu = _run(
            _scenario("pd", "lockstep", lockstep_s),
            out_dir / f"lockstep-{name}",
            groups=groups,
            procs=procs,
        )
        doc.setdefault("tick_breakdown", {})[name] = tick_breakdown(
            rec, procs, _inproc_ms_per_tick(doc)
        )
        _progress(progress, f"realtime pd, {realtime_s:g} s, layout {name} ...")
        rt, _ = _run(
            _scenario("pd", "realtime", realtime_s),
            out_dir / f"realtime-{name}",
            trace=True,
            groups=groups,
        )
        acq, plant = rt.statuses.get("acquisition", {}), rt.statuses.get("plant", {})
        e2e = e2e_from_traces(acq.get("trace_pub", []), plant.get("trace_rx", []), WARMUP_S)
        periods = e2e["periods"]
        points = trace_points(rt.statuses)
        layouts[name] = {
            "rtf_lockstep": rec.sim_s / rec.wall_s,
            "wall_lockstep_s": rec.wall_s,
            "e2e_ms_p50": _pct(e2e["e2e_s"], 50, 1e3),
            "e2e_ms_p99": _pct(e2e["e2e_s"], 99, 1e3),
            "deadline_miss_frac": e2e["late"] / periods if periods else None,
            "processes": len(SERVICES) - sum(len(g) - 1 for g in groups),
            "cpu_s_per_sim_s": _cpu_per_sim_s(rec, launcher_cpu),
            "stages_ms": e2e_stages(points, WARMUP_S),
        }
    doc["layouts"] = layouts
    for name in ("grouped", "all"):
        doc[f"rtf_lockstep_{name}"] = layouts[name]["rtf_lockstep"]
        doc[f"e2e_ms_p50_{name}"] = layouts[name]["e2e_ms_p50"]
        doc[f"e2e_ms_p99_{name}"] = layouts[name]["e2e_ms_p99"]
    bare = doc.get("e2e_bare_ms_p50")
    doc["group_all_over_inproc"] = _ratio(layouts["all"]["wall_lockstep_s"], doc["inproc_wall_s"])
    doc["e2e_over_bare"] = _ratio(doc.get("e2e_ms_p50"), bare)
    doc["e2e_grouped_over_bare"] = _ratio(layouts["grouped"]["e2e_ms_p50"], bare)
    doc["e2e_all_over_bare"] = _ratio(layouts["all"]["e2e_ms_p50"], bare)


def _measure_fleet(doc: dict[str, Any], duration_s: float, out_dir: Path, progress: bool) -> None:
    """Lockstep wall time of ``fleet4`` (4 vehicles, 25 services) over its first vehicle run
    alone (7 services), both in one process (``--group all``), one after the other in this
    bench (docs/fleet.md): ``fleet_wall_ratio_4_over_1``, 4 when the cost grows as the
    work does."""
    fleet = replace(load_scenario("fleet4"), duration_s=duration_s)
    one = replace(fleet.for_vehicle("auv1"), name="fleet4-auv1")
    walls: dict[str, float] = {}
    for label, sc in (("1", one), ("4", fleet)):
        _progress(progress, f"lockstep fleet4, {label} vehicle(s), {duration_s:g} s, --group all")
        rec, _ = _run(sc, out_dir / f"fleet-{label}", groups=(SERVICES,))
        walls[label] = rec.wall_s
    doc["fleet"] = {"duration_s": duration_s, "wall_1_s": walls["1"], "wall_4_s": walls["4"]}
    doc["fleet_wall_ratio_4_over_1"] = _ratio(walls["4"], walls["1"])


def _measure_sweep(
    doc: dict[str, Any], duration_s: float, seeds: tuple[int, ...], out_dir: Path, progress: bool
) -> None:
    """`hil sweep` throughput (simulated seconds per wall second, start-up, shut-down and
    plots included) of two fault levels x ``seeds``, with --jobs 1 and --jobs 2."""
    from hil.studies.sweep import sweep

    base = load_scenario("nominal")
    sets = [("faults.topics.buffer.drop_p", [0.0, 0.3])]
    runs = 2 * len(seeds)
    res: dict[str, Any] = {"runs": runs, "duration_s": duration_s, "layout": "one process"}
    for jobs in (1, 2):
        _progress(progress, f"hil sweep, {runs} runs of {duration_s:g} s, --jobs {jobs} ...")
        t0 = time.monotonic()
        results = sweep(
            base,
            sets,
            out_dir / f"sweep-jobs{jobs}",
            seeds=seeds,
            duration_s=duration_s,
            jobs=jobs,
            progress=False,
        )
        wall = time.monotonic() - t0
        res[f"jobs{jobs}"] = {
            "wall_s": wall,
            "failed": sum(r["status"] != "ok" for r in results),
        }
        doc[f"sweep_sim_s_per_wall_s_jobs{jobs}"] = len(results) * duration_s / wall
    doc["sweep"] = res
    doc["sweep_jobs2_speedup"] = _ratio(
        doc["sweep_sim_s_per_wall_s_jobs2"], doc["sweep_sim_s_per_wall_s_jobs1"]
    )
    _measure_sweep_cluster(doc, base, sets, seeds, duration_s, out_dir, progress)


def _measure_sweep_cluster(
    doc: dict[str, Any],
    base: Scenario,
    sets: list[tuple[str, list[Any]]],
    seeds: tuple[int, ...],
    duration_s: float,
    out_dir: Path,
    progress: bool,
) -> None:
    """The same sweep on a Dask LocalCluster of 2 workers (`hil sweep --cluster local:2`,
    the cluster's start-up included): ``sweep_cluster2_speedup`` over --jobs 1, and
    ``sweep_cluster2_over_jobs2``, that over ``sweep_jobs2_speedup`` (what Dask costs)."""
    from hil.studies.cluster import ClusterSpec
    from hil.studies.sweep import sweep

    try:
        import distributed  # noqa: F401 - only whether the cluster extra is there
    except ImportError:
        doc["sweep_cluster2_speedup"] = doc["sweep_cluster2_over_jobs2"] = None
        doc["sweep"]["cluster2"] = {"skipped": "no dask: pip install -e '.[cluster]'"}
        return
    runs = doc["sweep"]["runs"]
    _progress(progress, f"hil sweep, {runs} runs of {duration_s:g} s, --cluster local:2 ...")
    t0 = time.monotonic()
    results = sweep(
        base, sets, out_dir / "sweep-cluster2", seeds=seeds, duration_s=duration_s,
        progress=False, cluster=ClusterSpec(cluster="local", workers=2),
    )  # fmt: skip
    wall = time.monotonic() - t0
    doc["sweep"]["cluster2"] = {
        "wall_s": wall,
        "failed": sum(r["status"] != "ok" for r in results),
    }
    doc["sweep_sim_s_per_wall_s_cluster2"] = len(results) * duration_s / wall
    doc["sweep_cluster2_speedup"] = _ratio(
        doc["sweep_sim_s_per_wall_s_cluster2"], doc["sweep_sim_s_per_wall_s_jobs1"]
    )
    doc["sweep_cluster2_over_jobs2"] = _ratio(
        doc["sweep_cluster2_speedup"], doc["sweep_jobs2_speedup"]
    )


TARGETS: dict[str, tuple[str, Any]] = {
    "rtf_lockstep_pd": (">=", 50.0),
    "rtf_lockstep_mpc": (">=", 30.0),
    "overhead_ratio": ("<=", 2.0),
    "group_all_over_inproc": ("<=", 1.25),
    "e2e_over_bare": ("<=", 1.5),
    "e2e_grouped_over_bare": ("<=", 1.25),
    "e2e_all_over_bare": ("<=", 1.25),
    "sweep_jobs2_speedup": (">=", 1.4),
    "sweep_cluster2_over_jobs2": (">=", 0.9),
    "fleet_wall_ratio_4_over_1": ("<=", 4.4),
    "e2e_ms_p99": ("<=", 5.0),
    "e2e_ms_p99_mpc": ("<=", 5.0),
    "deadline_miss_frac": ("<=", 0.0),
    "deadline_miss_frac_mpc": ("<=", 0.0),
}


def _targets(doc: dict[str, Any]) -> dict[str, tuple[str, float]]:
    out = {k: (op, float(v)) for k, (op, v) in TARGETS.items()}
    if doc.get("hop_bare_us_p50"):
        out["hop_us_p50"] = ("<=", 1.5 * doc["hop_bare_us_p50"])
    if doc.get("e2e_bare_ms_p50"):
        out["e2e_ms_p50"] = ("<=", 1.25 * doc["e2e_bare_ms_p50"])
    return out


def _f(v: Any, unit: str = "") -> str:
    return "-" if v is None else f"{v:.3g}{unit}"


def _stage_label(a: str, b: str) -> str:
    """``acq->loc`` for a hop, ``loc`` for a service's own computation."""
    x, y = a.split("_")[0], b.split("_")[0]
    return x if x == y else f"{x}->{y}"


def _breakdown_lines(breakdown: dict[str, Any]) -> list[str]:
    """The per-tick breakdown of each lockstep layout, one line each (ms per tick)."""
    if not breakdown:
        return []
    lines = [
        "  lockstep tick (PD), per tick: wall beside the in-process floor; CPU ms in the "
        "services' steps, runtime + transport, harness; wake-ups; launcher messages in/out",
        f"  {'layout':<10} {'wall':>7} {'inproc':>7} {'steps':>7} {'rt+tr':>7} {'harness':>7} "
        f"{'total':>7} {'wakeups':>8} {'in/out':>9}",
    ]
    for name, b in breakdown.items():
        cpu, launcher = b["cpu_ms"], b["processes"].get("launcher", {})
        io = f"{launcher.get('messages_in', 0):.1f}/{launcher.get('messages_out', 0):.1f}"
        lines.append(
            f"  {name:<10} {b['wall_ms']:>7.2f} {_f(b['inproc_ms']):>7} "
            f"{cpu['services_steps']:>7.2f} {cpu['runtime_transport']:>7.2f} "
            f"{cpu['harness']:>7.2f} {cpu['total']:>7.2f} {b['wakeups']:>8.1f} {io:>9}"
        )
    return lines


def table(doc: dict[str, Any]) -> str:
    """The human-readable summary: each measurement, its target and whether it is met."""
    targets = _targets(doc)
    units = {"us": " us", "ms": " ms", "_s": " s"}
    lines = [f"  {'measurement':<24} {'value':>12}   {'target':<14} met"]
    for key in KEYS:
        v = doc.get(key)
        if isinstance(v, dict):
            continue
        unit = next((u for k, u in units.items() if k in key), "")
        if key.startswith("sweep_"):  # simulated s per wall s, a ratio
            unit = ""
        val = "-" if v is None else f"{v:.4g}{unit}"
        tgt, met = "", ""
        if key in targets and v is not None:
            op, lim = targets[key]
            tgt = f"{op} {lim:.4g}"
            met = "yes" if (v >= lim if op == ">=" else v <= lim) else "NO"
        lines.append(f"  {key:<24} {val:>12}   {tgt:<14} {met}")
    lines.append("  floors measured in this run:")
    for key in CONTEXT_KEYS:
        v = doc.get(key)
        unit = next((u for k, u in units.items() if k in key), "")
        lines.append(f"  {key:<24} {'-' if v is None else f'{v:.4g}{unit}':>12}")
    by_stage = [
        (law, (doc.get(f"e2e_detail{sfx}") or {}).get("stages_ms") or {})
        for sfx, law in (("", "PD"), ("_mpc", "MPC"))
    ]
    for name in ("grouped", "all"):
        by_stage.append((f"PD {name}", (doc.get("layouts") or {}).get(name, {}).get("stages_ms")))
    for law, stages in by_stage:
        if stages and stages.get("n"):
            parts = [f"{_stage_label(a, b)} {stages[s]['p50_ms']:.2f}" for s, a, b in E2E_STAGES]
            lines.append(f"  e2e by stage, {law}, median ms: " + ", ".join(parts))
    plat = doc.get("platform") or {}
    if plat:
        lines.append(
            f"  platform (no Zenoh): {plat['stalls_over_5ms_per_s']:.1f} stalls > 5 ms per s, "
            f"longest {plat['stall_ms_max']:.1f} ms"
        )
    layouts = doc.get("layouts") or {}
    if layouts:
        lines.append(
            f"  {'layout (PD)':<12} {'processes':>9} {'lockstep rtf':>12} {'wall':>8} "
            f"{'e2e p50':>9} {'e2e p99':>9}"
        )
        for name, lay in layouts.items():
            lines.append(
                f"  {name:<12} {lay['processes']:>9} {_f(lay['rtf_lockstep']):>12} "
                f"{_f(lay['wall_lockstep_s'], ' s'):>8} {_f(lay['e2e_ms_p50'], ' ms'):>9} "
                f"{_f(lay['e2e_ms_p99'], ' ms'):>9}"
            )
        inproc = doc.get("inproc_wall_s")
        rtf_inproc = _ratio(doc.get("sim_s_inproc"), inproc)
        lines.append(f"  {'in-process':<12} {1:>9} {_f(rtf_inproc):>12} {_f(inproc, ' s'):>8}")
        e2e_bare = _f(doc.get("e2e_bare_ms_p50"), " ms"), _f(doc.get("e2e_bare_ms_p99"), " ms")
        lines.append(f"  {'bare chain':<12} {4:>9} {'':>21} {e2e_bare[0]:>9} {e2e_bare[1]:>9}")
    lines.extend(_breakdown_lines(doc.get("tick_breakdown") or {}))
    for key in ("cpu_s_per_sim_s", "cpu_s_per_sim_s_mpc"):
        cpu = doc.get(key) or {}
        lines.append(
            f"  {key}: " + ", ".join(f"{n} {v:.3f}" for n, v in cpu.items()) + " (CPU s / sim s)"
        )
    m = doc.get("machine", {})
    lines.append(
        f"  machine: {m.get('cpus')} CPUs, load average {m.get('loadavg_start', [0])[0]:.2f} "
        f"at start, {m.get('loadavg_end', [0])[0]:.2f} at end; an empty Python loop "
        f"{_f(doc.get('bench_machine_loop_ns'))} ns per iteration at start, "
        f"{_f(doc.get('bench_machine_loop_ns_end'))} at end"
    )
    return "\n".join(lines)


def _main_role(argv: list[str]) -> int:
    """``python -m hil.studies.bench _hop_recv EP N`` / ``_hop_send EP N``: the hop's two ends."""
    role, endpoint, n = argv[0], argv[1], int(argv[2])
    if role == "_hop_recv":
        _role_hop_recv(endpoint, n)
    elif role == "_hop_send":
        _role_hop_send(endpoint, n)
    else:
        raise SystemExit(f"unknown role {role!r}")
    return 0


if __name__ == "__main__":
    sys.exit(_main_role(sys.argv[1:]))


__all__ = ["KEYS", "e2e_from_traces", "e2e_stages", "measure", "table"]
