"""Controller service: PD (eq 14) or adaptive MPC (eqs 15-17) on fixes and nav (adapter).

It sees only what a real AUV has: fixes, its own nav sensors and the ship's acoustic
telemetry; never a truth topic.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import ClassVar, Literal

import numpy as np

from services.controller.mpc import AdaptiveMPC, MPCConfig
from services.controller.pd import PDGains, pd_control, tau_clip
from shared.config import require
from shared.geometry import rotation_2d, wrap_angle
from shared.protocol import ControlMode, Fix, Message, NavSensors, ShipTelemetry, ThrustCommand
from shared.runtime import Outputs, RuntimeConfig, Service, new_trace
from shared.vehicle import VehicleParams


@dataclass(frozen=True)
class ControllerConfig:
    """Control law, its tuning, thrust limits, and the lost-fix watchdog.

    ``nominal`` is the controller's model of the vehicle (the plant may differ).
    ``watchdog_s``: with no valid fix for this long the controller goes SAFE: it brakes
    (tau = -Kv_safe nu) instead of holding a stale command, because a command computed from
    a position that is no longer known keeps pushing the vehicle in a direction that is no
    longer right; braking keeps it near where the ship was last seen, so the beacon stays in
    range when fixes return.

    ``mpc_feed_forward``: where the MPC takes the ship's velocity ``w`` (held over the horizon)
    from. ``"telemetry"`` (default): the ship's speed and heading from its acoustic telemetry
    packet, if not older than ``telemetry_max_age_s`` (else none). ``"smoother"``: the
    localizer's Kalman relative velocity plus the AUV's own velocity; this closes a positive
    feedback loop (the constant-velocity smoother lags the thrust-driven accelerations, so
    ``w`` contains the AUV's own recent velocity change and the MPC chases it: in the
    distributed loop the thrust cycles between its bounds at about 1 Hz and the smoother's gate
    drops 29 % of the fixes), kept only for comparison. ``"none"``: a stationary ship over
    the horizon (Section III-B), which leaves a steady lag behind a moving ship.
    """

    law: Literal["pd", "mpc"] = "pd"
    pd: PDGains = field(default_factory=PDGains)
    mpc: MPCConfig = field(default_factory=MPCConfig)
    nominal: VehicleParams = field(default_factory=VehicleParams)
    tau_max: tuple[float, float, float] = (1000.0, 1000.0, 500.0)
    watchdog_s: float = 0.5
    safe_kv: tuple[float, float, float] = (60.0, 100.0, 20.0)
    use_smoothed_velocity: bool = True
    mpc_feed_forward: Literal["telemetry", "smoother", "none"] = "telemetry"
    telemetry_max_age_s: float = 3.0

    def __post_init__(self) -> None:
        require(all(t > 0 for t in self.tau_max), "tau_max", "must be positive")
        require(self.watchdog_s > 0, "watchdog_s", "must be > 0")
        require(all(k >= 0 for k in self.safe_kv), "safe_kv", "must be >= 0")
        require(self.telemetry_max_age_s > 0, "telemetry_max_age_s", "must be > 0")


class ControllerService(Service[ControllerConfig]):
    """Computes the thrust command from each new fix; brakes when fixes stop coming."""

    NAME = "controller"
    INPUTS = ("fix", "nav", "telemetry")
    OUTPUTS = ("thrust",)
    SAME_TICK = ("localizer", "plant", "ship")
    REALTIME_TRIGGER = "fix"
    REALTIME_IDLE_S = 0.05  # in realtime the watchdog must run when fixes stop coming
    CONFIG: ClassVar[type] = ControllerConfig

    def __init__(self, cfg: ControllerConfig, runtime: RuntimeConfig, out: Outputs) -> None:
        super().__init__(cfg, runtime, out)
        self.fix: Fix | None = None
        self.new_fix = False
        self.nav: NavSensors | None = None
        self.heading_ref_rad: float | None = None
        self.ship_telemetry: ShipTelemetry | None = None
        self.last_valid_t_s: float | None = None
        self.safe = False
        self.mpc = AdaptiveMPC(cfg.mpc, cfg.nominal) if cfg.law == "mpc" else None
        self.counts = {"commands": 0, "watchdog_trips": 0, "mpc_failures": 0, "safe_steps": 0}
        # With HIL_TRACE: (monotonic s, buffer seq) of each fix taken in and command published.
        self.trace_rx, self.trace_pub = new_trace(), new_trace()

    def on_message(self, topic: str, msg: Message) -> None:
        if isinstance(msg, Fix):
            if self.trace_rx is not None:
                self.trace_rx.append((time.monotonic(), msg.buffer_seq))
            self.fix, self.new_fix = msg, True
        elif isinstance(msg, NavSensors):
            self.nav = msg
        elif isinstance(msg, ShipTelemetry):
            self.heading_ref_rad = msg.heading_rad
            self.ship_telemetry = msg

    def step(self, t_s: float, k: int) -> None:
        nav, fix = self.nav, self.fix
        if nav is None:
            return
        if self.new_fix and fix is not None and fix.valid:
            self.new_fix = False
            self.last_valid_t_s = t_s
            if self.safe:
                self.safe = False
            self._command(fix, nav, t_s)
            return
        self.new_fix = False
        since = self.last_valid_t_s
        if since is not None and t_s - since >= self.cfg.watchdog_s - 1e-9:
            if not self.safe:
                self.safe = True
                self.counts["watchdog_trips"] += 1
            nu = np.array([nav.u_mps, nav.v_mps, nav.yaw_rate_rps])
            tau = tau_clip(-np.asarray(self.cfg.safe_kv) * nu, self.cfg.tau_max)
            self.counts["safe_steps"] += 1
            self._publish(tau, ControlMode.SAFE, 0 if fix is None else fix.buffer_seq, t_s)

    def _command(self, fix: Fix, nav: NavSensors, t_s: float) -> None:
        psi = nav.heading_rad
        psi_ref = psi if self.heading_ref_rad is None else self.heading_ref_rad
        yaw_err = float(wrap_angle(psi_ref - psi))
        e_b = np.array([fix.e_x_m, fix.e_y_m])
        nu = np.array([nav.u_mps, nav.v_mps, nav.yaw_rate_rps])
        rot = rotation_2d(psi)
        # Relative velocity of the ship w.r.t. the AUV, world-aligned: from the smoother when
        # it has one; otherwise assume the ship still over the period (Section III-B).
        if fix.smoothed and self.cfg.use_smoothed_velocity:
            v_rel_w = np.array([fix.vx_w_mps, fix.vy_w_mps])
        else:
            v_rel_w = -(rot @ nu[:2])
        if self.mpc is not None:
            eta_err_w = np.array([*(rot @ e_b), yaw_err])
            feed = None
            tel = self.ship_telemetry
            if self.cfg.mpc_feed_forward == "telemetry":
                if tel is not None and t_s - tel.t_sent_s <= self.cfg.telemetry_max_age_s:
                    h = tel.heading_rad
                    v_ship_w = tel.speed_mps * np.array([np.cos(h), np.sin(h)])
                    feed = np.array([*(v_ship_w - rot @ nu[:2]), -nu[2]])
            elif (
                self.cfg.mpc_feed_forward == "smoother"
                and fix.smoothed
                and self.cfg.use_smoothed_velocity
            ):
                feed = np.array([*v_rel_w, -nu[2]])
            res = self.mpc.step(eta_err_w, nu, psi, feed)
            mode = ControlMode.MPC if res.ok else ControlMode.MPC_FALLBACK
            if not res.ok:
                self.counts["mpc_failures"] += 1
            self._publish(res.tau, mode, fix.buffer_seq, t_s)
            return
        eta_err = np.array([e_b[0], e_b[1], yaw_err])
        nu_err = np.array([*(rot.T @ v_rel_w), -nu[2]])
        tau = tau_clip(pd_control(eta_err, nu_err, self.cfg.pd), self.cfg.tau_max)
        self._publish(tau, ControlMode.PD, fix.buffer_seq, t_s)

    def _publish(self, tau: np.ndarray, mode: ControlMode, fix_seq: int, t_s: float) -> None:
        if not np.all(np.isfinite(tau)):
            tau = np.zeros(3)
        self.counts["commands"] += 1
        self.out.publish(
            "thrust",
            ThrustCommand(
                seq=0,
                t_s=t_s,
                fix_seq=fix_seq,
                mode=int(mode),
                tau_surge_n=float(tau[0]),
                tau_sway_n=float(tau[1]),
                tau_yaw_nm=float(tau[2]),
            ),
        )
        if self.trace_pub is not None:
            self.trace_pub.append((time.monotonic(), fix_seq))

    def status(self) -> dict[str, object]:
        extra: dict[str, object] = dict(self.counts)
        if self.trace_rx is not None and self.trace_pub is not None:
            extra["trace_rx"], extra["trace_pub"] = list(self.trace_rx), list(self.trace_pub)
        if self.mpc is not None:
            extra["mpc_setups"] = self.mpc.setup_count
        return extra
