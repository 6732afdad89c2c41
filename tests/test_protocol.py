"""Wire protocol: a round trip for every message, every rejection path, and the doc in sync."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from shared import protocol as P  # noqa: N812 (short name used throughout)
from shared.names import SERVICES
from shared.protocol_doc import generated

RNG = np.random.default_rng(7)


def samples() -> dict[type[P.Message], P.Message]:
    """One valid, non-trivial instance of every message type."""
    track3 = RNG.normal(size=(11, 3))
    track7 = RNG.normal(size=(11, 7))
    return {
        P.ClockTick: P.ClockTick(seq=5, t_s=0.25, tick=5, dt_s=0.05),
        P.Done: P.Done(
            seq=5, t_s=0.25, tick=5, n_topics=2,
            topic_ids=np.array([2, 3], np.uint32), put_counts=np.array([6, 1], np.uint32),
        ),
        P.ShipState: P.ShipState(
            seq=1, t_s=1.0, x_m=1.5, y_m=-2.0, heading_rad=0.3, vx_mps=0.4, vy_mps=0.1,
            yaw_rate_rps=0.01, n_track=11, track=track3,
        ),
        P.BeaconParams: P.BeaconParams(seq=1, t_s=0.0, freq_hz=100.0, amplitude=2.0,
                                       phase0_rad=0.5),
        P.ShipTelemetry: P.ShipTelemetry(seq=2, t_s=1.25, heading_rad=-1.0, speed_mps=0.5,
                                         t_sent_s=1.0),
        P.AuvState: P.AuvState(
            seq=3, t_s=0.05, x_m=5.0, y_m=-5.0, psi_rad=0.2, u_mps=0.3, v_mps=-0.1, r_rps=0.02,
            depth_m=3.8, n_track=11, track=track7,
        ),
        P.NavSensors: P.NavSensors(seq=3, t_s=0.05, heading_rad=0.2, yaw_rate_rps=0.01,
                                   u_mps=0.3, v_mps=0.0, depth_m=3.8),
        P.AcqBuffer: P.AcqBuffer(
            seq=9, t_s=0.5, t0_s=0.45, fs_hz=1e4, gain=32767.0, n_channels=4, n_samples=500,
            sample_type=P.SampleType.INT16, flags=P.FLAG_CLIPPED,
            samples=RNG.integers(-3000, 3000, size=(4, 500)).astype(np.int16),
        ),
        P.Fix: P.Fix(
            seq=9, t_s=0.475, buffer_seq=9, valid=1, reason=0, smoothed=1, alpha_rad=1.0,
            beta_rad=2.0, snr_db=30.0, range_m=6.0, e_x_m=-3.0, e_y_m=4.0, cov_xx=0.01,
            cov_xy=0.001, cov_yy=0.02, vx_w_mps=0.1, vy_w_mps=-0.2, heading_rad=0.3,
        ),
        P.ThrustCommand: P.ThrustCommand(seq=9, t_s=0.5, fix_seq=9, mode=P.ControlMode.MPC,
                                         tau_surge_n=-100.0, tau_sway_n=250.0, tau_yaw_nm=3.5),
        P.LinkStatus: P.LinkStatus(seq=1, t_s=0.5, d_m=4.0, psi_rad=0.3, p_r_w=1e-7,
                                   bitrate_bps=5e8, bits_delivered=1e9, in_cone=1, link_up=1),
        P.DataChunk: P.DataChunk(seq=1, t_s=0.5, chunk_id=7, n_bytes=5, data=b"hello"),
    }


def test_every_message_type_has_a_sample() -> None:
    assert set(samples()) == set(P.MESSAGE_TYPES.values())


@pytest.mark.parametrize("cls", list(P.MESSAGE_TYPES.values()), ids=lambda c: c.__name__)
def test_round_trip(cls: type[P.Message]) -> None:
    msg = samples()[cls]
    wire = msg.encode()
    back = P.decode(wire, cls)
    assert back == msg
    assert back.encode() == wire
    assert wire[:2] == b"AH" and wire[2] == P.PROTOCOL_VERSION and wire[3] == cls.TYPE_ID


def test_float_buffer_round_trip() -> None:
    x = RNG.normal(size=(4, 500)).astype(np.float32)
    msg = P.AcqBuffer(seq=1, t_s=0.05, samples=x, sample_type=P.SampleType.FLOAT32)
    back = P.decode(msg.encode(), P.AcqBuffer)
    assert back.samples.dtype == np.float32
    np.testing.assert_array_equal(back.samples, x)


def test_header_layout_is_documented_layout() -> None:
    wire = P.ClockTick(seq=0x01020304, t_s=1.5, tick=7, dt_s=0.05).encode()
    magic, version, tid, seq, t_s = struct.unpack_from("<2sBBId", wire, 0)
    assert (magic, version, tid, seq, t_s) == (b"AH", 1, 1, 0x01020304, 1.5)
    assert struct.unpack_from("<Qd", wire, 16) == (7, 0.05)
    assert len(wire) == 32


@pytest.mark.parametrize("cls", list(P.MESSAGE_TYPES.values()), ids=lambda c: c.__name__)
def test_truncated_and_extended_are_rejected(cls: type[P.Message]) -> None:
    wire = samples()[cls].encode()
    for cut in (0, 1, 15, 16, len(wire) - 1):
        with pytest.raises(P.DecodeError, match=r"truncated|needs|got"):
            P.decode(wire[:cut], cls)
    with pytest.raises(P.DecodeError, match=r"trailing|needs|got"):
        P.decode(wire + b"\x00", cls)


def test_bad_magic_version_type() -> None:
    wire = bytearray(samples()[P.Fix].encode())
    bad = bytearray(wire)
    bad[0] = ord("X")
    with pytest.raises(P.DecodeError, match="magic"):
        P.decode(bytes(bad))
    bad = bytearray(wire)
    bad[2] = 2
    with pytest.raises(P.DecodeError, match="version 2"):
        P.decode(bytes(bad))
    bad = bytearray(wire)
    bad[3] = 200
    with pytest.raises(P.DecodeError, match="unknown message type 200"):
        P.decode(bytes(bad))
    with pytest.raises(P.DecodeError, match="where AcqBuffer was expected"):
        P.decode(bytes(wire), P.AcqBuffer)


def _set_f64(wire: bytes, offset: int, value: float) -> bytes:
    b = bytearray(wire)
    struct.pack_into("<d", b, offset, value)
    return bytes(b)


def test_nan_and_inf_are_rejected_everywhere() -> None:
    fix = samples()[P.Fix].encode()
    for off in (8, 23, 55, 111):  # header t_s, alpha, e_x, heading
        for v in (math.nan, math.inf):
            with pytest.raises(P.DecodeError, match="not finite"):
                P.decode(_set_f64(fix, off, v), P.Fix)
    ship = samples()[P.ShipState].encode()
    with pytest.raises(P.DecodeError, match="track contains non-finite"):
        P.decode(_set_f64(ship, len(ship) - 8, math.nan), P.ShipState)
    buf = P.AcqBuffer(seq=1, t_s=0.05, samples=np.full((4, 500), np.nan, np.float32))
    with pytest.raises(P.DecodeError, match="non-finite"):
        P.decode(buf.encode(), P.AcqBuffer)


def test_wrong_shape_is_rejected() -> None:
    msg = samples()[P.AcqBuffer]
    wire = bytearray(msg.encode())
    struct.pack_into("<H", wire, 42, 499)  # n_samples says 499, payload holds 500
    with pytest.raises(P.DecodeError, match="4x499 int16 needs 3992 sample bytes, got 4000"):
        P.decode(bytes(wire), P.AcqBuffer)
    struct.pack_into("<HB", wire, 42, 500, 9)  # unknown sample type
    with pytest.raises(P.DecodeError, match="unknown sample_type 9"):
        P.decode(bytes(wire), P.AcqBuffer)
    ship = bytearray(samples()[P.ShipState].encode())
    struct.pack_into("<H", ship, 64, 2000)
    with pytest.raises(P.DecodeError, match="n_track=2000 exceeds"):
        P.decode(bytes(ship), P.ShipState)


def test_out_of_range_values_are_rejected() -> None:
    cases = [
        (samples()[P.Fix].replace(valid=2), "valid=2"),
        (samples()[P.Fix].replace(reason=42), "reason=42"),
        (samples()[P.Fix].replace(alpha_rad=4.0), "alpha_rad"),
        (samples()[P.ThrustCommand].replace(mode=9), "mode=9"),
        (samples()[P.ThrustCommand].replace(tau_surge_n=1e7), "tau_surge_n"),
        (samples()[P.AuvState].replace(depth_m=-1.0), "depth_m"),
        (samples()[P.NavSensors].replace(u_mps=80.0), "speed"),
        (samples()[P.AcqBuffer].replace(fs_hz=0.5), "fs_hz"),
        (samples()[P.AcqBuffer].replace(gain=-1.0), "gain"),
        (samples()[P.LinkStatus].replace(bitrate_bps=-1.0), "non-negative"),
        (samples()[P.BeaconParams].replace(freq_hz=1e6), "freq_hz"),
    ]
    for msg, text in cases:
        with pytest.raises(P.DecodeError, match=text):
            P.decode(msg.encode())


def test_topic_table_is_consistent() -> None:
    ids = [t.id for t in P.TOPICS.values()]
    assert len(set(ids)) == len(ids)
    keys = [t.suffix for t in P.TOPICS.values()]
    assert len(set(keys)) == len(keys)
    assert {t.publisher for t in P.TOPICS.values()} - {"clock", "app"} == set(SERVICES)
    assert P.TOPICS["buffer"].key("hil", "auv1") == "hil/auv1/acq/buffer"


def test_protocol_doc_matches_code() -> None:
    doc = (Path(__file__).parents[1] / "docs" / "protocol.md").read_text(encoding="utf-8")
    begin = "<!-- BEGIN GENERATED: python -m shared.protocol_doc -->\n"
    end = "<!-- END GENERATED -->"
    assert begin in doc and end in doc
    section = doc.split(begin, 1)[1].split(end, 1)[0]
    assert section == generated(), "docs/protocol.md is stale: regenerate its tables"


def test_fix_reason_codes_match_the_localizer() -> None:
    """The wire's reason codes and the localizer core's enum are the same numbering."""
    from services.localizer.core import FixReason

    assert {m.name: m.value for m in FixReason} == {m.name: m.value for m in P.FixReasonCode}
