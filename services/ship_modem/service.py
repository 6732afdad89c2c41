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
from services.modem.slots import MediumSlots, acoustic_ack_slot, owned_fraction
from shared.protocol import FRAME_FLAG_PAYLOAD, Message, OpticalFrames, TransferInfo
from shared.runtime import Outputs, RuntimeConfig, Service

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ShipModemConfig:
    """The ship modem's settings: the scenario's ``offload`` section (shared with the AUV's)
    and, in a fleet, the slots of the vehicle whose link this instance receives.

    Attributes
    ----------
    offload : OffloadConfig
        The offload section.
    slots : MediumSlots
        The vehicle's place in the fleet's slot schedule (:mod:`services.modem.slots`, set per
        vehicle by the harness). With ``count > 1`` this instance hears the ship's one optical
        receiver only in the vehicle's optical turns, and its acoustic acks go in the
        vehicle's turns of the ship's one acoustic transmitter.
    """

    offload: OffloadConfig = field(default_factory=OffloadConfig)
    slots: MediumSlots = field(default_factory=MediumSlots)


class ShipModemService(Service[ShipModemConfig]):
    """Takes frames and manifests off the optical link, journals and delivers them in order
    exactly once, verifies each transfer's SHA-256 and acknowledges on the return channel
    (acoustic: every ``ack_interval_s``, in a fleet of ``count`` once every
    ``count * ack_interval_s`` in the vehicle's turn; optical: every period)."""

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
        self.ack_slot: int | None = None  # fleet: the last of the vehicle's acoustic slots seen
        self.counts = {"acks_sent": 0, "frame_messages": 0}
        if cfg.slots.count > 1:  # a fleet's turns; one vehicle's status stays as it was
            self.counts.update(frames_off_slot=0, manifests_off_slot=0)

    def _heard(self, t_s: float) -> bool:
        """Whether an optical message stamped ``t_s`` came in this vehicle's turn.

        The period ``(t_s - dt_s, t_s]`` it was sent in must be (partly) the vehicle's
        optical slot: outside it the ship's one receiver is another vehicle's, and does not
        hear this one (only a device that ignores the schedule sends then). Always True for
        one vehicle.
        """
        slots = self.cfg.slots
        return slots.count == 1 or owned_fraction(t_s - self.runtime.dt_s, t_s, slots) > 0.0

    def on_message(self, topic: str, msg: Message) -> None:
        rx = self.rx
        if rx is None:
            return
        t_off = self.cfg.offload.time_offset_s  # the journals' clock (OffloadConfig)
        if isinstance(msg, OpticalFrames):
            self.counts["frame_messages"] += 1
            if not self._heard(msg.t_s):
                self.counts["frames_off_slot"] += int(msg.n_frames)
                return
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
            if not self._heard(msg.t_s):  # manifests cross the same optical link
                self.counts["manifests_off_slot"] += 1
                return
            rx.on_manifest(
                msg.transfer_id, msg.kind, bool(msg.closed), msg.frame_bytes, msg.size_bytes,
                msg.seed, msg.t_open_s, msg.sha256, msg.t_s + t_off,
            )  # fmt: skip

    def step(self, t_s: float, k: int) -> None:
        rx = self.rx
        if rx is None:
            return
        oc = self.cfg.offload
        if oc.return_channel == "acoustic" and self.cfg.slots.count > 1:
            due = self._ack_turn(t_s)
        else:  # one vehicle (or the optical return): the path from before fleets, unchanged
            due = oc.return_channel == "optical" or t_s - self.t_ack >= oc.ack_interval_s - 1e-9
        if not due or not rx.transfers:
            rx.flush()
            return
        self.t_ack = t_s
        self.out.publish("ack", ack_message(rx.ack(), t_s))  # ack() makes the journal durable
        self.counts["acks_sent"] += 1

    def _ack_turn(self, t_s: float) -> bool:
        """Whether this step opens one of the vehicle's slots on the shared acoustic return.

        The ship's one acoustic transmitter sends one ack packet per ``ack_interval_s``
        slot, round-robin over the fleet (``../shared/DESIGN.md``, "Third wave"): this
        vehicle's ack goes at the first step of each slot ``j`` with ``j % count == index``
        (period ``count * ack_interval_s``, phase ``index * ack_interval_s``); a slot with
        nothing to acknowledge at its start passes. The delay (``ack_delay_s``) is applied
        at the AUV as ever.
        """
        j = acoustic_ack_slot(t_s, self.cfg.offload.ack_interval_s, self.cfg.slots)
        if j is None or j == self.ack_slot:
            return False
        self.ack_slot = j
        return True

    def status(self) -> dict[str, object]:
        if self.rx is None:
            return {"offload": None}
        return {
            "offload": {
                **self.rx.counts, **self.counts, "journal_notes": list(self.journal_notes)
            }
        }
