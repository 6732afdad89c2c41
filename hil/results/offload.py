"""Accounting of the optical data offload (issue 14): metrics.json ``data``, a figure panel and
the summary line.

The numbers come from the two ends' journals in ``OUT/offload/`` (the AUV modem's send journal
and the ship modem's receive journal, ``services/modem/arq.py``), not from the services'
statuses, because the journals are what survives restarts and kills: the receive journal's
delivery records are the application's log, so a frame delivered twice, by any incarnation,
shows up there, and both ends journal their counters every period. Statuses are used only for
a modem that keeps no journal here (a device), and only their non-negative integers.

Definitions (bytes unless stated):

- ``offered_bytes``: admitted into the AUV's storage (what the source produced minus
  ``storage_overflow_bytes``, refused because storage was full);
- ``delivered_bytes``: distinct frames delivered in order at the ship;
  ``duplicates_delivered``: delivery records beyond the first for a frame (frames);
- ``lost_bytes``: frames the AUV freed because they were acknowledged, yet the ship neither
  delivered nor holds: the one way the ARQ can lose data;
- ``backlog_end_bytes``: offered, not delivered when the run ended (still held in the AUV's
  storage or, out of order, at the ship: not lost);
- ``transfers_truncated``: transfers part of which the source could not store (storage full),
  or that are empty; never counted as verified, whatever their SHA-256 says;
- ``goodput_bps``: ``8 delivered_bytes / window``; ``capacity_bps``: the link budget's bit rate
  at BER 1e-4 (``modem/link``) averaged over the same window, from the first byte offered to
  the last delivered; ``goodput_link_up_bps``: the same bytes over the time in the window the
  link was up; ``goodput_bound_bps``: over that time, the mean of the best expected goodput
  the link model allows (any rate of the modem's range, any frame length 256 B - 64 KiB);
- ``latency_s_p50/p99``: per frame, from its last byte in storage to its delivery;
- ``journal_records_damaged``: records of either journal skipped because their CRC failed.

A run resumed on a ``journal_dir`` that holds an earlier run counts this run's deliveries for
goodput and latency (the journals' clock goes on from the earlier run's end:
``journal_time_offset_s``); ``delivered_bytes`` and the verdicts cover every run.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from services.modem.arq import JournalScan, read_records, receiver_log, sender_log
from services.modem.core import goodput_bound_bps, q_factor
from services.modem.offload import OffloadConfig


def _frame_len(tr: Mapping[str, Any], idx: int) -> int:
    fb = int(tr["frame_bytes"])
    return max(min(fb, int(tr["size"]) - idx * fb), 0)


def _incarnations(
    name: str, statuses: Mapping[str, Any], retired: Mapping[str, Any]
) -> list[Mapping[str, Any]]:
    """The ``offload`` block of each incarnation's last status; a status or block of the
    wrong shape (a device's, say) is left out, never trusted."""
    items = list(retired.get(name) or [])
    if statuses.get(name) is not None:
        items.append(statuses[name])
    out = []
    for st in items:
        block = st.get("offload") if isinstance(st, Mapping) else None
        if isinstance(block, Mapping):
            out.append(block)
    return out


def data_metrics(
    journal_dir: Path,
    statuses: Mapping[str, Mapping[str, Any]],
    retired: Mapping[str, Iterable[Mapping[str, Any]]],
    link: LinkSeries,
    cfg: OffloadConfig,
) -> dict[str, Any]:
    """metrics.json ``data`` from the journals in ``journal_dir`` and the link series.

    Parameters
    ----------
    journal_dir : Path
        ``OUT/offload`` (or the scenario's ``journal_dir``).
    statuses, retired : mapping
        The last status of each service and of each killed incarnation (RunRecord): only
        for the counters a device keeps outside any journal (a modem replaced by hardware).
    link : LinkSeries
        The run's ``modem/link`` series.
    cfg : OffloadConfig
        The scenario's offload section (rates, frame lengths, the journals' time offset).
    """
    scan_tx, scan_rx = JournalScan(), JournalScan()
    tx = sender_log(read_records(journal_dir / "modem.journal", scan_tx))
    rx = receiver_log(read_records(journal_dir / "ship_modem.journal", scan_rx))
    transfers: dict[int, dict[str, Any]] = tx["transfers"]  # type: ignore[assignment]
    deliveries: list[tuple[int, int, int, float, float]] = rx["deliveries"]  # type: ignore[assignment]
    verdicts: dict[int, int] = rx["verdicts"]  # type: ignore[assignment]
    t0_run = cfg.time_offset_s  # this run's start on the journals' clock
    offered = sum(int(tr["size"]) for tr in transfers.values())
    seen, delivered, dup = _delivered(deliveries)
    lost = _lost(transfers, tx["acked"], rx["held"], seen)  # type: ignore[arg-type]
    sent = _counts(tx["counts"], _incarnations("modem", statuses, retired))  # type: ignore[arg-type]
    got = _counts(rx["counts"], _incarnations("ship_modem", statuses, retired))  # type: ignore[arg-type]
    mine = [d for d in deliveries if d[4] >= t0_run - 1e-9]  # this run's deliveries
    _s, delivered_run, _d = _delivered(mine)
    growth = [(t, b) for t, b in tx["growth"] if t >= t0_run - 1e-9]  # type: ignore[attr-defined]
    earlier = [b for t, b in tx["growth"] if t < t0_run - 1e-9]  # type: ignore[attr-defined]
    if earlier and earlier[-1] > delivered - delivered_run:
        growth.insert(0, (t0_run, earlier[-1]))  # resumed with a backlog: the window opens now
    rates = _throughput(growth, mine, delivered_run, link, cfg)
    lat = np.array([td - ta for _tid, _i, _n, ta, td in mine], dtype=float)
    truncated = {
        tid for tid, tr in transfers.items()
        if int(tr["refused_bytes"]) > 0 or (tr["closed"] and int(tr["size"]) == 0)
    }
    n_verified = sum(1 for tid, v in verdicts.items() if v == 1 and tid not in truncated)
    n_failed = sum(1 for tid, v in verdicts.items() if v == 2 and tid not in truncated)
    return {
        "offered_bytes": offered,
        "delivered_bytes": delivered,
        "duplicates_delivered": dup,
        "lost_bytes": lost,
        "backlog_end_bytes": offered - delivered,
        "retransmitted_bytes": sent.get("retransmitted_bytes", 0),
        **rates,
        "latency_s_p50": float(np.percentile(lat, 50)) if lat.size else None,
        "latency_s_p99": float(np.percentile(lat, 99)) if lat.size else None,
        "backlog_peak_bytes": sent.get("backlog_peak_bytes", 0),
        "storage_overflow_bytes": int(tx["overflow"]),  # type: ignore[call-overload]
        "transfers": len(transfers),
        "transfers_verified": n_verified,
        "transfers_failed": n_failed,
        "transfers_truncated": len(truncated),
        "transfers_incomplete": len(transfers) - n_verified - n_failed - len(truncated),
        "truncated_refused_bytes": sum(int(transfers[t]["refused_bytes"]) for t in truncated),
        "frames_sent": sent.get("frames_sent", 0),
        "frames_retransmitted": sent.get("frames_retransmitted", 0),
        "frames_lost_channel": sent.get("frames_lost_channel", 0),
        "duplicates_suppressed": got.get("duplicates_suppressed", 0),
        "frames_corrupt": got.get("frames_corrupt", 0),
        "frame_bytes": sorted({int(tr["frame_bytes"]) for tr in transfers.values()}),
        "journal_records_damaged": scan_tx.damaged + scan_rx.damaged,
        "journal_time_offset_s": t0_run,
        "verified_by": "SHA-256 per transfer at the ship modem",
    }


def _counts(journaled: Mapping[str, int], statuses: list[Mapping[str, Any]]) -> dict[str, int]:
    """A modem's counters: as its journal last held them (they span every incarnation and
    survive a kill), or, for a modem that keeps no journal here (a device), the sum over its
    incarnations' last statuses (non-negative integers only: a status is untrusted input)."""
    if journaled:
        return dict(journaled)
    out: dict[str, int] = {}
    for st in statuses:
        for key, value in st.items():
            if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
                out[key] = out.get(key, 0) + value
    return out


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


class LinkSeries(NamedTuple):
    """The run's ``modem/link`` series, as the accounting needs it.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Run time, s.
    bitrate_bps : ndarray, shape (n,)
        The link budget's bit rate at the target BER (the paper's capacity), bit/s.
    link_up : ndarray of bool, shape (n,)
        The optical link is up.
    ber : float
        The target BER the bit rate is defined at (``modem.optical.ber``).
    """

    t: Any
    bitrate_bps: Any
    link_up: Any
    ber: float


def _throughput(
    growth: list[tuple[float, int]],
    deliveries: list[tuple[int, int, int, float, float]],
    delivered: int,
    link: LinkSeries,
    cfg: OffloadConfig,
) -> dict[str, float | None]:
    """Goodput and what bounds it over the window from the first byte offered to the last
    delivered (journal time): ``window_s``, ``goodput_bps`` (offered load), ``capacity_bps``
    (the link series' mean), ``link_up_s``, ``goodput_link_up_bps`` (over the time the link
    was up) and ``goodput_bound_bps`` (the mean, over that time, of the best expected goodput
    any rate of the modem's range and any frame length from 256 B to 64 KiB gives under the
    link model). None where there is no such window."""
    out: dict[str, float | None] = dict.fromkeys(
        ("goodput_bps", "capacity_bps", "window_s", "link_up_s", "goodput_link_up_bps",
         "goodput_bound_bps")
    )  # fmt: skip
    t0 = next((tg for tg, size in growth if size > 0), None)
    t1 = max((d[4] for d in deliveries), default=None)
    if t0 is None or t1 is None or t1 <= t0:
        return out
    out["window_s"] = t1 - t0
    out["goodput_bps"] = 8.0 * delivered / (t1 - t0)
    tt = np.asarray(link.t, dtype=float) + cfg.time_offset_s
    if tt.size == 0:
        return out
    sel = (tt >= t0 - 1e-9) & (tt <= t1 + 1e-9)
    rate = np.asarray(link.bitrate_bps, dtype=float)
    if sel.any():
        out["capacity_bps"] = float(np.mean(rate[sel]))
    dt = float(np.median(np.diff(tt))) if tt.size > 1 else 0.0
    up = sel & np.asarray(link.link_up, dtype=bool)
    out["link_up_s"] = float(up.sum() * dt)
    if up.any() and dt > 0:
        out["goodput_link_up_bps"] = 8.0 * delivered / out["link_up_s"]  # type: ignore[operator]
        # The bit rate is defined at the target BER: B = root_gap^2 / Q^2 (core.root_gap_per_s).
        gap = q_factor(link.ber) * np.sqrt(np.clip(rate[up], 0.0, None))
        bound = goodput_bound_bps(gap, cfg.line_rates(), cfg.frame_header_bytes)
        out["goodput_bound_bps"] = float(np.mean(bound))
    return out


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
        text = f"goodput {gp / 1e6:.1f} Mbit/s, capacity {cap / 1e6:.1f} Mbit/s"
        up, bound = data.get("goodput_link_up_bps"), data.get("goodput_bound_bps")
        if up is not None and bound:
            text += f"\nwhile the link was up {up / 1e6:.1f} of a bound {bound / 1e6:.1f} Mbit/s"
        a.text(
            0.02,
            0.95,
            text,
            transform=a.transAxes,
            va="top",
            fontsize=8,
        )
    a.set_xlabel("t (s)")
    a.set_ylabel("MB")
    a.grid(alpha=0.3)
    a.legend(loc="lower right", fontsize=8)


def summary_line(data: Mapping[str, Any] | None) -> str | None:
    """One line for the end-of-run summary (a truncated transfer is never called verified)."""
    if not data:
        return None

    def mbit(v: float | None) -> str:
        return "-" if v is None or not math.isfinite(v) else f"{v / 1e6:.1f}"

    verdict = f"{data['transfers_verified']}/{data['transfers']} verified (SHA-256)"
    if data.get("transfers_truncated"):
        verdict += (
            f", {data['transfers_truncated']} truncated (storage full: "
            f"{data['truncated_refused_bytes'] / 1e6:.2f} MB refused)"
        )
    if data.get("transfers_failed"):
        verdict += f", {data['transfers_failed']} FAILED"
    damaged = data.get("journal_records_damaged") or 0
    line = (
        f"{data['delivered_bytes'] / 1e6:.2f} / {data['offered_bytes'] / 1e6:.2f} MB delivered, "
        f"lost {data['lost_bytes']} B, duplicates {data['duplicates_delivered']}, {verdict}; "
        f"goodput {mbit(data['goodput_bps'])} of capacity {mbit(data['capacity_bps'])} Mbit/s"
    )
    if data.get("goodput_link_up_bps") is not None:
        line += (
            f"; while the link was up {mbit(data['goodput_link_up_bps'])} of a bound "
            f"{mbit(data.get('goodput_bound_bps'))} Mbit/s"
        )
    if damaged:
        line += f"; {damaged} damaged journal record(s) skipped"
    return line
