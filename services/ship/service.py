"""Ship service: the surface ship's truth, its beacon and its acoustic telemetry (adapter)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from services.ship.core import BezierPath, BezierPathConfig
from shared.config import require
from shared.protocol import BeaconParams, ShipState, ShipTelemetry
from shared.runtime import Outputs, RuntimeConfig, Service


@dataclass(frozen=True)
class ShipConfig:
    """Ship path, beacon tone (eq 1) and the telemetry packet's period and delay.

    ``telemetry_delay_s`` stands for the acoustic packet's air time plus its travel time (the
    range is a few metres, so travel is ~5 ms and the packet time dominates).
    """

    path: BezierPathConfig = field(default_factory=BezierPathConfig)
    beacon_freq_hz: float = 100.0
    beacon_amplitude: float = 1.0
    beacon_phase0_deg: float = 0.0
    beacon_period_s: float = 1.0
    telemetry_period_s: float = 1.0
    telemetry_delay_s: float = 0.25
    track_step_s: float = 0.005

    def __post_init__(self) -> None:
        require(self.beacon_freq_hz > 0, "beacon_freq_hz", "must be > 0")
        require(self.beacon_amplitude > 0, "beacon_amplitude", "must be > 0")
        require(self.beacon_period_s > 0, "beacon_period_s", "must be > 0")
        require(self.telemetry_period_s > 0, "telemetry_period_s", "must be > 0")
        require(self.telemetry_delay_s >= 0, "telemetry_delay_s", "must be >= 0")
        require(0 < self.track_step_s <= 0.05, "track_step_s", "must be in (0, 0.05] s")


class ShipService(Service[ShipConfig]):
    """Publishes ship truth with its track over the last period, the beacon and telemetry."""

    NAME = "ship"
    INPUTS = ()
    OUTPUTS = ("ship_truth", "beacon", "telemetry")
    CONFIG: ClassVar[type] = ShipConfig

    def __init__(self, cfg: ShipConfig, runtime: RuntimeConfig, out: Outputs) -> None:
        super().__init__(cfg, runtime, out)
        self.path = BezierPath(cfg.path)
        self.t_prev: float | None = None
        self.next_beacon_s = 0.0
        self.next_telemetry_s = 0.0
        self.pending: list[ShipTelemetry] = []

    def step(self, t_s: float, k: int) -> None:
        cfg = self.cfg
        t0 = t_s if self.t_prev is None else self.t_prev
        n = max(round((t_s - t0) / cfg.track_step_s), 0)
        times = np.linspace(t0, t_s, n + 1)
        states = self.path.states(times)
        s = states[-1]
        track = np.column_stack([times, states[:, 0], states[:, 1]])
        self.out.publish(
            "ship_truth",
            ShipState(
                seq=0,
                t_s=t_s,
                x_m=float(s[0]),
                y_m=float(s[1]),
                heading_rad=float(s[2]),
                vx_mps=float(s[3]),
                vy_mps=float(s[4]),
                yaw_rate_rps=float(s[6]),
                n_track=len(track),
                track=track,
            ),
        )
        if t_s >= self.next_beacon_s - 1e-9:
            self.out.publish(
                "beacon",
                BeaconParams(
                    seq=0,
                    t_s=t_s,
                    freq_hz=cfg.beacon_freq_hz,
                    amplitude=cfg.beacon_amplitude,
                    phase0_rad=math.radians(cfg.beacon_phase0_deg),
                ),
            )
            self.next_beacon_s += cfg.beacon_period_s
        if t_s >= self.next_telemetry_s - 1e-9:
            self.pending.append(
                ShipTelemetry(
                    seq=0,
                    t_s=t_s + cfg.telemetry_delay_s,
                    heading_rad=float(s[2]),
                    speed_mps=float(s[5]),
                    t_sent_s=t_s,
                )
            )
            self.next_telemetry_s += cfg.telemetry_period_s
        while self.pending and self.pending[0].t_s <= t_s + 1e-9:
            self.out.publish("telemetry", self.pending.pop(0))
        self.t_prev = t_s
