"""`hil sweep SCENARIO --set KEY=V1,V2,...`: run a grid of fault levels (or any scenario
parameter) x controllers x seeds and tabulate and plot the metrics against the level.

KEY is a dotted path into the scenario mapping, e.g. ``faults.topics.buffer.drop_p`` or
``faults.topics.fix.latency_ms`` (missing sections are created: the fault schema is in
``docs/faults.md``); ``--set`` may be repeated (the grid is their product; the plot's x axis is
the first one). Each grid point is one full `hil run` in its own process, ``--jobs`` of them
at a time, each on its own router and key prefix. By default a run's services share one
process (:func:`one_process_args`: ``--group`` of every service without service faults): a
sweep is after results, which are the same bit for bit in every layout (docs/architecture.md),
and one process per service costs a run nearly two cores of messaging on a small machine,
which left nothing for a second job (docs/performance.md, "Sweeps"). ``separate=True``
(``hil sweep --separate``) or explicit groups (``--group``) choose otherwise. Writes::

    OUT/sweep.csv      one row per run: the swept values, controller, seed, status, metrics
    OUT/summary.csv    per (values, controller): mean, sd, min, max over the seeds
    OUT/summary.md     the same as a markdown table (mean +- sd)
    OUT/sweep.png      the chosen metrics against the first KEY, one line per controller,
                       mean with the min-max spread over the seeds
    OUT/points/*.json  the scenario of every run;  OUT/runs/<label>/  each run's own output

A run whose folder already holds a metrics.json for the same scenario is reused, so an
interrupted sweep can be continued by running the same command again.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from hil.harness.scenario import VEHICLE_SECTIONS, Scenario
from hil.studies.cluster import ClusterSpec, Task, project_fingerprint, run_tasks
from shared.config import from_mapping, to_mapping
from shared.names import SERVICES

DEFAULT_METRICS = ("time_in_cone_frac", "t_a_s", "loc_rmse_m")
TABLE_METRICS = (
    "time_in_cone_frac",
    "t_a_s",
    "t_b_s",
    "loc_rmse_m",
    "rmse_x_m",
    "rmse_y_m",
    "link_outage_s",
    "watchdog_trips",
)
FLEET_METRICS = ("fleet.goodput_bps", "fleet.jain_fairness", "fleet.min_separation_m")
"""A fleet's default metrics (docs/fleet.md): keys of its metrics.json ``fleet`` block."""
FLEET_TABLE_METRICS = (
    *FLEET_METRICS,
    "fleet.time_below_limit_s",
    "fleet.vehicles_in_cone",
)
LABELS = {
    "time_in_cone_frac": "time in cone",
    "t_a_s": "t_a [s]",
    "t_b_s": "t_b [s]",
    "loc_rmse_m": "loc. RMSE [m]",
    "rmse_x_m": "RMSE_x [m]",
    "rmse_y_m": "RMSE_y [m]",
    "link_outage_s": "link outage [s]",
    "watchdog_trips": "watchdog trips",
    "restarts": "restarts",
    "fleet.goodput_bps": "fleet goodput [bit/s]",
    "fleet.jain_fairness": "Jain fairness",
    "fleet.min_separation_m": "min separation [m]",
    "fleet.time_below_limit_s": "below limit [s]",
    "fleet.vehicles_in_cone": "vehicles in cone",
}


def metric_of(doc: Mapping[str, Any], key: str) -> Any:
    """``key`` of a metrics.json: a top-level key, or a dotted path into it
    (``fleet.goodput_bps``, ``vehicles.auv2.t_a_s``: a fleet's, docs/fleet.md); None when
    absent."""
    if key in doc:
        return doc[key]
    cur: Any = doc
    for part in key.split("."):
        if not isinstance(cur, Mapping) or part not in cur:
            return None
        cur = cur[part]
    return cur


def split_values(text: str) -> list[Any]:
    """``"0,0.2,[1, 2]"`` -> ``[0, 0.2, [1, 2]]`` (commas inside brackets stay; YAML values)."""
    parts: list[str] = []
    cur: list[str] = []
    depth = 0
    for ch in text:
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    parts.append("".join(cur))
    out = []
    for p in parts:
        p = p.strip()
        if not p:
            raise ValueError(f"empty value in {text!r}")
        out.append(yaml.safe_load(p))
    return out


def parse_set(item: str) -> tuple[str, list[Any]]:
    key, sep, values = item.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"--set {item!r}: expected KEY=V1,V2,...")
    return key.strip(), split_values(values)


def set_path(data: dict[str, Any], key: str, value: Any) -> None:
    """Set ``data[a][b][c] = value`` for ``key = "a.b.c"`` (creating missing mappings; an
    integer part indexes a list)."""
    parts = key.split(".")
    node: Any = data
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(node, list):
            try:
                idx = int(part)
            except ValueError:
                raise ValueError(f"{key}: {part!r} indexes a list, it must be an integer") from None
            if not -len(node) <= idx < len(node):
                raise ValueError(f"{key}: index {idx} is out of range (length {len(node)})")
            if last:
                node[idx] = value
            else:
                node = node[idx]
            continue
        if not isinstance(node, dict):
            raise ValueError(f"{key}: {'.'.join(parts[:i])} is a value, not a section")
        if last:
            node[part] = value
        else:
            if node.get(part) is None:
                node[part] = {}
            node = node[part]


@dataclass(frozen=True)
class Point:
    """One run of the grid."""

    values: tuple[tuple[str, Any], ...]
    controller: str
    seed: int
    label: str
    scenario: Scenario


def _fmt_value(v: Any) -> str:
    return json.dumps(v) if not isinstance(v, str) else v


def _slug(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_.=" else "_" for ch in text)


def set_everywhere(data: dict[str, Any], key: str, value: Any) -> None:
    """:func:`set_path`, and in a fleet (docs/fleet.md) the same key of every vehicle's own
    section too (``plant.depth_m``, ``controller.law``): a swept value applies to every vehicle,
    as a top-level section does. Faults stay top-level: they already apply to every vehicle."""
    set_path(data, key, value)
    section = key.split(".", 1)[0]
    if section in VEHICLE_SECTIONS and section != "faults":
        for entry in data.get("vehicles") or ():
            set_path(entry, key, value)


def build_grid(
    base: Scenario,
    sets: Sequence[tuple[str, list[Any]]],
    controllers: Sequence[str],
    seeds: Sequence[int],
    duration_s: float | None = None,
) -> list[Point]:
    """Every (values, controller, seed) point, each a validated :class:`Scenario`.

    Raises
    ------
    ConfigError
        When a value does not fit the scenario schema (naming the dotted key).
    """
    base_map = to_mapping(base)
    points = []
    for combo in itertools.product(*(vals for _, vals in sets)):
        values = tuple((k, v) for (k, _), v in zip(sets, combo, strict=True))
        for law in controllers:
            for seed in seeds:
                data = json.loads(json.dumps(base_map))
                for k, v in values:
                    set_everywhere(data, k, v)
                set_everywhere(data, "controller.law", law)
                data["seed"] = seed
                if duration_s is not None:
                    data["duration_s"] = duration_s
                where = " ".join(f"{k}={_fmt_value(v)}" for k, v in values) or "base"
                sc = from_mapping(Scenario, data, where=f"sweep point {where}")
                tag = "_".join(f"{k.rsplit('.', 1)[-1]}={_fmt_value(v)}" for k, v in values)
                label = _slug(f"{tag}_{law}_s{seed}" if tag else f"{law}_s{seed}")
                points.append(Point(values, law, seed, label, sc))
    return points


class _Runner:
    """Runs points as `hil run` subprocesses, ``jobs`` at a time; Ctrl-C stops them cleanly.

    Each run has its own embedded router (on a free port) and its own key prefix
    (``sweep<index>``), so runs at the same time cannot hear each other; the series do not
    depend on the prefix, so the results are those of ``--jobs 1``. The runs are quiet; this
    prints one line per finished run with what is running and what is left."""

    def __init__(
        self,
        out: Path,
        jobs: int,
        progress: bool,
        run_args: Sequence[str] = (),
        layout: Callable[[Scenario], list[str]] | None = None,
    ) -> None:
        self.out = out
        self.jobs = jobs
        self.progress = progress
        self.run_args = tuple(run_args)
        self.layout = layout  # per point: its process groups (one_process_args)
        self.procs: set[subprocess.Popen[bytes]] = set()
        self.lock = threading.Lock()
        self.stopping = False
        self.done = 0
        self.running = 0
        self.t0 = time.monotonic()

    def run_point(self, p: Point, total: int, index: int = 0) -> dict[str, Any]:
        with self.lock:
            self.running += 1
        try:
            return self._run_point(p, total, index)
        finally:
            with self.lock:
                self.running -= 1

    def _run_point(self, p: Point, total: int, index: int) -> dict[str, Any]:
        run_dir = self.out / "runs" / p.label
        point_file = self.out / "points" / f"{p.label}.json"
        mapping = to_mapping(p.scenario)
        point_file.write_text(json.dumps(mapping, indent=1), encoding="utf-8")
        t0 = time.monotonic()
        doc: dict[str, Any] = {}
        kept = finished_run(self.out, p)
        reused = kept is not None
        if kept is not None:
            doc, status = kept, kept_status(kept)
        else:
            extra = self.layout(p.scenario) if self.layout is not None else []
            status = self._launch(point_file, run_dir, f"sweep{index}", extra)
            if status == "ok":
                try:
                    doc = json.loads((run_dir / "metrics.json").read_text(encoding="utf-8"))
                except (OSError, ValueError):
                    status = "no metrics.json"
        with self.lock:
            self.done += 1
            if self.progress:
                what = "reused" if reused else f"{time.monotonic() - t0:.1f} s"
                elapsed = time.monotonic() - self.t0
                left = total - self.done
                eta = f", ~{elapsed / self.done * left:.0f} s left" if left else ""
                print(
                    f"  [{self.done}/{total}] {p.label}: {status} ({what}); "
                    f"{self.running - 1} running, {left - self.running + 1} waiting, "
                    f"{elapsed:.0f} s{eta}",
                    file=sys.stderr,
                    flush=True,
                )
        return {"point": p, "status": status, "metrics": doc, "dir": str(run_dir)}

    def _launch(
        self, point_file: Path, run_dir: Path, prefix: str, extra: Sequence[str] = ()
    ) -> str:
        if self.stopping:
            return "not run (interrupted)"
        run_dir.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "hil", "run", str(point_file), "--out", str(run_dir)]
        cmd += ["--prefix", prefix, *self.run_args, *extra]
        with open(run_dir / "hil.log", "wb") as log:
            proc = subprocess.Popen(
                [*cmd, "--quiet"],
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,  # Ctrl-C reaches the sweep, which stops the runs
            )
            with self.lock:
                self.procs.add(proc)
            try:
                code = proc.wait()
            finally:
                with self.lock:
                    self.procs.discard(proc)
        if code == 0:
            return "ok"
        tail = (run_dir / "hil.log").read_text(errors="replace").strip().splitlines()[-1:]
        return f"failed (exit {code}): {tail[0] if tail else ''}"

    def interrupt(self) -> None:
        self.stopping = True
        with self.lock:
            procs = list(self.procs)
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)  # hil run stops its services and exits
        for proc in procs:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _same_scenario(path: Path, mapping: Any) -> bool:
    try:
        return bool(json.loads(path.read_text(encoding="utf-8")) == json.loads(json.dumps(mapping)))
    except (OSError, ValueError):
        return False


def _num(v: Any) -> float | None:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, int | float) and math.isfinite(v):
        return float(v)
    return None


def summarize(results: Sequence[dict[str, Any]], metrics: Sequence[str]) -> list[dict[str, Any]]:
    """Per (values, controller): n, and mean/sd/min/max over seeds of each metric."""
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in results:
        p: Point = r["point"]
        key = (json.dumps(p.values), p.controller)
        groups.setdefault(key, []).append(r)
    rows = []
    for (values_json, law), rs in groups.items():
        row: dict[str, Any] = {
            "values": [tuple(x) for x in json.loads(values_json)],
            "controller": law,
            "runs": len(rs),
            "ok": sum(r["status"] == "ok" for r in rs),
        }
        for m in metrics:
            xs = [x for r in rs if (x := _num(metric_of(r["metrics"], m))) is not None]
            n = len(xs)
            mean = sum(xs) / n if n else None
            sd = (
                math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1))
                if n > 1 and mean is not None
                else None
            )
            row[m] = {
                "n": n,
                "mean": mean,
                "sd": sd,
                "min": min(xs) if xs else None,
                "max": max(xs) if xs else None,
            }
        rows.append(row)
    return rows


def _cell(stat: dict[str, Any], runs: int, spec: str = "{:.3g}") -> str:
    if stat["mean"] is None:
        return "-"
    text = spec.format(stat["mean"])
    if stat["sd"] is not None:
        text += " ± " + spec.format(stat["sd"])
    if stat["n"] < runs:
        text += f" (n={stat['n']})"
    return text


def summary_markdown(
    rows: Sequence[dict[str, Any]], keys: Sequence[str], metrics: Sequence[str], seeds: int
) -> str:
    head = [
        *(k.rsplit(".", 1)[-1] for k in keys),
        "controller",
        *(LABELS.get(m, m) for m in metrics),
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        vals = [_fmt_value(v) for _, v in row["values"]]
        cells = [_cell(row[m], row["runs"]) for m in metrics]
        ctrl = row["controller"] + (
            f" ({row['ok']}/{row['runs']} ok)" if row["ok"] < row["runs"] else ""
        )
        lines.append("| " + " | ".join([*vals, ctrl, *cells]) + " |")
    lines.append("")
    lines.append(f"mean ± sd over {seeds} seed(s); n = runs with a value when fewer.")
    return "\n".join(lines)


def write_tables(
    out: Path,
    results: Sequence[dict[str, Any]],
    keys: Sequence[str],
    metrics: Sequence[str],
    seeds: int,
    table: Sequence[str] = TABLE_METRICS,
) -> list[dict[str, Any]]:
    cols = list(dict.fromkeys([*table, *metrics, "restarts", "wall_s"]))
    with (out / "sweep.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow([*keys, "controller", "seed", "status", "complete", *cols, "dir"])
        for r in results:
            p: Point = r["point"]
            m = r["metrics"]
            w.writerow(
                [
                    *(_fmt_value(v) for _, v in p.values),
                    p.controller,
                    p.seed,
                    r["status"],
                    bool(m.get("complete", r["status"] == "ok")) and r["status"] == "ok",
                    *("" if (v := metric_of(m, c)) is None else v for c in cols),
                    r["dir"],
                ]
            )
    rows = summarize(results, cols)
    with (out / "summary.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        stats = ("mean", "sd", "min", "max", "n")
        w.writerow([*keys, "controller", "runs", "ok", *(f"{c}_{s}" for c in cols for s in stats)])
        for row in rows:
            w.writerow(
                [
                    *(_fmt_value(v) for _, v in row["values"]),
                    row["controller"],
                    row["runs"],
                    row["ok"],
                    *("" if row[c][s] is None else row[c][s] for c in cols for s in stats),
                ]
            )
    md = summary_markdown(rows, keys, list(dict.fromkeys([*metrics, *table])), seeds)
    (out / "summary.md").write_text(md + "\n", encoding="utf-8")
    return rows


def plot_sweep(
    path: Path, rows: Sequence[dict[str, Any]], keys: Sequence[str], metrics: Sequence[str]
) -> None:
    """The metrics against the first key: mean per controller, min-max spread over seeds;
    y axes include zero."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"pd": "tab:red", "mpc": "tab:blue"}
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.6), squeeze=False)
    lines: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for row in rows:
        rest = tuple((k, json.dumps(v)) for k, v in row["values"][1:])
        lines.setdefault((row["controller"], rest), []).append(row)
    for ax, m in zip(axes[0], metrics, strict=True):
        for (law, rest), rs in lines.items():
            pts = []
            for r in rs:
                x = _num(r["values"][0][1]) if r["values"] else 0.0
                st = r[m]
                if x is not None and st["mean"] is not None:
                    pts.append((x, st["mean"], st["min"], st["max"]))
            if not pts:
                continue
            pts.sort()
            xs = [p[0] for p in pts]
            mean = [p[1] for p in pts]
            lo = [p[1] - p[2] for p in pts]
            hi = [p[3] - p[1] for p in pts]
            label = law + "".join(f", {k.rsplit('.', 1)[-1]}={v}" for k, v in rest)
            ax.errorbar(
                xs, mean, yerr=[lo, hi], marker="o", capsize=3, label=label, color=colors.get(law)
            )
        # From zero: a flat result must look flat (autoscale zoomed 0.490-0.500 to full height).
        lo, hi = ax.get_ylim()
        ax.set_ylim(min(lo, 0.0), max(hi, 0.0))
        ax.set_xlabel(keys[0] if keys else "")
        ax.set_ylabel(LABELS.get(m, m))
        ax.set_title(LABELS.get(m, m))
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        else:  # no run gave this metric (e.g. t_a where the AUV never reached the cone)
            ax.text(0.5, 0.5, "no value in any run", ha="center", transform=ax.transAxes)
    fig.suptitle("mean over seeds, bars: min-max", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def one_process_args(sc: Scenario) -> list[str]:
    """The `hil run` options that put the run's services in one process: every service but
    those with service faults (which need a process of their own); none when the scenario
    names its own groups or fewer than two services would share."""
    if sc.processes.groups:
        return []
    members = [s for s in SERVICES if s not in sc.faults.services]
    return ["--group", ",".join(members)] if len(members) >= 2 else []


def sweep(
    base: Scenario,
    sets: Sequence[tuple[str, list[Any]]],
    out: Path,
    *,
    controllers: Sequence[str] = ("pd",),
    seeds: Sequence[int] = (1,),
    duration_s: float | None = None,
    jobs: int = 1,
    metrics: Sequence[str] = DEFAULT_METRICS,
    progress: bool = True,
    run_args: Sequence[str] = (),
    separate: bool = False,
    cluster: ClusterSpec | None = None,
) -> list[dict[str, Any]]:
    """Run the grid and write the tables and the plot (see the module docstring).
    ``run_args``: extra `hil run` options for every run (e.g. ``--group all``); without a
    ``--group`` among them each run's services share one process unless ``separate``.
    ``cluster``: the runs as Dask tasks (:mod:`hil.studies.cluster`) instead of ``jobs``
    local processes; the tables are the same."""
    table: Sequence[str] = TABLE_METRICS
    if base.is_fleet:  # a fleet's metrics.json has its per-run figures in `fleet`
        table = FLEET_TABLE_METRICS
        metrics = FLEET_METRICS if tuple(metrics) == DEFAULT_METRICS else metrics
    points = build_grid(base, sets, controllers, seeds, duration_s)
    (out / "points").mkdir(parents=True, exist_ok=True)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    write_plan(out, base, sets, controllers, seeds, duration_s, metrics, run_args, separate)
    layout: Callable[[Scenario], list[str]] | None = None
    if not separate and "--group" not in run_args:
        layout = one_process_args
    t0 = time.monotonic()
    if cluster is not None:
        results = _sweep_on_cluster(points, out, cluster, run_args, layout, progress)
    else:
        results = _sweep_here(points, out, jobs, run_args, layout, progress)
    keys = [k for k, _ in sets]
    rows = write_tables(out, results, keys, metrics, len(seeds), table)
    plot_sweep(out / "sweep.png", rows, keys, metrics)
    wall = time.monotonic() - t0
    meta = {
        "scenario": base.name,
        "sets": [[k, v] for k, v in sets],
        "controllers": list(controllers),
        "seeds": list(seeds),
        "duration_s": duration_s if duration_s is not None else base.duration_s,
        "jobs": jobs,
        "cluster": None if cluster is None else (cluster.scheduler or cluster.cluster),
        "run_args": list(run_args),
        "layout": "separate" if separate else ("one process" if layout else "given groups"),
        "runs": len(points),
        "failed": sum(r["status"] != "ok" for r in results),
        "wall_s": wall,
    }
    (out / "sweep.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return results


def _sweep_here(
    points: Sequence[Point],
    out: Path,
    jobs: int,
    run_args: Sequence[str],
    layout: Callable[[Scenario], list[str]] | None,
    progress: bool,
) -> list[dict[str, Any]]:
    """The grid as ``jobs`` local `hil run` processes at a time (`hil sweep --jobs`)."""
    runner = _Runner(out, jobs, progress, run_args, layout)
    if progress:
        print(f"sweep: {len(points)} runs, {jobs} at a time, into {out}/", file=sys.stderr)
    pool = ThreadPoolExecutor(max_workers=jobs)
    try:
        futures = [pool.submit(runner.run_point, p, len(points), i) for i, p in enumerate(points)]
        results = [f.result() for f in futures]
    except KeyboardInterrupt:
        runner.interrupt()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return results


def kept_status(doc: dict[str, Any]) -> str:
    """The status of a run kept from before (its metrics.json): "ok", or why it failed."""
    if doc.get("complete", True) is not False:
        return "ok"
    return f"failed (before): {doc.get('reason') or 'incomplete'}"


def finished_run(out: Path, p: Point) -> dict[str, Any] | None:
    """The metrics of ``p``'s run if ``OUT/runs/<label>/`` holds a finished one for the same
    scenario (a resumed sweep keeps it), else None."""
    run_dir = out / "runs" / p.label
    if not _same_scenario(run_dir / "scenario.json", to_mapping(p.scenario)):
        return None
    try:
        doc: dict[str, Any] = json.loads((run_dir / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc


def _sweep_on_cluster(
    points: Sequence[Point],
    out: Path,
    spec: ClusterSpec,
    run_args: Sequence[str],
    layout: Callable[[Scenario], list[str]] | None,
    progress: bool,
) -> list[dict[str, Any]]:
    """The grid as Dask tasks (:mod:`hil.studies.cluster`): finished runs are kept, the
    others submitted; each result is written into ``OUT/runs/<label>/`` as it comes."""
    results: dict[str, dict[str, Any]] = {}
    todo: list[Task] = []
    fingerprint = project_fingerprint()
    for i, p in enumerate(points):
        run_dir = out / "runs" / p.label
        mapping = to_mapping(p.scenario)
        (out / "points" / f"{p.label}.json").write_text(json.dumps(mapping, indent=1), "utf-8")
        done = finished_run(out, p)
        if done is not None:
            results[p.label] = {"point": p, "status": kept_status(done), "metrics": done,
                                "dir": str(run_dir)}  # fmt: skip
            continue
        extra = layout(p.scenario) if layout is not None else []
        todo.append(Task(p.label, mapping, f"sweep{i}", (*run_args, *extra), fingerprint,
                         spec.figure))  # fmt: skip
    by_label = {p.label: p for p in points}
    if progress:
        kept = len(points) - len(todo)
        print(f"sweep: {len(points)} runs into {out}/" + (
            f"; {kept} finished before (kept), submitting {len(todo)}" if kept else ""
        ), file=sys.stderr, flush=True)  # fmt: skip

    def on_result(t: Task, res: dict[str, Any]) -> None:
        p = by_label[t.label]
        run_dir = out / "runs" / p.label
        results[p.label] = _write_run(run_dir, p, res)

    if todo:
        run_tasks(todo, spec, on_result, progress)
    return [results[p.label] for p in points]


def _write_run(run_dir: Path, p: Point, res: dict[str, Any]) -> dict[str, Any]:
    """A worker's result as the run folder `hil run` would have left (metrics.json last, so
    that a folder with one is a finished run), and the sweep's row for it."""
    tmp = run_dir.with_name(run_dir.name + ".part")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    (tmp / "scenario.json").write_text(json.dumps(to_mapping(p.scenario), indent=1), "utf-8")
    (tmp / "hil.log").write_text(f"{res.get('log', '')}\n(ran on {res.get('worker')})\n", "utf-8")
    if res.get("series"):
        (tmp / "series.csv").write_text(res["series"], encoding="utf-8")
    if res.get("figure"):
        (tmp / "figure.png").write_bytes(res["figure"])
    doc: dict[str, Any] = {}
    status = res["status"]
    if res.get("metrics"):
        try:
            doc = json.loads(res["metrics"])
        except ValueError:
            status = "metrics.json from the worker is not JSON"
        else:  # a failed run's too (complete: false, its reason): a finished row
            (tmp / "metrics.json").write_text(res["metrics"], encoding="utf-8")
    shutil.rmtree(run_dir, ignore_errors=True)
    tmp.rename(run_dir)
    return {"point": p, "status": status, "metrics": doc, "dir": str(run_dir)}


PLAN = "sweep-plan.json"
"""What `hil sweep --resume OUT` needs to rebuild the grid: written when a sweep starts."""


def write_plan(
    out: Path,
    base: Scenario,
    sets: Sequence[tuple[str, list[Any]]],
    controllers: Sequence[str],
    seeds: Sequence[int],
    duration_s: float | None,
    metrics: Sequence[str],
    run_args: Sequence[str],
    separate: bool,
) -> None:
    plan = {
        "scenario": to_mapping(base),
        "sets": [[k, v] for k, v in sets],
        "controllers": list(controllers),
        "seeds": list(seeds),
        "duration_s": duration_s,
        "metrics": list(metrics),
        "run_args": list(run_args),
        "separate": separate,
    }
    (out / PLAN).write_text(json.dumps(plan, indent=1) + "\n", encoding="utf-8")


def read_plan(out: Path) -> dict[str, Any]:
    """The plan of the sweep in ``out`` (see :data:`PLAN`), its scenario a :class:`Scenario`.

    Raises
    ------
    ValueError
        Naming the file, when it is missing or not a plan.
    """
    path = out / PLAN
    try:
        plan: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
        plan["scenario"] = from_mapping(Scenario, plan["scenario"], where=str(path))
        plan["sets"] = [(k, list(v)) for k, v in plan["sets"]]
        keys = ("controllers", "seeds", "duration_s", "metrics", "run_args", "separate")
        missing = [k for k in keys if k not in plan]
        if missing:
            raise KeyError(", ".join(missing))
    except FileNotFoundError:
        raise ValueError(f"{path} does not exist: is {out} the --out of a `hil sweep`?") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is not a sweep plan ({type(exc).__name__}: {exc})") from None
    return plan
