"""Plant service: the AUV vehicle (eqs 11-13) integrated at 5 ms under the held command."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from shared.config import require
from shared.geometry import wrap_angle
from shared.protocol import AuvState, Message, NavSensors, ThrustCommand
from shared.runtime import Outputs, RuntimeConfig, Service, new_trace
from shared.vehicle import VehicleParams, rk4_stepper


@dataclass(frozen=True)
class Impulse:
    """An external force/torque tau_w (eq 11) applied from ``t_s`` for ``duration_s``."""

    t_s: float = 30.0
    duration_s: float = 1.0
    tau_w: tuple[float, float, float] = (350.0, 350.0, 350.0)

    def __post_init__(self) -> None:
        require(self.t_s >= 0, "t_s", "must be >= 0")
        require(self.duration_s > 0, "duration_s", "must be > 0")


@dataclass(frozen=True)
class NavNoise:
    """Standard deviations of the onboard navigation sensors' white noise."""

    heading_std_deg: float = 0.0
    yaw_rate_std_rps: float = 0.0
    velocity_std_mps: float = 0.0
    depth_std_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("heading_std_deg", "yaw_rate_std_rps", "velocity_std_mps", "depth_std_m"):
            require(getattr(self, name) >= 0, name, "must be >= 0")


@dataclass(frozen=True)
class PlantConfig:
    """Initial pose (Section IV-B), depth, integrator step, true parameters, disturbances.

    ``params`` are the TRUE plant parameters; the controller keeps its own nominal copy, so
    a model-error scenario sets them apart (``mass_factor``/``damping_factor`` scale them).
    """

    start_x_m: float = 5.0
    start_y_m: float = -5.0
    start_yaw_deg: float = 0.0
    depth_m: float = 3.8
    dt_s: float = 0.005
    publish_period_s: float = 0.05
    params: VehicleParams = field(default_factory=VehicleParams)
    mass_factor: float = 1.0
    damping_factor: float = 1.0
    disturbances: tuple[Impulse, ...] = ()
    nav_noise: NavNoise = field(default_factory=NavNoise)

    def __post_init__(self) -> None:
        require(0 < self.depth_m < 1000, "depth_m", "must be in (0, 1000) m")
        require(0 < self.dt_s <= 0.05, "dt_s", "must be in (0, 0.05] s")
        require(self.publish_period_s >= self.dt_s, "publish_period_s", "must be >= dt_s")
        ratio = self.publish_period_s / self.dt_s
        require(abs(ratio - round(ratio)) < 1e-9, "publish_period_s", "must be a multiple of dt_s")
        require(self.mass_factor > 0, "mass_factor", "must be > 0")
        require(self.damping_factor >= 0, "damping_factor", "must be >= 0")

    @property
    def true_params(self) -> VehicleParams:
        return self.params.scaled(self.mass_factor, self.damping_factor)


def disturbance_at(t_s: float, impulses: tuple[Impulse, ...]) -> np.ndarray:
    """Sum of the impulses active at ``t_s`` (N, N, N m), shape (3,)."""
    tau_w = np.zeros(3)
    for imp in impulses:
        if imp.t_s <= t_s + 1e-12 < imp.t_s + imp.duration_s:
            tau_w += imp.tau_w
    return tau_w


class PlantService(Service[PlantConfig]):
    """Integrates the vehicle with the last thrust command; publishes truth and nav sensors."""

    NAME = "plant"
    INPUTS = ("thrust",)
    OUTPUTS = ("auv_truth", "nav")
    PREV_TICK = ("controller",)
    REALTIME_PERIOD_S = 0.005
    CONFIG: ClassVar[type] = PlantConfig

    def __init__(self, cfg: PlantConfig, runtime: RuntimeConfig, out: Outputs) -> None:
        super().__init__(cfg, runtime, out)
        self.params = cfg.true_params
        self.x = np.array(
            [cfg.start_x_m, cfg.start_y_m, math.radians(cfg.start_yaw_deg), 0.0, 0.0, 0.0]
        )
        # A plant restarted in a run (start_tick > 0) starts its integration at that tick,
        # from the start pose the launcher gives it (the last one recorded): integrating
        # from t = 0 would publish one track of every 5 ms sub-step since the start, a
        # message too big to decode that blocked the restarted process (issue 12).
        self.n_steps = round(runtime.start_tick * runtime.dt_s / cfg.dt_s)
        self.t_s = self.n_steps * cfg.dt_s
        self.tau = np.zeros(3)
        # Rows [t_s, *x] of the sub-steps since the last publication, as plain tuples.
        self.track: list[tuple[float, ...]] = [(self.t_s, *self.x.tolist())]
        self._rk4 = rk4_stepper(self.params)
        self.next_publish_s = self.t_s
        self.rng = np.random.default_rng([runtime.seed, 2])
        self.commands = 0
        self.trace = new_trace()  # (receive time, fix_seq) of each command, with HIL_TRACE

    def on_message(self, topic: str, msg: Message) -> None:
        assert isinstance(msg, ThrustCommand)
        if self.trace is not None:
            self.trace.append((time.monotonic(), msg.fix_seq))
        self.tau = msg.tau
        self.commands += 1

    def step(self, t_s: float, k: int) -> None:
        cfg = self.cfg
        # Integer step count from the start: no drift of the 5 ms grid over long runs.
        target = math.floor(t_s / cfg.dt_s + 1e-9)
        if self.n_steps < target:
            # rk4_step on plain floats (rk4_stepper: the same bits, a seventh of the cost).
            x = tuple(self.x.tolist())
            tau = self.tau.tolist()
            rk4, h, track = self._rk4, cfg.dt_s, self.track
            while self.n_steps < target:
                t1, t2, t3 = tau
                if cfg.disturbances:
                    w = disturbance_at(self.t_s, cfg.disturbances).tolist()
                    t1, t2, t3 = t1 + w[0], t2 + w[1], t3 + w[2]
                else:  # tau + zeros(3), as rk4_step(..., tau_w=zeros) adds it
                    t1, t2, t3 = t1 + 0.0, t2 + 0.0, t3 + 0.0
                x = rk4(x, t1, t2, t3, h)
                self.n_steps += 1
                self.t_s = self.n_steps * h
                track.append((self.t_s, *x))
            self.x = np.array(x)
        if self.t_s >= self.next_publish_s - 1e-9:
            self._publish()
            self.next_publish_s += cfg.publish_period_s

    def _publish(self) -> None:
        x, t = self.x, self.t_s
        track = np.array(self.track)
        self.track = [self.track[-1]]
        self.out.publish(
            "auv_truth",
            AuvState(
                seq=0,
                t_s=t,
                x_m=x[0],
                y_m=x[1],
                psi_rad=x[2],
                u_mps=x[3],
                v_mps=x[4],
                r_rps=x[5],
                depth_m=self.cfg.depth_m,
                n_track=len(track),
                track=track,
            ),
        )
        nn, g = self.cfg.nav_noise, self.rng.standard_normal(5)
        self.out.publish(
            "nav",
            NavSensors(
                seq=0,
                t_s=t,
                heading_rad=float(wrap_angle(x[2] + math.radians(nn.heading_std_deg) * g[0])),
                yaw_rate_rps=float(x[5] + nn.yaw_rate_std_rps * g[1]),
                u_mps=float(x[3] + nn.velocity_std_mps * g[2]),
                v_mps=float(x[4] + nn.velocity_std_mps * g[3]),
                depth_m=float(max(self.cfg.depth_m + nn.depth_std_m * g[4], 0.0)),
            ),
        )

    def status(self) -> dict[str, object]:
        out: dict[str, object] = {"commands": self.commands, "sim_t_s": self.t_s}
        if self.trace is not None:
            out["trace_rx"] = list(self.trace)
        return out
