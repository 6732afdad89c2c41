"""Acquisition service: the acoustic channel (eqs 1-4) and the 4-channel DAQ (adapter)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from services.acquisition.core import AcousticChannelConfig, BeaconParams, synthesize_buffer
from shared.protocol import (
    FLAG_CLIPPED,
    AcqBuffer,
    AuvState,
    Message,
    SampleType,
    ShipState,
)
from shared.protocol import BeaconParams as BeaconMsg
from shared.runtime import Outputs, RuntimeConfig, Service

_HISTORY_S = 0.5


@dataclass(frozen=True)
class AcquisitionConfig:
    """The acoustic channel and DAQ settings (sample rate, block size, noise, ADC)."""

    channel: AcousticChannelConfig = field(default_factory=AcousticChannelConfig)


class AcquisitionService(Service[AcquisitionConfig]):
    """Every period, synthesises the last window's 4 hydrophone signals from the two tracks."""

    NAME = "acquisition"
    INPUTS = ("ship_truth", "auv_truth", "beacon")
    OUTPUTS = ("buffer",)
    SAME_TICK = ("ship", "plant")
    CONFIG: ClassVar[type] = AcquisitionConfig

    def __init__(self, cfg: AcquisitionConfig, runtime: RuntimeConfig, out: Outputs) -> None:
        super().__init__(cfg, runtime, out)
        self.ship_rows: deque[np.ndarray] = deque()
        self.auv_rows: deque[np.ndarray] = deque()
        self.depth_m: float | None = None
        self.beacon: BeaconParams | None = None
        self.rng = np.random.default_rng([runtime.seed, 3])
        self.window_s = cfg.channel.n_samples / cfg.channel.fs_hz
        self.next_t0_s: float | None = None
        self.skipped: dict[str, int] = {"no_beacon": 0, "no_track": 0}

    def on_message(self, topic: str, msg: Message) -> None:
        if isinstance(msg, ShipState):
            self._append(self.ship_rows, msg.track, msg.t_s)
        elif isinstance(msg, AuvState):
            self._append(self.auv_rows, msg.track[:, :4], msg.t_s)
            self.depth_m = msg.depth_m
        elif isinstance(msg, BeaconMsg):
            self.beacon = BeaconParams(msg.freq_hz, msg.amplitude, msg.phase0_rad)

    @staticmethod
    def _append(rows: deque[np.ndarray], track: np.ndarray, t_s: float) -> None:
        for row in track:
            if not rows or row[0] > rows[-1][0]:
                rows.append(np.array(row))
        while rows and rows[0][0] < t_s - _HISTORY_S:
            rows.popleft()

    def step(self, t_s: float, k: int) -> None:
        # Windows tile time: [t0, t0 + T) then [t0 + T, ...), whatever the timer's jitter.
        if self.next_t0_s is None:
            self.next_t0_s = max(t_s - self.window_s, 0.0) if k != 0 else 0.0
            if k == 0 and self.runtime.clock == "lockstep":
                return  # no window has been observed yet at t = 0
        t0 = self.next_t0_s
        if t0 + self.window_s > t_s + 1e-9:
            return
        if self.beacon is None:
            self.skipped["no_beacon"] += 1
            return
        if len(self.ship_rows) < 1 or len(self.auv_rows) < 1 or self.depth_m is None:
            self.skipped["no_track"] += 1
            return
        buf = synthesize_buffer(
            t0,
            np.array(self.ship_rows),
            np.array(self.auv_rows),
            self.depth_m,
            self.beacon,
            self.cfg.channel,
            self.rng,
        )
        quantized = buf.samples.dtype == np.int16
        self.out.publish(
            "buffer",
            AcqBuffer(
                seq=0,
                t_s=t0 + self.window_s,
                t0_s=t0,
                fs_hz=buf.fs_hz,
                gain=buf.gain,
                n_channels=buf.samples.shape[0],
                n_samples=buf.samples.shape[1],
                sample_type=SampleType.INT16 if quantized else SampleType.FLOAT32,
                flags=FLAG_CLIPPED if buf.clipped else 0,
                samples=buf.samples,
            ),
        )
        self.next_t0_s = t0 + self.window_s
        # In realtime a late timer must not fall further behind: skip to the newest window.
        if self.next_t0_s + 2 * self.window_s <= t_s:
            self.next_t0_s = t_s - self.window_s

    def status(self) -> dict[str, object]:
        return {"skipped": dict(self.skipped)}
