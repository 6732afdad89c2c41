"""Acquisition service: the acoustic channel (eqs 1-4) and the 4-channel DAQ (adapter)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import ClassVar, Literal

import numpy as np

from services.acquisition.core import AcousticChannelConfig, BeaconParams, synthesize_buffer
from services.acquisition.wav import WavSource, load_wav
from shared.config import require
from shared.protocol import (
    FLAG_CLIPPED,
    AcqBuffer,
    AuvState,
    Message,
    SampleType,
    ShipState,
)
from shared.protocol import BeaconParams as BeaconMsg
from shared.runtime import Outputs, RuntimeConfig, Service, new_trace

_HISTORY_S = 0.5


@dataclass(frozen=True)
class AcquisitionConfig:
    """The acoustic channel and DAQ settings (sample rate, block size, noise, ADC).

    ``source``: ``synth`` synthesises the channel (eqs 1-4) from the truth tracks; ``wav``
    plays the multichannel WAV file ``wav_path`` instead (one channel per hydrophone, any
    sample rate, resampled to ``channel.fs_hz``; samples times ``wav_gain``; the file's first
    sample is t = 0; ``wav_loop`` starts it again at its end). See ``services/acquisition/wav.py``.

    ``realtime_lag_s``: in realtime, the device publishes the window ``[t_k - T, t_k)`` this
    long after ``t_k``, so that the ship's and the plant's states at ``t_k`` (published at
    ``t_k``) have arrived and the window is made from truth rather than extrapolated; it also
    moves the sense-to-actuate chain off the instant at which ship and plant publish
    (docs/performance.md). A real DAQ has no such lag; the emulated one adds it to the
    command's delay. Lockstep ignores it.
    """

    channel: AcousticChannelConfig = field(default_factory=AcousticChannelConfig)
    source: Literal["synth", "wav"] = "synth"
    wav_path: str = ""
    wav_gain: float = 1.0
    wav_loop: bool = False
    realtime_lag_s: float = 0.005

    def __post_init__(self) -> None:
        require(
            math.isfinite(self.realtime_lag_s) and 0.0 <= self.realtime_lag_s < 0.05,
            "realtime_lag_s",
            "must be in [0, 0.05) s",
        )
        require(self.source != "wav" or bool(self.wav_path), "wav_path", "needed with source wav")
        require(math.isfinite(self.wav_gain) and self.wav_gain > 0, "wav_gain", "must be > 0")


class AcquisitionService(Service[AcquisitionConfig]):
    """Every period, synthesises the last window's 4 hydrophone signals from the two tracks."""

    NAME = "acquisition"
    INPUTS = ("ship_truth", "auv_truth", "beacon")
    OUTPUTS = ("buffer",)
    SAME_TICK = ("ship", "plant")
    CONFIG: ClassVar[type] = AcquisitionConfig

    def __init__(self, cfg: AcquisitionConfig, runtime: RuntimeConfig, out: Outputs) -> None:
        super().__init__(cfg, runtime, out)
        # Track history, rows [t_s, ...] strictly increasing in time (last _HISTORY_S seconds).
        self.ship_rows: np.ndarray = np.zeros((0, 3))
        self.auv_rows: np.ndarray = np.zeros((0, 4))
        self.depth_m: float | None = None
        self.beacon: BeaconParams | None = None
        self.rng = np.random.default_rng([runtime.seed, 3])
        self.window_s = cfg.channel.n_samples / cfg.channel.fs_hz
        self.next_t0_s: float | None = None
        self.trace = new_trace()  # (publish time, seq) of each buffer, with HIL_TRACE
        self.skipped: dict[str, int] = {"no_beacon": 0, "no_track": 0, "wav_ended": 0}
        self.extrapolated: dict[str, float] = {"buffers": 0, "max_ms": 0.0}
        self.wav: WavSource | None = None
        if cfg.source == "wav":  # a missing or wrong file stops start-up, naming the file
            ch = cfg.channel
            samples = load_wav(cfg.wav_path, len(ch.hydrophones_m), ch.fs_hz, cfg.wav_gain)
            self.wav = WavSource(samples, ch.fs_hz, ch.n_samples, cfg.wav_loop)

    def on_message(self, topic: str, msg: Message) -> None:
        if isinstance(msg, ShipState):
            self.ship_rows = self._append(self.ship_rows, msg.track, msg.t_s)
        elif isinstance(msg, AuvState):
            self.auv_rows = self._append(self.auv_rows, msg.track[:, :4], msg.t_s)
            self.depth_m = msg.depth_m
        elif isinstance(msg, BeaconMsg):
            self.beacon = BeaconParams(msg.freq_hz, msg.amplitude, msg.phase0_rad)

    @staticmethod
    def _append(rows: np.ndarray, track: np.ndarray, t_s: float) -> np.ndarray:
        """``rows`` with the rows of ``track`` that are newer than every row before them (in
        order), less the rows older than ``t_s - _HISTORY_S``; a new array (inputs untouched).

        Array form of appending row by row when newer than the last kept row: a row is newer
        than the last kept one exactly when it is newer than the running maximum of the times
        before it (a row that was not kept is not newer than that maximum)."""
        t = track[:, 0]
        last = rows[-1, 0] if len(rows) else -math.inf
        before = np.maximum.accumulate(np.concatenate(([last], t)))[:-1]
        out = np.concatenate((rows, track[t > before]))
        return out[np.searchsorted(out[:, 0], t_s - _HISTORY_S, side="left") :]

    def step(self, t_s: float, k: int) -> None:
        # Windows tile time: [t0, t0 + T) then [t0 + T, ...), whatever the timer's jitter.
        if self.next_t0_s is None:
            self.next_t0_s = max(t_s - self.window_s, 0.0) if k != 0 else 0.0
            if k == 0 and self.runtime.clock == "lockstep":
                return  # no window has been observed yet at t = 0
        t0 = self.next_t0_s
        if t0 + self.window_s > t_s + 1e-9:
            return
        if self.wav is not None:
            wav_buf = self.wav.buffer(t0)
            if wav_buf is None:
                self.skipped["wav_ended"] += 1
                return
            buf = wav_buf
        elif self.beacon is None:
            self.skipped["no_beacon"] += 1
            return
        elif len(self.ship_rows) < 1 or len(self.auv_rows) < 1 or self.depth_m is None:
            self.skipped["no_track"] += 1
            return
        else:
            # How far the window outruns the truth it is made from (held at its last value
            # beyond it, synthesize_buffer): in realtime the timer's lag (realtime_lag_s) lets
            # the states of the window's end arrive first; in lockstep the rule makes it zero.
            behind_s = t0 + self.window_s - min(self.ship_rows[-1, 0], self.auv_rows[-1, 0])
            if behind_s > 1e-9:
                self.extrapolated["buffers"] += 1
                self.extrapolated["max_ms"] = max(self.extrapolated["max_ms"], behind_s * 1e3)
            buf = synthesize_buffer(
                t0,
                self.ship_rows,
                self.auv_rows,
                self.depth_m,
                self.beacon,
                self.cfg.channel,
                self.rng,
            )
        quantized = buf.samples.dtype == np.int16
        t_pub = time.monotonic()
        sent = self.out.publish(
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
        if self.trace is not None:
            self.trace.append((t_pub, sent.seq))
        self.next_t0_s = t0 + self.window_s
        # In realtime a late timer must not fall further behind: skip to the newest window.
        if self.next_t0_s + 2 * self.window_s <= t_s:
            self.next_t0_s = t_s - self.window_s

    def realtime_phase_s(self) -> float:
        return self.cfg.realtime_lag_s

    def status(self) -> dict[str, object]:
        out: dict[str, object] = {
            "skipped": dict(self.skipped),
            "extrapolated": dict(self.extrapolated),
        }
        if self.trace is not None:
            out["trace_pub"] = list(self.trace)
        return out
