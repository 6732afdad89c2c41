"""The media a fleet of AUVs shares around one ship (services/modem/slots.py): the slot
schedule, and the two modem services driven in-process (no Zenoh, no processes, no sleeps).

Optical TDMA at the ship's single receiver, acks taking turns on the one acoustic return
(``../shared/DESIGN.md``, "Third wave: a fleet"); with one vehicle every output is the one of
before fleets.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import numpy as np
import pytest

from services.modem.core import link_budget
from services.modem.offload import OffloadConfig, OffloadSender, retransmission_timeout_s
from services.modem.service import ModemConfig, ModemService
from services.modem.slots import (
    MediumSlots,
    acoustic_ack_period_s,
    acoustic_ack_slot,
    owned_fraction,
    owns_optical,
)
from services.ship_modem.service import ShipModemConfig, ShipModemService
from shared.config import ConfigError, from_mapping
from shared.protocol import (
    AuvState,
    DataChunk,
    FrameAck,
    LinkStatus,
    Message,
    OpticalFrames,
    ShipState,
    TransferInfo,
    decode,
)
from shared.runtime import RuntimeConfig

DT = 0.05  # the lockstep period, s
DEPTH_M = 3.8


class _Out:
    """Outputs that keep what was published, in order."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, Message]] = []

    def publish(self, topic: str, msg: Message) -> Message:
        self.sent.append((topic, msg))
        return msg


def _slot_of_period(k: int, count: int, slot_s: float = 0.5) -> int:
    """The vehicle owning the period ((k-1) dt, k dt], by integer arithmetic on the grid."""
    per_slot = round(slot_s / DT)
    return ((k - 1) // per_slot) % count


# -- the schedule ---------------------------------------------------------------------------


@pytest.mark.parametrize("count", [1, 2, 3, 4, 7])
def test_at_every_instant_exactly_one_vehicle_owns_the_receiver(count: int) -> None:
    rng = np.random.default_rng(11)
    grid = [k * DT for k in range(-50, 2000)]
    drifted = list(np.cumsum(np.full(2000, DT)))  # float drift of a summed clock
    times = [*grid, *drifted, *rng.uniform(-30.0, 300.0, 2000).tolist()]
    for t in times:
        owners = [i for i in range(count) if owns_optical(t, MediumSlots(count, i))]
        assert len(owners) == 1, (t, owners)


@pytest.mark.parametrize("count", [1, 2, 3, 5])
def test_the_fractions_of_a_period_add_up_to_one(count: int) -> None:
    rng = np.random.default_rng(12)
    for t0, span in zip(rng.uniform(-10, 100, 300), rng.uniform(0.001, 7.0, 300), strict=True):
        fr = [owned_fraction(t0, t0 + span, MediumSlots(count, i)) for i in range(count)]
        assert all(0.0 <= f <= 1.0 for f in fr)
        assert sum(fr) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize(("count", "slot_s"), [(2, 0.5), (4, 0.5), (3, 0.3), (5, 1.25)])
def test_over_long_windows_each_vehicle_owns_one_in_count(count: int, slot_s: float) -> None:
    for i in range(count):
        s = MediumSlots(count, i, slot_s)
        assert owned_fraction(0.0, 1000 * count * slot_s, s) == pytest.approx(1 / count)
        # Not whole cycles: within one cycle's worth of the window.
        t0, t1 = 0.137, 0.137 + 997.3
        assert abs(owned_fraction(t0, t1, s) - 1 / count) <= count * slot_s / (t1 - t0)


def test_lockstep_periods_are_wholly_owned_or_not_on_the_grid() -> None:
    """0.5 s slots on the 0.05 s grid: a period is all or nothing, even where ``k * 0.05``
    is not exact in float (``30 * 0.05 = 1.5000000000000002``), and the owner changes every
    ten periods."""
    for count in (2, 3, 4):
        for i in range(count):
            s = MediumSlots(count, i)
            t_prev = 0.0
            for k in range(1, 2400):
                for t0, t1 in ((k * DT - DT, k * DT), (t_prev, t_prev + DT)):
                    f = owned_fraction(t0, t1, s)
                    assert f in (0.0, 1.0), (count, i, k, f)
                    assert (f == 1.0) == (_slot_of_period(k, count) == i), (count, i, k)
                t_prev += DT  # the clock as a running sum drifts off the grid
    s = MediumSlots(2, 1)
    assert not owns_optical(0.5 - 1e-6, s) and owns_optical(0.5, s)
    assert owns_optical(30 * DT - 1e-12, MediumSlots(2, 1))  # snapped onto 1.5 (slot 3)
    assert owned_fraction(0.45, 0.5, s) == 0.0 and owned_fraction(0.5, 0.55, s) == 1.0
    assert owned_fraction(0.4, 0.6, s) == pytest.approx(0.5)  # a period across a boundary
    assert owned_fraction(0.5, 0.5, s) == 0.0  # an empty period


def test_one_vehicle_owns_everything() -> None:
    s = MediumSlots()
    assert (s.count, s.index, s.optical_slot_s) == (1, 0, 0.5)
    for t in (-3.2, 0.0, 0.49, 0.5, 17.123):
        assert owns_optical(t, s) and owned_fraction(t - DT, t, s) == 1.0
        assert acoustic_ack_slot(t, 1.0, s) == math.floor(t)
    assert acoustic_ack_period_s(1.0, s) == 1.0


def test_acoustic_slots_take_turns() -> None:
    s = MediumSlots(3, 1)
    assert acoustic_ack_period_s(1.0, s) == 3.0
    mine = [k * DT for k in range(400) if acoustic_ack_slot(k * DT, 1.0, s) is not None]
    starts = sorted({math.floor(t + 1e-9) for t in mine})
    assert starts == list(range(1, 20, 3))  # phase 1 s, period 3 s
    assert acoustic_ack_slot(4.0, 1.0, s) == 4 and acoustic_ack_slot(3.95, 1.0, s) is None


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"count": 0}, "count"),
        ({"count": 2, "index": 2}, "index"),
        ({"count": 2, "index": -1}, "index"),
        ({"optical_slot_s": 0.0}, "optical_slot_s"),
        ({"optical_slot_s": math.nan}, "optical_slot_s"),
    ],
)
def test_medium_slots_validation_names_the_field(kwargs: dict[str, float], field: str) -> None:
    with pytest.raises(ValueError, match=f"^{field}: must be"):
        MediumSlots(**kwargs)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=rf"slots(: |\.){field}: must be"):
        from_mapping(ModemConfig, {"slots": kwargs}, "fleet.yaml")
    with pytest.raises(ConfigError, match=rf"slots(: |\.){field}: must be"):
        from_mapping(ShipModemConfig, {"slots": kwargs}, "fleet.yaml")


# -- the AUV modem ---------------------------------------------------------------------------


def _run_modem(
    cfg: ModemConfig,
    duration_s: float = 20.0,
    x_m: Callable[[float], float] = lambda _t: 0.5,
    chunk_bytes: int = 0,
    seed: int = 3,
) -> tuple[ModemService, list[tuple[str, Message]]]:
    """The modem alone, stepped over ``duration_s`` with the ship at the origin and the AUV
    at ``(x_m(t), 0)``, 3.8 m down; a chunk of ``chunk_bytes`` offered every 0.25 s."""
    out = _Out()
    svc = ModemService(cfg, RuntimeConfig(seed=seed), out)  # type: ignore[arg-type]
    for k in range(round(duration_s / DT) + 1):
        t = k * DT
        svc.on_message("ship_truth", ShipState(seq=k + 1, t_s=t))
        svc.on_message("auv_truth", AuvState(seq=k + 1, t_s=t, x_m=x_m(t), depth_m=DEPTH_M))
        if chunk_bytes and k % 5 == 0:
            svc.on_message("data_tx", DataChunk(seq=k + 1, t_s=t, chunk_id=k, n_bytes=chunk_bytes))
        svc.step(t, k)
    return svc, out.sent


def _links(sent: list[tuple[str, Message]]) -> list[LinkStatus]:
    return [m for n, m in sent if n == "link" and isinstance(m, LinkStatus)]


def _crossing(t: float) -> float:
    return -3.0 + 0.3 * t  # in and out of the cone (radius 2.19 m at 3.8 m) over 20 s


OFFLOAD = OffloadConfig(enabled=True, rate_bps=0.0, total_bytes=2_000_000, transfer_bytes=1_000_000)


def test_one_vehicle_gives_the_outputs_of_before_fleets() -> None:
    """count == 1 takes the one-vehicle path whatever its other fields: every published byte
    and the status are the default config's, and the bits are the link budget's integral."""
    base = ModemConfig(offload=OFFLOAD)
    lone = ModemConfig(offload=OFFLOAD, slots=MediumSlots(count=1, index=0, optical_slot_s=0.3))
    a_svc, a = _run_modem(base, x_m=_crossing, chunk_bytes=3_000_000)
    b_svc, b = _run_modem(lone, x_m=_crossing, chunk_bytes=3_000_000)
    assert [(n, m.encode()) for n, m in a] == [(n, m.encode()) for n, m in b]
    assert a_svc.status() == b_svc.status()
    assert "periods_owned" not in a_svc.status()
    assert {n for n, _m in a} == {"link", "data_rx", "frames", "transfer"}
    bits, links = 0.0, _links(a)
    for prev, cur in itertools.pairwise(links):
        lb = link_budget((0.0, 0.0), (_crossing(cur.t_s), 0.0), DEPTH_M, a_svc.optical)
        if lb.link_up:
            bits += lb.bitrate_bps * (cur.t_s - prev.t_s)
        assert cur.bits_delivered == bits
    assert bits > 0 and any(not m.link_up for m in links)


def test_four_vehicles_each_carry_a_quarter_of_the_bits() -> None:
    """20 s in the cone at a fixed geometry: the link budget is the same for all, the bits
    of each of four are about a quarter (exactly so over whole cycles), and the four add up
    to what one alone delivers."""
    _svc, lone = _run_modem(ModemConfig())
    one = _links(lone)
    fleet = [_links(_run_modem(ModemConfig(slots=MediumSlots(4, i)))[1]) for i in range(4)]
    physical = ("t_s", "d_m", "psi_rad", "p_r_w", "bitrate_bps", "in_cone", "link_up")
    for links in fleet:
        for m, r in zip(links, one, strict=True):
            assert all(getattr(m, f) == getattr(r, f) for f in physical)
    total = one[-1].bits_delivered
    assert total > 0 and all(m.link_up for m in one)
    shares = [links[-1].bits_delivered / total for links in fleet]
    assert shares == pytest.approx([0.25] * 4, rel=0.01)
    assert sum(links[-1].bits_delivered for links in fleet) == pytest.approx(total, rel=1e-12)
    # Bits grow only in the vehicle's own periods.
    for i, links in enumerate(fleet):
        for k in range(1, len(links)):
            grew = links[k].bits_delivered > links[k - 1].bits_delivered
            assert grew == (_slot_of_period(k, 4) == i), (i, k)


def test_plain_data_leaves_only_in_owned_turns() -> None:
    """96 Mbit/s offered against a quarter of 524 Mbit/s: everything leaves, but only in the
    vehicle's own turns, on credit earned in them (26 Mbit per owned period, 24 a chunk)."""
    slots = MediumSlots(4, 2)
    _one, lone = _run_modem(ModemConfig(), chunk_bytes=3_000_000)
    svc, sent = _run_modem(ModemConfig(slots=slots), chunk_bytes=3_000_000)
    rx = [m for n, m in sent if n == "data_rx"]
    assert rx and all(_slot_of_period(round(m.t_s / DT), 4) == 2 for m in rx)
    assert len({m.t_s for m in rx}) < len({m.t_s for n, m in lone if n == "data_rx"})
    assert svc.counts["chunks_refused"] == 0
    assert svc.counts["chunks_out"] + len(svc.queue) == svc.counts["chunks_in"] == 81
    assert 8 * 3_000_000 * svc.counts["chunks_out"] <= _links(sent)[-1].bits_delivered
    st = svc.status()
    # Ticks 1..400 are 40 slots, ten of them this vehicle's; tick 0's period (-0.05, 0] is
    # the last slot of the cycle before (vehicle 3's).
    assert st["periods_owned"] == 100 and st["periods_quiet"] == 301


def test_offload_frames_and_manifests_only_in_owned_slots() -> None:
    slots = MediumSlots(4, 1)
    _svc, sent = _run_modem(ModemConfig(offload=OFFLOAD, slots=slots))
    optical = [m for n, m in sent if n in ("frames", "transfer")]
    assert any(isinstance(m, OpticalFrames) for m in optical)
    assert any(isinstance(m, TransferInfo) for m in optical)
    for m in optical:
        k = round(m.t_s / DT)
        assert _slot_of_period(k, 4) == 1, (type(m).__name__, m.t_s)
        assert owned_fraction(m.t_s - DT, m.t_s, slots) == 1.0


def test_a_part_owned_period_gets_the_frame_slots_of_its_owned_time() -> None:
    cfg = OffloadConfig(enabled=True, rate_bps=0.0, total_bytes=50_000_000, frame_bytes=10_000)
    whole, half = OffloadSender(cfg, seed=1), OffloadSender(cfg, seed=1)
    gap = 3e4  # a good link: the line rate is the fastest
    n_whole = sum(
        isinstance(m, OpticalFrames) and m.n_frames for _t, m in whole.step(0.05, 1, DT, gap)
    )
    n_half = sum(
        isinstance(m, OpticalFrames) and m.n_frames
        for _t, m in half.step(0.05, 1, DT, gap, owned=0.5)
    )
    assert n_whole > 0 and abs(n_half - n_whole / 2) <= 1
    assert half.step(0.10, 2, DT, gap, owned=0.0) == []
    assert half.credit_bits == 0.0  # a frame does not straddle two turns


def test_the_retransmission_timeout_waits_for_the_vehicles_ack_turn() -> None:
    acoustic = OffloadConfig(enabled=True)
    assert retransmission_timeout_s(acoustic, MediumSlots()) == acoustic.retransmission_timeout_s
    assert retransmission_timeout_s(acoustic, MediumSlots()) == 1.0 + 0.5 + 1.0
    assert retransmission_timeout_s(acoustic, MediumSlots(4, 3)) == 4 * 1.0 + 0.5 + 1.0
    assert OffloadSender(acoustic, 1, MediumSlots(4, 3)).tx.rto_s == 5.5
    assert OffloadSender(acoustic, 1).tx.rto_s == 2.5
    fixed = OffloadConfig(enabled=True, rto_s=0.7)
    assert retransmission_timeout_s(fixed, MediumSlots(4, 0)) == 0.7
    optical = OffloadConfig(enabled=True, return_channel="optical")
    assert retransmission_timeout_s(optical, MediumSlots(4, 0)) == 0.5


# -- the ship modem and the whole link -------------------------------------------------------


def _ship(slots: MediumSlots, cfg: OffloadConfig = OFFLOAD) -> tuple[ShipModemService, _Out]:
    out = _Out()
    cfg_s = ShipModemConfig(offload=cfg, slots=slots)
    return ShipModemService(cfg_s, RuntimeConfig(seed=3), out), out  # type: ignore[arg-type]


def test_the_ship_drops_frames_sent_outside_the_vehicles_slot() -> None:
    """A device that ignores the schedule sends all the time: the ship's receiver hears it
    only in its vehicle's turn (vehicle 0 of 2) and counts the rest."""
    rogue = OffloadSender(OFFLOAD, seed=3)  # count 1: it knows nothing of the fleet
    ship, _out = _ship(MediumSlots(2, 0))
    off = on = off_manifests = 0
    for k in range(1, 201):
        t = k * DT
        for topic, msg in rogue.step(t, k, DT, root_gap=3e4):
            mine = _slot_of_period(k, 2) == 0
            if isinstance(msg, OpticalFrames):
                on, off = (on + msg.n_frames, off) if mine else (on, off + msg.n_frames)
            else:
                off_manifests += not mine
            ship.on_message(topic, msg)
        ship.step(t, k)
    assert off > 0 and on > 0
    st = ship.status()["offload"]
    assert isinstance(st, dict)
    assert st["frames_off_slot"] == off and st["manifests_off_slot"] == off_manifests
    assert st["frames_accepted"] + st["duplicates_suppressed"] + st["frames_unknown"] == on


def test_one_vehicle_ship_modem_is_as_before() -> None:
    runs = []
    for slots in (MediumSlots(), MediumSlots(1, 0, 0.2)):
        snd = OffloadSender(OFFLOAD, seed=3)
        ship, out = _ship(slots)
        for k in range(1, 201):
            for topic, msg in snd.step(k * DT, k, DT, root_gap=3e4):
                ship.on_message(topic, msg)
            ship.step(k * DT, k)
        runs.append(([(n, m.encode()) for n, m in out.sent], ship.status()))
    assert runs[0] == runs[1] and runs[0][0]
    assert "frames_off_slot" not in runs[0][1]["offload"]  # type: ignore[operator]
    acks = [decode(wire, FrameAck).t_s for _n, wire in runs[0][0]]
    assert np.allclose(np.diff(acks), 1.0)  # an ack a second, as before fleets


def _fleet_vehicle(
    slots: MediumSlots, duration_s: float, cfg: OffloadConfig = OFFLOAD
) -> tuple[ModemService, ShipModemService, list[FrameAck], list[tuple[float, float]]]:
    """One vehicle's modem and its ship modem instance in lockstep (acks one period late,
    as PREV_TICK), AUV fixed in the cone: the acks and, per ack, (made, due at the AUV)."""
    out_m = _Out()
    modem = ModemService(ModemConfig(offload=cfg, slots=slots), RuntimeConfig(seed=3), out_m)  # type: ignore[arg-type]
    ship, out_s = _ship(slots, cfg)
    acks: list[FrameAck] = []
    arrivals: list[tuple[float, float]] = []
    for k in range(round(duration_s / DT) + 1):
        t = k * DT
        fresh = [m for _n, m in out_s.sent if isinstance(m, FrameAck)]
        out_s.sent.clear()
        for ack in fresh:
            modem.on_message("ack", ack)
        modem.on_message("ship_truth", ShipState(seq=k + 1, t_s=t))
        modem.on_message("auv_truth", AuvState(seq=k + 1, t_s=t, x_m=0.5, depth_m=DEPTH_M))
        modem.step(t, k)
        assert modem.offload is not None
        arrivals += [(a.t_s, due) for ack in fresh for due, a in modem.offload.acks if a is ack]
        for topic, msg in out_m.sent:
            if topic in ("frames", "transfer"):
                ship.on_message(topic, msg)
        out_m.sent.clear()
        ship.step(t, k)
        acks += [m for _n, m in out_s.sent if isinstance(m, FrameAck)]
    return modem, ship, acks, arrivals


@pytest.mark.parametrize(("count", "index"), [(3, 1), (4, 0), (4, 3), (2, 1)])
def test_acks_come_at_the_vehicles_phase_every_count_intervals(count: int, index: int) -> None:
    _modem, _ship_svc, acks, arrivals = _fleet_vehicle(MediumSlots(count, index), 20.0)
    times = [a.t_s for a in acks]
    assert len(times) >= 3
    assert np.allclose(np.diff(times), count * 1.0)
    assert all(round(t) % count == index and abs(t - round(t)) < 1e-9 for t in times)
    # The acoustic delay is unchanged: each reaches the AUV 0.5 s after the ship made it.
    assert arrivals and all(due == pytest.approx(made + 0.5) for made, due in arrivals)


def test_four_vehicles_each_offload_everything_in_their_turns() -> None:
    """Four vehicles, each with its own modem and ship modem instance: every transfer is
    verified, nothing is lost, duplicated or heard off its slot."""
    for i in range(4):
        modem, ship, acks, _arr = _fleet_vehicle(MediumSlots(4, i), 30.0)
        st = ship.status()["offload"]
        assert isinstance(st, dict)
        assert st["transfers_verified"] == 2, (i, st)
        assert st["delivered_bytes"] == OFFLOAD.total_bytes
        assert st["frames_off_slot"] == 0 and st["manifests_off_slot"] == 0
        assert st["frames_corrupt"] == 0
        snd = modem.status()["offload"]
        assert isinstance(snd, dict)
        assert snd["transfers_verified_acked"] == 2 and snd["storage_bytes"] == 0
        assert acks
