"""The end-of-run summary a person reads in the terminal (``hil run``, ``hil report``)."""

from __future__ import annotations

from typing import Any


def fmt(v: Any, unit: str = "") -> str:
    """A summary's value: ``-`` for None, 4 significant digits for a float."""
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}{unit}"
    return f"{v}{unit}"


def summary_table(doc: dict[str, Any]) -> str:
    """Human-readable end-of-run summary."""

    rows = [
        ("controller / clock / seed", f"{doc['controller']} / {doc['clock']} / {doc['seed']}"),
        ("cone arrival t_a", fmt(doc["t_a_s"], " s")),
        ("link established t_b", fmt(doc["t_b_s"], " s")),
        ("restore time", fmt(doc["restore_s"], " s")),
        (
            "RMSE x / y / theta",
            f"{fmt(doc['rmse_x_m'])} m / {fmt(doc['rmse_y_m'])} m / "
            f"{fmt(doc['rmse_theta_rad'])} rad",
        ),
        ("time in cone", fmt(100 * doc["time_in_cone_frac"], " %")),
        ("bits delivered", fmt(doc["bits_delivered"], " bit")),
        ("mean bit rate", fmt(doc["mean_bitrate_bps"] / 1e6, " Mbit/s")),
        ("localisation RMSE", fmt(doc["loc_rmse_m"], " m")),
        (
            "restarts / watchdog trips",
            f"{fmt(doc.get('restarts'))} / {fmt(doc.get('watchdog_trips'))}",
        ),
        ("link outage after t_a", fmt(doc.get("link_outage_s"), " s")),
        (
            "untrusted (refused)",
            f"{doc.get('untrusted_total', 0)}"
            + "".join(f", {k} {v}" for k, v in sorted(doc.get("untrusted", {}).items())),
        ),
        (
            "simulated / wall",
            f"{doc['sim_s']:g} s / {doc['wall_s']:.2f} s "
            f"(x{doc['sim_s'] / max(doc['wall_s'], 1e-9):.1f})",
        ),
    ]
    unauth = doc.get("unauthenticated") or {}
    if unauth:  # an --external device without the run's key: taken, judged by plausibility
        rows.append(
            (
                "without a MAC (taken)",
                f"{doc.get('unauthenticated_total', 0)}"
                + "".join(f", {k} {v}" for k, v in sorted(unauth.items())),
            )
        )
    refused = doc.get("status_fields_refused") or []
    if refused:
        rows.append(("status fields refused", _refusals_line(refused, doc.get("untrusted", {}))))
    for i, g in enumerate(doc.get("gaps") or []):
        rows.append(("gap in the series" if i == 0 else "", _gap_line(g)))
    if doc.get("data"):
        from hil.results.offload import summary_line

        rows.append(("data offload", summary_line(doc["data"]) or "-"))
    if not doc.get("complete", True):
        rows.insert(0, ("INCOMPLETE RUN", str(doc.get("reason", ""))))
    w = max(len(r[0]) for r in rows)
    lines = [f"  {k:<{w}}  {v}" for k, v in rows]
    lines.append(f"  {'service':<12} {'pid':>8} {'published':>10} {'received':>10} {'rejected':>9}")
    for s in doc["services"]:
        lines.append(
            f"  {s['name']:<12} {s['pid'] or 0:>8} {s['published']:>10} {s['received']:>10} "
            f"{s['rejected']:>9}"
        )
    return "\n".join(lines)


def _refusals_line(refused: list[dict[str, Any]], untrusted: dict[str, Any]) -> str:
    """How many status fields each service had refused, and the first three by name."""
    per = {k.split("/", 1)[1]: v for k, v in sorted(untrusted.items()) if k.startswith("status/")}
    head = ", ".join(f"{name} {n}" for name, n in per.items()) or str(len(refused))
    named = "; ".join(f"{r['service']}.{r['field']} ({r['why']})" for r in refused[:3])
    more = sum(per.values()) - min(len(refused), 3)
    return f"{head}: {named}" + (f"; and {more} more (metrics.json)" if more > 0 else "")


def _gap_line(g: dict[str, Any]) -> str:
    """One gap: when, how many rows, why (its rows are NaN in the AUV's columns)."""
    return (
        f"t = {g['start_s']:.2f} - {g['end_s']:.2f} s, {g['rows']} rows without an AUV state "
        f"(gap = 1 in series.csv): {g['reason']}"
    )
