"""Phase-difference localisation of the ship's beacon (Algorithm 1, eqs 18-21).

Channel order and array geometry: sensors 1, 2 at ``(-b12/2, 0, 0)``, ``(+b12/2, 0, 0)`` and
sensors 3, 4 at ``(0, -b34/2, 0)``, ``(0, +b34/2, 0)`` in the body frame (x forward, y
starboard, z down), the array centre being the body origin at depth ``depth_m``. The ship is on
the surface, so seen from the AUV it is "up" (negative body z).

With ``s`` the unit vector from the array centre to the beacon, ``cos(alpha) = s_x`` and
``cos(beta) = s_y``; ``dphi_12 = phi_2 - phi_1`` is positive when sensor 2 is nearer the source
(eq 18). Then ``|cos psi_inc| = sqrt(sin^2 alpha - cos^2 beta) = h / r`` and eq (21) returns the
horizontal relative position ``e_b`` of the ship in the AUV's body frame.

Eq (18) is a plane-wave (far-field) approximation. At the ranges of this problem (3.8-12 m
for a 2 m baseline) it underestimates the horizontal range by up to a few per cent, so by
default the far-field solution is refined with a few Newton steps on the exact spherical-wave
path differences (``LocalizerConfig.wave_model = "spherical"``); ``"plane"`` is the paper's
Algorithm 1 unchanged.

Pure: no I/O, inputs never modified, no NaN in any output.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from shared.config import require


class FixReason(enum.IntEnum):
    """Why a fix is (in)valid. Integer values are stable (they go on the wire)."""

    OK = 0
    """Valid fix."""
    LOW_SNR = 1
    """Some channel's estimated SNR is below ``min_snr_db``."""
    ARCCOS_DOMAIN = 2
    """``|v_a dphi / (2 pi f d)| > 1`` for a pair: eq (19) has no solution."""
    BELOW_HORIZON = 3
    """``cos^2 alpha + cos^2 beta >= 1``: no direction towards the surface fits (eq 21); also
    directions so near the horizon that the range would exceed ``max_range_m``."""
    NONFINITE_INPUT = 4
    """A sample, the depth or the gain is NaN or infinite."""
    CLIPPED = 5
    """The ADC saturated and ``reject_clipped`` is set."""
    STALE = 6
    """Set by the service adapter (buffer too old), never by :func:`localize`."""
    GATED = 7
    """Set by the service adapter (rejected by the Kalman gate), never by :func:`localize`."""
    INVALID_DEPTH = 8
    """``depth_m <= 0``: the geometry of eq (21) needs the AUV below the beacon."""
    NO_CONVERGENCE = 9
    """The spherical-wave refinement did not converge."""


@dataclass(frozen=True)
class LocalizerConfig:
    """Localiser parameters.

    Attributes
    ----------
    fs_hz : float
        Sampling rate, Hz (sets the FFT bin frequencies).
    sound_speed_mps : float
        Sound speed v_a, m/s.
    baseline_12_m, baseline_34_m : float
        Distances between sensors 1-2 (body x) and 3-4 (body y), m.
    min_snr_db : float
        Every channel's estimated SNR must reach this, dB, for a valid fix.
    expected_freq_hz : float or None
        Beacon frequency. When set, the peak is searched within ``+-freq_search_hz`` of it and
        this frequency is used in eq (19). When None the whole spectrum except DC is searched
        (as Algorithm 1) and the peak bin's frequency is used.
    freq_search_hz : float
        Half-width of the peak search band around ``expected_freq_hz``, Hz.
    wave_model : "spherical" or "plane"
        ``"plane"``: eqs (18)-(21) as in the paper. ``"spherical"``: the plane-wave solution
        refined by Newton steps on the exact path differences (removes the far-field bias).
    phase_uncertainty_std_rad : float
        Known std of the per-sensor phase offset (eq 2's phi_wi, calibration error); added to
        the CRB phase variance in the predicted covariance. It does not affect the estimate.
    reject_clipped : bool
        Declare a fix invalid (CLIPPED) when the buffer was saturated. Symmetric clipping keeps
        the phase of the fundamental, so the default is to keep such fixes.
    max_range_m : float
        Directions so close to the horizon that eq (21) puts the ship farther than this are
        reported as BELOW_HORIZON (a tiny phase error there moves the fix by kilometres).
    """

    fs_hz: float = 10_000.0
    sound_speed_mps: float = 1500.0
    baseline_12_m: float = 2.0
    baseline_34_m: float = 2.0
    min_snr_db: float = 3.0
    expected_freq_hz: float | None = 100.0
    freq_search_hz: float = 20.0
    wave_model: Literal["spherical", "plane"] = "spherical"
    phase_uncertainty_std_rad: float = 0.0
    reject_clipped: bool = False
    max_range_m: float = 500.0

    def __post_init__(self) -> None:
        require(math.isfinite(self.fs_hz) and self.fs_hz > 0.0, "fs_hz", "must be > 0")
        require(
            math.isfinite(self.sound_speed_mps) and self.sound_speed_mps > 0.0,
            "sound_speed_mps",
            "must be > 0",
        )
        require(
            math.isfinite(self.baseline_12_m) and self.baseline_12_m > 0.0,
            "baseline_12_m",
            "must be > 0",
        )
        require(
            math.isfinite(self.baseline_34_m) and self.baseline_34_m > 0.0,
            "baseline_34_m",
            "must be > 0",
        )
        require(math.isfinite(self.min_snr_db), "min_snr_db", "must be finite")
        if self.expected_freq_hz is not None:
            require(
                math.isfinite(self.expected_freq_hz)
                and 0.0 < self.expected_freq_hz < self.fs_hz / 2.0,
                "expected_freq_hz",
                "must be in (0, fs_hz / 2)",
            )
        require(
            math.isfinite(self.freq_search_hz) and self.freq_search_hz >= 0.0,
            "freq_search_hz",
            "must be >= 0",
        )
        require(self.wave_model in ("spherical", "plane"), "wave_model", "spherical or plane")
        require(
            math.isfinite(self.phase_uncertainty_std_rad) and self.phase_uncertainty_std_rad >= 0.0,
            "phase_uncertainty_std_rad",
            "must be >= 0",
        )
        require(
            math.isfinite(self.max_range_m) and self.max_range_m > 0.0,
            "max_range_m",
            "must be > 0",
        )


def _frozen(a: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.array(a, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class Fix:
    """One relative-position fix of the ship in the AUV body frame.

    The fix refers to the middle of the buffer, the centroid of its sample instants
    ``t0 + (N - 1) / (2 fs)`` (see :func:`window_mid_time_s`): the FFT phase of a tone whose
    phase drifts linearly over the window equals the phase at that instant.

    All fields are finite. An invalid fix has zeros where no value exists (e.g. ``e_b_m`` and
    ``range_m``); ``snr_db`` and ``channel_snr_db`` are reported whenever they were computed.

    Attributes
    ----------
    valid : bool
        True when ``reason`` is OK.
    reason : FixReason
        Why the fix is (in)valid.
    alpha_rad, beta_rad : float
        Angles between the direction to the beacon and body x, body y, rad, in [0, pi]: eq (19)
        with the plane-wave model, the angles of the refined direction with the spherical one.
    snr_db : float
        Mean channel SNR ``10 log10(mean_i SNR_i)``, dB.
    channel_snr_db : ndarray, shape (4,)
        Estimated SNR of each channel, dB.
    e_b_m : ndarray, shape (2,)
        Horizontal position of the ship relative to the AUV, body x and y, m (eq 21).
    range_m : float
        Slant range AUV-ship, m (``r`` of eq 20).
    aoa_std_rad : ndarray, shape (2,)
        Predicted std of ``alpha`` and ``beta`` from the phase CRB at the measured SNRs, rad.
    cov_e_m2 : ndarray, shape (2, 2)
        Predicted covariance of ``e_b_m`` (first-order propagation through eq 21), m^2.
        Symmetric positive semi-definite.
    dphi_rad : ndarray, shape (2,)
        Measured ``dphi_12`` and ``dphi_34`` wrapped to (-pi, pi], rad.
    freq_hz : float
        Frequency of the peak bin, Hz.
    """

    valid: bool
    reason: FixReason
    alpha_rad: float
    beta_rad: float
    snr_db: float
    channel_snr_db: NDArray[np.float64]
    e_b_m: NDArray[np.float64]
    range_m: float
    aoa_std_rad: NDArray[np.float64]
    cov_e_m2: NDArray[np.float64]
    dphi_rad: NDArray[np.float64]
    freq_hz: float


def window_mid_time_s(t0_s: float, n_samples: int, fs_hz: float) -> float:
    """Time a fix refers to: centroid of the buffer's sample instants, s.

    Parameters
    ----------
    t0_s : float
        Time of the first sample, s.
    n_samples : int
        Samples per channel.
    fs_hz : float
        Sampling rate, Hz.
    """
    return t0_s + (n_samples - 1) / (2.0 * fs_hz)


def phase_crb_std_rad(
    snr_linear: float | NDArray[np.float64], n_samples: int
) -> NDArray[np.float64]:
    """Cramer-Rao bound on the std of a tone's phase, known frequency.

    For ``A sin(2 pi f t + phi) + w``, ``w`` white Gaussian of variance sigma^2, N samples and
    unknown A, phi, the Fisher information of phi is ``N A^2 / (2 sigma^2) = N SNR`` (the
    amplitude/phase cross term vanishes over whole cycles), so ``std >= sqrt(1 / (N SNR))``
    with ``SNR = A^2 / (2 sigma^2)``. The FFT phase at a bin-centred tone attains it. The
    difference of two independent channels has the sum of the variances (2x for equal SNR).

    Parameters
    ----------
    snr_linear : float or ndarray
        SNR ``A^2 / (2 sigma^2)``, linear (> 0).
    n_samples : int
        Samples N.

    Returns
    -------
    ndarray, shape of ``snr_linear``
        Std of the phase, rad.
    """
    snr = np.maximum(np.asarray(snr_linear, dtype=np.float64), 1e-300)
    return np.sqrt(1.0 / (n_samples * snr))


_SNR_FLOOR_LIN = 1e-12  # reported as -120 dB when no tone is measurable
_NEWTON_MAX_ITER = 30
_NEWTON_TOL_M = 1e-10  # per metre of range


class _Solved(NamedTuple):
    """A position solved by eqs (18)-(21): ``e_b`` (m), the angles (rad) and the Jacobian
    ``(j11, j12, j21, j22)`` of the path differences with respect to ``e_b``."""

    e: NDArray[np.float64]
    alpha: float
    beta: float
    jac: tuple[float, float, float, float]


def _invalid(
    reason: FixReason,
    channel_snr_lin: NDArray[np.float64] | None = None,
    alpha: float = 0.0,
    beta: float = 0.0,
    dphi: NDArray[np.float64] | None = None,
    freq_hz: float = 0.0,
) -> Fix:
    if channel_snr_lin is None:
        ch_db = np.zeros(4)
        snr_db = 0.0
    else:
        ch_db = 10.0 * np.log10(channel_snr_lin)
        snr_db = float(10.0 * np.log10(np.mean(channel_snr_lin)))
    return Fix(
        valid=False,
        reason=reason,
        alpha_rad=float(alpha),
        beta_rad=float(beta),
        snr_db=snr_db,
        channel_snr_db=_frozen(ch_db),
        e_b_m=_frozen(np.zeros(2)),
        range_m=0.0,
        aoa_std_rad=_frozen(np.zeros(2)),
        cov_e_m2=_frozen(np.zeros((2, 2))),
        dphi_rad=_frozen(np.zeros(2) if dphi is None else dphi),
        freq_hz=float(freq_hz),
    )


def _valid_fix(
    solved: _Solved,
    range_m: float,
    channel_snr_lin: NDArray[np.float64],
    aoa_std: NDArray[np.float64],
    cov: NDArray[np.float64],
    dphi: NDArray[np.float64],
    freq_hz: float,
) -> Fix:
    return Fix(
        valid=True,
        reason=FixReason.OK,
        alpha_rad=solved.alpha,
        beta_rad=solved.beta,
        snr_db=float(10.0 * np.log10(np.mean(channel_snr_lin))),
        channel_snr_db=_frozen(10.0 * np.log10(channel_snr_lin)),
        e_b_m=_frozen(solved.e),
        range_m=range_m,
        aoa_std_rad=_frozen(aoa_std),
        cov_e_m2=_frozen(cov),
        dphi_rad=_frozen(dphi),
        freq_hz=freq_hz,
    )


def _path_diffs(
    ex: float, ey: float, h: float, b12: float, b34: float
) -> tuple[float, float, float, float, float, float]:
    """Exact path differences ``d1 - d2``, ``d3 - d4`` and their Jacobian wrt ``(ex, ey)``.

    Returns ``(f12, f34, j11, j12, j21, j22)``; scalar arithmetic, as this runs in a loop.
    """
    a12, a34 = b12 / 2.0, b34 / 2.0
    h2 = h * h
    d1 = math.sqrt((ex + a12) ** 2 + ey * ey + h2)
    d2 = math.sqrt((ex - a12) ** 2 + ey * ey + h2)
    d3 = math.sqrt(ex * ex + (ey + a34) ** 2 + h2)
    d4 = math.sqrt(ex * ex + (ey - a34) ** 2 + h2)
    j11 = (ex + a12) / d1 - (ex - a12) / d2
    j12 = ey / d1 - ey / d2
    j21 = ex / d3 - ex / d4
    j22 = (ey + a34) / d3 - (ey - a34) / d4
    return d1 - d2, d3 - d4, j11, j12, j21, j22


def _refine_spherical(
    ex: float, ey: float, dd12: float, dd34: float, h: float, b12: float, b34: float
) -> tuple[float, float, bool]:
    """Newton iterations for ``(ex, ey)`` matching the measured path differences exactly."""
    for _ in range(_NEWTON_MAX_ITER):
        f12, f34, j11, j12, j21, j22 = _path_diffs(ex, ey, h, b12, b34)
        r12, r34 = dd12 - f12, dd34 - f34
        # d1 - d2 cannot be computed better than a few ulps of the range
        scale = max(1.0, math.sqrt(ex * ex + ey * ey + h * h))
        if max(abs(r12), abs(r34)) <= 1e-13 * scale:
            return ex, ey, True
        det = j11 * j22 - j12 * j21
        if not (math.isfinite(det) and abs(det) > 1e-300):
            return ex, ey, False
        sx = (j22 * r12 - j12 * r34) / det
        sy = (j11 * r34 - j21 * r12) / det
        ex, ey = ex + sx, ey + sy
        if not (math.isfinite(ex) and math.isfinite(ey)):
            return ex, ey, False
        if max(abs(sx), abs(sy)) < _NEWTON_TOL_M * scale:
            return ex, ey, True
    return ex, ey, False


@functools.lru_cache(maxsize=32)
def _search_bins(
    n: int, fs_hz: float, expected_freq_hz: float | None, freq_search_hz: float
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Bin frequencies of an n-point rfft and the bins searched for the peak (read-only).

    Cached: they depend only on the buffer length and the configuration, and building the
    masks cost a third of the rest of :func:`localize`.
    """
    n_bins = n // 2 + 1
    df = fs_hz / n
    freqs = np.asarray(np.arange(n_bins) * df, dtype=np.float64)
    search = np.ones(n_bins, dtype=bool)
    search[0] = False  # DC carries no usable phase
    if expected_freq_hz is not None:
        search &= np.abs(freqs - expected_freq_hz) <= freq_search_hz + 1e-9 * df
        if not np.any(search):  # band narrower than a bin: take the nearest bin
            search[int(np.clip(round(expected_freq_hz / df), 1, n_bins - 1))] = True
    idx = np.flatnonzero(search)
    freqs.setflags(write=False)
    idx.setflags(write=False)
    return freqs, idx


@functools.lru_cache(maxsize=64)
def _noise_bins(n: int, k: int) -> NDArray[np.intp]:
    """Bins of an n-point rfft outside the peak k +-2, DC and Nyquist (read-only, cached)."""
    n_bins = n // 2 + 1
    idx = np.arange(n_bins)
    noise_bins = (np.abs(idx - k) > 2) & (idx > 0)
    if n % 2 == 0:
        noise_bins &= idx < n_bins - 1
    if np.count_nonzero(noise_bins) < 4:
        noise_bins = idx != k
    out = np.flatnonzero(noise_bins)
    out.setflags(write=False)
    return out


def _row_median(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.median(a, axis=1)`` for finite ``a``, bit for bit, at a third of its cost.

    The same selection (``np.partition`` at the middle index or indices) and the same mean
    of the two middle values for an even count, without np.median's generic machinery.
    """
    m = a.shape[1]
    h = m // 2
    if m % 2:
        return np.partition(a, h, axis=1)[:, h]
    part = np.partition(a, (h - 1, h), axis=1)
    return (part[:, h - 1] + part[:, h]) / 2.0


def _scaled_samples(
    samples: NDArray[np.floating] | NDArray[np.integer], depth_m: float, gain: float
) -> NDArray[np.float64] | FixReason:
    """The buffer in input units, or why it cannot give a fix.

    Parameters
    ----------
    samples : ndarray, shape (4, N)
        Channels 1-4, float input units or integer ADC counts (never modified).
    depth_m : float
        Depth of the array centre below the beacon, m.
    gain : float
        Counts per input unit.

    Returns
    -------
    ndarray, shape (4, N), or FixReason
        ``samples / gain`` as float64 (a new array), or NONFINITE_INPUT / INVALID_DEPTH.

    Raises
    ------
    ValueError
        When ``samples`` is not 2-D with 4 rows and at least 8 columns.
    """
    x_in = np.asarray(samples)
    if x_in.ndim != 2 or x_in.shape[0] != 4 or x_in.shape[1] < 8:
        raise ValueError(f"samples: must have shape (4, N >= 8), got {x_in.shape}")
    if not (math.isfinite(gain) and gain > 0.0):
        return FixReason.NONFINITE_INPUT
    x = x_in.astype(np.float64)  # a new array: the input is never touched
    if gain != 1.0:
        x /= gain
    if not (np.all(np.isfinite(x)) and math.isfinite(depth_m)):
        return FixReason.NONFINITE_INPUT
    if depth_m <= 0.0:
        return FixReason.INVALID_DEPTH
    return x


def _spectrum(x: NDArray[np.float64]) -> tuple[NDArray[np.complex128], NDArray[np.float64]]:
    """Real FFT of each channel, without a window, and its power (Algorithm 1, line 1).

    No window is applied: phase is what matters, and at the defaults (100 Hz, 500 samples at
    10 kHz) the tone is exactly 5 cycles, bin-centred, so the rectangular window is exact and
    the FFT phase attains the CRB. An off-bin tone shifts every channel's phase by the same
    amount, which cancels in the difference; only the small leakage of the negative-frequency
    image (relative size about ``sin(pi delta) / (pi (2 k + delta))`` for a tone ``delta`` bins
    off bin k) differs between channels. Example: a 1 m/s closing speed Doppler-shifts the
    tone by 0.07 Hz (0.003 bin), which costs about 0.2 mrad of phase difference, ~5 mm at 6 m.

    Parameters
    ----------
    x : ndarray, shape (4, N)
        Channels 1-4, input units.

    Returns
    -------
    spec : ndarray, complex, shape (4, N // 2 + 1)
        ``rfft`` of each channel.
    power : ndarray, shape (4, N // 2 + 1)
        ``|spec|^2``, (input units)^2; not finite for astronomically large samples.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        spec = np.fft.rfft(x, axis=1)  # (4, n // 2 + 1)
        power = spec.real**2 + spec.imag**2
    return spec, power


def _peak_bin(power: NDArray[np.float64], n: int, cfg: LocalizerConfig) -> tuple[int, float]:
    """Bin of the beacon's tone: the peak of the channel-summed power (Algorithm 1, line 2).

    The peak is taken from the power summed over the four channels, not per channel as in
    Algorithm 1: the phase difference is only meaningful when both phases come from the same
    bin, and the sum is the better (non-coherent) detector of the common tone at low SNR.

    Parameters
    ----------
    power : ndarray, shape (4, N // 2 + 1)
        Power spectrum of each channel.
    n : int
        Samples per channel N.
    cfg : LocalizerConfig
        Sets the bins searched (``expected_freq_hz``, ``freq_search_hz``) and ``fs_hz``.

    Returns
    -------
    k : int
        Peak bin.
    f_peak : float
        Its frequency, Hz.
    """
    freqs, search_idx = _search_bins(n, cfg.fs_hz, cfg.expected_freq_hz, cfg.freq_search_hz)
    total = power.sum(axis=0)
    k = int(search_idx[np.argmax(total[search_idx])])
    return k, float(freqs[k])


def _channel_snr(power: NDArray[np.float64], n: int, k: int) -> NDArray[np.float64]:
    """Estimated SNR of each channel at the peak bin, linear.

    Noise power per bin ``P_n`` = median of ``|X_k|^2`` over the bins outside the peak +-2
    bins, DC and Nyquist, divided by ln 2 (the median of an exponential variable is ln 2 times
    its mean; the median ignores leakage and interferers); signal power ``P_s`` = sum of
    ``|X_k|^2`` over the peak +-1 bins minus ``3 P_n`` (so an off-bin tone is not
    under-counted). With ``|X|^2 = (N A / 2)^2`` for the tone and ``N sigma^2`` per noise bin,
    ``SNR = A^2 / (2 sigma^2) = 2 P_s / (N P_n)``.

    Parameters
    ----------
    power : ndarray, shape (4, N // 2 + 1)
        Power spectrum of each channel.
    n : int
        Samples per channel N.
    k : int
        Peak bin.

    Returns
    -------
    ndarray, shape (4,)
        SNR ``A^2 / (2 sigma^2)`` of each channel, linear, clipped to [1e-12, 1e30].
    """
    n_bins = power.shape[1]
    p_noise = _row_median(power[:, _noise_bins(n, k)]) / math.log(2.0)
    sig_bins = slice(max(k - 1, 1), min(k + 2, n_bins))
    n_sig = sig_bins.stop - sig_bins.start
    p_sig = power[:, sig_bins].sum(axis=1) - n_sig * p_noise
    tiny = np.finfo(np.float64).tiny
    snr_lin = np.where(p_sig > 0.0, 2.0 * p_sig / (n * np.maximum(p_noise, tiny)), _SNR_FLOOR_LIN)
    return np.clip(snr_lin, _SNR_FLOOR_LIN, 1e30)


def _phase_differences(spec: NDArray[np.complex128], k: int) -> NDArray[np.float64]:
    """``dphi_12 = Phi_2 - Phi_1`` and ``dphi_34 = Phi_4 - Phi_3`` at bin k (Algorithm 1).

    Parameters
    ----------
    spec : ndarray, complex, shape (4, N // 2 + 1)
        ``rfft`` of each channel.
    k : int
        Peak bin.

    Returns
    -------
    ndarray, shape (2,)
        The two phase differences wrapped to (-pi, pi], rad.
    """
    phi = np.angle(spec[:, k])
    dphi = np.angle(np.exp(1j * np.array([phi[1] - phi[0], phi[3] - phi[2]])))  # (-pi, pi]
    if dphi[0] == -math.pi:
        dphi[0] = math.pi
    if dphi[1] == -math.pi:
        dphi[1] = math.pi
    return dphi


def _direction_cosines(
    dphi: NDArray[np.float64], lam: float, b12: float, b34: float
) -> tuple[NDArray[np.float64], float, float]:
    """Path differences (eq 18) and ``cos(alpha)``, ``cos(beta)`` (eq 19).

    Parameters
    ----------
    dphi : ndarray, shape (2,)
        ``dphi_12``, ``dphi_34``, rad.
    lam : float
        Wavelength ``v_a / f``, m.
    b12, b34 : float
        Baselines of the pairs 1-2 and 3-4, m.

    Returns
    -------
    dd : ndarray, shape (2,)
        Path differences ``d1 - d2``, ``d3 - d4``, m.
    u, v : float
        ``cos(alpha)``, ``cos(beta)``; outside [-1, 1] when eq (19) has no solution.
    """
    dd = dphi * lam / (2.0 * math.pi)  # path differences d1 - d2, d3 - d4 (eq 18)
    u, v = dd[0] / b12, dd[1] / b34  # cos(alpha), cos(beta) (eq 19)
    return dd, u, v


def _far_field_position(
    u: float, v: float, h: float, max_range_m: float
) -> tuple[NDArray[np.float64], float] | None:
    """Horizontal position of the ship from the direction cosines and the depth (eq 21).

    Parameters
    ----------
    u, v : float
        ``cos(alpha)``, ``cos(beta)``, each in [-1, 1].
    h : float
        Depth of the array centre below the beacon, m (> 0).
    max_range_m : float
        Farthest slant range accepted, m.

    Returns
    -------
    (e, den) or None
        ``e_b`` (ndarray, shape (2,), body x and y, m) and ``|cos psi_inc| = h / r``; None
        when no direction towards the surface fits or the range would exceed ``max_range_m``.
    """
    den2 = 1.0 - u * u - v * v  # sin^2 alpha - cos^2 beta = cos^2 psi_inc
    if den2 <= 0.0 or h / math.sqrt(den2) > max_range_m:
        return None
    den = math.sqrt(den2)
    return np.array([h * u / den, h * v / den]), den  # eq (21)


def _plane_jacobian(
    e: NDArray[np.float64], h: float, den: float, b12: float, b34: float
) -> tuple[float, float, float, float]:
    """Jacobian of the plane-wave path differences (eqs 18, 21) with respect to ``e_b``.

    Parameters
    ----------
    e : ndarray, shape (2,)
        ``e_b`` of eq (21), m.
    h : float
        Depth, m.
    den : float
        ``h / r``.
    b12, b34 : float
        Baselines, m.

    Returns
    -------
    tuple of float
        ``(j11, j12, j21, j22)``: d(d1 - d2)/d(ex, ey), d(d3 - d4)/d(ex, ey), dimensionless.
    """
    r3 = (h / den) ** 3
    j11, j12 = b12 * (e[1] ** 2 + h * h) / r3, -b12 * e[0] * e[1] / r3
    j21, j22 = -b34 * e[0] * e[1] / r3, b34 * (e[0] ** 2 + h * h) / r3
    return j11, j12, j21, j22


def _spherical_position(
    e: NDArray[np.float64], dd: NDArray[np.float64], h: float, b12: float, b34: float
) -> _Solved | None:
    """The far-field fix refined on the exact spherical-wave path differences.

    Parameters
    ----------
    e : ndarray, shape (2,)
        Far-field ``e_b`` of eq (21), m: the start of the Newton steps.
    dd : ndarray, shape (2,)
        Measured path differences ``d1 - d2``, ``d3 - d4`` (eq 18), m.
    h : float
        Depth, m.
    b12, b34 : float
        Baselines, m.

    Returns
    -------
    _Solved or None
        The refined ``e_b``, the angles of the refined direction to body x and y (consistent
        with ``e_b``) and the exact path differences' Jacobian there; None when the Newton
        steps did not converge.
    """
    ex, ey, converged = _refine_spherical(
        float(e[0]), float(e[1]), float(dd[0]), float(dd[1]), h, b12, b34
    )
    if not converged:
        return None
    _, _, j11, j12, j21, j22 = _path_diffs(ex, ey, h, b12, b34)
    # Report the angles of the refined direction, consistent with e_b.
    r_ref = math.sqrt(ex * ex + ey * ey + h * h)
    alpha, beta = math.acos(ex / r_ref), math.acos(ey / r_ref)
    return _Solved(np.array([ex, ey]), alpha, beta, (j11, j12, j21, j22))


def _predicted_covariance(
    snr_lin: NDArray[np.float64],
    n: int,
    lam: float,
    alpha: float,
    beta: float,
    jac: tuple[float, float, float, float],
    cfg: LocalizerConfig,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Predicted std of the angles and covariance of ``e_b`` from the phase CRB.

    The CRB phase variance of each channel (:func:`phase_crb_std_rad`, plus the known
    ``phase_uncertainty_std_rad``) gives that of the path differences; eq (19) maps it to the
    angles, the inverse Jacobian of the path differences to ``e_b`` (first order).

    Parameters
    ----------
    snr_lin : ndarray, shape (4,)
        SNR of each channel, linear.
    n : int
        Samples per channel N.
    lam : float
        Wavelength, m.
    alpha, beta : float
        Angles to body x and y, rad (in (0, pi) for a valid fix).
    jac : tuple of float
        ``(j11, j12, j21, j22)``, d(path differences)/d(e_b).
    cfg : LocalizerConfig
        Baselines and phase uncertainty.

    Returns
    -------
    aoa_std : ndarray, shape (2,)
        Std of ``alpha`` and ``beta``, rad.
    cov : ndarray, shape (2, 2)
        Covariance of ``e_b``, m^2, symmetric; either may be non-finite near the horizon.
    """
    b12, b34 = cfg.baseline_12_m, cfg.baseline_34_m
    var_phi = phase_crb_std_rad(snr_lin, n) ** 2 + cfg.phase_uncertainty_std_rad**2
    var_dphi = np.array([var_phi[0] + var_phi[1], var_phi[2] + var_phi[3]])
    var_dd = var_dphi * (lam / (2.0 * math.pi)) ** 2
    sin_a, sin_b = math.sin(alpha), math.sin(beta)  # > 0 for a valid fix (den2 > 0)
    aoa_std = np.sqrt(var_dd) / np.array([b12 * sin_a, b34 * sin_b])  # via eq (19)
    j11, j12, j21, j22 = jac
    det = j11 * j22 - j12 * j21
    jinv = np.array([[j22, -j12], [-j21, j11]]) / det
    cov = (jinv * var_dd) @ jinv.T  # J^-1 diag(var_dd) J^-T
    cov = 0.5 * (cov + cov.T)
    return aoa_std, cov


def _solve_position(
    dphi: NDArray[np.float64], h: float, lam: float, cfg: LocalizerConfig
) -> _Solved | tuple[FixReason, float, float]:
    """Position of the ship from the phase differences and the depth (eqs 18-21).

    Parameters
    ----------
    dphi : ndarray, shape (2,)
        ``dphi_12``, ``dphi_34``, rad.
    h : float
        Depth of the array centre below the beacon, m (> 0).
    lam : float
        Wavelength ``v_a / f``, m.
    cfg : LocalizerConfig
        Baselines, ``max_range_m`` and ``wave_model``.

    Returns
    -------
    _Solved or (FixReason, alpha, beta)
        The solution, or why there is none with the angles known by then (0 when not yet).
    """
    b12, b34 = cfg.baseline_12_m, cfg.baseline_34_m
    dd, u, v = _direction_cosines(dphi, lam, b12, b34)  # eqs (18), (19)
    if abs(u) > 1.0 or abs(v) > 1.0:
        return FixReason.ARCCOS_DOMAIN, 0.0, 0.0
    alpha, beta = math.acos(u), math.acos(v)  # eq (19)
    far = _far_field_position(u, v, h, cfg.max_range_m)  # eq (21)
    if far is None:
        return FixReason.BELOW_HORIZON, alpha, beta
    e, den = far
    # jac = d(path differences)/d(e); its inverse maps the path-difference noise to e.
    if cfg.wave_model == "spherical":
        refined = _spherical_position(e, dd, h, b12, b34)
        return (FixReason.NO_CONVERGENCE, alpha, beta) if refined is None else refined
    return _Solved(e, alpha, beta, _plane_jacobian(e, h, den, b12, b34))


def localize(
    samples: NDArray[np.floating] | NDArray[np.integer],
    depth_m: float,
    cfg: LocalizerConfig,
    gain: float = 1.0,
    *,
    clipped: bool = False,
) -> Fix:
    """Estimate the ship's body-frame relative position from one buffer (Algorithm 1).

    Its steps, a function each: FFT of each channel (:func:`_spectrum`), peak bin
    (:func:`_peak_bin`), SNR per channel (:func:`_channel_snr`), phase differences
    (:func:`_phase_differences`), position by eqs (18)-(21), optionally refined on the
    spherical-wave model (:func:`_solve_position`), predicted covariance
    (:func:`_predicted_covariance`).

    Parameters
    ----------
    samples : ndarray, shape (4, N)
        Channels 1-4; float input units or integer ADC counts.
    depth_m : float
        Depth of the array centre below the beacon, m (from the depth sensor).
    cfg : LocalizerConfig
        Parameters.
    gain : float
        Counts per input unit; samples are divided by it.
    clipped : bool
        The DAQ reported saturation (used only with ``cfg.reject_clipped``).

    Returns
    -------
    Fix
        Finite in every field; ``valid`` False with a ``reason`` when no fix exists.

    Raises
    ------
    ValueError
        When ``samples`` is not 2-D with 4 rows and at least 8 columns.
    """
    x = _scaled_samples(samples, depth_m, gain)
    if isinstance(x, FixReason):
        return _invalid(x)
    n = x.shape[1]
    spec, power = _spectrum(x)
    if not np.all(np.isfinite(power)):  # finite but astronomically large samples
        return _invalid(FixReason.NONFINITE_INPUT)
    k, f_peak = _peak_bin(power, n, cfg)
    snr_lin = _channel_snr(power, n, k)
    dphi = _phase_differences(spec, k)
    reject = functools.partial(_invalid, channel_snr_lin=snr_lin, dphi=dphi, freq_hz=f_peak)
    if cfg.reject_clipped and clipped:
        return reject(FixReason.CLIPPED)
    if np.any(10.0 * np.log10(snr_lin) < cfg.min_snr_db):
        return reject(FixReason.LOW_SNR)

    f_ac = cfg.expected_freq_hz if cfg.expected_freq_hz is not None else f_peak
    lam = cfg.sound_speed_mps / f_ac
    h = float(depth_m)
    solved = _solve_position(dphi, h, lam, cfg)
    if not isinstance(solved, _Solved):
        reason, alpha, beta = solved
        return reject(reason, alpha=alpha, beta=beta)
    e, alpha, beta, jac = solved
    range_m = float(math.sqrt(e[0] ** 2 + e[1] ** 2 + h * h))
    aoa_std, cov = _predicted_covariance(snr_lin, n, lam, alpha, beta, jac, cfg)
    if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(aoa_std))):
        return reject(FixReason.BELOW_HORIZON, alpha=alpha, beta=beta)
    return _valid_fix(solved, range_m, snr_lin, aoa_std, cov, dphi, f_peak)


__all__ = [
    "Fix",
    "FixReason",
    "LocalizerConfig",
    "localize",
    "phase_crb_std_rad",
    "window_mid_time_s",
]
