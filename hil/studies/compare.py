"""`hil compare SCENARIO`: the paper's PD-versus-adaptive-MPC study (Section IV, Table IV).

Runs SCENARIO twice as full multi-process runs (exactly what `hil run` does, through
:func:`hil.studies.run.execute`), once with the PD law of eq (14) and once with the adaptive MPC of
eqs (15)-(17), same seed, same start, same ship path, and writes::

    DIR/compare.json       {"pd": {...}, "mpc": {...}}: each run's metrics.json document
    DIR/compare.md         Table IV in the paper's shape, ours beside the paper's numbers
    DIR/states.png         x, y and yaw of the ship and both AUVs vs time  (Fig 11a / 14a)
    DIR/xy.png             2-D view of the three tracks                     (Fig 11b / 14b)
    DIR/link_length.png    optical link length d with d_C                   (Fig 12a / 15a)
    DIR/bitrate.png        log10 of the bit rate with the 10 Mbps line      (Fig 12b / 15b)
    DIR/pointing.png       receiver pointing error psi with Psi_C           (Fig 13 / 16)
    DIR/figure.png         the four-panel overview of `hil run`, both runs
    DIR/pd/, DIR/mpc/      each run's own folder (metrics.json, series.csv, figure.png, logs/)

The paper's rows are its Table IV: the nominal ones for a scenario without a disturbance
impulse, the "with disturbances" ones for a scenario with one.
"""

from __future__ import annotations

import datetime
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hil.harness.run_dir import dump_json
from hil.harness.scenario import Scenario, apply_cli
from hil.results.figures import LAW_COLORS as COLORS
from hil.results.figures import (
    LAW_LABELS,
    mark_disturbance,
    mark_faults,
    panel_bitrate,
    panel_link_length,
    panel_pointing,
    panel_xy,
)
from hil.results.series import Series, read_series_csv, yaw_error
from hil.studies.run import execute

Law = Literal["pd", "mpc"]
LAWS: tuple[Law, ...] = ("pd", "mpc")

# Table IV of the paper: RMSE_x [m], RMSE_y [m], RMSE_theta [rad], t_a [s].
PAPER_TABLE_IV: dict[str, dict[str, dict[str, float]]] = {
    "nominal": {
        "pd": {"rmse_x_m": 1.628, "rmse_y_m": 1.201, "rmse_theta_rad": 0.860, "t_a_s": 5.216},
        "mpc": {"rmse_x_m": 2.932, "rmse_y_m": 0.658, "rmse_theta_rad": 0.107, "t_a_s": 4.139},
    },
    "disturbance": {
        "pd": {"rmse_x_m": 2.436, "rmse_y_m": 1.344, "rmse_theta_rad": 0.889, "t_a_s": 5.215},
        "mpc": {"rmse_x_m": 2.890, "rmse_y_m": 0.682, "rmse_theta_rad": 0.356, "t_a_s": 4.139},
    },
}

# (metrics.json key, column head, format) of the Table IV-shaped table.
TABLE_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("rmse_x_m", "RMSE_x [m]", "{:.3f}"),
    ("rmse_y_m", "RMSE_y [m]", "{:.3f}"),
    ("rmse_theta_rad", "RMSE_θ [rad]", "{:.3f}"),
    ("t_a_s", "t_a [s]", "{:.3f}"),
    ("t_b_s", "t_b [s]", "{:.3f}"),
    ("restore_s", "restore Δt [s]", "{:.3f}"),
    ("time_in_cone_frac", "time in cone [%]", "{:.1f}"),
)

# Past the approach from the paper's start (both laws arrive within about 5 s).
STEADY_FROM_S = 10.0

FIGURES = (
    ("states.png", "11a", "14a", "states vs time: x, y, yaw of the ship and both AUVs"),
    ("xy.png", "11b", "14b", "2-D view"),
    ("link_length.png", "12a", "15a", "optical link length d with d_C"),
    ("bitrate.png", "12b", "15b", "log10 of the bit rate"),
    ("pointing.png", "13", "16", "receiver pointing error psi"),
)


def paper_case(sc: Scenario) -> str:
    """Which Table IV rows apply: ``"disturbance"`` if the scenario has an impulse."""
    return "nominal" if sc.disturbance_t_s is None else "disturbance"


def _fmt(value: Any, spec: str, key: str = "") -> str:
    if value is None:
        return "–"
    if key == "time_in_cone_frac":
        value = 100.0 * float(value)
    return spec.format(value)


def _commit() -> str:
    """Short commit of the working tree the runs came from (``+dirty`` if modified)."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + ("+dirty" if dirty else "")


def _horizontal_offset(s: Series) -> np.ndarray:
    return np.asarray(np.hypot(s["ship_x_m"] - s["auv_x_m"], s["ship_y_m"] - s["auv_y_m"]))


def _rms_after(x: np.ndarray, t: np.ndarray, t0: float) -> float | None:
    sel = x[t >= t0]
    return float(np.sqrt(np.mean(sel**2))) if sel.size else None


def _max_after(x: np.ndarray, t: np.ndarray, t0: float) -> float | None:
    sel = x[t >= t0]
    return float(np.max(sel)) if sel.size else None


def extra_rows(sc: Scenario, runs: dict[str, Series]) -> list[tuple[str, dict[str, str]]]:
    """Rows beyond Table IV: tracking after the approach, peak offset after the impulse."""
    t0 = STEADY_FROM_S
    measures: list[tuple[str, Callable[[Series], float | None]]] = [
        (
            f"RMSE_x after {t0:g} s [m]",
            lambda s: _rms_after(s["ship_x_m"] - s["auv_x_m"], s.t, t0),
        ),
        (
            f"RMSE_y after {t0:g} s [m]",
            lambda s: _rms_after(s["ship_y_m"] - s["auv_y_m"], s.t, t0),
        ),
        (f"RMSE_θ after {t0:g} s [rad]", lambda s: _rms_after(yaw_error(s), s.t, t0)),
        (
            f"max horizontal offset after {t0:g} s [m]",
            lambda s: _max_after(_horizontal_offset(s), s.t, t0),
        ),
    ]
    td = sc.disturbance_t_s
    if td is not None:
        measures.append(
            (
                f"max horizontal offset from the impulse at {td:g} s on [m]",
                lambda s: _max_after(_horizontal_offset(s), s.t, td),
            )
        )
    measures += [
        (
            f"RMS thrust surge / sway after {t0:g} s [N]",
            lambda s: _rms_after(np.hypot(s["tau_surge_n"], s["tau_sway_n"]), s.t, t0),
        ),
        (
            f"RMS thrust step surge / sway after {t0:g} s [N]",
            lambda s: _rms_after(
                np.hypot(np.diff(s["tau_surge_n"]), np.diff(s["tau_sway_n"])), s.t[1:], t0
            ),
        ),
    ]
    spec = {label: "{:.1f}" if label.endswith("[N]") else "{:.3f}" for label, _ in measures}
    return [
        (label, {law: _fmt(fn(s), spec[label]) for law, s in runs.items()})
        for label, fn in measures
    ]


def _doc_rows(docs: dict[str, dict[str, Any]]) -> list[tuple[str, dict[str, str]]]:
    def mbps(v: Any) -> str:
        return f"{float(v) / 1e6:.1f}"

    return [
        ("mean bit rate [Mbit/s]", {k: mbps(d["mean_bitrate_bps"]) for k, d in docs.items()}),
        ("bits delivered [Gbit]", {k: f"{d['bits_delivered'] / 1e9:.2f}" for k, d in docs.items()}),
        ("localisation RMSE [m]", {k: _fmt(d["loc_rmse_m"], "{:.3f}") for k, d in docs.items()}),
        ("MPC failures (PD fallback)", {k: str(d.get("mpc_failures", 0)) for k, d in docs.items()}),
        ("wall time [s]", {k: f"{d['wall_s']:.1f}" for k, d in docs.items()}),
    ]


PAPER_DURATION_S = 100.0
"""Length of the paper's runs (Figs 11-16, Table IV)."""


def duration_note(sc: Scenario) -> str | None:
    """A warning when the run's duration is not the paper's (its rows are for 100 s runs)."""
    if abs(sc.duration_s - PAPER_DURATION_S) < 1e-9:
        return None
    return (
        f"note: {sc.duration_s:g} s simulated, the paper's rows are for {PAPER_DURATION_S:g} s "
        "runs: RMSE, time in cone and bits delivered are not comparable one to one"
    )


def table_iv_markdown(sc: Scenario, docs: dict[str, dict[str, Any]]) -> str:
    """Table IV in the paper's shape: per law, our row and the paper's row."""
    case = paper_case(sc)
    suffix = " (disturbances)" if case == "disturbance" else ""
    head = "| control scheme | " + " | ".join(h for _, h, _ in TABLE_COLUMNS) + " |"
    rule = "|---|" + "---:|" * len(TABLE_COLUMNS)
    lines = [head, rule]
    for law in LAWS:
        ours = docs[law]
        paper = PAPER_TABLE_IV[case][law]
        lines.append(
            f"| {LAW_LABELS[law]}{suffix}, ours | "
            + " | ".join(_fmt(ours.get(k), f, k) for k, _, f in TABLE_COLUMNS)
            + " |"
        )
        lines.append(
            f"| {LAW_LABELS[law]}{suffix}, paper | "
            + " | ".join(_fmt(paper.get(k), f, k) for k, _, f in TABLE_COLUMNS)
            + " |"
        )
    return "\n".join(lines)


def _two_column_table(rows: list[tuple[str, dict[str, str]]]) -> str:
    lines = ["| | PD | Adaptive MPC |", "|---|---:|---:|"]
    lines += [f"| {label} | {v.get('pd', '–')} | {v.get('mpc', '–')} |" for label, v in rows]
    return "\n".join(lines)


def compare_markdown(
    sc: Scenario, docs: dict[str, dict[str, Any]], runs: dict[str, Series], out_dir: Path
) -> str:
    """The whole compare.md."""
    case = paper_case(sc)
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    rm = sc.metrics
    to = "the end" if rm.rmse_to_s is None else f"{rm.rmse_to_s:g} s"
    window = f"{rm.rmse_from_s:g} s to {to}"
    parts = [
        f"# PD vs adaptive MPC: `{sc.name}`",
        "",
        f"{sc.description}".strip(),
        "",
        f"- simulated {sc.duration_s:g} s, {sc.clock} clock, seed {sc.seed}; "
        f"run {stamp}, commit {_commit()}",
        f"- each run's own folder: `{out_dir / 'pd'}`, `{out_dir / 'mpc'}`",
        f"- paper's rows: Table IV, {case} case; the paper reports RMSE and t_a only (–)",
        *([f"- **{duration_note(sc)}**"] if duration_note(sc) else []),
        f"- RMSE window: {window} (the scenario's `metrics`), per sample, ship minus AUV, "
        "yaw wrapped; t_a first entry into the cone, t_b entry for good, restore Δt from "
        "leaving after the impulse to re-entering for good (0 = never left)",
        "",
        "## Table IV",
        "",
        table_iv_markdown(sc, docs),
        "",
        "## More measurements",
        "",
        _two_column_table(extra_rows(sc, runs) + _doc_rows(docs)),
        "",
        "## Figures",
        "",
    ]
    for fname, fig_nom, fig_dist, what in FIGURES:
        fig = fig_nom if case == "nominal" else fig_dist
        parts.append(f"- `{fname}`: {what} (shape of Fig. {fig})")
    parts += ["- `figure.png`: four-panel overview (as `hil run`), both runs", ""]
    return "\n".join(parts)


def summary_text(sc: Scenario, docs: dict[str, dict[str, Any]]) -> str:
    """Plain-text end-of-command table: ours beside the paper's, per law."""
    case = paper_case(sc)
    cols = [("PD", docs["pd"]), ("PD paper", PAPER_TABLE_IV[case]["pd"])]
    cols += [("MPC", docs["mpc"]), ("MPC paper", PAPER_TABLE_IV[case]["mpc"])]
    label_w = max(len(h) for _, h, _ in TABLE_COLUMNS)
    lines = [f"  {'':<{label_w}}  " + "".join(f"{c:>11}" for c, _ in cols)]
    for key, head, spec in TABLE_COLUMNS:
        cells = "".join(f"{_fmt(d.get(key), spec, key):>11}" for _, d in cols)
        lines.append(f"  {head:<{label_w}}  {cells}")
    fails = docs["mpc"].get("mpc_failures", 0)
    lines.append(f"  {'MPC failures':<{label_w}}  {'':>11}{'':>11}{fails:>11}")
    note = duration_note(sc)
    if note:
        lines.append(f"  {note}")
    return "\n".join(lines)


def plot_compare(out_dir: Path, runs: dict[str, Series], sc: Scenario) -> list[Path]:
    """The five figures of Figs 11-13 (nominal) / 14-16 (disturbance), both laws on each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    case = paper_case(sc)
    first = runs[LAWS[0]]
    tag = f"{sc.name}, seed {sc.seed}"
    paths: list[Path] = []

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        path = out_dir / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)

    fig_no = {name: (n, d) for name, n, d, _ in FIGURES}
    idx = 0 if case == "nominal" else 1

    # states vs time (Fig 11a / 14a)
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    heads = (
        ("x (m)", "ship_x_m", "auv_x_m"),
        ("y (m)", "ship_y_m", "auv_y_m"),
        ("yaw (rad)", "ship_heading_rad", "auv_psi_rad"),
    )
    for a, (ylabel, ship_key, auv_key) in zip(axes, heads, strict=True):
        mark_disturbance(a, sc)
        mark_faults(a, sc, runs)
        ship = first[ship_key]
        if ship_key == "ship_heading_rad":
            ship = np.unwrap(ship)
        a.plot(first.t, ship, "g--", label="ship (receiver)")
        for law, s in runs.items():
            v = s[auv_key]
            if auv_key == "auv_psi_rad":
                v = np.unwrap(v)
            a.plot(s.t, v, color=COLORS[law], label=f"AUV, {LAW_LABELS[law]}")
        a.set_ylabel(ylabel)
        a.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    axes[0].set_title(f"states (shape of Fig. {fig_no['states.png'][idx]}): {tag}")
    save(fig, "states.png")

    # 2-D view (Fig 11b / 14b)
    fig, a = plt.subplots(figsize=(8, 6.5))
    panel_xy(a, runs)
    a.set_title(f"2-D view (shape of Fig. {fig_no['xy.png'][idx]}): {tag}")
    save(fig, "xy.png")

    # link length d (Fig 12a / 15a)
    fig, a = plt.subplots(figsize=(9, 4.5))
    panel_link_length(a, runs, sc)
    a.set_title(f"length of the optical link (shape of Fig. {fig_no['link_length.png'][idx]})")
    save(fig, "link_length.png")

    # log10 bit rate (Fig 12b / 15b)
    fig, a = plt.subplots(figsize=(9, 4.5))
    panel_bitrate(a, runs, sc)
    a.set_title(f"bit rate (shape of Fig. {fig_no['bitrate.png'][idx]})")
    save(fig, "bitrate.png")

    # pointing error psi (Fig 13 / 16)
    fig, a = plt.subplots(figsize=(9, 4.5))
    panel_pointing(a, runs, sc)
    a.set_title(f"receiver pointing error (shape of Fig. {fig_no['pointing.png'][idx]})")
    save(fig, "pointing.png")
    return paths


def write_outputs(
    sc: Scenario, out_dir: Path, docs: dict[str, dict[str, Any]], runs: dict[str, Series]
) -> list[Path]:
    """compare.json, compare.md and the figures; returns the paths written."""
    from hil.results.figures import plot_runs

    dump_json(out_dir / "compare.json", {law: docs[law] for law in LAWS})
    (out_dir / "compare.md").write_text(compare_markdown(sc, docs, runs, out_dir), encoding="utf-8")
    paths = [out_dir / "compare.json", out_dir / "compare.md"]
    paths += plot_compare(out_dir, runs, sc)
    plot_runs(
        out_dir / "figure.png",
        {law: runs[law] for law in LAWS},
        sc,
        title=f"{sc.name}: PD (red) vs adaptive MPC (blue), {sc.clock}, seed {sc.seed}",
    )
    paths.append(out_dir / "figure.png")
    return paths


def compare(
    sc: Scenario, out_dir: Path, *, progress: bool = True
) -> tuple[dict[str, dict[str, Any]], list[Path]]:
    """Run ``sc`` with each law into ``out_dir/<law>`` and write the comparison."""
    out_dir.mkdir(parents=True, exist_ok=True)
    docs: dict[str, dict[str, Any]] = {}
    runs: dict[str, Series] = {}
    for i, law in enumerate(LAWS, start=1):
        run_sc = apply_cli(sc, law, None, None, None)
        run_dir = out_dir / law
        print(
            f"[{i}/{len(LAWS)}] {LAW_LABELS[law]}: {sc.name}, {sc.duration_s:g} s simulated, "
            f"seed {sc.seed} -> {run_dir}/",
            file=sys.stderr,
            flush=True,
        )
        t0 = time.monotonic()
        doc = execute(run_sc, run_dir, progress=progress)
        docs[law] = doc
        runs[law] = read_series_csv(run_dir / "series.csv")
        print(
            f"[{i}/{len(LAWS)}] {LAW_LABELS[law]} done in {time.monotonic() - t0:.1f} s: "
            f"t_a {_fmt(doc['t_a_s'], '{:.2f}')} s, "
            f"time in cone {100 * doc['time_in_cone_frac']:.1f} %, "
            f"MPC failures {doc.get('mpc_failures', 0)}",
            file=sys.stderr,
            flush=True,
        )
    print("writing compare.json, compare.md and the figures", file=sys.stderr, flush=True)
    return docs, write_outputs(sc, out_dir, docs, runs)






__all__: Sequence[str] = ("PAPER_TABLE_IV", "compare")
