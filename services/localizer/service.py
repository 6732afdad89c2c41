"""Localizer service: Algorithm 1 on each buffer, optional Kalman smoothing (adapter)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from services.localizer.core import LocalizerConfig, localize, window_mid_time_s
from services.localizer.kalman import KalmanConfig, KalmanResult, KalmanState, RelativeKalman
from shared.config import require
from shared.geometry import rotation_2d
from shared.protocol import AcqBuffer, Fix, FixReasonCode, Message, NavSensors
from shared.runtime import Outputs, RuntimeConfig, Service, new_trace


@dataclass(frozen=True)
class LocalizerServiceConfig:
    """Algorithm 1 settings, the smoother, and how old or disordered a buffer may be."""

    core: LocalizerConfig = field(default_factory=LocalizerConfig)
    smoothing: bool = True
    kalman: KalmanConfig = field(default_factory=KalmanConfig)
    max_buffer_age_s: float = 0.5

    def __post_init__(self) -> None:
        require(self.max_buffer_age_s > 0, "max_buffer_age_s", "must be > 0")


class LocalizerService(Service[LocalizerServiceConfig]):
    """Turns acquisition buffers into relative-position fixes; sees no truth topic."""

    NAME = "localizer"
    INPUTS = ("buffer", "nav")
    OUTPUTS = ("fix",)
    SAME_TICK = ("acquisition", "plant")
    REALTIME_TRIGGER = "buffer"
    CONFIG: ClassVar[type] = LocalizerServiceConfig

    def __init__(self, cfg: LocalizerServiceConfig, runtime: RuntimeConfig, out: Outputs) -> None:
        super().__init__(cfg, runtime, out)
        self.pending: list[AcqBuffer] = []
        self.nav: NavSensors | None = None
        self.last_seq = 0
        self.last_t_s = -np.inf
        self.kf = RelativeKalman(cfg.kalman) if cfg.smoothing else None
        self.counts = {"fixes": 0, "valid": 0, "stale": 0, "out_of_order": 0, "gated": 0}
        # With HIL_TRACE: (monotonic s, buffer seq) of each buffer taken in and fix published.
        self.trace_rx, self.trace_pub = new_trace(), new_trace()

    def unusable(self, topic: str, msg: Message) -> str | None:
        """A buffer Algorithm 1 cannot use: not the 4 hydrophones of eqs (18)-(21), another
        sampling rate than configured, or not one control period of samples."""
        if isinstance(msg, AcqBuffer):
            n_expected = round(self.runtime.dt_s * self.cfg.core.fs_hz)
            if (
                msg.n_channels != 4
                or abs(msg.fs_hz - self.cfg.core.fs_hz) > 1e-6 * self.cfg.core.fs_hz
                or msg.n_samples != n_expected
            ):
                return "unusable"
        return None

    def on_message(self, topic: str, msg: Message) -> None:
        if isinstance(msg, NavSensors):
            self.nav = msg
        elif isinstance(msg, AcqBuffer):
            if self.trace_rx is not None:
                self.trace_rx.append((time.monotonic(), msg.seq))
            if msg.seq <= self.last_seq or msg.t_s <= self.last_t_s:
                self.counts["out_of_order"] += 1
                return
            self.pending.append(msg)

    def step(self, t_s: float, k: int) -> None:
        pending, self.pending = self.pending, []
        for buf in pending:
            if buf.t_s < t_s - self.cfg.max_buffer_age_s:
                self.counts["stale"] += 1
                continue
            # Checked again here: two buffers that came in the same period in the wrong order
            # both passed on_message (last_seq moves only when a buffer is processed).
            if buf.seq <= self.last_seq or buf.t_s <= self.last_t_s:
                self.counts["out_of_order"] += 1
                continue
            self._process(buf)

    def _process(self, buf: AcqBuffer) -> None:
        self.last_seq, self.last_t_s = buf.seq, buf.t_s
        if self.nav is None:
            return  # depth and heading are needed for eq (21) and the world rotation
        nav = self.nav
        fix = localize(buf.samples, nav.depth_m, self.cfg.core, buf.gain, clipped=buf.clipped)
        t_mid = window_mid_time_s(buf.t0_s, buf.n_samples, buf.fs_hz)
        e_b, cov = fix.e_b_m, fix.cov_e_m2
        reason = int(fix.reason)
        valid = fix.valid
        vel_w = np.zeros(2)
        smoothed = 0
        if self.kf is not None:
            rot = rotation_2d(nav.heading_rad)
            res: KalmanResult | KalmanState | None
            if valid:
                res = self.kf.update(t_mid, rot @ e_b, rot @ cov @ rot.T)
                if not res.accepted:
                    self.counts["gated"] += 1
                    valid, reason = False, int(FixReasonCode.GATED)
            else:
                res = self.kf.predict_to(t_mid)
            if res is not None and self.kf.initialized:
                e_b = rot.T @ res.x[:2]
                cov = rot.T @ res.P[:2, :2] @ rot
                vel_w = res.x[2:4]
                smoothed = 1
        self.counts["fixes"] += 1
        self.counts["valid"] += int(valid)
        self.out.publish(
            "fix",
            Fix(
                seq=0,
                t_s=t_mid,
                buffer_seq=buf.seq,
                valid=int(valid),
                reason=reason,
                smoothed=smoothed,
                alpha_rad=fix.alpha_rad,
                beta_rad=fix.beta_rad,
                snr_db=fix.snr_db,
                range_m=fix.range_m,
                e_x_m=float(e_b[0]),
                e_y_m=float(e_b[1]),
                cov_xx=float(cov[0, 0]),
                cov_xy=float(cov[0, 1]),
                cov_yy=float(cov[1, 1]),
                vx_w_mps=float(vel_w[0]),
                vy_w_mps=float(vel_w[1]),
                heading_rad=nav.heading_rad,
            ),
        )
        if self.trace_pub is not None:
            self.trace_pub.append((time.monotonic(), buf.seq))

    def status(self) -> dict[str, object]:
        out: dict[str, object] = dict(self.counts)
        if self.trace_rx is not None and self.trace_pub is not None:
            out["trace_rx"], out["trace_pub"] = list(self.trace_rx), list(self.trace_pub)
        return out
