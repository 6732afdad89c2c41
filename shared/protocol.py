"""Wire protocol: topics, message schemas and the binary encoding, in one place.

Every message is ``HEADER | BODY`` in little-endian byte order (see ``docs/protocol.md``):

=======  ======  =====================================================
offset   type    field
=======  ======  =====================================================
0        u8[2]   magic ``b"AH"`` (0x41 0x48)
2        u8      protocol version (:data:`PROTOCOL_VERSION`)
3        u8      message type id (``TYPE_ID`` of the class below)
4        u32     seq: per-publisher, per-topic sequence number
8        f64     t_s: simulated time the message refers to, seconds
16       ...     body: the fixed fields of the type, then its arrays
=======  ======  =====================================================

A message class declares its fixed fields as ``(name, struct code)`` pairs and its arrays as
``(name, dtype, shape)`` where a shape item that is a string names a fixed field holding that
dimension. :func:`decode` validates everything it reads (magic, version, type, length, shapes,
finite floats, ranges in ``validate``) and raises :class:`DecodeError` with one reason.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, ClassVar, TypeVar

import numpy as np
import numpy.typing as npt

PROTOCOL_VERSION = 1
MAGIC = b"AH"
HEADER = struct.Struct("<2sBBId")
HEADER_SIZE = HEADER.size  # 16
MAX_TRACK = 1000
MAX_CHANNELS = 16
MAX_SAMPLES = 65535
MAX_CHUNK_BYTES = 1 << 20

M = TypeVar("M", bound="Message")


class DecodeError(ValueError):
    """A payload is not a valid message; the text says why."""


@dataclass(frozen=True)
class Message:
    """Base of every wire message: header fields ``seq`` and ``t_s`` plus a typed body."""

    TYPE_ID: ClassVar[int] = 0
    FIELDS: ClassVar[tuple[tuple[str, str], ...]] = ()
    ARRAYS: ClassVar[tuple[tuple[str, str, tuple[str | int, ...]], ...]] = ()
    _BODY: ClassVar[struct.Struct]

    seq: int
    t_s: float

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls._BODY = struct.Struct("<" + "".join(code for _, code in cls.FIELDS))

    def validate(self) -> None:
        """Raise :class:`DecodeError` when a value is out of its documented range."""

    def encode(self) -> bytes:
        """Serialise to the wire format (header, fixed fields, arrays)."""
        head = HEADER.pack(MAGIC, PROTOCOL_VERSION, self.TYPE_ID, self.seq & 0xFFFFFFFF, self.t_s)
        values = []
        for name, code in self.FIELDS:
            v = getattr(self, name)
            values.append(int(v) if code in "BHIQbhiq?" else v)
        parts = [head, self._BODY.pack(*values)]
        for name, dtype, _shape in self.ARRAYS:
            parts.append(np.ascontiguousarray(getattr(self, name), dtype=dtype).tobytes())
        return b"".join(parts)

    def replace(self: M, **changes: Any) -> M:
        """Copy with some fields changed (e.g. ``seq`` set by the publisher)."""
        return dataclasses.replace(self, **changes)

    def with_seq(self: M, seq: int) -> M:
        """Copy with ``seq`` set: ``replace(seq=seq)`` for the publisher's hot path, without
        re-running ``__init__`` on every field (a quarter of the cost; values are shared, as
        with ``replace``)."""
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        new.__dict__["seq"] = seq
        return new


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise DecodeError(f"field {name} is not finite ({value!r})")


def _in(name: str, value: float, lo: float, hi: float) -> None:
    if not lo <= value <= hi:
        raise DecodeError(f"field {name}={value!r} out of range [{lo}, {hi}]")


def _array_eq(a: Any, b: Any) -> bool:
    return bool(np.array_equal(a, b))


# ---------------------------------------------------------------------------------------------
# Clock


@dataclass(frozen=True)
class ClockTick(Message):
    """Lockstep clock: start tick ``tick`` at simulated time ``t_s``; period ``dt_s``."""

    TYPE_ID = 1
    FIELDS = (("tick", "Q"), ("dt_s", "d"))
    tick: int = 0
    dt_s: float = 0.05

    def validate(self) -> None:
        _in("dt_s", self.dt_s, 1e-6, 10.0)


@dataclass(frozen=True, eq=False)
class Done(Message):
    """A service finished tick ``tick``; ``put_counts[i]`` messages had been put on the wire on
    topic ``topic_ids[i]`` since it started (cumulative).

    Zenoh does not order samples of different keys against each other at a subscriber, so a
    receiver does not take "done" to mean "everything before it has arrived": it waits until
    it has taken in as many messages of each topic as the producer says it put.
    """

    TYPE_ID = 2
    FIELDS = (("tick", "Q"), ("n_topics", "H"))
    ARRAYS = (("topic_ids", "<u4", ("n_topics",)), ("put_counts", "<u4", ("n_topics",)))
    tick: int = 0
    n_topics: int = 0
    topic_ids: npt.NDArray[np.uint32] = dataclasses.field(
        default_factory=lambda: np.zeros(0, np.uint32)
    )
    put_counts: npt.NDArray[np.uint32] = dataclasses.field(
        default_factory=lambda: np.zeros(0, np.uint32)
    )

    def counts(self) -> Mapping[int, int]:
        """Put count per topic id (read-only; made once per Done: a lockstep tick asks it of
        every done several times, in the services and in the harness)."""
        cached = self.__dict__.get("_counts")
        if cached is None:
            ids, counts = self.topic_ids.tolist(), self.put_counts.tolist()
            if len(ids) != len(counts):
                raise ValueError(f"{len(ids)} topic ids but {len(counts)} put counts")
            cached = MappingProxyType(dict(zip(ids, counts, strict=True)))
            object.__setattr__(self, "_counts", cached)  # frozen: a cache, not a field
        return cached

    def __eq__(self, other: object) -> bool:
        return _eq_with_arrays(self, other)


# ---------------------------------------------------------------------------------------------
# Ship


@dataclass(frozen=True, eq=False)
class ShipState(Message):
    """Ship truth at ``t_s`` (world frame) and its track over the last period.

    ``track`` is (n, 3): rows ``[t_s, x_m, y_m]`` in time order, ending at ``t_s``.
    """

    TYPE_ID = 3
    FIELDS = (
        ("x_m", "d"),
        ("y_m", "d"),
        ("heading_rad", "d"),
        ("vx_mps", "d"),
        ("vy_mps", "d"),
        ("yaw_rate_rps", "d"),
        ("n_track", "H"),
    )
    ARRAYS = (("track", "<f8", ("n_track", 3)),)
    x_m: float = 0.0
    y_m: float = 0.0
    heading_rad: float = 0.0
    vx_mps: float = 0.0
    vy_mps: float = 0.0
    yaw_rate_rps: float = 0.0
    n_track: int = 0
    track: npt.NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))

    def validate(self) -> None:
        _in("heading_rad", self.heading_rad, -4 * math.pi, 4 * math.pi)
        _in("speed", math.hypot(self.vx_mps, self.vy_mps), 0.0, 50.0)

    def __eq__(self, other: object) -> bool:
        return _eq_with_arrays(self, other)


@dataclass(frozen=True)
class BeaconParams(Message):
    """The ship beacon's tone (eq 1): frequency, source amplitude A0 and initial phase."""

    TYPE_ID = 4
    FIELDS = (("freq_hz", "d"), ("amplitude", "d"), ("phase0_rad", "d"))
    freq_hz: float = 100.0
    amplitude: float = 1.0
    phase0_rad: float = 0.0

    def validate(self) -> None:
        _in("freq_hz", self.freq_hz, 1.0, 5000.0)
        _in("amplitude", self.amplitude, 0.0, 1e9)


@dataclass(frozen=True)
class ShipTelemetry(Message):
    """Low-rate acoustic data packet from the ship: heading and speed, as the AUV receives it."""

    TYPE_ID = 5
    FIELDS = (("heading_rad", "d"), ("speed_mps", "d"), ("t_sent_s", "d"))
    heading_rad: float = 0.0
    speed_mps: float = 0.0
    t_sent_s: float = 0.0

    def validate(self) -> None:
        _in("heading_rad", self.heading_rad, -4 * math.pi, 4 * math.pi)
        _in("speed_mps", self.speed_mps, 0.0, 50.0)


# ---------------------------------------------------------------------------------------------
# AUV


@dataclass(frozen=True, eq=False)
class AuvState(Message):
    """AUV truth at ``t_s``: eta = [x_m, y_m, psi_rad] (world), nu = [u, v, r] (body), depth.

    ``track`` is (n, 7): rows ``[t_s, x_m, y_m, psi_rad, u_mps, v_mps, r_rps]`` of the
    integrator sub-steps over the last period, ending at ``t_s``.
    """

    TYPE_ID = 6
    FIELDS = (
        ("x_m", "d"),
        ("y_m", "d"),
        ("psi_rad", "d"),
        ("u_mps", "d"),
        ("v_mps", "d"),
        ("r_rps", "d"),
        ("depth_m", "d"),
        ("n_track", "H"),
    )
    ARRAYS = (("track", "<f8", ("n_track", 7)),)
    x_m: float = 0.0
    y_m: float = 0.0
    psi_rad: float = 0.0
    u_mps: float = 0.0
    v_mps: float = 0.0
    r_rps: float = 0.0
    depth_m: float = 0.0
    n_track: int = 0
    track: npt.NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros((0, 7)))

    def validate(self) -> None:
        _in("depth_m", self.depth_m, 0.0, 11000.0)
        _in("speed", math.hypot(self.u_mps, self.v_mps), 0.0, 50.0)

    def __eq__(self, other: object) -> bool:
        return _eq_with_arrays(self, other)


@dataclass(frozen=True)
class NavSensors(Message):
    """Onboard navigation sensors (with their noise): compass, gyro, DVL, depth sensor."""

    TYPE_ID = 7
    FIELDS = (
        ("heading_rad", "d"),
        ("yaw_rate_rps", "d"),
        ("u_mps", "d"),
        ("v_mps", "d"),
        ("depth_m", "d"),
    )
    heading_rad: float = 0.0
    yaw_rate_rps: float = 0.0
    u_mps: float = 0.0
    v_mps: float = 0.0
    depth_m: float = 0.0

    def validate(self) -> None:
        _in("heading_rad", self.heading_rad, -4 * math.pi, 4 * math.pi)
        _in("depth_m", self.depth_m, 0.0, 11000.0)
        _in("speed", math.hypot(self.u_mps, self.v_mps), 0.0, 50.0)


# ---------------------------------------------------------------------------------------------
# Acquisition


class SampleType(enum.IntEnum):
    """Sample encoding of an acquisition buffer."""

    INT16 = 1
    FLOAT32 = 2


_SAMPLE_DTYPE: dict[SampleType, np.dtype[Any]] = {
    SampleType.INT16: np.dtype("<i2"),
    SampleType.FLOAT32: np.dtype("<f4"),
}
FLAG_CLIPPED = 0x01


@dataclass(frozen=True, eq=False)
class AcqBuffer(Message):
    """One DAQ block: ``n_channels`` x ``n_samples`` samples from ``t0_s`` at ``fs_hz``.

    ``samples`` is channel-major (row c = hydrophone c+1). Physical value = sample / gain.
    ``t_s`` is the end of the window (t0_s + n_samples / fs_hz), when the block is complete.
    """

    TYPE_ID = 8
    FIELDS = (
        ("t0_s", "d"),
        ("fs_hz", "d"),
        ("gain", "d"),
        ("n_channels", "H"),
        ("n_samples", "H"),
        ("sample_type", "B"),
        ("flags", "B"),
    )
    ARRAYS = ()
    t0_s: float = 0.0
    fs_hz: float = 10_000.0
    gain: float = 1.0
    n_channels: int = 4
    n_samples: int = 500
    sample_type: int = SampleType.FLOAT32
    flags: int = 0
    samples: npt.NDArray[Any] = dataclasses.field(
        default_factory=lambda: np.zeros((4, 500), np.float32)
    )

    @property
    def clipped(self) -> bool:
        return bool(self.flags & FLAG_CLIPPED)

    def encode(self) -> bytes:
        dtype = _SAMPLE_DTYPE[SampleType(self.sample_type)]
        head = Message.encode(self)
        return head + np.ascontiguousarray(self.samples, dtype=dtype).tobytes()

    def validate(self) -> None:
        _in("fs_hz", self.fs_hz, 1.0, 1e7)
        if not (self.gain > 0 and math.isfinite(self.gain)):
            raise DecodeError(f"field gain={self.gain!r} must be positive")
        _in("n_channels", self.n_channels, 1, MAX_CHANNELS)
        _in("n_samples", self.n_samples, 1, MAX_SAMPLES)
        if self.samples.dtype.kind == "f" and not np.isfinite(self.samples).all():
            raise DecodeError("samples contain non-finite values")

    def __eq__(self, other: object) -> bool:
        return _eq_with_arrays(self, other)


# ---------------------------------------------------------------------------------------------
# Localizer, controller, modem


class FixReasonCode(enum.IntEnum):
    """Why a fix is (in)valid; the same numbering as ``services.localizer.core.FixReason``."""

    OK = 0
    LOW_SNR = 1
    ARCCOS_DOMAIN = 2
    BELOW_HORIZON = 3
    NONFINITE_INPUT = 4
    CLIPPED = 5
    STALE = 6
    GATED = 7
    INVALID_DEPTH = 8
    NO_CONVERGENCE = 9


@dataclass(frozen=True)
class Fix(Message):
    """Relative position of the ship seen from the AUV (Algorithm 1), at the window's middle.

    ``e_x_m, e_y_m``: body frame; ``cov_*``: its covariance (m^2); ``vx_w, vy_w``: relative
    velocity in a world-aligned frame from the Kalman smoother (0 when ``smoothed`` is 0);
    ``heading_rad``: compass heading used to rotate body to world.
    """

    TYPE_ID = 9
    FIELDS = (
        ("buffer_seq", "I"),
        ("valid", "B"),
        ("reason", "B"),
        ("smoothed", "B"),
        ("alpha_rad", "d"),
        ("beta_rad", "d"),
        ("snr_db", "d"),
        ("range_m", "d"),
        ("e_x_m", "d"),
        ("e_y_m", "d"),
        ("cov_xx", "d"),
        ("cov_xy", "d"),
        ("cov_yy", "d"),
        ("vx_w_mps", "d"),
        ("vy_w_mps", "d"),
        ("heading_rad", "d"),
    )
    buffer_seq: int = 0
    valid: int = 0
    reason: int = 0
    smoothed: int = 0
    alpha_rad: float = 0.0
    beta_rad: float = 0.0
    snr_db: float = 0.0
    range_m: float = 0.0
    e_x_m: float = 0.0
    e_y_m: float = 0.0
    cov_xx: float = 0.0
    cov_xy: float = 0.0
    cov_yy: float = 0.0
    vx_w_mps: float = 0.0
    vy_w_mps: float = 0.0
    heading_rad: float = 0.0

    def validate(self) -> None:
        _in("valid", self.valid, 0, 1)
        if self.reason not in FixReasonCode._value2member_map_:
            raise DecodeError(f"field reason={self.reason} is not a known FixReason")
        _in("alpha_rad", self.alpha_rad, 0.0, math.pi)
        _in("beta_rad", self.beta_rad, 0.0, math.pi)
        _in("range_m", self.range_m, 0.0, 1e5)
        if self.cov_xx < 0 or self.cov_yy < 0:
            raise DecodeError("covariance diagonal must be non-negative")


class ControlMode(enum.IntEnum):
    """Which law produced a thrust command."""

    PD = 0
    MPC = 1
    SAFE = 2
    MPC_FALLBACK = 3
    EXTERNAL = 4  # a law outside the project: a ROS 2 node's wrench through the bridge


@dataclass(frozen=True)
class ThrustCommand(Message):
    """Generalised force tau = [surge N, sway N, yaw N m] (body frame), held until the next."""

    TYPE_ID = 10
    FIELDS = (
        ("fix_seq", "I"),
        ("mode", "B"),
        ("tau_surge_n", "d"),
        ("tau_sway_n", "d"),
        ("tau_yaw_nm", "d"),
    )
    fix_seq: int = 0
    mode: int = ControlMode.PD
    tau_surge_n: float = 0.0
    tau_sway_n: float = 0.0
    tau_yaw_nm: float = 0.0

    def validate(self) -> None:
        if self.mode not in ControlMode._value2member_map_:
            raise DecodeError(f"field mode={self.mode} is not a known ControlMode")
        for name in ("tau_surge_n", "tau_sway_n", "tau_yaw_nm"):
            _in(name, getattr(self, name), -1e5, 1e5)

    @property
    def tau(self) -> npt.NDArray[np.float64]:
        return np.array([self.tau_surge_n, self.tau_sway_n, self.tau_yaw_nm])


@dataclass(frozen=True)
class LinkStatus(Message):
    """Optical link state (eqs 5-10): slant length, pointing error, power, bit rate, cone."""

    TYPE_ID = 11
    FIELDS = (
        ("d_m", "d"),
        ("psi_rad", "d"),
        ("p_r_w", "d"),
        ("bitrate_bps", "d"),
        ("bits_delivered", "d"),
        ("in_cone", "B"),
        ("link_up", "B"),
    )
    d_m: float = 0.0
    psi_rad: float = 0.0
    p_r_w: float = 0.0
    bitrate_bps: float = 0.0
    bits_delivered: float = 0.0
    in_cone: int = 0
    link_up: int = 0

    def validate(self) -> None:
        _in("d_m", self.d_m, 0.0, 1e6)
        _in("psi_rad", self.psi_rad, 0.0, math.pi)
        _in("in_cone", self.in_cone, 0, 1)
        _in("link_up", self.link_up, 0, 1)
        if self.p_r_w < 0 or self.bitrate_bps < 0 or self.bits_delivered < 0:
            raise DecodeError("power, bit rate and bits delivered must be non-negative")


@dataclass(frozen=True)
class DataChunk(Message):
    """Application data offered to or delivered by the optical modem."""

    TYPE_ID = 12
    FIELDS = (("chunk_id", "I"), ("n_bytes", "I"))
    chunk_id: int = 0
    n_bytes: int = 0
    data: bytes = b""

    def encode(self) -> bytes:
        return Message.encode(self) + bytes(self.data)

    def validate(self) -> None:
        _in("n_bytes", self.n_bytes, 0, MAX_CHUNK_BYTES)


# ---------------------------------------------------------------------------------------------
# Optical data offload (selective-repeat ARQ over the optical link; docs/protocol.md#offload)

MAX_FRAMES = 1000
MAX_FRAME_PAYLOAD_BYTES = 1 << 21
FRAME_FLAG_PAYLOAD = 0x01
TRANSFER_FILE = 1
TRANSFER_SYNTHETIC = 2
ACK_OPEN = 0
ACK_VERIFIED = 1
ACK_FAILED = 2


@dataclass(frozen=True, eq=False)
class OpticalFrames(Message):
    """Frames that crossed the optical channel in one period (AUV modem to ship modem).

    ``frames`` rows are ``[transfer_id, frame_index, n_bytes, flags]``: frame ``i`` of a
    transfer holds bytes ``[i * frame_bytes, i * frame_bytes + n_bytes)``; ``flags`` bit 0 says
    its payload follows (file sources); without it (synthetic sources) the receiver rebuilds the
    bytes from the transfer's seed. ``digest`` is each frame's BLAKE2b-64 of its bytes,
    ``t_avail_s`` when its last byte was in the AUV's storage (for latency). After the arrays,
    ``payload_bytes`` bytes: the payloads of the frames with bit 0 set, in row order.
    """

    TYPE_ID = 13
    FIELDS = (("n_frames", "H"), ("payload_bytes", "I"), ("line_rate_bps", "d"))
    ARRAYS = (
        ("frames", "<u4", ("n_frames", 4)),
        ("digest", "<u8", ("n_frames",)),
        ("t_avail_s", "<f8", ("n_frames",)),
    )
    n_frames: int = 0
    payload_bytes: int = 0
    line_rate_bps: float = 0.0
    frames: npt.NDArray[np.uint32] = dataclasses.field(
        default_factory=lambda: np.zeros((0, 4), np.uint32)
    )
    digest: npt.NDArray[np.uint64] = dataclasses.field(
        default_factory=lambda: np.zeros(0, np.uint64)
    )
    t_avail_s: npt.NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))
    payload: bytes = b""

    def encode(self) -> bytes:
        return Message.encode(self) + bytes(self.payload)

    def validate(self) -> None:
        _in("n_frames", self.n_frames, 0, MAX_FRAMES)
        _in("line_rate_bps", self.line_rate_bps, 0.0, 1e12)
        lengths = self.frames[:, 2].astype(np.int64)
        if np.any(lengths <= 0) or np.any(lengths > MAX_FRAME_PAYLOAD_BYTES):
            raise DecodeError(f"frame n_bytes must be in [1, {MAX_FRAME_PAYLOAD_BYTES}]")
        carried = int(lengths[(self.frames[:, 3] & FRAME_FLAG_PAYLOAD) != 0].sum())
        if carried != self.payload_bytes:
            raise DecodeError(
                f"frames with payload say {carried} bytes, payload_bytes is {self.payload_bytes}"
            )

    def __eq__(self, other: object) -> bool:
        return _eq_with_arrays(self, other)


@dataclass(frozen=True, eq=False)
class FrameAck(Message):
    """Selective acknowledgement from the ship modem (on the return channel).

    ``entries`` rows are ``[transfer_id, next_index, state, n_ranges]``: every frame below
    ``next_index`` has been delivered in order; ``state`` is 0 (open), 1 (verified by SHA-256)
    or 2 (failed); the entry's next ``n_ranges`` rows of ``ranges`` are ``[first, end)`` frame
    indices held (journaled) beyond ``next_index``. ``t_s`` is when the ack was sent.
    """

    TYPE_ID = 14
    FIELDS = (("n_entries", "H"), ("n_ranges", "H"))
    ARRAYS = (("entries", "<u4", ("n_entries", 4)), ("ranges", "<u4", ("n_ranges", 2)))
    n_entries: int = 0
    n_ranges: int = 0
    entries: npt.NDArray[np.uint32] = dataclasses.field(
        default_factory=lambda: np.zeros((0, 4), np.uint32)
    )
    ranges: npt.NDArray[np.uint32] = dataclasses.field(
        default_factory=lambda: np.zeros((0, 2), np.uint32)
    )

    def validate(self) -> None:
        if int(self.entries[:, 3].astype(np.int64).sum()) != self.n_ranges:
            raise DecodeError("the entries' n_ranges do not add up to n_ranges")
        if np.any(self.entries[:, 2] > ACK_FAILED):
            raise DecodeError("entry state must be 0, 1 or 2")
        if np.any(self.ranges[:, 0] >= self.ranges[:, 1]):
            raise DecodeError("every range must have first < end")

    def __eq__(self, other: object) -> bool:
        return _eq_with_arrays(self, other)


@dataclass(frozen=True)
class TransferInfo(Message):
    """A transfer's manifest (AUV modem to ship modem): what it is and, once closed, its size
    and SHA-256. ``kind`` 1 = file (payload carried), 2 = synthetic (bytes of frame ``i`` are
    ``numpy.random.default_rng([seed, transfer_id, i]).bytes(n)``)."""

    TYPE_ID = 15
    FIELDS = (
        ("transfer_id", "I"),
        ("kind", "B"),
        ("closed", "B"),
        ("frame_bytes", "I"),
        ("size_bytes", "Q"),
        ("seed", "Q"),
        ("t_open_s", "d"),
        ("sha256", "32s"),
    )
    transfer_id: int = 0
    kind: int = TRANSFER_SYNTHETIC
    closed: int = 0
    frame_bytes: int = 16384
    size_bytes: int = 0
    seed: int = 0
    t_open_s: float = 0.0
    sha256: bytes = bytes(32)

    def validate(self) -> None:
        _in("kind", self.kind, TRANSFER_FILE, TRANSFER_SYNTHETIC)
        _in("closed", self.closed, 0, 1)
        _in("frame_bytes", self.frame_bytes, 1, MAX_FRAME_PAYLOAD_BYTES)


MESSAGE_TYPES: dict[int, type[Message]] = {
    cls.TYPE_ID: cls
    for cls in (
        ClockTick,
        Done,
        ShipState,
        BeaconParams,
        ShipTelemetry,
        AuvState,
        NavSensors,
        AcqBuffer,
        Fix,
        ThrustCommand,
        LinkStatus,
        DataChunk,
        OpticalFrames,
        FrameAck,
        TransferInfo,
    )
}


def _eq_with_arrays(a: Message, b: object) -> bool:
    if type(a) is not type(b):
        return NotImplemented
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not _array_eq(x, y):
                return False
        elif x != y:
            return False
    return True


def peek_type(payload: bytes | bytearray | memoryview) -> int:
    """Message type id of ``payload`` without decoding the body (or raise DecodeError)."""
    if len(payload) < HEADER_SIZE:
        raise DecodeError(f"truncated: {len(payload)} bytes, header needs {HEADER_SIZE}")
    return int(payload[3])


@functools.cache
def _dtype(spec: str) -> np.dtype[Any]:
    """``np.dtype(spec)``, built once per spec."""
    return np.dtype(spec)


def _decode_header(
    buf: bytes | memoryview, n: int, expect: type[Message] | None
) -> tuple[type[Message], int, float]:
    """The message class, ``seq`` and ``t_s`` of a payload's header (checked)."""
    if n < HEADER_SIZE:
        raise DecodeError(f"truncated: {n} bytes, header needs {HEADER_SIZE}")
    magic, version, type_id, seq, t_s = HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise DecodeError(f"bad magic {bytes(magic)!r}, expected {MAGIC!r}")
    if version != PROTOCOL_VERSION:
        raise DecodeError(f"protocol version {version}, this build speaks {PROTOCOL_VERSION}")
    cls = MESSAGE_TYPES.get(type_id)
    if cls is None:
        raise DecodeError(f"unknown message type {type_id}")
    if expect is not None and cls is not expect:
        raise DecodeError(f"message type {cls.__name__} where {expect.__name__} was expected")
    if not math.isfinite(t_s):
        raise DecodeError(f"header t_s is not finite ({t_s!r})")
    return cls, seq, t_s


def _decode_fields(
    buf: bytes | memoryview, n: int, cls: type[Message], kwargs: dict[str, Any]
) -> int:
    """Add the fixed-size body fields to ``kwargs``; returns the offset after them."""
    body = cls._BODY
    end = HEADER_SIZE + body.size
    if n < end:
        raise DecodeError(f"truncated: {n} bytes, {cls.__name__} needs at least {end}")
    values = body.unpack_from(buf, HEADER_SIZE)
    for (name, code), v in zip(cls.FIELDS, values, strict=True):
        if code == "d":
            _finite(name, v)
        kwargs[name] = v
    return end


def _decode_arrays(
    buf: bytes | memoryview, n: int, cls: type[Message], kwargs: dict[str, Any], offset: int
) -> int:
    """Add the arrays (shapes from the fields already in ``kwargs``) from ``offset`` on;
    returns the offset after them."""
    for name, dtype, shape_spec in cls.ARRAYS:
        shape = tuple(kwargs[s] if isinstance(s, str) else s for s in shape_spec)
        if isinstance(shape_spec[0], str) and kwargs[shape_spec[0]] > MAX_TRACK:
            raise DecodeError(f"{shape_spec[0]}={kwargs[shape_spec[0]]} exceeds {MAX_TRACK}")
        dt = _dtype(dtype)
        count = math.prod(shape)  # not np.prod: that cost half of decoding a Done
        size = count * dt.itemsize
        if n < offset + size:
            raise DecodeError(f"truncated: array {name} needs {size} bytes at offset {offset}")
        arr = np.frombuffer(buf, dtype=dt, count=count, offset=offset).reshape(shape)
        if dt.kind == "f" and not np.isfinite(arr).all():
            raise DecodeError(f"array {name} contains non-finite values")
        kwargs[name] = arr
        offset += size
    return offset


def _decode_tail(
    buf: bytes | memoryview, n: int, cls: type[Message], kwargs: dict[str, Any], offset: int
) -> int:
    """Add the variable-length tail of the messages that have one (AcqBuffer's samples,
    DataChunk's data, OpticalFrames' payload); returns the offset after it."""
    if cls is AcqBuffer:
        try:
            sdt = _SAMPLE_DTYPE[SampleType(kwargs["sample_type"])]
        except ValueError:
            raise DecodeError(f"unknown sample_type {kwargs['sample_type']}") from None
        shape = (kwargs["n_channels"], kwargs["n_samples"])
        size = shape[0] * shape[1] * sdt.itemsize
        if n - offset != size:
            raise DecodeError(
                f"AcqBuffer of {shape[0]}x{shape[1]} {sdt.name} needs {size} sample bytes, "
                f"got {n - offset}"
            )
        kwargs["samples"] = np.frombuffer(buf, dtype=sdt, offset=offset).reshape(shape)
        return n
    if cls is DataChunk:
        if n - offset != kwargs["n_bytes"]:
            raise DecodeError(f"DataChunk says {kwargs['n_bytes']} bytes, got {n - offset}")
        kwargs["data"] = bytes(buf[offset:])
        return n
    if cls is OpticalFrames:
        if n - offset != kwargs["payload_bytes"]:
            raise DecodeError(
                f"OpticalFrames says {kwargs['payload_bytes']} payload bytes, got {n - offset}"
            )
        kwargs["payload"] = bytes(buf[offset:])
        return n
    return offset


def decode(payload: bytes | bytearray | memoryview, expect: type[M] | None = None) -> M:
    """Parse and validate one message.

    Parameters
    ----------
    payload : bytes
        The whole wire message.
    expect : type, optional
        The message class the topic carries; another type is rejected.

    Raises
    ------
    DecodeError
        With a one-line reason: truncated, bad magic, wrong version, unknown or unexpected
        type, length mismatch, bad shape, non-finite value or out-of-range field.
    """
    buf = memoryview(payload).cast("B") if not isinstance(payload, bytes) else payload
    n = len(buf)
    cls, seq, t_s = _decode_header(buf, n, expect)
    kwargs: dict[str, Any] = {"seq": seq, "t_s": t_s}
    offset = _decode_fields(buf, n, cls, kwargs)
    offset = _decode_arrays(buf, n, cls, kwargs, offset)
    offset = _decode_tail(buf, n, cls, kwargs, offset)
    if offset != n:
        raise DecodeError(f"{n - offset} trailing bytes after {cls.__name__}")
    msg = cls(**kwargs)
    msg.validate()
    return msg  # type: ignore[return-value]


# ---------------------------------------------------------------------------------------------
# Topics


@dataclass(frozen=True)
class Topic:
    """A topic: key suffix (after ``prefix/vehicle/``), the message it carries, and its role."""

    id: int
    name: str
    suffix: str
    message: type[Message]
    publisher: str
    rate_hz: float
    truth: bool = False
    doc: str = ""

    def key(self, prefix: str, vehicle: str) -> str:
        return f"{prefix}/{vehicle}/{self.suffix}"


TOPICS: dict[str, Topic] = {
    t.name: t
    for t in (
        Topic(1, "tick", "clock/tick", ClockTick, "clock", 20.0, doc="lockstep tick"),
        Topic(2, "ship_truth", "ship/truth", ShipState, "ship", 20.0, truth=True),
        Topic(3, "beacon", "ship/beacon", BeaconParams, "ship", 1.0, truth=True),
        Topic(4, "telemetry", "ship/telemetry", ShipTelemetry, "ship", 1.0),
        Topic(5, "auv_truth", "auv/truth", AuvState, "plant", 20.0, truth=True),
        Topic(6, "nav", "auv/nav", NavSensors, "plant", 20.0),
        Topic(7, "buffer", "acq/buffer", AcqBuffer, "acquisition", 20.0),
        Topic(8, "fix", "loc/fix", Fix, "localizer", 20.0),
        Topic(9, "thrust", "ctrl/thrust", ThrustCommand, "controller", 20.0),
        Topic(10, "link", "modem/link", LinkStatus, "modem", 20.0, truth=True),
        Topic(11, "data_tx", "modem/tx", DataChunk, "app", 0.0),
        Topic(12, "data_rx", "modem/rx", DataChunk, "modem", 0.0),
        Topic(13, "frames", "modem/frames", OpticalFrames, "modem", 0.0, doc="optical data"),
        Topic(14, "ack", "modem/ack", FrameAck, "ship_modem", 0.0, doc="return channel"),
        Topic(15, "transfer", "modem/transfer", TransferInfo, "modem", 0.0, doc="manifests"),
    )
}
"""Every data topic. ``truth`` topics carry ground truth: only the acoustic channel, the
optical channel and the harness may subscribe to them."""

TOPICS_BY_ID: dict[int, Topic] = {t.id: t for t in TOPICS.values()}



def done_key(prefix: str, vehicle: str, service: str) -> str:
    """Key on which ``service`` announces the end of each lockstep tick."""
    return f"{prefix}/{vehicle}/clock/done/{service}"


def alive_key(prefix: str, vehicle: str, service: str) -> str:
    """Liveliness token key of ``service``."""
    return f"{prefix}/{vehicle}/alive/{service}"


def run_key(prefix: str, vehicle: str) -> str:
    """Liveliness token the harness holds while a run is on: it goes away when the run is over
    (after the last statuses were collected) or when the harness dies. A device watches it
    to stop on its own (docs/protocol.md, "End of the run")."""
    return f"{prefix}/{vehicle}/run"


def status_key(prefix: str, vehicle: str, service: str) -> str:
    """Queryable key answering ``service``'s counters as JSON."""
    return f"{prefix}/{vehicle}/status/{service}"


def control_key(prefix: str, vehicle: str, what: str) -> str:
    """Queryable key of a run-control endpoint (e.g. ``faults``)."""
    return f"{prefix}/{vehicle}/control/{what}"
