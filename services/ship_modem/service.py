"""The ship's optical modem: ARQ receiver of the data offload, acks on the return channel
(adapter over :class:`services.modem.arq.ArqReceiver`)."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from services.modem.arq import (
    ArqReceiver,
    DirSink,
    FrameIn,
    JournalScan,
    MemorySink,
    OutputSink,
)
from services.modem.offload import OffloadConfig, ack_message
from shared.protocol import FRAME_FLAG_PAYLOAD, Message, OpticalFrames, TransferInfo
from shared.runtime import Outputs, RuntimeConfig, Service

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ShipModemConfig:
    """The ship modem's settings: the scenario's ``offload`` section (shared with the AUV's)."""

    offload: OffloadConfig = field(default_factory=OffloadConfig)


class ShipModemService(Service[ShipModemConfig]):
    """Takes frames and manifests off the optical link, journals and delivers them in order
    exactly once, verifies each transfer's SHA-256 and acknowledges on the return channel
    (acoustic: every ``ack_interval_s``; optical: every period)."""

    NAME = "ship_modem"
    INPUTS = ("frames", "transfer")
    OUTPUTS = ("ack",)
    SAME_TICK = ("modem",)
    CONFIG: ClassVar[type] = ShipModemConfig

    def __init__(self, cfg: ShipModemConfig, runtime: RuntimeConfig, out: Outputs) -> None:
        super().__init__(cfg, runtime, out)
        oc = cfg.offload
        self.rx: ArqReceiver | None = None
        self.journal_notes: list[str] = []
        if oc.enabled:
            sink: OutputSink = (
                DirSink(Path(oc.journal_dir) / "received", oc.fsync)
                if oc.journal_dir
                else MemorySink()
            )
            journal = oc.journal("ship_modem")
            self.rx = ArqReceiver(journal, sink, oc.max_ranges)
            scan: JournalScan | None = getattr(journal, "scan", None)
            notes = [scan.describe()] if scan is not None and scan.describe() else []
            self.journal_notes = notes + self.rx.replay_notes
            for note in self.journal_notes:
                log.warning("ship_modem: receive journal: %s", note)
        self.t_ack = -math.inf
        self.counts = {"acks_sent": 0, "frame_messages": 0}

    def on_message(self, topic: str, msg: Message) -> None:
        rx = self.rx
        if rx is None:
            return
        t_off = self.cfg.offload.time_offset_s  # the journals' clock (OffloadConfig)
        if isinstance(msg, OpticalFrames):
            self.counts["frame_messages"] += 1
            off = 0
            for (tid, idx, n, flags), dig, ta in zip(
                msg.frames.tolist(), msg.digest.tolist(), msg.t_avail_s.tolist(), strict=True
            ):
                data = None
                if flags & FRAME_FLAG_PAYLOAD:
                    data = msg.payload[off : off + n]
                    off += n
                rx.on_frame(FrameIn(tid, idx, n, dig, ta, data), msg.t_s + t_off, deliver=False)
            rx.deliver_all(msg.t_s + t_off)
        elif isinstance(msg, TransferInfo):
            rx.on_manifest(
                msg.transfer_id, msg.kind, bool(msg.closed), msg.frame_bytes, msg.size_bytes,
                msg.seed, msg.t_open_s, msg.sha256, msg.t_s + t_off,
            )

    def step(self, t_s: float, k: int) -> None:
        rx = self.rx
        if rx is None:
            return
        oc = self.cfg.offload
        due = oc.return_channel == "optical" or t_s - self.t_ack >= oc.ack_interval_s - 1e-9
        if not due or not rx.transfers:
            rx.flush()
            return
        self.t_ack = t_s
        self.out.publish("ack", ack_message(rx.ack(), t_s))  # ack() makes the journal durable
        self.counts["acks_sent"] += 1

    def status(self) -> dict[str, object]:
        if self.rx is None:
            return {"offload": None}
        return {
            "offload": {
                **self.rx.counts, **self.counts, "journal_notes": list(self.journal_notes)
            }
        }
