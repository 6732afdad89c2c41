"""What the physics allows a localisation to be: the tolerances of the checks of meaning.

The acquisition and localizer checks (:mod:`hil.bringup.acq_meaning`, :mod:`hil.bringup.meaning`)
judge a device's fixes not against a fixed distance but against the Cramer-Rao bound (CRB) of
the geometry and the SNR the buffers carry: a tone's phase cannot be measured better than
``sqrt(1 / (N SNR))`` rad (``services/localizer/core.py``, :func:`phase_crb_std_rad`), a
phase difference of two channels has the sum of their variances, eq (18) turns it into a path
difference (``lambda / (2 pi)`` per radian) and the Jacobian of the exact path differences
maps that onto the horizontal position (eqs 19-21). An error is then measured in standard
deviations of that bound, along the true direction to the ship (the range) and across it (the
bearing):

* a device is *unbiased* when the mean of its normalised errors is within ``bias_sigma``
  (1: a systematic error smaller than the noise of one fix, which then adds at most that
  noise again to the error);
* it is *efficient* when their spread is within ``spread_sigma`` times the bound (1.5: the
  localizer's FFT phase attains the CRB for a bin-centred tone, a windowed FFT costs about
  1.2).

(``AcqTolerances`` and ``LocTolerances`` hold the two numbers.)

A systematic error of the path differences is then fitted as a scale per pair
(:func:`fit_path_scale`): the bearing stays right and the range is too short or too long
(sound speed, baseline or tone frequency), or the scale is negative (a sign error).

Pure: arrays in, arrays out; nothing here reads a message.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from services.localizer.core import phase_crb_std_rad

PAIRS = ((0, 1), (2, 3))
"""The hydrophone pairs whose phase differences the localizer uses: 1-2 (body x), 3-4 (body
y), 0-based (docs/protocol.md, "Array geometry and channel order")."""


def hydrophone_ranges(
    e_b: NDArray[np.float64], depth_m: float | NDArray[np.float64], hyd: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Distance from each hydrophone to the beacon, for ship positions in the body frame.

    Parameters
    ----------
    e_b : ndarray, shape (n, 2)
        Horizontal position of the ship relative to the array centre, body x and y, m.
    depth_m : float or ndarray, shape (n,)
        Depth of the array centre below the beacon (m, > 0); the beacon is at the surface.
    hyd : ndarray, shape (H, 3)
        Hydrophone positions in the body frame (x fwd, y stbd, z down), m.

    Returns
    -------
    ndarray, shape (n, H)
        Distances, m.
    """
    e = np.atleast_2d(np.asarray(e_b, dtype=np.float64))
    h = np.broadcast_to(np.asarray(depth_m, dtype=np.float64), (len(e),))
    dx = e[:, 0:1] - hyd[None, :, 0]
    dy = e[:, 1:2] - hyd[None, :, 1]
    dz = -h[:, None] - hyd[None, :, 2]  # the beacon is h above the array centre (z down)
    return np.sqrt(dx * dx + dy * dy + dz * dz)


def path_differences(
    e_b: NDArray[np.float64], depth_m: float | NDArray[np.float64], hyd: NDArray[np.float64]
) -> NDArray[np.float64]:
    """The exact path differences ``d1 - d2`` and ``d3 - d4`` of eq (18), (n, 2) m.

    ``d1 - d2 > 0`` when hydrophone 2 (forward) is nearer the beacon, the sign of the
    localizer's ``dphi_12 = phi_2 - phi_1``.
    """
    d = hydrophone_ranges(e_b, depth_m, hyd)
    return np.column_stack([d[:, a] - d[:, b] for a, b in PAIRS])


def _path_jacobian(
    e_b: NDArray[np.float64], depth_m: NDArray[np.float64], hyd: NDArray[np.float64]
) -> NDArray[np.float64]:
    """d(path differences)/d(e_b), (n, 2, 2): row i the pair, column j the body axis."""
    e = np.atleast_2d(e_b)
    d = hydrophone_ranges(e, depth_m, hyd)  # (n, H)
    grad = (e[:, None, :] - hyd[None, :, :2]) / d[:, :, None]  # dd_i/de, (n, H, 2)
    return np.stack([grad[:, a] - grad[:, b] for a, b in PAIRS], axis=1)


def path_difference_variance(
    snr_linear: NDArray[np.float64], n_samples: int, wavelength_m: float
) -> NDArray[np.float64]:
    """Variance of each pair's measured path difference at the CRB, (n, 2) m^2.

    Parameters
    ----------
    snr_linear : ndarray, shape (n, 4)
        SNR ``A^2 / (2 sigma^2)`` of each channel, linear.
    n_samples : int
        Samples per channel N.
    wavelength_m : float
        ``c / f``, m.
    """
    var_phi = phase_crb_std_rad(np.asarray(snr_linear, dtype=np.float64), n_samples) ** 2
    var_dphi = np.column_stack([var_phi[:, a] + var_phi[:, b] for a, b in PAIRS])
    return var_dphi * (wavelength_m / (2.0 * math.pi)) ** 2  # eq (18)


def crb_covariance(
    e_b: NDArray[np.float64],
    depth_m: float | NDArray[np.float64],
    hyd: NDArray[np.float64],
    var_dd: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Covariance of the horizontal position at the CRB, ``J^-1 diag(var_dd) J^-T``.

    Parameters
    ----------
    e_b : ndarray, shape (n, 2)
        True horizontal position of the ship in the body frame, m.
    depth_m : float or ndarray, shape (n,)
        Depth, m.
    hyd : ndarray, shape (H, 3)
        Hydrophone positions, m.
    var_dd : ndarray, shape (n, 2)
        Variance of each pair's path difference (:func:`path_difference_variance`), m^2.

    Returns
    -------
    ndarray, shape (n, 2, 2)
        m^2; not finite where the geometry is singular (the ship on the horizon).
    """
    e = np.atleast_2d(np.asarray(e_b, dtype=np.float64))
    h = np.broadcast_to(np.asarray(depth_m, dtype=np.float64), (len(e),))
    jac = _path_jacobian(e, h, hyd)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        det = jac[:, 0, 0] * jac[:, 1, 1] - jac[:, 0, 1] * jac[:, 1, 0]
        inv = np.empty_like(jac)
        inv[:, 0, 0], inv[:, 1, 1] = jac[:, 1, 1] / det, jac[:, 0, 0] / det
        inv[:, 0, 1], inv[:, 1, 0] = -jac[:, 0, 1] / det, -jac[:, 1, 0] / det
        cov = np.einsum("nij,nj,nkj->nik", inv, var_dd, inv)
    return np.asarray(0.5 * (cov + np.swapaxes(cov, 1, 2)), dtype=np.float64)


@dataclass(frozen=True)
class Normalised:
    """Errors of fixes in standard deviations of the CRB, in range and in bearing.

    Attributes
    ----------
    radial : ndarray, shape (n,)
        ``(|e| - |e_true|) / sigma_u``, ``sigma_u`` the CRB's standard deviation along the
        true direction ``u`` to the ship (positive: the fix is too far).
    cross : ndarray, shape (n,)
        ``wrap(bearing(e) - bearing(e_true)) |e_true| / sigma_w``, ``sigma_w`` the CRB's
        standard deviation across ``u`` (positive: turned from body x towards body y); for a
        small error it is the error across the bearing, and a fix on the wrong side of the
        array is ``pi |e_true| / sigma_w`` off, not 0.
    sigma_radial_m, sigma_cross_m : ndarray, shape (n,)
        ``sigma_u``, ``sigma_w``, m.
    radial_m : ndarray, shape (n,)
        ``|e| - |e_true|``, m.
    true_range_m : ndarray, shape (n,)
        ``|e_true|``, the true horizontal distance to the ship, m.
    """

    radial: NDArray[np.float64]
    cross: NDArray[np.float64]
    sigma_radial_m: NDArray[np.float64]
    sigma_cross_m: NDArray[np.float64]
    radial_m: NDArray[np.float64]
    true_range_m: NDArray[np.float64]

    @property
    def n(self) -> int:
        return int(self.radial.size)

    def bias(self) -> tuple[float, float]:
        """Mean normalised error (radial, cross); nan without fixes."""
        if not self.n:
            return math.nan, math.nan
        return float(np.mean(self.radial)), float(np.mean(self.cross))

    def spread(self) -> tuple[float, float]:
        """Standard deviation of the normalised errors about their mean (radial, cross)."""
        if self.n < 2:
            return math.nan, math.nan
        return float(np.std(self.radial)), float(np.std(self.cross))

    def bias_allowed(self, bias_sigma: float, spread_sigma: float, which: int) -> float:
        """The largest mean normalised error accepted: ``bias_sigma`` plus three standard
        errors of the mean itself, ``3 s / sqrt(n)`` with ``s`` the spread but at most
        ``spread_sigma`` (a device with more scatter fails on its spread; its scatter must
        not excuse a bias), so that a device within the bound is not failed for the scatter
        of its own mean over a short run."""
        spread = self.spread()[which]
        if not math.isfinite(spread) or not self.n:
            return bias_sigma
        return bias_sigma + 3.0 * min(spread, spread_sigma) / math.sqrt(self.n)

    def relative_range_error(self) -> float:
        """Median of (fix range - true range) / true range: the range's scale error."""
        if not self.n:
            return math.nan
        return float(np.median(self.radial_m / self.true_range_m))

    def bearing_crb_deg(self) -> float:
        """Median standard deviation of the bearing at the CRB, degrees."""
        if not self.n:
            return math.nan
        return float(np.degrees(np.median(self.sigma_cross_m / self.true_range_m)))

    def mean_turn_deg(self) -> float:
        """Mean signed bearing error, degrees."""
        if not self.n:
            return math.nan
        return float(np.degrees(np.mean(self.cross * self.sigma_cross_m / self.true_range_m)))


def normalise(
    e: NDArray[np.float64],
    e_true: NDArray[np.float64],
    cov: NDArray[np.float64],
    min_range_m: float = 0.05,
) -> Normalised:
    """Errors of fixes ``e`` against ``e_true`` in CRB standard deviations.

    Parameters
    ----------
    e, e_true : ndarray, shape (n, 2)
        Fixes and the truth, body frame, m.
    cov : ndarray, shape (n, 2, 2)
        The CRB covariance at each (:func:`crb_covariance`), m^2.
    min_range_m : float
        Fixes with the ship nearer than this (horizontally) have no direction and are left
        out, as are those whose covariance is not finite and positive.

    Returns
    -------
    Normalised
        Only the rows kept.
    """
    e, e_true = np.atleast_2d(e), np.atleast_2d(e_true)
    rho = np.hypot(e_true[:, 0], e_true[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        u = e_true / rho[:, None]
    w = np.column_stack([-u[:, 1], u[:, 0]])
    var_u = np.einsum("ni,nij,nj->n", u, cov, u)
    var_w = np.einsum("ni,nij,nj->n", w, cov, w)
    keep = (rho >= min_range_m) & np.isfinite(var_u) & np.isfinite(var_w)
    keep &= (var_u > 0) & (var_w > 0)
    e, e_true, rho = e[keep], e_true[keep], rho[keep]
    su, sw = np.sqrt(var_u[keep]), np.sqrt(var_w[keep])
    along = np.hypot(e[:, 0], e[:, 1]) - rho
    turn = np.arctan2(e[:, 1], e[:, 0]) - np.arctan2(e_true[:, 1], e_true[:, 0])
    turn = np.angle(np.exp(1j * turn))  # wrapped to (-pi, pi]
    return Normalised(along / su, turn * rho / sw, su, sw, along, rho)


# ---------------------------------------------------------------------------------------------
# Scale of the path differences


@dataclass(frozen=True)
class PathScale:
    """The measured path differences against the true ones, fitted as ``dd = s dd_true``.

    Attributes
    ----------
    per_pair : tuple of 2 float
        Scale of pair 1-2 and of pair 3-4 (nan where the pair's geometry did not vary enough
        to measure it).
    per_pair_se : tuple of 2 float
        Their standard errors at the CRB.
    common, common_se : float
        One scale for both pairs and its standard error.
    n : int
        Buffers fitted.
    """

    per_pair: tuple[float, float]
    per_pair_se: tuple[float, float]
    common: float
    common_se: float
    n: int

    @property
    def measurable(self) -> bool:
        """The common scale is known to better than 5 % (the geometry showed the array a
        path difference several times the noise)."""
        return math.isfinite(self.common) and self.common_se < 0.05

    def deviates(self, k: float = 5.0) -> bool:
        """The common scale is ``k`` standard errors or more from 1."""
        return self.measurable and abs(self.common - 1.0) > k * self.common_se

    def pairs_differ(self, k: float = 5.0) -> bool:
        """The two pairs' scales differ by ``k`` combined standard errors or more."""
        (a, b), (sa, sb) = self.per_pair, self.per_pair_se
        if not (math.isfinite(a) and math.isfinite(b)):
            return False
        return abs(a - b) > k * math.hypot(sa, sb) and abs(a - b) > 0.01

    def negated(self) -> bool:
        """Both pairs' path differences have the wrong sign (a scale near -1)."""
        a, b = self.per_pair
        return all(math.isfinite(s) and -1.3 < s < -0.7 for s in (a, b))


def fit_path_scale(
    dd_meas: NDArray[np.float64], dd_true: NDArray[np.float64], var_dd: NDArray[np.float64]
) -> PathScale:
    """Weighted least-squares scale of the measured path differences, per pair and common.

    Parameters
    ----------
    dd_meas, dd_true : ndarray, shape (n, 2)
        Measured (``dphi lambda / (2 pi)``, eq 18) and true path differences, m.
    var_dd : ndarray, shape (n, 2)
        Their variance at the CRB, m^2 (the weights).

    Returns
    -------
    PathScale
    """
    m, t = np.atleast_2d(dd_meas), np.atleast_2d(dd_true)
    w = 1.0 / np.maximum(np.atleast_2d(var_dd), 1e-300)
    ok = np.all(np.isfinite(m) & np.isfinite(t) & np.isfinite(w), axis=1)
    m, t, w = m[ok], t[ok], w[ok]
    info = np.sum(w * t * t, axis=0)  # Fisher information of each pair's scale
    with np.errstate(divide="ignore", invalid="ignore"):
        per = np.sum(w * m * t, axis=0) / info
        se = 1.0 / np.sqrt(info)
    per = np.where(se < 0.5, per, np.nan)
    total = float(np.sum(info))
    common = float(np.sum(w * m * t) / total) if total > 0 else math.nan
    common_se = 1.0 / math.sqrt(total) if total > 0 else math.inf
    return PathScale(
        (float(per[0]), float(per[1])),
        (float(se[0]), float(se[1])),
        common,
        common_se,
        len(m),
    )


def describe_scale(
    scale: PathScale,
    sound_speed_mps: float,
    baselines_m: Sequence[float],
    freq_hz: float,
    measured_freq_hz: float | None,
) -> str:
    """A scale error in words, with its factor and what would cause it.

    ``s`` = measured / true path difference. The device's sound speed would be ``c / s``, its
    baseline ``s b``, its tone ``s f`` (eq 18: ``dphi = 2 pi f dd / c``, read back with the
    contract's ``c`` and ``f``). A tone measured off the beacon's frequency by about that
    factor names the tone; pairs scaled differently name the baselines.
    """
    s, se = scale.common, scale.common_se
    head = (
        f"a scale error of the path differences: {s:.3f} x the truth's (+- {se:.3f}, "
        f"{scale.n} buffers): the bearing is right, the range too "
        f"{'short' if s < 1 else 'long'}"
    )
    if measured_freq_hz is not None and abs(measured_freq_hz / freq_hz - s) < max(
        5 * se, 0.2 * abs(1 - s)
    ):
        return (
            f"{head}; the tone is at {measured_freq_hz:.2f} Hz, not the beacon's "
            f"{freq_hz:g} Hz (a device whose tone frequency is {s:.3f} x the beacon's)"
        )
    if scale.pairs_differ():
        (a, b) = scale.per_pair
        return (
            f"{head}; the pairs differ (1-2: {a:.3f} x, 3-4: {b:.3f} x): the hydrophone "
            f"baselines (1-2 {a * baselines_m[0]:.3f} m, 3-4 {b * baselines_m[1]:.3f} m "
            f"instead of {baselines_m[0]:g} and {baselines_m[1]:g} m)"
        )
    return (
        f"{head}; likely causes: the sound speed (the device's is {sound_speed_mps / s:.0f} "
        f"m/s, {1 / s:.3f} x the contract's {sound_speed_mps:g}), or both baselines "
        f"{s:.3f} x {baselines_m[0]:g} m, or the tone {s:.3f} x {freq_hz:g} Hz"
    )


# ---------------------------------------------------------------------------------------------
# The tone


def tone_frequency_hz(
    x: NDArray[np.float64], fs_hz: float, f0_hz: float, half_width_hz: float
) -> float:
    """Frequency of the strongest tone within ``f0 +- half_width`` of a buffer's channels.

    A zoomed DFT of the channel-summed power on a 0.5 Hz grid, refined on a 0.01 Hz one; the
    localizer's FFT has 20 Hz bins (fs / N), too coarse to see a tone a few per cent off.

    Parameters
    ----------
    x : ndarray, shape (C, N)
        Samples, input units.
    fs_hz, f0_hz, half_width_hz : float
        Sampling rate, the expected tone, the search half-width, Hz.

    Returns
    -------
    float
        Hz.
    """
    n = x.shape[1]
    t = np.arange(n) / fs_hz
    xc = x - x.mean(axis=1, keepdims=True)

    def power(freqs: NDArray[np.float64]) -> NDArray[np.float64]:
        basis = np.exp(-2j * np.pi * freqs[:, None] * t[None, :])  # (G, N)
        spec = xc @ basis.T  # (C, G)
        return np.asarray(np.sum(np.abs(spec) ** 2, axis=0), dtype=np.float64)

    coarse = np.arange(f0_hz - half_width_hz, f0_hz + half_width_hz + 1e-9, 0.5)
    coarse = coarse[coarse > 0]
    best = float(coarse[int(np.argmax(power(coarse)))])
    fine = np.arange(best - 0.5, best + 0.5 + 1e-9, 0.01)
    return float(fine[int(np.argmax(power(fine)))])


def circular_spread_rad(phases: NDArray[np.float64]) -> float:
    """Circular standard deviation ``sqrt(-2 ln R)`` of angles, rad (0 when all agree)."""
    if not phases.size:
        return math.nan
    r = float(np.abs(np.mean(np.exp(1j * phases))))
    return math.sqrt(max(-2.0 * math.log(max(r, 1e-300)), 0.0))
