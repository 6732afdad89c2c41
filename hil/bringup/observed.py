"""What a run showed: its messages decoded by topic (:class:`Observed`) and its truth as tracks
(:class:`Truth`), the common input of the checks of meaning (:mod:`hil.bringup.meaning`).

Pure: payloads and configs in, arrays out.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from hil.harness.scenario import Scenario
from shared.geometry import wrap_angle
from shared.protocol import TOPICS, AuvState, DecodeError, Message, ShipState, decode

_BY_SUFFIX = {t.suffix: t for t in TOPICS.values()}


# ---------------------------------------------------------------------------------------------
# What a run shows


@dataclass
class Observed:
    """Decoded messages of a run by topic name, each topic in arrival order.

    ``scenario`` holds the configs the emulated twins and the truth model use (the run's, when
    known; else the defaults); ``undecodable`` counts payloads dropped per topic.
    """

    msgs: dict[str, list[Message]]
    scenario: Scenario
    undecodable: dict[str, int] = field(default_factory=dict)
    order: list[tuple[str, int]] = field(default_factory=list)
    """Arrival order over all topics: (topic, index into ``msgs[topic]``)."""

    def of(self, topic: str) -> list[Message]:
        return self.msgs.get(topic, [])


def observe(items: Iterable[tuple[str, bytes]], scenario: Scenario) -> Observed:
    """Decode ``(key suffix, payload)`` items (``acq/buffer``, ...) of the known data topics."""
    msgs: dict[str, list[Message]] = {}
    bad: dict[str, int] = {}
    order: list[tuple[str, int]] = []
    for suffix, payload in items:
        topic = _BY_SUFFIX.get(suffix)
        if topic is None:
            continue
        try:
            msg = decode(payload, topic.message)
        except DecodeError:
            bad[topic.name] = bad.get(topic.name, 0) + 1
            continue
        into = msgs.setdefault(topic.name, [])
        order.append((topic.name, len(into)))
        into.append(msg)
    return Observed(msgs, scenario, bad, order)


# ---------------------------------------------------------------------------------------------
# Truth


def _merge_track(tracks: Iterable[NDArray[np.float64]], n_cols: int) -> NDArray[np.float64]:
    rows = [t for t in tracks if t.ndim == 2 and t.shape[1] == n_cols and len(t)]
    if not rows:
        return np.zeros((0, n_cols))
    arr = np.concatenate(rows)
    _, first = np.unique(arr[:, 0], return_index=True)  # sorted by time, one row per time
    return arr[first]


@dataclass(frozen=True)
class Truth:
    """The run's truth as tracks: ship rows ``[t_s, x_m, y_m]`` and AUV rows ``[t_s, x_m, y_m,
    psi_rad, u_mps, v_mps, r_rps]`` (world frame; psi unwrapped), and the AUV's depth."""

    ship: NDArray[np.float64]
    auv: NDArray[np.float64]
    depth_m: float

    @property
    def span_s(self) -> tuple[float, float]:
        lo = max(self.ship[0, 0], self.auv[0, 0])
        hi = min(self.ship[-1, 0], self.auv[-1, 0])
        return float(lo), float(hi)

    def covers(self, t0_s: float, t1_s: float) -> bool:
        lo, hi = self.span_s
        return lo - 1e-9 <= t0_s and t1_s <= hi + 1e-9

    def relative_body(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Ship position relative to the AUV in the AUV's body frame at times ``t_s``, (n, 2) m."""
        t = np.asarray(t_s, dtype=np.float64)
        dx = np.interp(t, self.ship[:, 0], self.ship[:, 1]) - np.interp(
            t, self.auv[:, 0], self.auv[:, 1]
        )
        dy = np.interp(t, self.ship[:, 0], self.ship[:, 2]) - np.interp(
            t, self.auv[:, 0], self.auv[:, 2]
        )
        psi = np.interp(t, self.auv[:, 0], self.auv[:, 3])
        c, s = np.cos(psi), np.sin(psi)
        return np.column_stack([c * dx + s * dy, -s * dx + c * dy])  # R(psi)^T (eq 13)


def truth_of(obs: Observed) -> Truth | None:
    """The truth tracks of a run, or None when either truth topic is missing."""
    ships = [m for m in obs.of("ship_truth") if isinstance(m, ShipState)]
    auvs = [m for m in obs.of("auv_truth") if isinstance(m, AuvState)]
    if not ships or not auvs:
        return None
    ship = _merge_track(
        [m.track for m in ships] + [np.array([[m.t_s, m.x_m, m.y_m]]) for m in ships], 3
    )
    auv = _merge_track(
        [m.track for m in auvs]
        + [np.array([[m.t_s, m.x_m, m.y_m, m.psi_rad, m.u_mps, m.v_mps, m.r_rps]]) for m in auvs],
        7,
    )
    auv[:, 3] = np.unwrap(auv[:, 3])
    return Truth(ship=ship, auv=auv, depth_m=float(auvs[-1].depth_m))


def bearing_err_deg(e: NDArray[np.float64], e_true: NDArray[np.float64]) -> NDArray[np.float64]:
    """|bearing(e) - bearing(e_true)| in degrees, rows of (n, 2) body-frame vectors."""
    d = np.arctan2(e[:, 1], e[:, 0]) - np.arctan2(e_true[:, 1], e_true[:, 0])
    return np.degrees(np.abs(wrap_angle(d)))
