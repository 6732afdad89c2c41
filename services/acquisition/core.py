"""Acoustic channel and four-channel DAQ emulation (paper eqs 1-4).

The ship's beacon emits a single tone (eq 1). Each hydrophone of the AUV receives it attenuated
by spreading and Thorp absorption (eqs 3-4), delayed by the straight-line propagation time, with
a per-sensor phase uncertainty and additive white Gaussian noise (eq 2). Doppler is not modelled
explicitly, as in the paper; the slow change of path length inside a buffer is still reflected
in the per-sample delay.

Frames: world x, y horizontal, z positive down; the ship's beacon is at the surface (z = 0) and
the AUV's body frame origin at depth ``depth_m``. Body x is forward, y starboard, z down; the
body-to-world rotation is R(psi) of eq (13).

Everything here is pure: no I/O, no global state, inputs are never modified, randomness comes
only from the ``rng`` argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from shared.config import require

DEFAULT_HYDROPHONES_M: tuple[tuple[float, float, float], ...] = (
    (-1.0, 0.0, 0.0),
    (1.0, 0.0, 0.0),
    (0.0, -1.0, 0.0),
    (0.0, 1.0, 0.0),
)
"""Body-frame hydrophone positions (x fwd, y stbd, z down; m): two orthogonal 2 m pairs."""


def thorp_absorption_db_per_km(f_khz: float) -> float:
    """Thorp's absorption coefficient, eq (4).

    Parameters
    ----------
    f_khz : float
        Carrier frequency in kHz (Thorp's formula is written for kHz).

    Returns
    -------
    float
        Absorption ``10 log10(alpha_bar)`` in dB/km.
    """
    f2 = f_khz * f_khz
    return 0.1 * f2 / (1.0 + f2) + 40.0 * f2 / (4100.0 + f2) + 2.75e-4 * f2 + 0.003  # eq (4)


def transmission_loss_db(
    d_m: float | NDArray[np.float64], f_hz: float, kappa: float
) -> float | NDArray[np.float64]:
    """Transmission loss ``10 log10 (A0 / A)^2`` of eq (3).

    The spreading term uses the distance in metres (1 m reference); Thorp gives the absorption
    in dB/km, so the absorption term is ``d_km * alpha_dB_per_km``.

    Parameters
    ----------
    d_m : float or ndarray, any shape
        Transmitter-receiver distance in m (> 0).
    f_hz : float
        Carrier frequency in Hz.
    kappa : float
        Geometric spreading factor (1 cylindrical ... 2 spherical).

    Returns
    -------
    float or ndarray, same shape as ``d_m``
        Loss in dB.
    """
    alpha_db_per_km = thorp_absorption_db_per_km(f_hz / 1000.0)
    d = np.asarray(d_m, dtype=np.float64)
    tl = kappa * 10.0 * np.log10(d) + (d / 1000.0) * alpha_db_per_km  # eq (3)
    if tl.ndim == 0:
        return float(tl)
    return tl


def received_amplitude(
    a0: float, d_m: float | NDArray[np.float64], f_hz: float, kappa: float
) -> float | NDArray[np.float64]:
    """Received amplitude ``A = A0 10^(-TL/20)`` from eq (3).

    Parameters
    ----------
    a0 : float
        Source amplitude A0 (amplitude at the 1 m reference distance).
    d_m : float or ndarray, any shape
        Distance in m (> 0).
    f_hz : float
        Carrier frequency in Hz.
    kappa : float
        Geometric spreading factor.

    Returns
    -------
    float or ndarray, same shape as ``d_m``
        Received amplitude, in the units of ``a0``.
    """
    tl = np.asarray(transmission_loss_db(d_m, f_hz, kappa))
    a = a0 * np.power(10.0, -tl / 20.0)
    if a.ndim == 0:
        return float(a)
    return a


@dataclass(frozen=True)
class AcousticChannelConfig:
    """Acoustic channel and DAQ parameters.

    Attributes
    ----------
    fs_hz : float
        Sampling rate of every channel, Hz.
    n_samples : int
        Samples per buffer and channel (500 -> 50 ms at 10 kHz).
    sound_speed_mps : float
        Constant sound speed v_a, m/s.
    spreading_kappa : float
        Geometric spreading factor kappa of eq (3), in [1, 2].
    snr_db : float
        SNR per hydrophone, ``10 log10((A^2 / 2) / sigma^2)``, where A is that hydrophone's
        received amplitude at its mean distance over the buffer. The noise level therefore
        follows the range so that the configured SNR holds at every range.
    add_noise : bool
        When false no noise is added (noise-free reference runs); the rng is still consumed
        the same way so seeds stay aligned.
    phase_uncertainty_std_rad : float
        Std of the per-sensor phase offset phi_wi of eq (2), drawn fresh for each buffer.
    hydrophones_m : tuple of (x, y, z)
        Body-frame hydrophone positions in m, in channel order.
    quantize : bool
        Emit int16 ADC counts instead of float32.
    adc_bits : int
        ADC resolution (2..16; the counts are stored as int16).
    adc_full_scale : float
        Input amplitude that maps to the largest code. 1.0 with A0 = 1 puts the received
        amplitude at 4-12 m (0.15-0.36 with kappa = 1.5) at 15-36 % of the range, leaving
        headroom for noise and closer ranges.
    """

    fs_hz: float = 10_000.0
    n_samples: int = 500
    sound_speed_mps: float = 1500.0
    spreading_kappa: float = 1.5
    snr_db: float = 30.0
    add_noise: bool = True
    phase_uncertainty_std_rad: float = 0.0
    hydrophones_m: tuple[tuple[float, float, float], ...] = field(default=DEFAULT_HYDROPHONES_M)
    quantize: bool = False
    adc_bits: int = 16
    adc_full_scale: float = 1.0

    def __post_init__(self) -> None:
        require(math.isfinite(self.fs_hz) and self.fs_hz > 0.0, "fs_hz", "must be > 0")
        require(self.n_samples >= 8, "n_samples", "must be >= 8")
        require(
            math.isfinite(self.sound_speed_mps) and self.sound_speed_mps > 0.0,
            "sound_speed_mps",
            "must be > 0",
        )
        require(1.0 <= self.spreading_kappa <= 2.0, "spreading_kappa", "must be in [1, 2]")
        require(
            math.isfinite(self.snr_db) and -100.0 <= self.snr_db <= 400.0,
            "snr_db",
            "must be in [-100, 400] dB",
        )
        require(
            math.isfinite(self.phase_uncertainty_std_rad) and self.phase_uncertainty_std_rad >= 0.0,
            "phase_uncertainty_std_rad",
            "must be >= 0",
        )
        require(len(self.hydrophones_m) >= 1, "hydrophones_m", "needs at least one sensor")
        for i, p in enumerate(self.hydrophones_m):
            require(
                len(p) == 3 and all(math.isfinite(float(c)) for c in p),
                f"hydrophones_m[{i}]",
                "must be three finite numbers (x, y, z) in m",
            )
        require(2 <= self.adc_bits <= 16, "adc_bits", "must be in [2, 16] (int16 samples)")
        require(
            math.isfinite(self.adc_full_scale) and self.adc_full_scale > 0.0,
            "adc_full_scale",
            "must be > 0",
        )

    @property
    def gain_counts_per_unit(self) -> float:
        """ADC gain: counts per input unit, ``(2^(bits-1) - 1) / full_scale``."""
        return float(2 ** (self.adc_bits - 1) - 1) / self.adc_full_scale


@dataclass(frozen=True)
class BeaconParams:
    """Beacon tone of eq (1): ``x_s(t) = A0 sin(2 pi f t + phi0)``.

    Attributes
    ----------
    freq_hz : float
        Tone frequency f_Ac, Hz.
    amplitude : float
        Source amplitude A0 (at 1 m).
    phase0_rad : float
        Initial phase phi0, rad.
    """

    freq_hz: float = 100.0
    amplitude: float = 1.0
    phase0_rad: float = 0.0

    def __post_init__(self) -> None:
        require(math.isfinite(self.freq_hz) and self.freq_hz > 0.0, "freq_hz", "must be > 0")
        require(
            math.isfinite(self.amplitude) and self.amplitude >= 0.0, "amplitude", "must be >= 0"
        )
        require(math.isfinite(self.phase0_rad), "phase0_rad", "must be finite")


@dataclass(frozen=True)
class AcquiredBuffer:
    """One DAQ buffer of all channels.

    Attributes
    ----------
    samples : ndarray, shape (n_channels, n_samples)
        float32 input units (volts-like), or int16 ADC counts when quantised. Read-only.
    gain : float
        Counts per input unit (divide ``samples`` by it to get input units); 1.0 for float.
    clipped : bool
        True when any sample exceeded the ADC range and was saturated (always False for float).
    t0_s : float
        Time of the first sample, s. Sample k is taken at ``t0_s + k / fs_hz``.
    fs_hz : float
        Sampling rate, Hz.
    """

    samples: NDArray[np.float32] | NDArray[np.int16]
    gain: float
    clipped: bool
    t0_s: float
    fs_hz: float

    @property
    def n_samples(self) -> int:
        """Samples per channel."""
        return int(self.samples.shape[1])


def _check_track(track: NDArray[np.float64], n_cols: int, name: str) -> NDArray[np.float64]:
    arr = np.array(track, dtype=np.float64, copy=True)
    if arr.ndim != 2 or arr.shape[1] != n_cols or arr.shape[0] < 1:
        raise ValueError(f"{name}: must have shape (n >= 1, {n_cols}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite")
    if arr.shape[0] > 1 and not np.all(np.diff(arr[:, 0]) > 0.0):
        raise ValueError(f"{name}: times (column 0) must be strictly increasing")
    return arr


def _interpolated_tracks(
    t: NDArray[np.float64], ship: NDArray[np.float64], auv: NDArray[np.float64]
) -> tuple[NDArray[np.float64], ...]:
    """Ship and AUV positions and the AUV's heading at each sample time.

    Both tracks are interpolated linearly per sample (heading unwrapped first) and held flat
    beyond their ends.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    ship : ndarray, shape (n, 3)
        Rows ``[t_s, x_m, y_m]`` of the beacon (ship).
    auv : ndarray, shape (m, 4)
        Rows ``[t_s, x_m, y_m, psi_rad]`` of the AUV body origin.

    Returns
    -------
    xs, ys, xa, ya, psi : ndarray, shape (N,) each
        Ship x, y (m), AUV x, y (m) and heading (rad).
    """
    # np.interp interpolates linearly and holds the end values flat outside the track.
    xs = np.interp(t, ship[:, 0], ship[:, 1])
    ys = np.interp(t, ship[:, 0], ship[:, 2])
    xa = np.interp(t, auv[:, 0], auv[:, 1])
    ya = np.interp(t, auv[:, 0], auv[:, 2])
    psi = np.interp(t, auv[:, 0], np.unwrap(auv[:, 3]))
    return xs, ys, xa, ya, psi


def _hydrophone_ranges(
    tracks: tuple[NDArray[np.float64], ...], depth_m: float, hyd: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Distance from each hydrophone to the beacon at each sample time (eq 13).

    Parameters
    ----------
    tracks : tuple of ndarray, shape (N,) each
        ``(xs, ys, xa, ya, psi)`` of :func:`_interpolated_tracks`.
    depth_m : float
        Depth of the AUV body origin, m (z down); the beacon is at the surface.
    hyd : ndarray, shape (H, 3)
        Body-frame hydrophone positions, m.

    Returns
    -------
    ndarray, shape (H, N)
        Distances, m.
    """
    xs, ys, xa, ya, psi = tracks
    c, s = np.cos(psi), np.sin(psi)
    bx, by, bz = hyd[:, 0:1], hyd[:, 1:2], hyd[:, 2:3]  # (H, 1)
    # eq (13): world = R(psi) body; the vector hydrophone -> beacon, (H, N)
    dx = xs - (xa + c * bx - s * by)
    dy = ys - (ya + s * bx + c * by)
    dz = 0.0 - (depth_m + bz)
    return np.sqrt(dx * dx + dy * dy + dz * dz)


def _received_tone(
    t: NDArray[np.float64],
    d: NDArray[np.float64],
    beacon: BeaconParams,
    cfg: AcousticChannelConfig,
    rng: np.random.Generator,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The noise-free tone at each hydrophone (eqs 1-3): attenuated, delayed, phase-offset.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    d : ndarray, shape (H, N)
        Hydrophone-beacon distances, m.
    beacon : BeaconParams
        Beacon tone (eq 1).
    cfg : AcousticChannelConfig
        Sound speed, spreading factor and phase uncertainty.
    rng : numpy.random.Generator
        Source of the per-sensor phase offsets phi_wi (H standard normals drawn).

    Returns
    -------
    amp : ndarray, shape (H, N)
        Received amplitude, units of ``beacon.amplitude``.
    x : ndarray, shape (H, N)
        Received signal, same units.
    """
    amp = np.asarray(
        received_amplitude(beacon.amplitude, d, beacon.freq_hz, cfg.spreading_kappa)
    )  # eq (3)
    phase_w = rng.standard_normal(size=(d.shape[0],)) * cfg.phase_uncertainty_std_rad  # phi_wi
    arg = 2.0 * np.pi * beacon.freq_hz * (t - d / cfg.sound_speed_mps)
    x = amp * np.sin(arg + beacon.phase0_rad + phase_w[:, None])  # eqs (1)-(2)
    return amp, x


def _with_noise(
    x: NDArray[np.float64],
    amp: NDArray[np.float64],
    cfg: AcousticChannelConfig,
    rng: np.random.Generator,
) -> NDArray[np.float64]:
    """``x`` plus the white Gaussian noise ``w_i`` of eq (2) at the configured SNR.

    Parameters
    ----------
    x : ndarray, shape (H, N)
        Noise-free signal (not modified).
    amp : ndarray, shape (H, N)
        Received amplitude; its mean over the buffer sets each hydrophone's noise level.
    cfg : AcousticChannelConfig
        ``snr_db`` and ``add_noise``.
    rng : numpy.random.Generator
        Source of the noise (H x N standard normals drawn, also when ``add_noise`` is off).

    Returns
    -------
    ndarray, shape (H, N)
        The noisy signal (``x`` itself when ``add_noise`` is off).
    """
    noise = rng.standard_normal(x.shape)
    if cfg.add_noise:
        snr_lin = 10.0 ** (cfg.snr_db / 10.0)
        a_ref = amp.mean(axis=1, keepdims=True)  # amplitude at each hydrophone's mean range
        sigma = a_ref / np.sqrt(2.0 * snr_lin)  # SNR = (A^2 / 2) / sigma^2
        x = x + sigma * noise
    return x


def _digitised(
    x: NDArray[np.float64], cfg: AcousticChannelConfig
) -> tuple[NDArray[np.float32] | NDArray[np.int16], float, bool]:
    """The DAQ's output: int16 ADC counts (saturating) or float32 samples.

    Parameters
    ----------
    x : ndarray, shape (H, N)
        Input signal, input units.
    cfg : AcousticChannelConfig
        ``quantize``, ``adc_bits`` and ``adc_full_scale``.

    Returns
    -------
    samples : ndarray, shape (H, N)
        int16 counts or float32 input units, read-only.
    gain : float
        Counts per input unit (1.0 for float).
    clipped : bool
        Whether any count was saturated.
    """
    if cfg.quantize:
        gain = cfg.gain_counts_per_unit
        top = float(2 ** (cfg.adc_bits - 1) - 1)
        bottom = -top - 1.0
        counts = np.rint(x * gain)
        clipped = bool(np.any(counts > top) or np.any(counts < bottom))
        samples: NDArray[np.float32] | NDArray[np.int16] = np.clip(counts, bottom, top).astype(
            np.int16
        )
    else:
        gain = 1.0
        clipped = False
        samples = x.astype(np.float32)
    samples.setflags(write=False)
    return samples, float(gain), clipped


def synthesize_buffer(
    t0_s: float,
    ship_track: NDArray[np.float64],
    auv_track: NDArray[np.float64],
    depth_m: float,
    beacon: BeaconParams,
    cfg: AcousticChannelConfig,
    rng: np.random.Generator,
) -> AcquiredBuffer:
    """Synthesise one buffer of every hydrophone (eqs 1-4).

    For sample time ``t_k = t0_s + k / fs`` and hydrophone i at world position
    ``p_i(t_k) = [x_auv, y_auv, depth_m] + R(psi) b_i`` (eq 13, ``b_i`` body position), the
    distance to the beacon at ``[x_ship, y_ship, 0]`` is ``d_i``, and the sample is
    ``A(d_i) sin(2 pi f (t_k - d_i / c) + phi0 + phi_wi) + w_i`` (eqs 1-2) with ``A`` from
    eqs (3)-(4). Both tracks are interpolated linearly per sample (heading unwrapped first) and
    held flat beyond their ends.

    Parameters
    ----------
    t0_s : float
        Time of the first sample, s.
    ship_track : ndarray, shape (n, 3)
        Rows ``[t_s, x_m, y_m]`` of the beacon (ship) position; times strictly increasing.
    auv_track : ndarray, shape (m, 4)
        Rows ``[t_s, x_m, y_m, psi_rad]`` of the AUV body origin; times strictly increasing.
    depth_m : float
        Depth of the AUV body origin, m (> 0, z down).
    beacon : BeaconParams
        Beacon tone (eq 1).
    cfg : AcousticChannelConfig
        Channel and DAQ parameters.
    rng : numpy.random.Generator
        Source of the phase offsets and noise (the only randomness).

    Returns
    -------
    AcquiredBuffer
        ``samples`` of shape (n_hydrophones, cfg.n_samples).

    Raises
    ------
    ValueError
        On malformed tracks or a non-positive / non-finite depth or time.
    """
    if not math.isfinite(t0_s):
        raise ValueError("t0_s: must be finite")
    if not (math.isfinite(depth_m) and depth_m > 0.0):
        raise ValueError("depth_m: must be finite and > 0")
    ship = _check_track(ship_track, 3, "ship_track")
    auv = _check_track(auv_track, 4, "auv_track")

    t = t0_s + np.arange(cfg.n_samples, dtype=np.float64) / cfg.fs_hz  # (N,)
    hyd = np.asarray(cfg.hydrophones_m, dtype=np.float64)  # (H, 3) body frame
    d = _hydrophone_ranges(_interpolated_tracks(t, ship, auv), depth_m, hyd)  # (H, N)
    amp, x = _received_tone(t, d, beacon, cfg, rng)  # eqs (1)-(3)
    samples, gain, clipped = _digitised(_with_noise(x, amp, cfg, rng), cfg)  # eq (2)
    return AcquiredBuffer(
        samples=samples, gain=gain, clipped=clipped, t0_s=float(t0_s), fs_hz=cfg.fs_hz
    )


__all__ = [
    "DEFAULT_HYDROPHONES_M",
    "AcousticChannelConfig",
    "AcquiredBuffer",
    "BeaconParams",
    "received_amplitude",
    "synthesize_buffer",
    "thorp_absorption_db_per_km",
    "transmission_loss_db",
]
