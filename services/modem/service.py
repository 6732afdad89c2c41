"""Optical modem service: link budget (eqs 5-10), connectivity cone, data delivery (adapter)."""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field, replace
from typing import ClassVar

from services.modem.core import (
    OpticalLinkConfig,
    link_budget,
    resolved_background_radiance,
    root_gap_per_s,
)
from services.modem.offload import OffloadConfig, OffloadSender
from services.modem.slots import MediumSlots, owned_fraction
from shared.config import require
from shared.protocol import AuvState, DataChunk, FrameAck, LinkStatus, Message, ShipState
from shared.runtime import Outputs, RuntimeConfig, Service

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ModemConfig:
    """Optical link parameters (Table I) and the modem's transmit queue limit.

    Data offered on ``modem/tx`` is queued (up to ``queue_limit_bytes``; beyond it a chunk is
    refused and counted, never silently lost) and delivered on ``modem/rx`` while the link is
    up, at the link's bit rate.

    ``slots`` places the vehicle in a fleet sharing the ship's one optical receiver
    (:mod:`services.modem.slots`, set per vehicle by the harness): with ``count > 1`` the
    modem transmits only in its own optical turns, so bits, plain data and offload frames
    accrue only for owned time, while the link budget in ``modem/link`` is unchanged.
    """

    optical: OpticalLinkConfig = field(default_factory=OpticalLinkConfig)
    queue_limit_bytes: int = 64 << 20
    # Set from the scenario's top-level `offload` section (hil.harness.scenario.service_config).
    offload: OffloadConfig = field(default_factory=OffloadConfig)
    slots: MediumSlots = field(default_factory=MediumSlots)

    def __post_init__(self) -> None:
        require(self.queue_limit_bytes > 0, "queue_limit_bytes", "must be > 0")


class ModemService(Service[ModemConfig]):
    """Publishes the optical link status each period and forwards data while the link is up."""

    NAME = "modem"
    INPUTS = ("ship_truth", "auv_truth", "data_tx", "ack")
    OUTPUTS = ("link", "data_rx", "frames", "transfer")
    SAME_TICK = ("ship", "plant")
    PREV_TICK = ("ship_modem",)  # its acks of tick k-1
    REALTIME_TRIGGER = "auv_truth"
    CONFIG: ClassVar[type] = ModemConfig

    def __init__(self, cfg: ModemConfig, runtime: RuntimeConfig, out: Outputs) -> None:
        super().__init__(cfg, runtime, out)
        # L_bg resolved once: with it left to None every link budget re-ran the calibration's
        # cache lookup (a config copy and its validation), a third of the modem's step.
        self.optical = replace(
            cfg.optical, background_radiance=resolved_background_radiance(cfg.optical)
        )
        self.ship: ShipState | None = None
        self.auv: AuvState | None = None
        self.t_prev_s: float | None = None
        self.bits = 0.0
        self.credit_bits = 0.0
        self.queue: deque[DataChunk] = deque()
        self.queued_bytes = 0
        self.counts = {"chunks_in": 0, "chunks_out": 0, "chunks_refused": 0}
        if cfg.slots.count > 1:  # a fleet's turns; one vehicle's status stays as it was
            self.counts.update(periods_owned=0, periods_quiet=0)
        # The offload's ARQ sender; rebuilt from its journal when this process is a restart.
        self.offload = (
            OffloadSender(cfg.offload, runtime.seed, cfg.slots) if cfg.offload.enabled else None
        )
        for note in self.offload.journal_notes if self.offload is not None else ():
            log.warning("modem: send journal: %s", note)

    def on_message(self, topic: str, msg: Message) -> None:
        if isinstance(msg, ShipState):
            self.ship = msg
        elif isinstance(msg, AuvState):
            self.auv = msg
        elif isinstance(msg, FrameAck):
            if self.offload is not None:
                self.offload.on_ack(msg)
        elif isinstance(msg, DataChunk):
            if self.queued_bytes + msg.n_bytes > self.cfg.queue_limit_bytes:
                self.counts["chunks_refused"] += 1
                return
            self.queue.append(msg)
            self.queued_bytes += msg.n_bytes
            self.counts["chunks_in"] += 1

    def step(self, t_s: float, k: int) -> None:
        ship, auv = self.ship, self.auv
        if ship is None or auv is None:
            return
        link = link_budget((ship.x_m, ship.y_m), (auv.x_m, auv.y_m), auv.depth_m, self.optical)
        dt = 0.0 if self.t_prev_s is None else max(t_s - self.t_prev_s, 0.0)
        self.t_prev_s = t_s
        period_s = dt or self.runtime.dt_s
        # One vehicle: the medium is its own, and the code path is exactly the one before
        # fleets (the behaviour digests pin it); in a fleet, its share of the period.
        owned = 1.0 if self.cfg.slots.count == 1 else self._owned(t_s, period_s)
        # Bits delivered over the period that ends now, at the rate seen at its end.
        if link.link_up:
            air_s = dt if owned >= 1.0 else dt * owned
            self.bits += link.bitrate_bps * air_s
            self.credit_bits += link.bitrate_bps * air_s
            if owned > 0.0:  # chunks leave only in the vehicle's own turns
                self._deliver(t_s)
        else:
            self.credit_bits = 0.0
        if self.offload is not None:
            gap = float(root_gap_per_s(link.p_r_w, self.optical))
            for topic, msg in self.offload.step(t_s, k, period_s, gap, owned=owned):
                self.out.publish(topic, msg)
        self.out.publish(
            "link",
            LinkStatus(
                seq=0,
                t_s=t_s,
                d_m=link.d_m,
                psi_rad=link.psi_rad,
                p_r_w=link.p_r_w,
                bitrate_bps=link.bitrate_bps,
                bits_delivered=self.bits,
                in_cone=int(link.in_cone),
                link_up=int(link.link_up),
            ),
        )

    def _owned(self, t_s: float, period_s: float) -> float:
        """Fraction of the period ``(t_s - period_s, t_s]`` that is this vehicle's optical
        turn at the ship's receiver; counts the periods it sends in and those it keeps quiet.
        """
        owned = owned_fraction(t_s - period_s, t_s, self.cfg.slots)
        self.counts["periods_owned" if owned > 0.0 else "periods_quiet"] += 1
        return owned

    def _deliver(self, t_s: float) -> None:
        while self.queue and self.queue[0].n_bytes * 8 <= self.credit_bits:
            chunk = self.queue.popleft()
            self.credit_bits -= chunk.n_bytes * 8
            self.queued_bytes -= chunk.n_bytes
            self.out.publish("data_rx", chunk.replace(t_s=t_s))
            self.counts["chunks_out"] += 1
        if not self.queue:
            self.credit_bits = 0.0

    def status(self) -> dict[str, object]:
        st: dict[str, object] = {
            **self.counts,
            "queued_bytes": self.queued_bytes,
            "bits_delivered": self.bits,
        }
        if self.offload is not None:
            st["offload"] = self.offload.status()
        return st
