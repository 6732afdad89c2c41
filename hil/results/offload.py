"""Accounting of the optical data offload (issue 14): metrics.json ``data``, a figure panel and
the summary line.

The numbers come from the two ends' journals in ``OUT/offload/`` (the AUV modem's send journal
and the ship modem's receive journal, ``services/modem/arq.py``), not from the services'
counters, because the journals are what survives restarts: the receive journal's delivery
records are the application's log, so a frame delivered twice, by any incarnation, shows up
there. Per-incarnation counters (retransmissions, channel losses) are summed over every
incarnation's last status.

Definitions (bytes unless stated):

- ``offered_bytes``: admitted into the AUV's storage (what the source produced minus
  ``storage_overflow_bytes``, refused because storage was full);
- ``delivered_bytes``: distinct frames delivered in order at the ship;
  ``duplicates_delivered``: delivery records beyond the first for a frame (frames);
- ``lost_bytes``: frames the AUV freed because they were acknowledged, yet the ship neither
  delivered nor holds: the one way the ARQ can lose data;
- ``backlog_end_bytes``: offered, not delivered when the run ended (still held in the AUV's
  storage or, out of order, at the ship: not lost);
- ``goodput_bps``: ``8 delivered_bytes / window``; ``capacity_bps``: the link budget's bit rate
  at BER 1e-4 (``modem/link``) averaged over the same window, from the first byte offered to
  the last delivered;
- ``latency_s_p50/p99``: per frame, from its last byte in storage to its delivery.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from services.modem.arq import read_records, receiver_log, sender_log


def _frame_len(tr: Mapping[str, Any], idx: int) -> int:
    fb = int(tr["frame_bytes"])
    return max(min(fb, int(tr["size"]) - idx * fb), 0)


def _incarnations(name: str, statuses: Mapping[str, Any], retired: Mapping[str, Any]) -> list:
    out = [s.get("offload") or {} for s in retired.get(name, [])]
    final = statuses.get(name)
    if final is not None:
        out.append(final.get("offload") or {})
    return out


def data_metrics(
    journal_dir: Path,
    statuses: Mapping[str, Mapping[str, Any]],
    retired: Mapping[str, Iterable[Mapping[str, Any]]],
    t: Any,
    capacity_bps: Any,
) -> dict[str, Any]:
    """metrics.json ``data`` from the journals in ``journal_dir`` and the services' statuses.

    Parameters
    ----------
    journal_dir : Path
        ``OUT/offload``.
    statuses, retired : mapping
        The last status of each service and of each killed incarnation (RunRecord).
    t, capacity_bps : array_like, shape (n,)
        The link series: time, s, and the link budget's bit rate, bit/s.
    """
    tx = sender_log(read_records(journal_dir / "modem.journal"))
    rx = receiver_log(read_records(journal_dir / "ship_modem.journal"))
    transfers: dict[int, dict[str, Any]] = tx["transfers"]  # type: ignore[assignment]
    deliveries: list[tuple[int, int, int, float, float]] = rx["deliveries"]  # type: ignore[assignment]
    held: dict[int, set[int]] = rx["held"]  # type: ignore[assignment]
    acked: dict[int, set[int]] = tx["acked"]  # type: ignore[assignment]
    verdicts: dict[int, int] = rx["verdicts"]  # type: ignore[assignment]
    growth: list[tuple[float, int]] = tx["growth"]  # type: ignore[assignment]

    offered = sum(int(tr["size"]) for tr in transfers.values())
    seen, delivered, dup = _delivered(deliveries)
    lost = _lost(transfers, acked, held, seen)
    senders = _incarnations("modem", statuses, retired)
    receivers = _incarnations("ship_modem", statuses, retired)

    def total(items: list[Mapping[str, Any]], key: str) -> int:
        return int(sum(int(s.get(key, 0)) for s in items))

    window, goodput, cap = _throughput(growth, deliveries, delivered, t, capacity_bps)
    lat = np.array([td - ta for _tid, _i, _n, ta, td in deliveries], dtype=float)
    n_verified = sum(1 for v in verdicts.values() if v == 1)
    n_failed = sum(1 for v in verdicts.values() if v == 2)
    return {
        "offered_bytes": offered,
        "delivered_bytes": delivered,
        "duplicates_delivered": dup,
        "lost_bytes": lost,
        "backlog_end_bytes": offered - delivered,
        "retransmitted_bytes": total(senders, "retransmitted_bytes"),
        "goodput_bps": goodput,
        "capacity_bps": cap,
        "window_s": window,
        "latency_s_p50": float(np.percentile(lat, 50)) if lat.size else None,
        "latency_s_p99": float(np.percentile(lat, 99)) if lat.size else None,
        "backlog_peak_bytes": max(
            (int(s.get("backlog_peak_bytes", 0)) for s in senders), default=0
        ),
        "storage_overflow_bytes": int(tx["overflow"]),  # type: ignore[call-overload]
        "transfers": len(transfers),
        "transfers_verified": n_verified,
        "transfers_failed": n_failed,
        "transfers_incomplete": len(transfers) - n_verified - n_failed,
        "frames_sent": total(senders, "frames_sent"),
        "frames_lost_channel": total(senders, "frames_lost_channel"),
        "duplicates_suppressed": total(receivers, "duplicates_suppressed"),
        "frames_corrupt": total(receivers, "frames_corrupt"),
        "verified_by": "SHA-256 per transfer at the ship modem",
    }


def _delivered(
    deliveries: list[tuple[int, int, int, float, float]],
) -> tuple[set[tuple[int, int]], int, int]:
    """The distinct frames delivered, as (transfer id, index), their bytes, and how many
    delivery records repeated a frame already delivered."""
    seen: set[tuple[int, int]] = set()
    dup = 0
    delivered = 0
    for tid, idx, n, _ta, _td in deliveries:
        if (tid, idx) in seen:
            dup += 1
            continue
        seen.add((tid, idx))
        delivered += n
    return seen, delivered, dup


def _lost(
    transfers: Mapping[int, Mapping[str, Any]],
    acked: Mapping[int, set[int]],
    held: Mapping[int, set[int]],
    seen: set[tuple[int, int]],
) -> int:
    """Bytes of the frames the AUV saw acknowledged that the ship neither delivered
    (``seen``) nor holds: the one way the ARQ can lose data."""
    lost = 0
    for tid, frames in acked.items():
        tr = transfers.get(tid)
        for idx in frames:
            if (tid, idx) not in seen and idx not in held.get(tid, set()):
                lost += _frame_len(tr, idx) if tr is not None else 0
    return lost


def _throughput(
    growth: list[tuple[float, int]],
    deliveries: list[tuple[int, int, int, float, float]],
    delivered: int,
    t: Any,
    capacity_bps: Any,
) -> tuple[float | None, float | None, float | None]:
    """``window_s``, ``goodput_bps`` and ``capacity_bps`` (the link series averaged over the
    window), the window running from the first byte offered to the last delivered; None
    when there is no such window."""
    t0 = next((tg for tg, size in growth if size > 0), None)
    t1 = max((d[4] for d in deliveries), default=None)
    goodput = cap = window = None
    if t0 is not None and t1 is not None and t1 > t0:
        window = t1 - t0
        goodput = 8.0 * delivered / window
        tt = np.asarray(t, dtype=float)
        sel = (tt >= t0) & (tt <= t1)
        cap = float(np.mean(np.asarray(capacity_bps, dtype=float)[sel])) if sel.any() else None
    return window, goodput, cap


def data_series(journal_dir: Path) -> dict[str, Any]:
    """Cumulative offered and delivered bytes over time (for the figure)."""
    tx = sender_log(read_records(journal_dir / "modem.journal"))
    rx = receiver_log(read_records(journal_dir / "ship_modem.journal"))
    growth: list[tuple[float, int]] = tx["growth"]  # type: ignore[assignment]
    deliveries: list[tuple[int, int, int, float, float]] = rx["deliveries"]  # type: ignore[assignment]
    seen: set[tuple[int, int]] = set()
    t_d, cum = [], []
    total = 0
    for tid, idx, n, _ta, td in deliveries:
        if (tid, idx) not in seen:
            seen.add((tid, idx))
            total += n
            t_d.append(td)
            cum.append(total)
    return {
        "t_offered": np.array([g[0] for g in growth]),
        "offered": np.array([g[1] for g in growth], dtype=float),
        "t_delivered": np.array(t_d),
        "delivered": np.array(cum, dtype=float),
    }


def panel_data(a: Any, ds: Mapping[str, Any], data: Mapping[str, Any]) -> None:
    """Offered and delivered data over time (MB) and the backlog between them."""
    a.step(ds["t_offered"], ds["offered"] / 1e6, where="post", color="tab:gray", label="offered")
    a.step(
        ds["t_delivered"],
        ds["delivered"] / 1e6,
        where="post",
        color="tab:green",
        label="delivered (in order, once)",
    )
    gp, cap = data.get("goodput_bps"), data.get("capacity_bps")
    if gp is not None and cap is not None:
        a.text(
            0.02,
            0.95,
            f"goodput {gp / 1e6:.1f} Mbit/s, capacity {cap / 1e6:.1f} Mbit/s",
            transform=a.transAxes,
            va="top",
            fontsize=8,
        )
    a.set_xlabel("t (s)")
    a.set_ylabel("MB")
    a.grid(alpha=0.3)
    a.legend(loc="lower right", fontsize=8)


def summary_line(data: Mapping[str, Any] | None) -> str | None:
    """One line for the end-of-run summary."""
    if not data:
        return None

    def mbit(v: float | None) -> str:
        return "-" if v is None or not math.isfinite(v) else f"{v / 1e6:.1f}"

    return (
        f"{data['delivered_bytes'] / 1e6:.2f} / {data['offered_bytes'] / 1e6:.2f} MB delivered, "
        f"lost {data['lost_bytes']} B, duplicates {data['duplicates_delivered']}, "
        f"{data['transfers_verified']}/{data['transfers']} verified (SHA-256); goodput "
        f"{mbit(data['goodput_bps'])} of capacity {mbit(data['capacity_bps'])} Mbit/s"
    )
